"""A ticket job to and from its wire form: the job spec samplers fetch.

The spec names a simulator registered on the worker; it never carries code.
"""

from __future__ import annotations

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.net.codec import ProtocolError, encode_array
from abcrl.policies import RandomPolicy
from abcrl.priors import prior_from_spec
from abcrl.statistics import FeatureSummary, UtilityStatistic
from abcrl.tickets import EarlyRejection, TicketJob


def job_to_wire(job_id: str, job: TicketJob) -> dict:
    st = job.statistic
    wire = {
        "job": job_id,
        "simulator": envs.spec_of(job.simulator),
        "prior": job.prior.to_spec(),
        "policy": {"kind": "random", "n_actions": job.policy.n_actions},
        "data_utility": float(job.data_utility),
        "statistic": {
            "name": st.name,
            "n_dat": st.n_dat,
            "n_trj": st.n_trj,
            "delta": float(st.delta),
            "u_range": float(st.u_range),
        },
        "n_trj": job.n_trj,
        "horizon": job.horizon,
        "gamma": float(job.gamma),
        "seed": job.seed,
        "geometric": bool(job.geometric),
    }
    config = envs.config_of(job.simulator)
    if config is not None:
        wire["simulator_config"] = config
    if job.early_rejection is not None:
        er = job.early_rejection
        wire["early_rejection"] = {"epsilon0": float(er.epsilon0), "n_sam": er.n_sam}
    if job.features is not None:
        f = job.features
        wire["features"] = {
            "basis": f.basis.to_dict(),
            "data": encode_array(f.data, "<f8"),  # nested: encode() does the top level only
            "weights": encode_array(f.weights, "<f8"),
        }
    return wire


def _features(spec: dict | None) -> FeatureSummary | None:
    if spec is None:
        return None
    return FeatureSummary(RBFBasis.from_dict(spec["basis"]), spec["data"], spec["weights"])


def job_from_wire(spec: dict, allow: envs.Allow = envs.BUILT_INS) -> TicketJob:
    """Rebuild a validated spec; an unknown simulator or an inconsistent job is a ProtocolError.

    A simulator module ``allow`` does not permit raises SimulatorNotAllowed, unimported.
    """
    try:
        sim = envs.make(spec["simulator"], allow, spec.get("simulator_config"))
        prior = prior_from_spec(spec["prior"])
        if spec["policy"]["n_actions"] != sim.n_actions:
            raise ValueError(f"{sim.name} has {sim.n_actions} actions")
        return TicketJob(
            simulator=sim,
            prior=prior,
            policy=RandomPolicy(spec["policy"]["n_actions"]),
            data_utility=spec["data_utility"],
            statistic=UtilityStatistic(**spec["statistic"]),
            n_trj=spec["n_trj"],
            horizon=spec["horizon"],
            gamma=spec["gamma"],
            seed=spec["seed"],
            geometric=spec["geometric"],
            early_rejection=(
                EarlyRejection(**spec["early_rejection"]) if "early_rejection" in spec else None
            ),
            features=_features(spec.get("features")),
        )
    except envs.SimulatorNotAllowed:
        raise
    except ValueError as exc:
        raise ProtocolError("field", f"job_spec: {exc}") from None
