"""Least-squares policy iteration (Lagoudakis & Parr 2003), as abcrl plans.

See docs/algorithm.md#planning-with-lspi.

φ(s, a) has one block per action: block a holds f(s) = [1, ψ(s)], the others
are zero. That structure is used directly: with F_a the features of the
transitions that took action a and F'_a those of their successors,

    A[a, a]  = ridge·I + F_aᵀ F_a                        (fixed across iterations)
    A[a, a'] −= γ F_aᵀ F'_a   over rows with π(s') = a', s' not terminal
    b[a]     = F_aᵀ r_a                                  (fixed)

so an iteration costs n·17² flops instead of n·17·51 for dense φ products.
w solves A w = b (never an explicit inverse).

Memory: features are made in pieces of CHUNK_ROWS rows, when needed, and only a
float32 copy of the successors' features is kept, to screen the greedy answers
(:class:`Successors`); the answers are those of the float64 features. A
mountain-car plan's LSPI peaked at 233 MB above its transitions with every
feature kept, and at 82 MB so (``python benchmarks/soak.py``: a planner's peak RSS).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.blas import one_thread
from abcrl.checks import check_int, check_real
from abcrl.limits import check_lspi_size
from abcrl.policies import LinearGreedyPolicy
from abcrl.rollout import Transitions
from abcrl.user_errors import Abandoned

#: Bounds that keep one plan's work finite whatever a job file or request asks.
MAX_LSPI_ITERATIONS = 10_000
MAX_RBF_PER_DIM = 64


@dataclass(frozen=True)
class LspiSettings:
    gamma: float = 0.99
    max_iterations: int = 25
    tolerance: float = 1e-6  # on ‖w_new − w_old‖₂
    ridge: float = 1e-6
    rbf_per_dim: int = 4
    #: The stopping rule says when to stop, not which iterate to hand back. When LSPI
    #: runs out of iterations it has often settled in a 2-cycle whose members
    #: balance (≈100) and fall (≈6) in turn (measured: ~30 % of pendulum
    #: models), so the planner judges the last two policies on this many
    #: episodes in the planning model and keeps the better. 0 returns the last
    #: iterate, as the paper's code does.
    select_episodes: int = 100
    #: How many of the final iterates that judgement compares: 2 are a
    #: 2-cycle's members. Where LSPI wanders instead of cycling (CartPole: the
    #: iterates' values jump between 10 and 99), comparing all of them
    #: (= max_iterations) finds the good ones.
    select_iterates: int = 2

    def __post_init__(self) -> None:
        check_real("gamma", self.gamma, low=0, high=1, low_open=True, high_open=True)
        check_int("max_iterations", self.max_iterations, low=1, high=MAX_LSPI_ITERATIONS)
        check_real("tolerance", self.tolerance, low=0, low_open=True)
        check_real("ridge", self.ridge, low=0, low_open=True, note=" (it keeps A invertible)")
        check_int("select_episodes", self.select_episodes, low=0)
        check_int("select_iterates", self.select_iterates, low=2, high=MAX_LSPI_ITERATIONS)
        check_int("rbf_per_dim", self.rbf_per_dim, low=1, high=MAX_RBF_PER_DIM)


@dataclass
class LspiResult:
    policy: LinearGreedyPolicy
    iterations: int
    converged: bool
    #: The iterates before the last one, newest first: up to
    #: ``select_iterates − 1`` of them (a 2-cycle's other member first).
    earlier: tuple[LinearGreedyPolicy, ...] = ()

    @property
    def previous(self) -> LinearGreedyPolicy | None:
        """The iterate before the last one, when there was one."""
        return self.earlier[0] if self.earlier else None


class PlanCancelled(Abandoned):
    """The caller's ``should_stop`` said to stop: nobody waits for this plan any more."""


def lspi(
    transitions: Transitions,
    basis: RBFBasis,
    n_actions: int,
    settings: LspiSettings = LspiSettings(),
    should_stop: Callable[[], bool] | None = None,
) -> LspiResult:
    """Policy iteration from w = 0 until the weights stop moving or the budget runs out.

    BLAS runs on one thread here (abcrl.blas: threaded products round differently),
    so the planner returns the same weights whatever the machine's load or threads.
    """
    with one_thread():
        return _lspi(transitions, basis, n_actions, settings, should_stop)


