"""Grid value iteration: the planner for models with up to three state dimensions.

See docs/algorithm.md#planning-with-grid-value-iteration.

1. A grid of ``cells`` points per dimension over the model's state box.
2. From every grid point and action, ``samples`` successors simulated in the
   model (one batched call of the simulator per action and chunk, uniforms from
   the stream (seed, PLAN)); each successor is spread over the 2^D corners of
   its grid cell with multilinear weights, terminal ones over none. That gives
   per action a sparse matrix P_a and the mean reward R_a.
3. Value iteration V ← max_a (R_a + γ P_a V) from V = 0 until no value moves by
   more than ``tolerance``; Q_a = R_a + γ P_a V is the policy's table.

The greedy policy interpolates Q at a state and takes the best action
(abcrl.policies.GridGreedyPolicy): plain numbers on the wire, like LSPI's.
Sparse products and elementwise sums only (no BLAS), in a fixed order: the
same request gives the same table on any machine.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from abcrl.checks import check_int, check_real
from abcrl.envs.base import Simulator
from abcrl.grid import MAX_GRID_DIM, Grid
from abcrl.limits import MAX_GRID_TABLE, MAX_PLAN_STEPS, MAX_PLAN_TRANSITIONS
from abcrl.lspi import PlanCancelled
from abcrl.policies import GridGreedyPolicy
from abcrl.seeding import Purpose, stream
from abcrl.user_errors import SimulatorError, simulator_errors

#: Most value-iteration sweeps one plan may ask for.
MAX_SWEEPS = 100_000
#: Rows simulated per call of the simulator.
_CHUNK = 1 << 16


@dataclass(frozen=True)
class GridSettings:
    #: Grid points per state dimension.
    cells: int = 101
    #: Successors simulated per grid point and action.
    samples: int = 8
    max_sweeps: int = 5000
    #: Stop when no value moves by more than this in a sweep (rewards' units).
    tolerance: float = 1e-4

    def __post_init__(self) -> None:
        check_int("grid cells", self.cells, low=2)
        check_int("grid samples", self.samples, low=1)
        check_int("grid max_sweeps", self.max_sweeps, low=1, high=MAX_SWEEPS)
        check_real("grid tolerance", self.tolerance, low=0, low_open=True)


@dataclass
class GridResult:
    policy: GridGreedyPolicy
    iterations: int
    converged: bool
    #: Mean of V over the grid: the planned value from a uniform start.
    value: float


def check_grid_size(
    settings: GridSettings, state_dim: int, n_actions: int, models: int = 1,
    step_cost: float = 1.0,
) -> None:  # fmt: skip
    """ValueError naming the product that is too large for grid value iteration (over
    ``models`` pooled models: each is simulated from every point; ``step_cost``: the
    simulator's substeps per step, abcrl.envs.base.Simulator.step_cost)."""
    if state_dim > MAX_GRID_DIM:
        raise ValueError(
            f"value iteration plans on a grid, for up to {MAX_GRID_DIM} state dimensions; "
            f"this simulator has {state_dim}: use --planner lspi or fqi"
        )
    points = settings.cells**state_dim
    for what, value, limit in (
        (f"grid points × actions ({settings.cells}^{state_dim} × {n_actions})",
         points * n_actions, MAX_GRID_TABLE),
        (f"grid points × actions × samples{' × models' if models > 1 else ''} "
         f"({settings.cells}^{state_dim} × {n_actions} × {settings.samples}"
         f"{f' × {models}' if models > 1 else ''}, simulated transitions)",
         points * n_actions * settings.samples * models, MAX_PLAN_TRANSITIONS),
    ):  # fmt: skip
        if value > limit:
            raise ValueError(f"{what} = {value:,} exceeds the limit of {limit:,}")
    work = float(points * n_actions * settings.samples * models) * float(step_cost)
    if not work <= MAX_PLAN_STEPS:
        raise ValueError(
            f"the grid's simulated transitions × step cost ({step_cost:g} substeps) = "
            f"{work:,.0f} simulated steps exceeds the limit of {MAX_PLAN_STEPS:,}"
        )


def value_iteration(
    sim: Simulator,
    theta: np.ndarray,
    *,
    gamma: float,
    seed: int,
    settings: GridSettings = GridSettings(),
    should_stop: Callable[[], bool] | None = None,
) -> GridResult:
    """Plan in μ_θ by value iteration on a grid; PlanCancelled when ``should_stop`` says so
    (asked between simulator calls and every 64 sweeps).

    θ of shape ``(K, P)`` plans in the K models' average: the grid spans the union of
    their boxes, and each model contributes ``samples`` successors per point and action
    (from the point clipped into its own box), weighted 1/K.
    """
    models = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    sim.check_theta(models)
    cost = sim.step_cost(models.min(axis=0), models.max(axis=0))
    check_grid_size(settings, sim.state_dim, sim.n_actions, len(models), cost)
    low, high = sim.state_bounds(models)
    grid = Grid(low.min(axis=0), high.max(axis=0), settings.cells)
    parts = [
        _model(sim, th, (low[k], high[k]), grid, settings.samples, seed, k, should_stop)
        for k, th in enumerate(models)
    ]
    rewards = sum(r for r, _ in parts) / len(parts)
    transitions = [sum(ps) / len(parts) for ps in zip(*(p for _, p in parts), strict=True)]
    v = np.zeros(grid.n_points)
    converged, sweeps = False, 0
    for sweeps in range(1, settings.max_sweeps + 1):
        if should_stop is not None and sweeps % 64 == 0 and should_stop():
            raise PlanCancelled(f"value iteration cancelled at sweep {sweeps}")
        new = _backup(rewards, transitions, v, gamma).max(axis=0)
        moved = float(np.max(np.abs(new - v)))
        v = new
        if moved <= settings.tolerance:
            converged = True
            break
    q = _backup(rewards, transitions, v, gamma)
    return GridResult(GridGreedyPolicy(grid, q), sweeps, converged, float(v.mean()))


def _backup(rewards: np.ndarray, transitions: list, v: np.ndarray, gamma: float) -> np.ndarray:
    """Q_a = R_a + γ P_a V for every action, shape ``(A, points)``."""
    q = np.empty_like(rewards)
    for a, p in enumerate(transitions):
        np.multiply(p @ v, gamma, out=q[a])
        q[a] += rewards[a]
    return q


def _model(
    sim: Simulator,
    theta: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    grid: Grid,
    samples: int,
    seed: int,
    k: int,
    should_stop: Callable[[], bool] | None,
) -> tuple[np.ndarray, list]:
    """Model k's mean rewards ``(A, points)`` and sparse successor matrices, one per action.

    Row i·samples + j of action a is grid point i's j-th successor under a, from the
    point clipped into the model's ``box``; its uniforms are drawn for every action in
    turn, each a block of shape (points × samples, U), from the stream (seed, PLAN)
    (model 0) or (seed, PLAN, 4, k).
    """
    from scipy import sparse  # deferred: a third of a second of every worker's start

    points = np.clip(grid.points(), box[0], box[1])
    n = grid.n_points * samples
    rng = stream(seed, Purpose.PLAN) if k == 0 else stream(seed, Purpose.PLAN, 4, k)
    start = np.asfortranarray(np.repeat(points, samples, axis=0))
    rows = np.repeat(np.arange(grid.n_points), samples)
    rewards = np.empty((sim.n_actions, grid.n_points))
    transitions = []
    for a in range(sim.n_actions):
        nxt = np.empty_like(start)
        reward = np.empty(n)
        terminal = np.empty(n, dtype=bool)
        for lo in range(0, n, _CHUNK):
            if should_stop is not None and should_stop():
                raise PlanCancelled("value iteration cancelled while simulating the model")
            hi = min(lo + _CHUNK, n)
            m = hi - lo
            u = rng.random((m, sim.step_uniforms))  # chunk by chunk: the same numbers
            with simulator_errors("value iteration's model", sim.name):
                s2, r, t = sim.step(
                    np.asfortranarray(np.broadcast_to(theta, (m, theta.size))),
                    np.asfortranarray(start[lo:hi]),
                    np.full(m, a, dtype=np.int64),
                    np.asfortranarray(u),
                )
            nxt[lo:hi], reward[lo:hi], terminal[lo:hi] = s2, r, t
        bad = ~(np.isfinite(reward) & np.all(np.isfinite(nxt), axis=1))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise SimulatorError(
                f"{sim.name}.step gave a non-finite reward or state from the grid point "
                f"{start[i].tolist()} under action {a} (θ = {theta.tolist()}): value iteration "
                "cannot plan in it"
            )
        rewards[a] = reward.reshape(grid.n_points, samples).mean(axis=1)
        index, weight = grid.corners(nxt)
        weight *= (~terminal)[:, None] / samples
        p = sparse.csr_matrix(
            (weight.ravel(), (np.repeat(rows, index.shape[1]), index.ravel())),
            shape=(grid.n_points, grid.n_points),
        )
        p.eliminate_zeros()
        transitions.append(p)
    return rewards, transitions
