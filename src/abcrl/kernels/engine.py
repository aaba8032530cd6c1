"""The fast engine: ticket episodes stepped by compiled kernels (numba) or, without
numba, by numpy running the same formulas, with the same numbers either way.

It covers what ABC's tickets spend their time on: a built-in domain
(mountain car, the pendulum) under uniformly random logged policies, the discounted
episode model, every statistic (the features' ψ sums accumulated in the kernels),
early rejection. Its random numbers are counter-based hashes
(abcrl.kernels.counter) and its sin and cos polynomials (abcrl.kernels.trig), so its
episodes are not the reference engine's (abcrl.rollout): the engine is part of the
job, and ``engine = "fast"`` gives the same answer on every worker, compiled or not.
See docs/algorithm.md#engines.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.envs.base import Simulator
from abcrl.envs.mountain_car import MountainCar
from abcrl.envs.pendulum import Pendulum
from abcrl.kernels import mountain_car, pendulum
from abcrl.kernels.counter import FIRST_STEP, row_keys, salts, uniforms
from abcrl.kernels.features import basis_grid
from abcrl.kernels.group_totals import GroupTotals
from abcrl.kernels.jit import compiled_available, kernel
from abcrl.policies import RandomPolicy
from abcrl.policy_mix import PolicyMix
from abcrl.rollout import (
    CHUNK_STEPS,
    Episodes,
    StopGroups,
    StopSummaries,
    psi_rest,
    simulate,
    stop_by_summaries,
    stop_groups_now,
    summary_totals,
)
from abcrl.statistics import psi_weights

#: The engines a job may name: the reference (numpy's generators, any simulator and
#: policy) and the fast one (this module).
ENGINES = ("reference", "fast")
_COMPACT_BELOW = 0.9

@dataclass(frozen=True)
class Domain:
    """A simulator's kernels: its per-row constants, start state and chunk of steps."""

    columns: Callable[[np.ndarray], np.ndarray]  # θ (n, P) → (C, n) constants
    reset: Callable  # (u, u, columns) → the state's coordinates
    chunk_numpy: Callable
    chunk_compiled: Callable
    #: Steps per kernel call: rows that finished are dropped between calls, so domains
    #: whose episodes are short step fewer at a time.
    steps_per_call: int = CHUNK_STEPS
    #: The column rows are sorted by before stepping (None: left in order), so that
    #: the rows of a block have about the same number of substeps.
    sort_by: int | None = None