def _lspi(
    transitions: Transitions,
    basis: RBFBasis,
    n_actions: int,
    settings: LspiSettings,
    should_stop: Callable[[], bool] | None,
) -> LspiResult:
    f = basis.n_features
    check_lspi_size("transitions", len(transitions), basis.k, basis.dim, n_actions)
    gamma = settings.gamma
    action = np.asarray(transitions.action)
    if action.size and (action.min() < 0 or action.max() >= n_actions):
        raise ValueError(
            f"transition actions must lie in 0 … {n_actions - 1}, "
            f"got {action.min()} … {action.max()}"
        )
    cont = ~np.asarray(transitions.terminal, dtype=bool)
    state, next_state = transitions.state, transitions.next_state

    a_fixed = settings.ridge * np.eye(n_actions * f)
    b = np.zeros(n_actions * f)
    # cross[a][:, block a'] = Σ f(s_i) f(s'_i)ᵀ over the rows of action a whose
    # successor the current policy answers with a'. w = 0 answers 0 everywhere
    # (lowest action on ties); after that only rows whose answer changed are
    # moved between blocks, so late iterations cost little. Terminal successors
    # do not bootstrap: they add nothing to cross and are never answered.
    cross = [np.zeros((f, n_actions * f)) for _ in range(n_actions)]
    succ: list[Successors] = []
    for a in range(n_actions):
        rows = np.flatnonzero(action == a)
        blk = slice(a * f, (a + 1) * f)
        sa = Successors(rows[cont[rows]], f)
        for part in _chunks(rows):
            fa = basis.features(state[part])
            fn = basis.features(next_state[part])
            going = cont[part]
            fn[~going] = 0.0
            a_fixed[blk, blk] += fa.T @ fa
            b[blk] += fa.T @ transitions.reward[part]
            cross[a][:, :f] += fa.T @ fn
            sa.keep(fn[going])
        succ.append(sa)

    weights = np.zeros((n_actions, f))
    kept: deque[np.ndarray] = deque(maxlen=settings.select_iterates - 1)  # newest first
    converged = False
    iterations = 0
    for iterations in range(1, settings.max_iterations + 1):
        if should_stop is not None and should_stop():
            raise PlanCancelled(f"LSPI cancelled at iteration {iterations}")
        a_mat = a_fixed.copy()
        for a in range(n_actions):
            a_mat[a * f : (a + 1) * f] -= gamma * cross[a]
        new = np.linalg.solve(a_mat, b).reshape(n_actions, f)
        step = float(np.linalg.norm(new - weights))
        if iterations > 1:
            kept.appendleft(weights)
        weights = new
        if step < settings.tolerance:
            converged = True
            break
        for a, sa in enumerate(succ):
            greedy = sa.greedy(basis, next_state, weights)
            changed = np.flatnonzero(greedy != sa.answers)
            if changed.size:
                _move(cross[a], basis, state, next_state, sa.rows[changed],
                      sa.answers[changed], greedy[changed], f)  # fmt: skip
                sa.answers = greedy
    earlier = tuple(LinearGreedyPolicy(basis, w) for w in kept)
    return LspiResult(LinearGreedyPolicy(basis, weights), iterations, converged, earlier)


#: Rows whose float64 features exist at once: LSPI keeps no float64 feature array of all
#: transitions (a mountain-car plan of 2000 rollouts has 730,000 of them: 190 MB of
#: features and successors' features, against 47 MB for the float32 copy it keeps).
#: 2¹⁴ was the fastest of 2¹² … 2¹⁶ there.
CHUNK_ROWS = 1 << 14
#: |fl32(x) − x| ≤ 2⁻²⁴|x| + 2⁻¹⁵⁰ for x in float32's range.
_F32_REL, _F32_ABS = 2.0**-24, 2.0**-150


def _chunks(rows: np.ndarray) -> list[np.ndarray]:
    """``rows`` in consecutive pieces of at most CHUNK_ROWS (fixed by the row count
    alone, so the sums' order is too)."""
    return [rows[i : i + CHUNK_ROWS] for i in range(0, rows.size, CHUNK_ROWS)]


