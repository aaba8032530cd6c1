"""ABC-LSPI end to end, in one process: the sequential reference of the service.

observe → ABC-RL (sample a model) → plan with LSPI in it → evaluate in the real
environment, next to the LSPI baseline on the observed data and the random
policy. Every stage draws from its own stream of the one seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from abcrl.allow import ANY, Allow
from abcrl.basis import RBFBasis
from abcrl.checks import check_choice, check_int, check_real
from abcrl.diagnostics import FIRST_DRAWS, diagnose, first_draws
from abcrl.envs.base import Simulator
from abcrl.limits import (
    check_data_size,
    check_job_size,
    check_judge_size,
)
from abcrl.lspi import LspiResult, LspiSettings
from abcrl.plain import from_plain, to_plain
from abcrl.planning import baseline, evaluate, plan
from abcrl.policies import Policy, RandomPolicy, policy_from_dict
from abcrl.priors import Prior
from abcrl.rejection import AbcResult, AbcSettings, abc_rl
from abcrl.rollout import Episodes, episodes_in_model, horizon_for, simulate, utility_range
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.statistics import (
    STATISTICS,
    SUMMARY_STATISTICS,
    FeatureSummary,
    UtilityStatistic,
    end_states,
    ends_scale,
    episode_summaries,
    feature_expectations,
    mean_summaries,
    summary_weights,
)
from abcrl.tickets import (
    EarlyRejection,
    LoggedPolicy,
    TicketJob,
    simulated_mix,
    simulator_errors,
    split_episodes,
)


@dataclass(frozen=True)
class SolveSettings:
    """The experiment's knobs; the defaults are the paper's Fig. 3 settings.

    See docs/algorithm.md#defaults.
    """

    n_dat: int = 100
    seed: int = 0
    abc: AbcSettings = field(default_factory=AbcSettings)
    n_trj: int = 100
    n_rol: int = 2000
    delta: float = 0.5
    statistic: str = "features"
    gamma: float = 0.99
    eval_episodes: int = 1000
    eval_horizon: int = 1000
    geometric: bool = False
    lspi: LspiSettings = field(default_factory=LspiSettings)

    def __post_init__(self) -> None:
        check_seed(self.seed)
        for name in ("n_dat", "n_trj", "n_rol", "eval_episodes", "eval_horizon"):
            check_int(name, getattr(self, name), low=1)
        check_real("gamma", self.gamma, low=0, high=1, low_open=True, high_open=True)
        if self.lspi.gamma != self.gamma:
            raise ValueError(
                f"lspi.gamma ({self.lspi.gamma}) must equal gamma ({self.gamma}): "
                "planning and evaluation share one discount"
            )
        check_choice("statistic", self.statistic, STATISTICS)
        if self.statistic in SUMMARY_STATISTICS and self.geometric:
            raise ValueError(
                f"the {self.statistic} statistic goes with the discounted episode model: "
                "drop --geometric"
            )
        check_real("delta", self.delta, low=0, high=1, low_open=True, high_open=True)
        if self.abc.nearest and self.statistic == "hoeffding":
            raise ValueError(
                "the nearest rule with the hoeffding statistic ranks draws as utility does (its "
                "bound term is the same for every draw) and reports ε below 0: use --statistic "
                "utility"
            )
        check_job_size(
            n_trj=self.n_trj,
            horizon=self.horizon,
            n_sam=self.abc.n_sam,
            max_rounds=1 if self.abc.nearest else self.abc.max_rounds,  # nearest: one level
            n_rol=self.n_rol,
        )
        check_data_size(n_dat=self.n_dat, horizon=self.horizon)
        check_judge_size("eval_episodes × eval_horizon", self.eval_episodes, self.eval_horizon)
        check_judge_size("select_episodes × H", self.lspi.select_episodes, self.horizon)

    @property
    def horizon(self) -> int:
        """H_sim for data and ABC episodes."""
        return horizon_for(self.gamma)

    def to_dict(self) -> dict[str, Any]:
        return to_plain(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SolveSettings:
        """The inverse of :meth:`to_dict` (a journaled run's settings, a result's, which
        also says ``horizon``); bad fields: ValueError."""
        d = dict(d)
        d.pop("horizon", None)
        for part in ("abc", "lspi"):  # written whole, always: a missing one is damage
            if part not in d:
                raise ValueError(f"not a SolveSettings dict: no {part!r}")
        return from_plain(cls, d)


def observe(
    sim: Simulator,
    n_dat: int,
    seed: int,
    *,
    horizon: int,
    gamma: float,
    policy: Policy | None = None,
) -> Episodes:
    """N_dat episodes of ``policy`` (default: the uniformly random one) in the real environment θ*.

    The episodes record which policy made them, as a logged history does.
    """
    policy = policy or RandomPolicy(sim.n_actions)
    episodes = episodes_in_model(
        sim,
        sim.theta_star_array(),
        n_dat,
        policy,
        stream(seed, Purpose.DATA),
        horizon=horizon,
        gamma=gamma,
        record=True,
    )
    return replace(episodes, policies=(policy,), policy=np.zeros(n_dat, dtype=np.int64))


def logged_policies(sim: Simulator, data: Episodes, n_trj: int) -> tuple[LoggedPolicy, ...]:
    """The data's policies with their episodes' count and mean utility, and each one's share
    of a ticket's N_trj simulated episodes (in the logged proportions).

    Episodes that do not say their policy (``data.policies`` empty) are of the uniformly
    random one, as every log before format version 2.
    """
    policies, index, used = _policy_index(sim, data)
    counts = tuple(int(np.sum(index == i)) for i in used)
    shares = split_episodes(n_trj, counts)
    return tuple(
        LoggedPolicy(policies[i], n, float(data.utility[index == i].mean()), m)
        for i, n, m in zip(used, counts, shares, strict=True)
    )


def _policy_index(sim: Simulator, data: Episodes) -> tuple[tuple[Policy, ...], np.ndarray, list]:
    """The data's policies, each episode's index among them, and the indices in use."""
    policies = data.policies or (RandomPolicy(sim.n_actions),)
    index = data.policy if data.policy is not None else np.zeros(data.utility.size, np.int64)
    return policies, index, [i for i in range(len(policies)) if np.any(index == i)]


#: Prior draws (N_trj episodes each) that set the features statistic's weights, and
#: whose state boxes bound the bases that are not a model's own.
PILOT_DRAWS = 200


def prior_basis(sim: Simulator, prior: Prior, settings: SolveSettings) -> RBFBasis:
    """The RBF grid over the union of the state boxes of the PILOT_DRAWS prior draws.

    The features statistic's summary and the LSPI baseline need a basis before
    any model is accepted; its bounds come from the prior (the draws of the
    pilot's streams), never from θ*, which only the real environment knows.
    """
    rngs = [stream(settings.seed, Purpose.PILOT, i) for i in range(PILOT_DRAWS)]
    low, high = sim.state_bounds(np.vstack([prior.sample(r, 1) for r in rngs]))
    return RBFBasis(low.min(axis=0), high.max(axis=0), settings.lspi.rbf_per_dim)


def feature_summary(
    sim: Simulator, data: Episodes, settings: SolveSettings, prior: Prior | None = None
) -> FeatureSummary:
    """The features statistic's inputs: each logged policy's mean summary, weights from a pilot.

    The pilot is PILOT_DRAWS prior draws from their own streams (seed, PILOT, i), each
    simulated under the logged policies as a ticket is, so the weights, and with them
    every distance, depend on the job alone.
    """
    if data.transitions is None:
        raise ValueError(f"the {settings.statistic} statistic needs the observed episodes' states")
    ends = settings.statistic == "ends"
    prior = prior or sim.default_prior()
    basis = prior_basis(sim, prior, settings)
    logged = logged_policies(sim, data, settings.n_trj)
    n = data.utility.size
    per_episode = episode_summaries(
        data.utility,
        feature_expectations(data.transitions, n, basis, settings.gamma),
        data.terminated if ends else None,
        end_states(data.transitions, n, sim.state_dim) if ends else None,
    )
    _, index, used = _policy_index(sim, data)
    observed = np.concatenate([per_episode[index == i].mean(axis=0) for i in used])
    mix = simulated_mix(logged)
    rngs = [stream(settings.seed, Purpose.PILOT, i) for i in range(PILOT_DRAWS)]
    theta = np.vstack([prior.sample(r, 1) for r in rngs])
    with simulator_errors(f"the features pilot ({PILOT_DRAWS} prior draws)", sim.name):
        ep = simulate(
            sim,
            np.repeat(theta, settings.n_trj, axis=0),
            mix,
            rngs,
            horizon=settings.horizon,
            gamma=settings.gamma,
            features=basis.features,
            ends=ends,
        )
    pilot = mean_summaries(
        episode_summaries(
            ep.utility, ep.feature_sums, ep.terminated if ends else None, ep.end_state
        ),
        PILOT_DRAWS,
        mix.counts,
    )
    per_policy = pilot.shape[1] // len(logged)
    scale = ends_scale(basis.n_features, basis.dim) if ends else np.ones(per_policy)
    weights = summary_weights(pilot) * np.tile(scale, len(logged))
    if len(logged) == 1:
        return FeatureSummary(basis, observed, weights, ends=ends)
    share = np.array([lp.n_dat for lp in logged], dtype=np.float64) / n
    weights *= np.repeat(np.sqrt(share), per_policy)  # each block's squares average
    whole = np.einsum("dpf,p->df", pilot.reshape(PILOT_DRAWS, len(logged), -1), share)
    log_weights = summary_weights(whole) * scale
    return FeatureSummary(basis, observed, weights, ends, share, log_weights)


def ticket_job(
    sim: Simulator,
    data: Episodes | Sequence[LoggedPolicy] | float,
    settings: SolveSettings,
    prior: Prior | None = None,
    *,
    features: FeatureSummary | None = None,
) -> TicketJob:
    """The ABC job for the observed episodes ``data``, for their logged policies (as a
    result's ``logged`` record holds them, :func:`logged_from_record`), or for a number:
    the mean utility of ``settings.n_dat`` episodes of the uniformly random policy.

    The features statistic needs the episodes themselves, or a summary already made
    from them (``features``).
    """
    if isinstance(data, Episodes):
        logged = logged_policies(sim, data, settings.n_trj)
    elif isinstance(data, (int, float)):
        random = RandomPolicy(sim.n_actions)
        logged = (LoggedPolicy(random, settings.n_dat, float(data), settings.n_trj),)
    else:
        logged = tuple(data)
    if settings.statistic in SUMMARY_STATISTICS and features is None:
        if not isinstance(data, Episodes):
            raise ValueError(f"the {settings.statistic} statistic needs the observed episodes")
        features = feature_summary(sim, data, settings, prior)
    elif settings.statistic not in SUMMARY_STATISTICS:
        features = None
    horizon = settings.horizon
    if settings.geometric:  # undiscounted sums of up to H rewards
        u_range = (sim.reward_range[1] - sim.reward_range[0]) * horizon
    else:
        u_range = utility_range(sim.reward_range, settings.gamma, horizon)
    return TicketJob(
        simulator=sim,
        prior=prior or sim.default_prior(),
        logged=logged,
        statistic=UtilityStatistic(settings.statistic, settings.delta, u_range),
        n_trj=settings.n_trj,
        horizon=horizon,
        gamma=settings.gamma,
        seed=settings.seed,
        geometric=settings.geometric,
        early_rejection=(
            EarlyRejection(settings.abc.epsilon, settings.abc.n_sam)
            # Its bounds are for utility; the nearest rule needs every distance.
            if settings.abc.early_rejection and features is None and not settings.abc.nearest
            else None
        ),
        features=features,
    )


#: How ABC-RL is run: in this process (the default) or on a cluster.
Sampler = Callable[[TicketJob, AbcSettings], AbcResult]
#: How the accepted model is planned in: (simulator, θ̂, settings) → LSPI result.
Planner = Callable[[Simulator, np.ndarray, "SolveSettings"], LspiResult]


def plan_locally(sim: Simulator, theta: np.ndarray, settings: SolveSettings) -> LspiResult:
    return plan(
        sim,
        theta,
        n_rol=settings.n_rol,
        horizon=settings.horizon,
        seed=settings.seed,
        settings=settings.lspi,
    )


def solve(
    sim: Simulator,
    settings: SolveSettings,
    prior: Prior | None = None,
    *,
    data: Episodes | None = None,
    sampler: Sampler = abc_rl,
    planner: Planner = plan_locally,
    on_abc: Callable[[AbcResult, LspiResult], None] | None = None,
) -> dict[str, Any]:
    """Run the whole experiment once; returns the JSON-ready result.

    ``data`` replaces the N_dat episodes drawn from the real environment (a
    logged history); ``sampler`` and ``planner`` let the distributed service
    run the same experiment with its workers.
    """
    t_start = time.perf_counter()
    if data is None:
        data = observe(
            sim, settings.n_dat, settings.seed, horizon=settings.horizon, gamma=settings.gamma
        )
    if data.utility.size != settings.n_dat:
        raise ValueError(
            f"settings.n_dat is {settings.n_dat} but the data has {data.utility.size} episodes"
        )
    data_utility = float(data.utility.mean())
    job = ticket_job(sim, data, settings, prior)

    t0 = time.perf_counter()
    accepted = sampler(job, settings.abc)
    n_sam = settings.abc.n_sam  # never more than a round's draws: as dear as one round, at most
    first = first_draws(job, accepted, n_sam if settings.abc.nearest else min(FIRST_DRAWS, n_sam))
    diagnostics = diagnose(
        first, accepted, job.prior, sim.param_names, bound=float(job.bounds.max()),
        nearest=settings.abc.nearest,
    )  # fmt: skip
    t1 = time.perf_counter()
    planned = planner(sim, accepted.theta, settings)
    if on_abc is not None:  # e.g. abcrl.files.outdir keeps every ticket and the policy
        on_abc(accepted, planned)
    t2 = time.perf_counter()
    # The features statistic already made this basis from the same prior draws.
    basis = job.features.basis if job.features is not None else None
    basis = basis or prior_basis(sim, prior or sim.default_prior(), settings)
    base = baseline(sim, data, basis, settings.lspi)
    t3 = time.perf_counter()
    ev = {
        "episodes": settings.eval_episodes,
        "horizon": settings.eval_horizon,
        "gamma": settings.gamma,
        "seed": settings.seed,
    }
    values = {
        "abc_lspi": evaluate(sim, planned.policy, **ev),
        "lspi": evaluate(sim, base.policy, **ev),
        "random": evaluate(sim, RandomPolicy(sim.n_actions), **ev),
    }
    t4 = time.perf_counter()
    return {
        "env": sim.name,
        "seed": settings.seed,
        "n_dat": settings.n_dat,
        "data_utility": data_utility,
        "statistic": settings.statistic,
        # The largest per-policy bound term (hoeffding's; 0 for the others).
        "statistic_bound": float(job.bounds.max()),
        "logged": logged_record(job.logged, job.bounds),
        **_features_record(job),
        "epsilon": accepted.epsilon,
        "rounds": accepted.rounds,
        "tickets_simulated": accepted.tickets_simulated,
        "accepted": {
            "ticket": accepted.ticket,
            "theta": accepted.theta.tolist(),
            "params": dict(zip(sim.param_names, accepted.theta.tolist(), strict=True)),
            "distance": accepted.distance,
            "utility": accepted.utility,
        },
        # The deciding round's lowest accepted tickets (abc.accept of them at most).
        "posterior": _posterior(accepted),
        "theta_star": list(sim.theta_star),
        "policy": {
            **_without_kind(planned.policy.to_dict()),
            "lspi_iterations": planned.iterations,
            "converged": planned.converged,
        },
        # LSPI on the log alone (the baseline): a policy the online loop may deploy.
        "lspi_policy": _without_kind(base.policy.to_dict()),
        "values": values,
        "diagnostics": diagnostics,
        "settings": _settings_dict(settings),
        "prior": (prior or sim.default_prior()).to_spec(),
        "seconds": {
            "data": t0 - t_start,
            "abc": t1 - t0,
            "planning": t2 - t1,
            "lspi": t3 - t2,
            "evaluation": t4 - t3,
            "total": t4 - t_start,
        },
    }


def _features_record(job: TicketJob) -> dict[str, Any]:
    """The features statistic's inputs, for the result (and for rebuilding the job from it)."""
    f = job.features
    if f is None:
        return {}
    record = {
        "basis": f.basis.to_dict(),
        "data": f.data.tolist(),
        "weights": f.weights.tolist(),
        "ends": f.ends,
        "pilot_draws": PILOT_DRAWS,
    }
    if f.shares is not None:
        record.update(shares=f.shares.tolist(), log_weights=f.log_weights.tolist())
    return {"statistic_features": record}


def logged_record(logged: Sequence[LoggedPolicy], bounds: np.ndarray) -> list[dict[str, Any]]:
    """The result's ``logged``: per logged policy, the policy (plain data), its episodes,
    their mean utility, its simulated episodes per ticket and its bound term."""
    return [
        {
            "policy": lp.policy.to_dict(),
            "episodes": lp.n_dat,
            "data_utility": lp.data_utility,
            "simulated": lp.n_trj,
            "bound": float(b),
        }
        for lp, b in zip(logged, bounds, strict=True)
    ]


def logged_from_record(record: Any, allow: Allow = ANY) -> tuple[LoggedPolicy, ...]:
    """The inverse of :func:`logged_record` (ValueError naming what is wrong)."""
    if not isinstance(record, list) or not record:
        raise ValueError("'logged' must be a non-empty list of logged policies")
    try:
        return tuple(
            LoggedPolicy(
                policy_from_dict(r["policy"], allow), r["episodes"], r["data_utility"],
                r["simulated"],
            )
            for r in record
        )  # fmt: skip
    except (KeyError, TypeError) as exc:
        raise ValueError(f"a logged policy record lacks {exc}") from None


def how_accepted(result: dict[str, Any]) -> str:
    """ "12 at ε=0.3 after 2 round(s), 1200 tickets simulated", or under the nearest rule
    "12, the first by number of the 20 nearest of 1000 draws (all within ε=0.3)"."""
    ticket, eps, n = result["accepted"]["ticket"], result["epsilon"], result["tickets_simulated"]
    if result["settings"]["abc"].get("nearest"):
        kept = len(result["posterior"]["ticket"])
        which = "the nearest" if kept == 1 else f"the first by number of the {kept} nearest"
        return f"{ticket}, {which} of {n} draws (all within ε={eps:g})"
    return f"{ticket} at ε={eps:g} after {result['rounds']} round(s), {n} tickets simulated"


def posterior_shortfall(result: dict[str, Any]) -> str | None:
    """A line for a result that kept fewer θ than ``--accept`` asked for, else None.

    The deciding round is the first that accepts anything; if ε₀ is small it
    accepts one ticket, and a one-point "posterior" should not pass unremarked.
    """
    asked = result["settings"]["abc"]["accept"]
    kept = len(result["posterior"]["ticket"])
    if asked <= 1 or kept >= asked:
        return None
    return (
        f"note: kept {kept} of --accept {asked}: the deciding round (ε = {result['epsilon']:g}) "
        f"accepted {kept}; for a larger sample raise --epsilon or --nsam"
    )


def _posterior(accepted: AbcResult) -> dict[str, list]:
    post = accepted.posterior
    return {
        "ticket": post.ticket.tolist(),
        "theta": post.theta.tolist(),
        "distance": post.distance.tolist(),
        "utility": post.utility.tolist(),
    }


def _without_kind(policy: dict[str, Any]) -> dict[str, Any]:
    """The returned policy is always linear-greedy: its record says so by its basis."""
    return {k: v for k, v in policy.items() if k != "kind"}


def _settings_dict(settings: SolveSettings) -> dict[str, Any]:
    d = settings.to_dict()
    d["horizon"] = settings.horizon
    return d
