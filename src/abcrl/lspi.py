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
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.blas import one_thread
from abcrl.checks import check_int, check_real
from abcrl.policies import LinearGreedyPolicy
from abcrl.rollout import Transitions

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


class PlanCancelled(RuntimeError):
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
    gamma = settings.gamma
    action = np.asarray(transitions.action)
    if action.size and (action.min() < 0 or action.max() >= n_actions):
        raise ValueError(
            f"transition actions must lie in 0 … {n_actions - 1}, "
            f"got {action.min()} … {action.max()}"
        )
    cont = ~np.asarray(transitions.terminal, dtype=bool)

    a_fixed = settings.ridge * np.eye(n_actions * f)
    b = np.zeros(n_actions * f)
    # Per action: features of its rows and of their successors, the successors of
    # terminal transitions zeroed so that they do not bootstrap. Built per block,
    # never as one big array: fresh memory is slow to touch on this kind of host.
    blocks: list[tuple[np.ndarray, np.ndarray]] = []
    for a in range(n_actions):
        rows = np.flatnonzero(action == a)
        # Row-major: _move gathers rows, which np.take does 3× faster in C order.
        fa = np.ascontiguousarray(basis.features(transitions.state[rows]))
        fn = np.ascontiguousarray(basis.features(transitions.next_state[rows]))
        fn[~cont[rows]] = 0.0
        blk = slice(a * f, (a + 1) * f)
        a_fixed[blk, blk] += fa.T @ fa
        b[blk] = fa.T @ transitions.reward[rows]
        blocks.append((fa, fn))

    # cross[a][:, block a'] = Σ f(s_i) f(s'_i)ᵀ over the rows of action a whose
    # successor the current policy answers with a'. w = 0 answers 0 everywhere
    # (lowest action on ties); after that only rows whose answer changed are
    # moved between blocks, so late iterations cost little.
    cross = [np.zeros((f, n_actions * f)) for _ in range(n_actions)]
    answers = []
    for a, (fa, fn) in enumerate(blocks):
        cross[a][:, :f] = fa.T @ fn
        answers.append(np.zeros(fa.shape[0], dtype=np.int64))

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
        for a, (fa, fn) in enumerate(blocks):
            greedy = np.argmax(fn @ weights.T, axis=1)
            changed = np.flatnonzero(greedy != answers[a])
            if changed.size:
                _move(cross[a], fa, fn, changed, answers[a][changed], greedy[changed], f)
                answers[a] = greedy
    earlier = tuple(LinearGreedyPolicy(basis, w) for w in kept)
    return LspiResult(LinearGreedyPolicy(basis, weights), iterations, converged, earlier)


def _move(
    cross: np.ndarray,
    fa: np.ndarray,
    fn: np.ndarray,
    changed: np.ndarray,
    old: np.ndarray,
    new: np.ndarray,
    f: int,
) -> None:
    """Move the changed rows' f(s) f(s')ᵀ terms from their old answer's block to their new one.

    One product per (old, new) pair: each row is gathered and multiplied once.
    """
    n_actions = cross.shape[1] // f
    pair = old * n_actions + new
    for p in np.unique(pair):
        rows = changed[pair == p]
        delta = np.take(fa, rows, axis=0).T @ np.take(fn, rows, axis=0)
        a_old, a_new = divmod(int(p), n_actions)
        cross[:, a_old * f : (a_old + 1) * f] -= delta
        cross[:, a_new * f : (a_new + 1) * f] += delta
