"""ABC-LSPI end to end, in one process: the sequential reference of the service.

observe → ABC-RL (sample a model) → plan with LSPI in it → evaluate in the real
environment, next to the LSPI baseline on the observed data and the random
policy. Every stage draws from its own stream of the one seed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from abcrl.allow import ANY, Allow
from abcrl.auto_stride import (
    AUTO,
    AUTO_MIN_EPISODES,
    AUTO_STRIDE_NOISE,
    choose_stride,
    stride_setting,
)
from abcrl.basis import RBFBasis
from abcrl.checks import check_choice, check_int, check_real
from abcrl.diagnostics import FIRST_DRAWS, diagnose, first_draws
from abcrl.envs.base import Simulator
from abcrl.fqi import FqiSettings, require_sklearn
from abcrl.kernels.engine import ENGINES, simulate_on
from abcrl.kernels.engine import unsupported as fast_unsupported
from abcrl.limits import (
    MAX_PLAN_MODELS,
    check_data_size,
    check_job_size,
    check_judge_size,
    check_lspi_size,
)
from abcrl.lspi import LspiSettings
from abcrl.plain import from_plain, to_plain
from abcrl.planning import PLANNERS, Planned, baseline, evaluate_all, plan_model
from abcrl.policies import LinearGreedyPolicy, Policy, RandomPolicy, policy_from_dict
from abcrl.policy_mix import PolicyMix
from abcrl.priors import Prior
from abcrl.rejection import AbcResult, AbcSettings, abc_rl
from abcrl.rollout import Episodes, episodes_in_model, horizon_for, log_horizon, utility_range
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.smc import SmcSettings, abc_smc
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
    split_episodes,
)
from abcrl.user_errors import SimulatorError, simulator_errors
from abcrl.value_iteration import GridSettings, check_grid_size

#: How models are accepted: the paper's rejection sampler, or ABC-SMC.
SAMPLERS = ("rejection", "smc")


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
    #: ``features`` and ``ends`` take ψ at every m-th step (1: every step): m times
    #: less of their cost, a little less information (docs/algorithm.md#features);
    #: ``"auto"``: the stride the log shows costs little (abcrl.auto_stride).
    feature_stride: int | str = AUTO
    lspi: LspiSettings = field(default_factory=LspiSettings)
    #: How the accepted model is planned in (abcrl.planning.PLANNERS).
    planner: str = "lspi"
    grid: GridSettings = field(default_factory=GridSettings)
    fqi: FqiSettings = field(default_factory=FqiSettings)
    #: Plan in the first K models of the posterior sample pooled (1: the paper's one
    #: accepted model, Thompson's step).
    plan_models: int = 1
    #: How models are accepted (SAMPLERS): rejection with ε doubling (the paper's), or
    #: ABC-SMC (abcrl.smc) with ``smc``'s settings.
    sampler: str = "rejection"
    smc: SmcSettings = field(default_factory=SmcSettings)
    #: Which engine simulates the tickets (abcrl.kernels.engine.ENGINES): the reference,
    #: or the fast one (compiled kernels for the built-in domains; other numbers).
    engine: str = "reference"

    def __post_init__(self) -> None:
        check_seed(self.seed)
        check_choice("engine", self.engine, ENGINES)
        check_choice("planner", self.planner, PLANNERS)
        if self.planner != "value-iteration" and self.grid != GridSettings():
            raise ValueError(
                f"grid settings ({_changed(self.grid)}) are value iteration's: "
                f"with --planner {self.planner} they would do nothing"
            )
        if self.planner != "fqi" and self.fqi != FqiSettings():
            raise ValueError(
                f"fqi settings ({_changed(self.fqi)}) are fitted Q-iteration's: "
                f"with --planner {self.planner} they would do nothing"
            )
        check_int("plan_models", self.plan_models, low=1, high=MAX_PLAN_MODELS)
        check_choice("sampler", self.sampler, SAMPLERS)
        if self.sampler == "rejection" and self.smc != SmcSettings():
            raise ValueError(
                f"smc settings ({_changed(self.smc)}) are ABC-SMC's: with --sampler rejection "
                "they would do nothing"
            )
        if self.sampler == "smc":
            # block: speed only; early rejection: generations g ≥ 1 stop tickets at ε_g
            rejection_only = replace(
                self.abc, block=AbcSettings().block, early_rejection=AbcSettings().early_rejection
            )
            if rejection_only != AbcSettings():
                raise ValueError(
                    f"abc settings ({_changed(rejection_only)}) are the rejection sampler's: "
                    "with --sampler smc they would do nothing (its generations are set by "
                    "--smc-population, --smc-quantile and --smc-generations)"
                )
            self.smc.check_size(1)  # the tickets; the kernel's size once θ's is known
            if self.statistic == "hoeffding":
                raise ValueError(
                    "ABC-SMC with the hoeffding statistic: its distances are shifted by the "
                    "bound term, so ε's quantiles fall below 0 and no generation follows the "
                    "first; use --statistic utility (the same ranking) or features"
                )
        kept = self.smc.population if self.sampler == "smc" else self.abc.accept
        if self.plan_models > kept:
            which = "smc population" if self.sampler == "smc" else "accept"
            raise ValueError(
                f"plan_models = {self.plan_models} is larger than the posterior sample "
                f"({which} = {kept}): keep at least as many models"
                + (" (--accept)" if self.sampler == "rejection" else "")
            )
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
        if self.engine == "fast" and self.geometric:
            raise ValueError(
                "the fast engine runs the discounted episode model only: drop --geometric or "
                "use --engine reference"
            )
        check_real("delta", self.delta, low=0, high=1, low_open=True, high_open=True)
        stride_setting(self.feature_stride, "feature_stride")
        if self.feature_stride != AUTO and self.statistic not in SUMMARY_STATISTICS:
            raise ValueError(
                f"feature_stride = {self.feature_stride} (--feature-stride, "
                "statistic.feature_stride) applies to the features and ends statistics only: "
                f"with statistic {self.statistic} it would do nothing, so leave it out"
            )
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

    def check_planning(
        self, sim: Simulator, prior: Prior | None = None, plans_here: bool = True
    ) -> None:
        """ValueError if the planner cannot plan in ``sim`` (its models drawn from
        ``prior``, default the simulator's), or ABC-SMC's proposals would not fit, within
        the limits. ``plans_here``: this machine plans (not a remote cluster's planners,
        which check their own dependencies)."""
        if self.sampler == "smc":
            self.smc.check_size(sim.n_params)
        k_and_dim = (self.lspi.rbf_per_dim, sim.state_dim)
        # the LSPI baseline on the observed data, whatever the planner
        check_lspi_size("N_dat × H", self.n_dat * self.horizon, *k_and_dim, sim.n_actions)
        if self.planner == "lspi":
            check_lspi_size("N_rol × H", self.n_rol * self.horizon, *k_and_dim, sim.n_actions)
        if self.planner == "value-iteration":
            low, high = (prior or sim.default_prior()).support()
            cost = sim.step_cost(np.asarray(low), np.asarray(high))
            check_grid_size(self.grid, sim.state_dim, sim.n_actions, self.plan_models, cost)
        if self.planner == "fqi" and plans_here:
            require_sklearn()  # checked where the job is given, not after its ABC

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
        if d.get("statistic", cls.statistic) in SUMMARY_STATISTICS:
            d.setdefault("feature_stride", 1)  # before strides, ψ was taken at every step
        elif d.get("feature_stride", 1) == 1:
            d["feature_stride"] = AUTO  # 1 until auto came: it did nothing there
        if d.get("feature_stride") == 0:
            d["feature_stride"] = AUTO  # auto's first encoding (2026-12-25)
        for part in ("abc", "lspi"):  # written whole, always: a missing one is damage
            # (grid and planner came later: a result without them planned with LSPI)
            if part not in d:
                raise ValueError(f"not a SolveSettings dict: no {part!r}")
        return from_plain(cls, d)


def _changed(settings: Any) -> str:
    """ "cells 51, samples 4": the fields of a settings object that differ from the defaults."""
    default = type(settings)()
    return ", ".join(
        f"{f} {getattr(settings, f)}"
        for f in settings.__dataclass_fields__
        if getattr(settings, f) != getattr(default, f)
    )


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

    The episodes record which policy made them, as a logged history does. The
    simulator's errors, and non-finite rewards or states, are a SimulatorError (one line).
    """
    policy = policy or RandomPolicy(sim.n_actions)
    what = f"drawing {n_dat} episodes at θ*"
    with simulator_errors(what, sim.name):
        episodes = episodes_in_model(
            sim, sim.theta_star_array(), n_dat, policy, stream(seed, Purpose.DATA),
            horizon=horizon, gamma=gamma, record=True,
        )  # fmt: skip
    tr = episodes.transitions
    finite = np.isfinite(tr.reward) & np.all(np.isfinite(tr.next_state), axis=1)
    if not finite.all():  # a log of it would be refused; a job would fail on its mean
        i = int(np.flatnonzero(~finite)[0])
        raise SimulatorError(
            f"{what}: {sim.name}.step gave a non-finite reward or state in episode "
            f"{int(tr.episode[i])}, from the state {tr.state[i].tolist()} under action "
            f"{int(tr.action[i])}"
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


def abc_horizon(data: object, settings: SolveSettings) -> int:
    """The steps ABC's episodes take: H, or the step count a log cut its episodes at
    (abcrl.rollout.log_horizon; ValueError for a log cut at several)."""
    if isinstance(data, Episodes):
        return log_horizon(data.length, data.terminated, settings.horizon)
    return settings.horizon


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
    _, index, used = _policy_index(sim, data)
    stride, noise = settings.feature_stride, None
    if stride == AUTO:
        stride, psi_sums, tried = choose_stride(data.transitions, n, basis, settings.gamma, index)
        noise = tuple(tried.items())
    else:
        psi_sums = feature_expectations(data.transitions, n, basis, settings.gamma, stride)
    per_episode = episode_summaries(
        data.utility,
        psi_sums,
        data.terminated if ends else None,
        end_states(data.transitions, n, sim.state_dim) if ends else None,
    )
    observed = np.concatenate([per_episode[index == i].mean(axis=0) for i in used])
    mix = simulated_mix(logged)
    rngs = [stream(settings.seed, Purpose.PILOT, i) for i in range(PILOT_DRAWS)]
    theta = np.vstack([prior.sample(r, 1) for r in rngs])
    rows = np.repeat(theta, settings.n_trj, axis=0)
    with simulator_errors(f"the features pilot ({PILOT_DRAWS} prior draws)", sim.name):
        ep = simulate_on(  # on the job's engine, as its tickets
            settings.engine, sim, rows, mix, rngs, horizon=abc_horizon(data, settings),
            gamma=settings.gamma, features=basis, ends=ends, feature_stride=stride,
        )  # fmt: skip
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
        return FeatureSummary(
            basis, observed, weights, ends=ends, stride=stride, stride_noise=noise
        )
    share = np.array([lp.n_dat for lp in logged], dtype=np.float64) / n
    weights *= np.repeat(np.sqrt(share), per_policy)  # each block's squares average
    whole = np.einsum("dpf,p->df", pilot.reshape(PILOT_DRAWS, len(logged), -1), share)
    log_weights = summary_weights(whole) * scale
    return FeatureSummary(
        basis, observed, weights, ends, share, log_weights, stride=stride, stride_noise=noise
    )


def check_engine(sim: Simulator, settings: SolveSettings, data: Episodes | None = None) -> None:
    """Refuse, before any work, a fast-engine job it has no kernels for: its simulator,
    or the logged policies of ``data`` (None: the random policy's episodes to be drawn)."""
    if settings.engine != "fast":
        return
    if data is None:
        mix = PolicyMix((RandomPolicy(sim.n_actions),), (settings.n_trj,))
    else:
        mix = simulated_mix(logged_policies(sim, data, settings.n_trj))
    why = fast_unsupported(sim, mix, geometric=settings.geometric)
    if why is not None:
        raise ValueError(f"{why}: use --engine reference")


def ticket_job(
    sim: Simulator,
    data: Episodes | Sequence[LoggedPolicy] | float,
    settings: SolveSettings,
    prior: Prior | None = None,
    *,
    features: FeatureSummary | None = None,
    horizon: int | None = None,
) -> TicketJob:
    """The ABC job for the observed episodes ``data``, for their logged policies (as a
    result's ``logged`` record holds them, :func:`logged_from_record`), or for a number:
    the mean utility of ``settings.n_dat`` episodes of the uniformly random policy.

    The features statistic needs the episodes themselves, or a summary already made
    from them (``features``). The episodes' length is H, or the step count the log cut
    its episodes at (:func:`abc_horizon`; ``horizon``: a result's ``abc_horizon``).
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
    if horizon is None:
        horizon = abc_horizon(data, settings)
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
            # The bounds cover the utility and ψ sums, not the ends coordinates; the
            # nearest rule needs every distance.
            if settings.abc.early_rejection
            and not settings.abc.nearest
            and (features is None or not features.ends)
            else None
        ),
        features=features,
        engine=settings.engine,
    )


def plan_posterior(
    sim: Simulator, accepted: AbcResult, settings: SolveSettings, planner: Planner
) -> tuple[Planned, dict[str, Any] | None]:
    """The plan to return and, with K > 1, the models it was planned in.

    K = 1 plans in the accepted model (the paper's Thompson step). Otherwise the plan
    is in the first K models of the posterior sample pooled (the accepted one first):
    LSPI's and FQI's rollouts are shared out among them, value iteration averages
    their successors (abcrl.planning.plan_model). A deciding round that kept fewer than K
    models pools those it kept.
    """
    if settings.plan_models == 1:
        return planner(sim, accepted.theta, settings), None
    post = accepted.posterior
    k = min(settings.plan_models, len(post.ticket))
    record = {"asked": settings.plan_models, "tickets": [int(t) for t in post.ticket[:k]]}
    return planner(sim, post.theta[:k], settings), record


#: How ABC-RL is run: in this process (the default) or on a cluster.
Sampler = Callable[[TicketJob, AbcSettings], AbcResult]
#: How the accepted model is planned in: (simulator, θ̂, settings) → the plan.
Planner = Callable[[Simulator, np.ndarray, "SolveSettings"], Planned]


def plan_locally(sim: Simulator, theta: np.ndarray, settings: SolveSettings) -> Planned:
    return plan_model(sim, theta, **plan_arguments(settings))


def plan_arguments(settings: SolveSettings) -> dict[str, Any]:
    """The keywords of abcrl.planning.plan_model for a job's settings: what a plan request
    carries."""
    return {
        "planner": settings.planner,
        "n_rol": settings.n_rol,
        "horizon": settings.horizon,
        "seed": settings.seed,
        "lspi": settings.lspi,
        "grid": settings.grid,
        "fqi": settings.fqi,
    }


def solve(
    sim: Simulator,
    settings: SolveSettings,
    prior: Prior | None = None,
    *,
    data: Episodes | None = None,
    sampler: Sampler = abc_rl,
    planner: Planner = plan_locally,
    on_abc: Callable[[AbcResult, Planned], None] | None = None,
    on_policy: Callable[[int, Policy], None] | None = None,
) -> dict[str, Any]:
    """Run the whole experiment once; returns the JSON-ready result.

    ``data`` replaces the N_dat episodes drawn from the real environment (a
    logged history); ``sampler`` and ``planner`` let the distributed service
    run the same experiment with its workers. ``on_policy(ticket, policy)`` hears the
    returned policy and the accepted ticket.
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
    smc = None
    if settings.sampler == "smc":
        smc = abc_smc(job, settings.smc, sampler=sampler, block=settings.abc.block)
        accepted = smc.accepted
    else:
        accepted = sampler(job, settings.abc)
    n_sam = settings.abc.n_sam  # never more than a round's draws: as dear as one round, at most
    if smc is not None:  # generation 0 holds the prior draws
        first = first_draws(job, smc.first, min(FIRST_DRAWS, settings.smc.first_draws))
    else:
        first = first_draws(
            job, accepted, n_sam if settings.abc.nearest else min(FIRST_DRAWS, n_sam)
        )
    diagnostics = diagnose(
        first, accepted, job.prior, sim.param_names, bound=float(job.bounds.max()),
        nearest=settings.abc.nearest, weights=None if smc is None else smc.weights,
        statistic=settings.statistic, feature_stride=job.features.stride if job.features else 1,
    )  # fmt: skip
    t1 = time.perf_counter()
    planned, plan_models = plan_posterior(sim, accepted, settings, planner)
    if on_policy is not None:
        on_policy(accepted.ticket, planned.policy)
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
    policies = {"abc_lspi": planned.policy, "lspi": base.policy,
                "random": RandomPolicy(sim.n_actions)}  # fmt: skip
    values = dict(zip(policies, evaluate_all(sim, tuple(policies.values()), **ev), strict=True))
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
        # A log cut at L < H steps: ABC's episodes were L steps (planning's still H).
        **({"abc_horizon": job.horizon} if job.horizon != settings.horizon else {}),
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
        # The deciding round's lowest accepted tickets (abc.accept of them at most); with
        # ABC-SMC the last generation, its tickets numbered within it, and its weights.
        "posterior": _posterior(accepted, None if smc is None else smc.weights),
        **({"smc": {"generations": smc.generations}} if smc is not None else {}),
        "theta_star": list(sim.theta_star),
        "policy": policy_record(planned),
        # With --plan-models K > 1: K, and the tickets of the models the plan pooled.
        **({"plan_models": plan_models} if plan_models is not None else {}),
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
        "stride": f.stride,
        "pilot_draws": PILOT_DRAWS,
    }
    if f.stride_noise is not None:  # auto's reasons: each stride tried, the noise it adds
        record["stride_noise"] = {
            str(m): v if math.isfinite(v) else None for m, v in f.stride_noise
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


def statistic_line(result: dict) -> str:
    """ "features (ψ every 4 steps, auto)", "utility (bound term 0.000)": what was compared."""
    features = result.get("statistic_features")
    if features is None:
        return f"{result['statistic']} (bound term {result['statistic_bound']:.3f})"
    m = features.get("stride", 1)  # results from before strides took every step
    asked = result.get("settings", {}).get("feature_stride", 1)
    how = "auto" if asked in (AUTO, 0) else "as asked"  # 0: auto's first code
    noise = features.get("stride_noise")
    if how == "auto" and isinstance(noise, dict):  # why: what each stride tried adds
        tried = ", ".join(
            f"{100 * v:.1f} % at {k}" if isinstance(v, (int, float)) else f"unmeasured at {k}"
            for k, v in noise.items()
        )
        limit = f"limit {100 * AUTO_STRIDE_NOISE:g} %"
        few = f": fewer than {AUTO_MIN_EPISODES} episodes"
        how += f": noise {tried} ({limit})" if tried else few
    every = "every step" if m == 1 else f"every {m} steps"
    return f"{result['statistic']} (ψ {every}, {how})"


def how_accepted(result: dict[str, Any]) -> str:
    """ "12 at ε=0.3 after 2 round(s), 1200 tickets simulated", or under the nearest rule
    "12, the first by number of the 20 nearest of 1000 draws (all within ε=0.3)"."""
    ticket, eps, n = result["accepted"]["ticket"], result["epsilon"], result["tickets_simulated"]
    if result["settings"]["abc"].get("nearest"):
        kept = len(result["posterior"]["ticket"])
        which = "the nearest" if kept == 1 else f"the first by number of the {kept} nearest"
        return f"{ticket}, {which} of {n} draws (all within ε={eps:g})"
    return f"{ticket} at ε={eps:g} after {result['rounds']} round(s), {n} tickets simulated"


def planned_label(result: dict[str, Any]) -> str:
    """What the returned policy is called in summaries: "ABC-LSPI", "ABC + value iteration"
    or "ABC + FQI"."""
    planner = result["settings"].get("planner", "lspi")
    named = {"lspi": "ABC-LSPI", "fqi": "ABC + FQI"}
    return named.get(planner, f"ABC + {planner.replace('-', ' ')}")


def pooled_line(record: dict[str, Any]) -> str:
    """ "3 posterior models pooled (tickets 75, 328, 593)" for a result's ``plan_models``,
    saying so when the deciding round kept fewer than asked."""
    tickets = record["tickets"]
    short = f" of --plan-models {record['asked']}" if len(tickets) < record["asked"] else ""
    return f"{len(tickets)}{short} posterior models pooled (tickets {', '.join(map(str, tickets))})"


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


def _posterior(accepted: AbcResult, weights: np.ndarray | None = None) -> dict[str, list]:
    post = accepted.posterior
    record = {
        "ticket": post.ticket.tolist(),
        "theta": post.theta.tolist(),
        "distance": post.distance.tolist(),
        "utility": post.utility.tolist(),
    }
    if weights is not None:
        record["weight"] = weights.tolist()
    return record


def policy_record(planned: Planned) -> dict[str, Any]:
    """The result's ``policy``: the plan's policy as plain data and how the planner ended.

    LSPI's record is as it always was: its basis, weights and ``lspi_iterations``, no
    kind. Value iteration's says its kind, grid, q and ``sweeps``; FQI's its kind,
    n_actions, forest and ``sweeps``.
    """
    if isinstance(planned.policy, LinearGreedyPolicy):
        return {
            **_without_kind(planned.policy.to_dict()),
            "lspi_iterations": planned.iterations,
            "converged": planned.converged,
        }
    record = planned.policy.to_dict()
    return {**record, "sweeps": planned.iterations, "converged": planned.converged}


#: A policy record's fields that say how it was planned, not what it is.
_PLAN_FIELDS = ("lspi_iterations", "sweeps", "converged")


def policy_from_record(record: Any) -> Policy:
    """The policy of a result's ``policy`` or ``lspi_policy`` record (ValueError)."""
    if not isinstance(record, dict):
        raise ValueError(f"a policy record is a table, got {record!r:.100}")
    d = {k: v for k, v in record.items() if k not in _PLAN_FIELDS}
    return policy_from_dict({"kind": "linear-greedy", **d} if "kind" not in d else d)


def _without_kind(policy: dict[str, Any]) -> dict[str, Any]:
    """A linear-greedy policy's record has no kind: it says so by its basis."""
    return {k: v for k, v in policy.items() if k != "kind"}


def _settings_dict(settings: SolveSettings) -> dict[str, Any]:
    d = settings.to_dict()
    d["horizon"] = settings.horizon
    return d
