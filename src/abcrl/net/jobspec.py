"""A ticket job to and from its wire form: the job spec samplers fetch.

The spec names a simulator registered on the worker; it never carries code.
"""

from __future__ import annotations

from abcrl import envs
from abcrl.allow import NotAllowed
from abcrl.basis import RBFBasis
from abcrl.code_id import code_id
from abcrl.net.codec import ProtocolError, encode_array
from abcrl.policies import policy_from_dict
from abcrl.priors import prior_from_spec
from abcrl.proposal import Proposal
from abcrl.statistics import FeatureSummary, UtilityStatistic
from abcrl.tickets import EarlyRejection, LoggedPolicy, TicketJob


def job_to_wire(job_id: str, job: TicketJob) -> dict:
    st = job.statistic
    wire = {
        "job": job_id,
        "simulator": envs.spec_of(job.simulator),
        "prior": job.prior.to_spec(),
        # Each logged policy as plain data (a user's class by its import path and params).
        "logged": [
            {
                "policy": lp.policy.to_dict(),
                "n_dat": lp.n_dat,
                "data_utility": float(lp.data_utility),
                "n_trj": lp.n_trj,
            }
            for lp in job.logged
        ],
        "statistic": {"name": st.name, "delta": float(st.delta), "u_range": float(st.u_range)},
        "n_trj": job.n_trj,
        "horizon": job.horizon,
        "gamma": float(job.gamma),
        "seed": job.seed,
        "geometric": bool(job.geometric),
        "engine": job.engine,
        "code": code_id(),  # a sampler running other code refuses the job
    }
    config = envs.config_of(job.simulator)
    if config is not None:
        wire["simulator_config"] = config
    if job.early_rejection is not None:
        er = job.early_rejection
        wire["early_rejection"] = {"epsilon0": float(er.epsilon0), "n_sam": er.n_sam}
    if job.proposal is not None:  # ABC-SMC's generation g ≥ 1
        pr = job.proposal
        wire["proposal"] = {
            "generation": int(pr.generation),
            "theta": encode_array(pr.theta, "<f8"),
            "weights": encode_array(pr.weights, "<f8"),
            "chol": encode_array(pr.chol, "<f8"),
        }
    if job.features is not None:
        f = job.features
        wire["features"] = {
            "basis": f.basis.to_dict(),
            "data": encode_array(f.data, "<f8"),  # nested: encode() does the top level only
            "weights": encode_array(f.weights, "<f8"),
            "ends": f.ends,
            "stride": f.stride,
        }
        if f.shares is not None:
            wire["features"]["shares"] = encode_array(f.shares, "<f8")
            wire["features"]["log_weights"] = encode_array(f.log_weights, "<f8")
    return wire


def _features(spec: dict | None) -> FeatureSummary | None:
    if spec is None:
        return None
    basis = RBFBasis.from_dict(spec["basis"])
    return FeatureSummary(
        basis, spec["data"], spec["weights"], spec["ends"],
        spec.get("shares"), spec.get("log_weights"), spec["stride"],
    )  # fmt: skip


def _proposal(spec: dict | None) -> Proposal | None:
    if spec is None:
        return None
    return Proposal(spec["generation"], spec["theta"], spec["weights"], spec["chol"])


def job_from_wire(spec: dict, allow: envs.Allow = envs.BUILT_INS) -> TicketJob:
    """Rebuild a validated spec; an unknown simulator or an inconsistent job is a ProtocolError.

    A simulator or policy module ``allow`` does not permit raises NotAllowed, unimported.
    """
    try:
        sim = envs.make(spec["simulator"], allow, spec.get("simulator_config"))
        prior = prior_from_spec(spec["prior"])
        logged = tuple(
            LoggedPolicy(policy_from_dict(lp["policy"], allow), lp["n_dat"], lp["data_utility"],
                         lp["n_trj"])
            for lp in spec["logged"]
        )  # fmt: skip
        return TicketJob(
            simulator=sim,
            prior=prior,
            logged=logged,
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
            proposal=_proposal(spec.get("proposal")),
            engine=spec["engine"],
        )
    except NotAllowed:
        raise
    except ValueError as exc:
        raise ProtocolError("field", f"job_spec: {exc}") from None
