"""``--out DIR``: a job's results on disk, for ``abcrl report DIR`` and for you.

DIR/result.json   the JSON result (as ``--json`` prints it)
DIR/run.json      the simulator, its parameters, θ* and the prior (plain data)
DIR/tickets.npz   every simulated ticket of the rounds ABC tried: ticket, theta,
                  utility, distance, complete (False: stopped early, distance
                  a lower bound), epsilon (its round's threshold). A cluster's
                  samplers may have run into the next round before the
                  decision reached them; those tickets count in
                  tickets_simulated but are not kept here.
DIR/posterior.npz the accepted tickets kept (``--accept K``), same arrays
DIR/policy.npz    the returned policy: basis low/high/k and weights
DIR/journal.sqlite the job spec and every ticket result (abcrl.journal), as a
                  coordinator's journal holds them

Every file is written whole or not at all (abcrl.atomic); nothing is pickled.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from abcrl import atomic
from abcrl.abc import AbcResult, round_epsilon
from abcrl.envs import Simulator, spec_of
from abcrl.lspi import LspiResult
from abcrl.priors import Prior
from abcrl.statistics import FeatureSummary
from abcrl.tickets import TicketResults


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    with atomic.atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)


def _tickets(res: TicketResults, epsilon0: float, n_sam: int) -> dict[str, np.ndarray]:
    return {
        "ticket": res.ticket,
        "theta": res.theta,
        "utility": res.utility,
        "distance": res.distance,
        "complete": res.complete,
        "epsilon": round_epsilon(epsilon0, res.ticket // n_sam),
    }


def write_out(
    out: str | Path,
    result: dict,
    abc: AbcResult,
    planned: LspiResult,
    sim: Simulator,
    prior: Prior,
) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = result["settings"]["abc"]
    e0, n_sam = s["epsilon"], s["n_sam"]
    run = {
        "simulator": spec_of(sim),
        "name": sim.name,
        "param_names": list(sim.param_names),
        "theta_star": list(sim.theta_star),
        "state_names": list(sim.state_names),
        "n_actions": sim.n_actions,
        "prior": prior.to_spec(),
        "n_sam": n_sam,
        "epsilon0": e0,
    }
    atomic.write_text(out / "run.json", json.dumps(run, indent=1))
    if abc.tickets is not None:
        tried = abc.tickets.take(abc.tickets.ticket < abc.rounds * n_sam)
        _save_npz(out / "tickets.npz", **_tickets(tried, e0, n_sam))
    _save_npz(out / "posterior.npz", **_tickets(abc.posterior, e0, n_sam))
    basis = planned.policy.basis
    _save_npz(
        out / "policy.npz",
        low=basis.low,
        high=basis.high,
        k=np.array(basis.k),
        weights=np.asarray(planned.policy.weights),
    )
    _journal(out / "journal.sqlite", result, abc, sim, prior)
    atomic.write_text(out / "result.json", json.dumps(result, indent=1))


def _journal(path: Path, result: dict, abc: AbcResult, sim: Simulator, prior: Prior) -> None:
    """The job as a journal: its spec (rebuilt from the result's settings) and its tickets."""
    from abcrl.journal import Journal
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.solve import SolveSettings, real_basis, ticket_job

    settings = SolveSettings.from_dict(result["settings"])
    job_id = result.get("job") or "job-local"
    features = None
    if "statistic_features" in result:  # rebuilt from the result, not from a second pilot
        sf = result["statistic_features"]
        basis = real_basis(sim, settings.lspi.rbf_per_dim)
        features = FeatureSummary(basis, sf["data"], sf["weights"])
    job = ticket_job(sim, result["data_utility"], settings, prior, features=features)
    spec = encode("job_spec", job_to_wire(job_id, job))
    path.unlink(missing_ok=True)
    with Journal(path) as journal:
        journal.start(job_id, spec, {"env": spec_of(sim), "settings": settings.to_dict()},
                      sim.n_params)  # fmt: skip
        if abc.tickets is not None:
            journal.add(job_id, abc.tickets)
        journal.finish(job_id, result)
