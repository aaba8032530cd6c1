"""Planning in a model and judging a policy: ABC-LSPI's plan, the LSPI baseline, evaluation.

:func:`plan` is what a planner worker computes for a request; :func:`baseline`
fits LSPI to the observed episodes; :func:`evaluate` is the value of a policy
in the real environment. Each draws from its own stream of the job's seed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.envs.base import Simulator
from abcrl.limits import MAX_PLAN_STEPS, check_simulated_work
from abcrl.lspi import LspiResult, LspiSettings, lspi
from abcrl.policies import Policy, RandomPolicy
from abcrl.rollout import Episodes, episodes_in_model
from abcrl.seeding import Purpose, stream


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

    ``should_stop`` is asked between LSPI iterations; when it says so the plan ends with
    PlanCancelled (a planner whose requester has given up stops computing).
    """
    theta = np.asarray(theta, dtype=np.float64)
    sim.check_theta(theta)
    check_simulated_work("N_rol", n_rol, horizon, sim.step_cost(theta, theta), MAX_PLAN_STEPS)
    rollouts = episodes_in_model(
        sim,
        theta,
        n_rol,
        RandomPolicy(sim.n_actions),
        stream(seed, Purpose.PLAN),
        horizon=horizon,
        gamma=settings.gamma,
        start="uniform",
        record=True,
    )
    low, high = sim.state_bounds(theta)
    basis = RBFBasis(low, high, settings.rbf_per_dim)
    res = lspi(rollouts.transitions, basis, sim.n_actions, settings, should_stop)
    if settings.select_episodes and not res.converged and res.earlier:
        res = _best_of_last(sim, theta, res, horizon=horizon, seed=seed, settings=settings)
    return res


def _best_of_last(
    sim: Simulator,
    theta: np.ndarray,
    res: LspiResult,
    *,
    horizon: int,
    seed: int,
    settings: LspiSettings,
) -> LspiResult:
    """Judge a non-converged LSPI's last iterates in μ_θ (common random numbers); keep the best.

    Ties go to the later iterate, so a policy that is as good as the last is
    never swapped for it.
    """
    candidates = (res.policy, *res.earlier)
    values = [
        episodes_in_model(
            sim,
            theta,
            settings.select_episodes,
            pol,
            stream(seed, Purpose.PLAN, 1),
            horizon=horizon,
            gamma=settings.gamma,
        ).utility.mean()
        for pol in candidates
    ]
    best = max(range(len(candidates)), key=lambda i: (values[i], -i))
    if best == 0:
        return res
    others = tuple(p for i, p in enumerate(candidates) if i != best)
    return LspiResult(candidates[best], res.iterations, res.converged, others)


def baseline(
    sim: Simulator, data: Episodes, basis: RBFBasis, settings: LspiSettings = LspiSettings()
) -> LspiResult:
    """LSPI on the observed episodes alone, over ``basis`` (abcrl.sequential.prior_basis: from
    the prior, never from θ*)."""
    return lspi(data.transitions, basis, sim.n_actions, settings)


def evaluate(
    sim: Simulator, policy: Policy, *, episodes: int, horizon: int, gamma: float, seed: int
) -> float:
    """Mean discounted utility of ``policy`` in the real environment."""
    ep = episodes_in_model(
        sim,
        sim.theta_star_array(),
        episodes,
        policy,
        stream(seed, Purpose.EVAL),
        horizon=horizon,
        gamma=gamma,
    )
    return float(ep.utility.mean())
