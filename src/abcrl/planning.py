"""Planning in a model and judging a policy: ABC-LSPI's plan, the LSPI baseline, evaluation.

:func:`plan_model` is what a planner worker computes for a request, with the
planner the job names (:data:`PLANNERS`): :func:`plan` (LSPI, the paper's),
grid value iteration (abcrl.value_iteration) or fitted Q-iteration (abcrl.fqi)
on the rollouts LSPI gets. :func:`baseline` fits LSPI to
the observed episodes; :func:`evaluate` is the value of a policy in the real
environment. Each draws from its own stream of the job's seed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.envs.base import Simulator
from abcrl.fqi import FqiResult, FqiSettings, fqi
from abcrl.limits import MAX_PLAN_STEPS, check_lspi_size, check_simulated_work
from abcrl.lspi import LspiResult, LspiSettings, lspi
from abcrl.policies import Policy, RandomPolicy
from abcrl.policy_mix import PolicyPerGroup
from abcrl.rollout import Episodes, Transitions, episodes_in_models, simulate
from abcrl.seeding import Purpose, stream
from abcrl.user_errors import SimulatorError, simulator_errors
from abcrl.value_iteration import GridSettings, value_iteration

#: The planners a job may name; ``lspi`` is the default and the paper's.
PLANNERS = ("lspi", "value-iteration", "fqi")


class Planned(Protocol):
    """What any planner returns (LspiResult, GridResult, FqiResult)."""

    policy: Policy
    iterations: int  # LSPI iterations, or value-iteration or FQI sweeps
    converged: bool


def plan_model(
    sim: Simulator,
    theta: np.ndarray,
    *,
    planner: str,
    n_rol: int,
    horizon: int,
    seed: int,
    lspi: LspiSettings = LspiSettings(),
    grid: GridSettings = GridSettings(),
    fqi: FqiSettings = FqiSettings(),
    should_stop: Callable[[], bool] | None = None,
) -> Planned:
    """The plan of the named planner in μ_θ, or in K models pooled (θ ``(K, P)``: each
    planner's docstring says how); ValueError for an unknown planner."""
    if planner == "lspi":
        return plan(
            sim, theta, n_rol=n_rol, horizon=horizon, seed=seed, settings=lspi,
            should_stop=should_stop,
        )  # fmt: skip
    if planner == "value-iteration":
        return value_iteration(
            sim, theta, gamma=lspi.gamma, seed=seed, settings=grid, should_stop=should_stop
        )
    if planner == "fqi":
        return plan_fqi(
            sim, theta, n_rol=n_rol, horizon=horizon, seed=seed, gamma=lspi.gamma,
            settings=fqi, should_stop=should_stop,
        )  # fmt: skip
    raise ValueError(f"planner = {planner!r}: must be one of {', '.join(PLANNERS)}")


def plan(
    sim: Simulator,
    theta: np.ndarray,
    *,
    n_rol: int,
    horizon: int,
    seed: int,
    settings: LspiSettings = LspiSettings(),
    should_stop: Callable[[], bool] | None = None,
) -> LspiResult:
    """ABC-LSPI's planning: N_rol random-policy rollouts in μ_θ from uniform states, then LSPI.

    θ of shape ``(K, P)`` pools the rollouts: rollout i is in model i mod K (from a
    uniform state of that model's box), and the basis spans the union of their boxes.
    ``should_stop`` is asked between LSPI iterations; when it says so the plan ends with
    PlanCancelled (a planner whose requester has given up stops computing).
    """
    check_lspi_size("N_rol × H", n_rol * horizon, settings.rbf_per_dim, sim.state_dim,
                    sim.n_actions)  # fmt: skip
    models, rollouts = _rollouts(sim, theta, n_rol=n_rol, horizon=horizon, seed=seed,
                                 gamma=settings.gamma)  # fmt: skip
    low, high = sim.state_bounds(models)
    basis = RBFBasis(low.min(axis=0), high.max(axis=0), settings.rbf_per_dim)
    res = lspi(rollouts.transitions, basis, sim.n_actions, settings, should_stop)
    if settings.select_episodes and not res.converged and res.earlier:
        res = _best_of_last(sim, models, res, horizon=horizon, seed=seed, settings=settings)
    return res


def plan_fqi(
    sim: Simulator,
    theta: np.ndarray,
    *,
    n_rol: int,
    horizon: int,
    seed: int,
    gamma: float,
    settings: FqiSettings = FqiSettings(),
    should_stop: Callable[[], bool] | None = None,
) -> FqiResult:
    """Fitted Q-iteration on the rollouts :func:`plan` gives LSPI (pooled alike for θ
    ``(K, P)``); its samples and trees draw from the stream (seed, PLAN, 5)."""
    _, rollouts = _rollouts(sim, theta, n_rol=n_rol, horizon=horizon, seed=seed, gamma=gamma)
    rng = stream(seed, Purpose.PLAN, 5)
    return fqi(rollouts.transitions, sim.n_actions, gamma, settings, rng, should_stop)


def _rollouts(
    sim: Simulator, theta: np.ndarray, *, n_rol: int, horizon: int, seed: int, gamma: float
) -> tuple[np.ndarray, Episodes]:
    """The models ``(K, P)`` and N_rol random-policy rollouts from uniform states, rollout
    i in model i mod K, from the stream (seed, PLAN)."""
    models = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    sim.check_theta(models)
    cost = sim.step_cost(models.min(axis=0), models.max(axis=0))
    check_simulated_work("N_rol", n_rol, horizon, cost, MAX_PLAN_STEPS)
    with simulator_errors("the planner's rollouts in the accepted model", sim.name):
        rollouts = episodes_in_models(
            sim, models, n_rol, RandomPolicy(sim.n_actions), stream(seed, Purpose.PLAN),
            horizon=horizon, gamma=gamma, start="uniform", record=True,
        )  # fmt: skip
    tr = rollouts.transitions
    bad = ~(np.isfinite(tr.reward) & np.all(np.isfinite(tr.next_state), axis=1))
    if bad.any():  # LSPI would fail on it with "policy weights must be finite"
        i = int(np.flatnonzero(bad)[0])
        raise SimulatorError(
            f"{sim.name}.step gave a non-finite reward or state in the planner's rollouts, "
            f"from the state {tr.state[i].tolist()} under action {int(tr.action[i])} (θ = "
            f"{models[int(tr.episode[i]) % len(models)].tolist()}): it cannot be planned in"
        )
    return models, rollouts


def _best_of_last(
    sim: Simulator,
    models: np.ndarray,
    res: LspiResult,
    *,
    horizon: int,
    seed: int,
    settings: LspiSettings,
) -> LspiResult:
    """Judge a non-converged LSPI's last iterates in the planning models (common random
    numbers); keep the best.

    Ties go to the later iterate, so a policy that is as good as the last is
    never swapped for it.
    """
    candidates = (res.policy, *res.earlier)
    values = side_by_side(
        sim, models, candidates, settings.select_episodes, lambda: stream(seed, Purpose.PLAN, 1),
        horizon=horizon, gamma=settings.gamma,
    )  # fmt: skip
    best = max(range(len(candidates)), key=lambda i: (values[i], -i))
    if best == 0:
        return res
    others = tuple(p for i, p in enumerate(candidates) if i != best)
    return LspiResult(candidates[best], res.iterations, res.converged, others)


def baseline(
    sim: Simulator, data: Episodes, basis: RBFBasis, settings: LspiSettings = LspiSettings()
) -> LspiResult:
    """LSPI on the observed episodes alone, over ``basis`` (abcrl.sequential.prior_basis: from
    the prior, never from θ*).

    Its sums depend on the order of the transitions, so they are taken episode by episode
    (a log file's order), not as they were drawn (step by step across episodes): the same
    episodes, drawn here or read from a file, give the same policy to the bit."""
    tr = data.transitions
    order = np.argsort(tr.episode, kind="stable")
    ordered = Transitions(tr.state[order], tr.action[order], tr.reward[order],
                          tr.next_state[order], tr.terminal[order], tr.episode[order])  # fmt: skip
    return lspi(ordered, basis, sim.n_actions, settings)


def evaluate(
    sim: Simulator, policy: Policy, *, episodes: int, horizon: int, gamma: float, seed: int
) -> float:
    """Mean discounted utility of ``policy`` in the real environment."""
    (value,) = evaluate_all(sim, (policy,), episodes=episodes, horizon=horizon, gamma=gamma,
                            seed=seed)  # fmt: skip
    return value


def evaluate_all(
    sim: Simulator,
    policies: Sequence[Policy],
    *,
    episodes: int,
    horizon: int,
    gamma: float,
    seed: int,
) -> list[float]:
    """:func:`evaluate` of each policy (the same numbers), in a batch per uniforms count."""
    star, values = sim.theta_star_array()[None], [0.0] * len(policies)
    for k in sorted({p.n_uniforms for p in policies}):
        alike = [i for i, p in enumerate(policies) if p.n_uniforms == k]
        with simulator_errors(f"evaluating the policies at θ* ({episodes} episodes)", sim.name):
            got = side_by_side(
                sim, star, [policies[i] for i in alike], episodes,
                lambda: stream(seed, Purpose.EVAL), horizon=horizon, gamma=gamma,
            )  # fmt: skip
        for i, v in zip(alike, got, strict=True):
            values[i] = v
    if not all(np.isfinite(values)):  # NaN in a result would not even be JSON
        raise SimulatorError(
            f"evaluating the policies at θ* ({episodes} episodes) gave the values {values}: "
            f"{sim.name} returned non-finite rewards there"
        )
    return values


def side_by_side(
    sim: Simulator,
    models: np.ndarray,
    policies: Sequence[Policy],
    n: int,
    new_stream: Callable[[], np.random.Generator],
    *,
    horizon: int,
    gamma: float,
) -> list[float]:
    """Each policy's mean utility over ``n`` episodes from its own copy of one stream,
    episode i in model i mod K of ``models`` ``(K, P)`` (common random numbers).

    One batch, policy i in group i (all with the same ``n_uniforms``, so each row reads
    its simulator's uniforms from where it would alone): each policy's episodes are those
    :func:`abcrl.rollout.episodes_in_models` gives it alone, number for number, while a
    step's per-call cost (a linear policy's features, the simulator's call) is paid once
    for all policies, not once each.
    """
    if len({p.n_uniforms for p in policies}) > 1:
        raise ValueError("policies judged side by side read the same number of uniforms")
    rows = np.tile(models[np.arange(n) % models.shape[0]], (len(policies), 1))
    streams = [new_stream() for _ in policies]
    mix = PolicyPerGroup(tuple(policies), (n,) * len(policies))
    ep = simulate(sim, rows, mix, streams, horizon=horizon, gamma=gamma)
    return [float(u.mean()) for u in ep.utility.reshape(len(policies), n)]