def _theta_columns(theta: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(theta.T)


DOMAINS: dict[type, Domain] = {
    MountainCar: Domain(
        _theta_columns, mountain_car.reset, mountain_car.chunk_numpy, mountain_car.chunk_compiled
    ),
    Pendulum: Domain(
        pendulum.columns,
        pendulum.reset,
        pendulum.chunk_numpy,
        pendulum.chunk_compiled,
        steps_per_call=2,
        sort_by=pendulum.SUBSTEPS,
    ),
}


def unsupported(sim: Simulator, mix: PolicyMix, *, geometric: bool) -> str | None:
    """Why the fast engine cannot run these tickets (None: it can)."""
    if type(sim) not in DOMAINS:
        names = ", ".join(sorted(s.name for s in DOMAINS))
        return f"the fast engine has kernels for the built-in {names} only, not {sim.name}"
    if not all(isinstance(p, RandomPolicy) for p in mix.policies):
        return "the fast engine simulates uniformly random logged policies only"
    if geometric:
        return "the fast engine runs the discounted episode model only (drop --geometric)"
    return None


def ticket_keys(streams: Sequence[np.random.Generator]) -> np.ndarray:
    """Each ticket's 64-bit key, the next draw of its stream after its θ."""
    return np.array([rng.integers(2**64, dtype=np.uint64) for rng in streams], dtype=np.uint64)


def simulate_on(
    engine: str,
    sim: Simulator,
    theta: np.ndarray,
    mix: PolicyMix,
    streams: Sequence[np.random.Generator] | None,
    *,
    keys: np.ndarray | None = None,
    horizon: int,
    gamma: float,
    geometric: bool = False,
    stop_groups: StopGroups | None = None,
    stop_summaries: StopSummaries | None = None,
    features: RBFBasis | None = None,
    ends: bool = False,
    feature_stride: int = 1,
) -> Episodes:
    """The episodes of rows ``theta`` on ``engine``, group j from ``streams[j]`` (drawn
    from by the reference engine, keyed from by the fast one, which takes the keys
    themselves when they are known, as ``keys``): tickets and the features pilot alike."""
    if engine == "fast":
        keys = ticket_keys(streams) if keys is None else keys
        return simulate_fast(
            sim, theta, mix, keys, horizon=horizon, gamma=gamma,
            stop_groups=stop_groups, features=features, ends=ends, stop_summaries=stop_summaries,
            feature_stride=feature_stride,
        )  # fmt: skip
    if streams is None:
        raise ValueError("the reference engine draws its episodes from the tickets' streams")
    return simulate(
        sim, theta, mix, streams, horizon=horizon, gamma=gamma, geometric=geometric,
        stop_groups=stop_groups, features=None if features is None else features.features,
        ends=ends, feature_stride=feature_stride, stop_summaries=stop_summaries,
    )  # fmt: skip


def simulate_fast(
    sim: Simulator,
    theta: np.ndarray,
    mix: PolicyMix,
    keys: np.ndarray,
    *,
    horizon: int,
    gamma: float,
    stop_groups: StopGroups | None = None,
    features: RBFBasis | None = None,
    ends: bool = False,
    stop_summaries: StopSummaries | None = None,
    compiled: bool | None = None,
    feature_stride: int = 1,
) -> Episodes:
    """One episode per row of ``theta`` (n, P): group j (ticket j, ``mix.group_size``
    rows) from ``keys[j]``. The fields of abcrl.rollout.simulate's Episodes it fills
    (utility, length, terminated, stopped, and with ``features`` (a 2-D basis)
    feature_sums, with ``ends`` end_state) mean what they mean there, ψ taken at every
    ``feature_stride``-th step.
    ``stop_summaries`` is early rejection with features: every CHUNK_STEPS steps it
    gets bounds on each group's mean summaries and stops the groups it proves rejected
    (their proven distances go into ``Episodes.stopped_distance``). ``compiled``: the
    numba kernels (None: when numba is there) or numpy's, with the same numbers."""
    if stop_summaries is not None and (features is None or ends or stop_groups is not None):
        raise ValueError("stop_summaries bounds the utility and ψ sums, with features alone")
    domain = DOMAINS[type(sim)]
    n, g = theta.shape[0], mix.group_size
    n_groups = keys.size
    if n != n_groups * g:
        raise ValueError(f"{n} rows are not {n_groups} tickets of {g} episodes")
    if compiled is None:
        compiled = compiled_available()
    chunk = domain.chunk_compiled if compiled else domain.chunk_numpy
    n_act = float(mix.policies[0].n_actions)
    hi, lo = row_keys(keys, g)
    cols = domain.columns(np.asarray(theta, dtype=np.float64))
    state = np.array(domain.reset(*uniforms(hi, lo, salts(0, 1)[0]), cols))
    step_salts = salts(FIRST_STEP, horizon)
    discs = np.empty(horizon)
    disc = 1.0
    for t in range(horizon):
        discs[t] = disc
        disc *= gamma

    utility, length, terminated = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, bool)
    n_feat = 0 if features is None else features.n_features
    feature_sums, sums = np.zeros((n, n_feat)), np.zeros((n_feat, n))
    end_state = np.zeros((n, state.shape[0])) if ends else None
    no_grid = (np.zeros((2, 0)), np.zeros(2))
    centres, inv_beta = basis_grid(features) if features is not None else no_grid
    fw = psi_weights(discs, np.arange(horizon), feature_stride, gamma)  # the kernels skip 0s
    ret, steps, ended = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, bool)
    live, rows = np.ones(n, dtype=bool), np.arange(n)
    if domain.sort_by is not None:  # a row's numbers do not depend on its place
        rows = np.argsort(cols[domain.sort_by], kind="stable")
        hi, lo = hi[rows], lo[rows]
        cols, state = np.ascontiguousarray(cols[:, rows]), np.ascontiguousarray(state[:, rows])
        sums = np.ascontiguousarray(sums[:, rows])
    stopping = stop_groups is not None or stop_summaries is not None
    stopped = np.full((n_groups, 2, len(mix.counts)), np.nan) if stopping else None
    stopped_distance = np.full(n_groups, np.nan) if stop_summaries is not None else None
    r_min, r_max = min(0.0, sim.reward_range[0]), max(0.0, sim.reward_range[1])
    group_totals = None
    if stop_summaries is not None and compiled:
        group_totals = GroupTotals(n, n_groups, mix, n_feat)

    def flush(mask: np.ndarray) -> None:
        done = rows[mask]
        utility[done], length[done], terminated[done] = ret[mask], steps[mask], ended[mask]
        if n_feat:
            feature_sums[done] = sums[:, mask].T
        if end_state is not None:  # a finished row keeps the state it ended in
            end_state[done] = state[:, mask].T

    for t0 in range(0, horizon, domain.steps_per_call):
        if stopped is not None and t0 and t0 % CHUNK_STEPS == 0:
            left = discs[t0] * (1.0 - gamma ** (horizon - t0)) / (1.0 - gamma)
            span = (r_min * left, r_max * left)
            if stop_groups is not None:
                partial = utility.copy()
                partial[rows] = ret
                now = stop_groups_now(stop_groups, partial, rows[live], mix, span, stopped)
            else:
                if group_totals is not None:
                    totals = group_totals(utility, feature_sums, rows, ret, sums, live)
                else:
                    args = (utility, feature_sums, rows, ret, sums.T, live, mix, n_groups)
                    totals = summary_totals(*args)
                rest = psi_rest(fw, t0, left, gamma, feature_stride)
                now = stop_by_summaries(
                    stop_summaries, totals, mix, (span, (0.0, rest)), stopped, stopped_distance,
                )  # fmt: skip
            live &= ~now[rows // g]
        if live.sum() < _COMPACT_BELOW * live.size:
            if compiled:  # one pass over the rows instead of a numpy copy per array
                ends_out = end_state if end_state is not None else np.zeros((0, 0))
                moved = _compacted(live, rows, ret, steps, ended, hi, lo, cols, state, sums)
                _compact_rows(
                    live, rows, ret, steps, ended, hi, lo, cols, state, sums, *moved,
                    utility, length, terminated, feature_sums, ends_out,
                )  # fmt: skip
                rows, ret, steps, ended, hi, lo, cols, state, sums = moved
                live = np.ones(rows.size, dtype=bool)
            else:
                flush(~live)
                keep = np.flatnonzero(live)
                rows, ret, steps, ended = rows[keep], ret[keep], steps[keep], ended[keep]
                hi, lo, live = hi[keep], lo[keep], live[keep]
                cols, state, sums = cols[:, keep], state[:, keep], sums[:, keep]  # C order
        if not live.any():
            break
        t1 = min(horizon, t0 + domain.steps_per_call)
        feat = (sums, fw[t0:t1], centres, inv_beta)
        salt, disc = step_salts[t0:t1], discs[t0:t1]
        chunk(state, ret, steps, live, ended, hi, lo, salt, disc, cols, n_act, feat)
    flush(np.ones(rows.size, dtype=bool))
    return Episodes(
        utility,
        length,
        terminated,
        stopped=stopped,
        feature_sums=feature_sums if features is not None else None,
        end_state=end_state,
        stopped_distance=stopped_distance,
    )


def _compacted(live: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Empty arrays shaped as ``arrays`` (rows on the last axis) for the live rows."""
    n = int(live.sum())
    return tuple(np.empty((*a.shape[:-1], n), dtype=a.dtype) for a in arrays)


def _compact_rows_loop(
    live, rows, ret, steps, ended, hi, lo, cols, state, sums,
    n_rows, n_ret, n_steps, n_ended, n_hi, n_lo, n_cols, n_state, n_sums,
    utility, length, terminated, feature_sums, end_state,
):  # fmt: skip
    """Live rows to the n_ arrays, in order; finished ones into the episodes' results
    (end_state too unless it is empty): what the numpy branch does, moved, not computed."""
    j = 0
    for i in range(live.size):
        if live[i]:
            n_rows[j], n_ret[j], n_steps[j], n_ended[j] = rows[i], ret[i], steps[i], ended[i]
            n_hi[j], n_lo[j] = hi[i], lo[i]
            for c in range(cols.shape[0]):
                n_cols[c, j] = cols[c, i]
            for c in range(state.shape[0]):
                n_state[c, j] = state[c, i]
            for c in range(sums.shape[0]):
                n_sums[c, j] = sums[c, i]
            j += 1
        else:
            r = rows[i]
            utility[r], length[r], terminated[r] = ret[i], steps[i], ended[i]
            for c in range(sums.shape[0]):
                feature_sums[r, c] = sums[c, i]
            if end_state.shape[0]:
                for c in range(state.shape[0]):
                    end_state[r, c] = state[c, i]


_compact_rows = kernel(_compact_rows_loop)


def warm(first: type | None = None) -> float:
    """Compile (or load from numba's disk cache) every domain's kernel and the
    compaction pass, ``first``'s domain first (the one a job waits for): a sampler does
    it in the background when its first fast job comes.
    The seconds it took (0 without numba)."""
    if not compiled_available():
        return 0.0
    start = time.perf_counter()
    for sim_type in sorted(DOMAINS, key=lambda t: t is not first):
        # One row and one step; the pendulum gets 8 rows and 64 steps, so that some of
        # its episodes end (all do within ~10 steps) and the compaction pass runs too.
        rows, horizon = (8, 64) if sim_type is Pendulum else (1, 1)
        sim = sim_type()
        theta = np.repeat(np.asarray(sim.theta_star, dtype=np.float64)[None, :], rows, axis=0)
        mix = PolicyMix((RandomPolicy(sim.n_actions),), (rows,))
        keys = np.zeros(1, np.uint64)
        simulate_fast(sim, theta, mix, keys, horizon=horizon, gamma=0.5, compiled=True)
    # early rejection's pass with features
    totals = GroupTotals(1, 1, PolicyMix((RandomPolicy(3),), (1,)), 1)
    one = np.zeros(1)
    totals(one, np.zeros((1, 1)), np.zeros(1, np.int64), one, np.zeros((1, 1)), np.ones(1, bool))
    return time.perf_counter() - start