class Successors:
    """The non-terminal successors of one action's rows: their transition indices, the
    policy's current answer at each, and a float32 copy of their features.

    The copy only screens the greedy answer: where the best action's Q beats the
    others' by more than the copy's rounding could move them, it is the answer of the
    float64 features; the other rows (near-ties) are answered from float64 features
    computed afresh, one row at a time in a fixed order, so no answer depends on
    the float32 copy or on the batch.
    """

    def __init__(self, rows: np.ndarray, n_features: int) -> None:
        self.rows = rows
        self.answers = np.zeros(rows.size, dtype=np.intp)
        # Fortran order: a piece's transpose is the (f, n) operand of one product.
        self.features32 = np.empty((rows.size, n_features), dtype=np.float32, order="F")
        self._filled = 0

    def keep(self, features: np.ndarray) -> None:
        """Append the next rows' features (in ``rows`` order) to the float32 copy."""
        self.features32[self._filled : self._filled + features.shape[0]] = features
        self._filled += features.shape[0]

    def greedy(self, basis: RBFBasis, next_state: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """argmax_a f(s')ᵀ w_a of the float64 features, lowest action on ties."""
        n_actions, f = weights.shape
        answers = np.empty(self.rows.size, dtype=np.intp)
        biggest = np.abs(weights).max(axis=0)  # S(s') = Σ_j f_j(s') max_a |w_aj| (f ≥ 0)
        w_and_s = np.vstack([weights, biggest])
        # |q̃ − q| ≤ (2⁻²⁴ + f·2⁻⁵²)·S + 2⁻¹⁵⁰ Σ_j max_a|w_aj| + f·2⁻¹⁰⁷⁴ (float64's
        # products underflowing) for each action's q̃ from the copy; twice that (one
        # action up, one down), with room, separates them.
        rel = 2.0 * (_F32_REL + (f + 2) * 2.0**-52) * (1 + 1e-6)
        absolute = 2.0 * (_F32_ABS * float(biggest.sum()) * (1 + 1e-6) + (f + 2) * 2.0**-1074)
        unsure = []
        for start in range(0, self.rows.size, CHUNK_ROWS):
            piece = self.features32[start : start + CHUNK_ROWS]
            q = w_and_s @ piece.T.astype(np.float64)  # (actions + 1, n): rows contiguous
            best, top, second = _top_two(q[:n_actions])
            answers[start : start + best.size] = best
            # NaN and ∞ fail the test and are answered from float64 features.
            sure = top - second > rel * q[n_actions] + absolute
            unsure.append(start + np.flatnonzero(~sure))
        for part in _chunks(np.concatenate(unsure) if unsure else np.empty(0, np.intp)):
            answers[part] = _exact_greedy(basis.features(next_state[self.rows[part]]), weights)
        return answers


def _top_two(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column of ``q`` (actions, n): a best row, its value and the runner-up's, in
    ufuncs over whole rows (numpy reduces short rows slowly). The best row is only
    right where it is unique, which is all the caller trusts it for."""
    top, second, low = q[0].copy(), np.full(q.shape[1], -np.inf), np.empty(q.shape[1])
    for a in range(1, q.shape[0]):
        np.maximum(second, np.minimum(top, q[a], out=low), out=second)
        np.maximum(top, q[a], out=top)
    best = np.zeros(q.shape[1], dtype=np.intp)
    for a in range(1, q.shape[0]):
        best += (q[a] == top) * a
    return best, top, second


def _exact_greedy(features: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """argmax_a Σ_j f_j w_aj, summed in j order for each row alone (no BLAS: its
    rounding may depend on how many rows it is given)."""
    q = features[:, :1] * weights[:, 0]
    for j in range(1, weights.shape[1]):
        q += features[:, j : j + 1] * weights[:, j]
    return np.argmax(q, axis=1)


def _move(
    cross: np.ndarray,
    basis: RBFBasis,
    state: np.ndarray,
    next_state: np.ndarray,
    rows: np.ndarray,
    old: np.ndarray,
    new: np.ndarray,
    f: int,
) -> None:
    """Move the changed rows' f(s) f(s')ᵀ terms from their old answer's block to their new one.

    The rows are sorted by (old, new) pair, so that each pair's rows are consecutive in
    features made for them in pieces: one product per pair and piece.
    """
    n_actions = cross.shape[1] // f
    pair = old * n_actions + new
    order = np.argsort(pair, kind="stable")
    rows, pair = rows[order], pair[order]
    for start in range(0, rows.size, CHUNK_ROWS):
        part, pp = rows[start : start + CHUNK_ROWS], pair[start : start + CHUNK_ROWS]
        fa, fn = basis.features(state[part]), basis.features(next_state[part])
        edges = np.flatnonzero(np.diff(pp)) + 1
        for lo, hi in zip(np.r_[0, edges], np.r_[edges, pp.size], strict=True):
            delta = fa[lo:hi].T @ fn[lo:hi]
            a_old, a_new = divmod(int(pp[lo]), n_actions)
            cross[:, a_old * f : (a_old + 1) * f] -= delta
            cross[:, a_new * f : (a_new + 1) * f] += delta
