"""Fitted Q-iteration with extremely randomised trees (Ernst, Geurts & Wehenkel 2005).

See docs/algorithm.md#planning-with-fitted-q-iteration.

FQI regresses Q on the rollouts LSPI gets: inputs x = (s, a), targets
y = r + γ max_a' Q(s', a') (r alone at a terminal transition), repeated. The
regressor is scikit-learn's ExtraTreesRegressor, the one the FQI paper found
best: a tree ensemble needs no basis chosen for the state box, and its
averaging makes each fit a non-expansion, so the iteration cannot diverge as
least squares on features can.

Refitting the trees every iteration costs a fit per step of the horizon. Here
the trees are fitted ``refits`` times; between fits their structure is frozen
and only the leaf values iterate (each leaf the mean of its samples' targets),
which is a fixed averager: value iteration on it converges, a sweep costs a
bincount and a gather, not a fit (Ernst et al. §4.3 freeze the structure for
the same reason). Each refit grows trees on the converged targets of the last.

1. ``samples`` transitions drawn without replacement from the rollouts;
2. ``refits`` times: fit the ensemble to y, then sweep y ← r + γ max_a' Q(s', a')
   through the frozen leaves until no target moves by more than ``tolerance``;
3. the policy: the last ensemble's arrays with the converged leaf values
   (abcrl.forest.Forest), greedy over the actions, the lowest on ties.

scikit-learn is an optional dependency (``pip install -e ".[fqi]"``); it is
imported when a plan needs it. The policy is plain arrays and acts without it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from abcrl.checks import check_int, check_real
from abcrl.forest import MAX_FOREST_DEPTH, MAX_FOREST_NODES, MAX_TREES, Forest, from_trees
from abcrl.limits import MAX_PLAN_TRANSITIONS
from abcrl.lspi import PlanCancelled
from abcrl.policies import ForestGreedyPolicy
from abcrl.rollout import Transitions

#: Most sweeps between two fits one plan may ask for.
MAX_SWEEPS = 100_000
#: Ask ``should_stop`` every this many sweeps.
_POLL = 50


class MissingDependency(ValueError):
    """The fqi planner was asked for where scikit-learn is not installed."""


@dataclass(frozen=True)
class FqiSettings:
    #: Transitions drawn from the rollouts for the regression.
    samples: int = 30_000
    #: Trees in the ensemble (Ernst et al.'s M).
    trees: int = 16
    #: Fewest samples in a leaf (2: fully grown trees, Ernst et al.'s n_min).
    min_leaf: int = 2
    #: How many times the trees are grown; leaf values iterate in between.
    refits: int = 6
    max_sweeps: int = 3000
    #: Stop sweeping when no target moves by more than this (rewards' units).
    tolerance: float = 1e-3

    def __post_init__(self) -> None:
        check_int("fqi samples", self.samples, low=1, high=MAX_PLAN_TRANSITIONS)
        check_int("fqi trees", self.trees, low=1, high=MAX_TREES)
        check_int("fqi min_leaf", self.min_leaf, low=1, high=self.samples)
        check_int("fqi refits", self.refits, low=1, high=1000)
        check_int("fqi max_sweeps", self.max_sweeps, low=1, high=MAX_SWEEPS)
        check_real("fqi tolerance", self.tolerance, low=0, low_open=True)
        nodes = self.trees * max_tree_nodes(self.samples, self.min_leaf)
        if nodes > MAX_FOREST_NODES:
            raise ValueError(
                f"fqi trees {self.trees} × up to {max_tree_nodes(self.samples, self.min_leaf)} "
                f"nodes each ({self.samples} samples, min_leaf {self.min_leaf}) = {nodes} "
                f"nodes: at most {MAX_FOREST_NODES}; use fewer trees or samples, or a larger "
                "min_leaf"
            )


def max_tree_nodes(samples: int, min_leaf: int) -> int:
    """Most nodes a tree over ``samples`` rows with leaves of ≥ ``min_leaf`` rows has."""
    return 2 * max(1, samples // min_leaf) - 1


@dataclass
class FqiResult:
    policy: ForestGreedyPolicy
    iterations: int  # sweeps, over all refits
    converged: bool  # the last refit's sweeps reached the tolerance


def require_sklearn() -> None:
    """MissingDependency, saying how to install it, where scikit-learn is missing."""
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise MissingDependency(
            "the fqi planner needs scikit-learn: pip install -e '.[fqi]' in your abcrl "
            "checkout, or pip install scikit-learn"
        ) from None


def fqi(
    transitions: Transitions,
    n_actions: int,
    gamma: float,
    settings: FqiSettings,
    rng: np.random.Generator,
    should_stop: Callable[[], bool] | None = None,
) -> FqiResult:
    """FQI on ``transitions`` (the module docstring says how); ``rng`` draws the samples
    and the trees' seeds. PlanCancelled when ``should_stop`` says so."""
    require_sklearn()
    from sklearn.ensemble import ExtraTreesRegressor

    n_all = len(transitions.state)
    take = np.sort(rng.choice(n_all, size=min(settings.samples, n_all), replace=False))
    s, a = transitions.state[take], transitions.action[take]
    r = transitions.reward[take].astype(np.float64)
    cont = gamma * ~transitions.terminal[take]
    x = np.column_stack([s, a]).astype(np.float64)
    successors = [np.column_stack([transitions.next_state[take], np.full(len(take), b)])
                  for b in range(n_actions)]  # fmt: skip
    y = r.copy()
    sweeps, converged = 0, False
    for _ in range(settings.refits):
        model = ExtraTreesRegressor(
            n_estimators=settings.trees,
            min_samples_leaf=settings.min_leaf,
            max_features=1.0,  # every input a candidate at each split (Ernst et al.'s K = n)
            max_depth=MAX_FOREST_DEPTH,  # a policy's descent is bounded (deeper is refused)
            random_state=int(rng.integers(2**31 - 1)),
            n_jobs=1,
        )
        model.fit(x, y)
        width = max(len(t.tree_.feature) for t in model.estimators_)
        offset = np.arange(settings.trees) * width
        leaf = (model.apply(x) + offset).reshape(-1)
        count = np.maximum(np.bincount(leaf, minlength=settings.trees * width), 1)
        nxt = np.stack([(model.apply(xb) + offset).T for xb in successors])  # (A, T, n)
        converged = False
        for sweep in range(settings.max_sweeps):
            if should_stop is not None and sweep % _POLL == 0 and should_stop():
                raise PlanCancelled("plan cancelled")
            values = np.bincount(leaf, np.repeat(y, settings.trees), minlength=count.size) / count
            q_next = values[nxt].sum(axis=1) / settings.trees  # (A, n)
            new = r + cont * q_next.max(axis=0)
            moved = float(np.max(np.abs(new - y)))
            y = new
            sweeps += 1
            if moved <= settings.tolerance:
                converged = True
                break
    values = np.bincount(leaf, np.repeat(y, settings.trees), minlength=count.size) / count
    policy = ForestGreedyPolicy(_forest(model, x.shape[1], values.reshape(settings.trees, width)),
                                n_actions)  # fmt: skip
    return FqiResult(policy, sweeps, converged)


def _forest(model, inputs: int, values: np.ndarray) -> Forest:
    """The fitted ensemble's arrays, each leaf holding ``values[tree, node]``."""
    trees = [t.tree_ for t in model.estimators_]
    return from_trees(
        inputs,
        [t.children_left for t in trees],
        [t.children_right for t in trees],
        [t.feature for t in trees],
        [t.threshold for t in trees],
        [values[i, : len(t.feature)] for i, t in enumerate(trees)],
    )
