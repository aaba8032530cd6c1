"""The features statistic's stride when the user leaves it to the log (``auto``).

ψ taken at every m-th step costs a ticket about m times less of ψ's work. What it
loses: an episode's strided sum is its every-step sum plus noise, the states the
stride skips. The log itself measures that noise: for each of its episodes both
sums are known. The stride chosen is the largest of AUTO_STRIDES whose noise, and
every smaller one's, adds at most AUTO_STRIDE_NOISE to the spread of an episode's
ψ sums between the log's episodes (per ψ coordinate, averaged over the
coordinates that move):

    noise(m) = mean_j  E[(S^m_j − S^1_j)²] / Var(S^1_j)

Var is within each logged policy's episodes, so a log of several policies is not
made to look noisier than one. The same noise enters every ticket's episodes, so
a stride that adds 5 % to this variance costs the statistic about what 5 % fewer
episodes would. Episodes shorter than a few strides (pendulum's ~9 steps) are
noisy at any m > 1 and keep m = 1; long smooth ones (mountain car's 459) get
m = 4. A log of fewer than AUTO_MIN_EPISODES episodes keeps m = 1: its
variances are too loose a measure. Nothing here uses θ* or the evaluation: only the log.
"""

from __future__ import annotations

import numbers

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.checks import BadValue
from abcrl.statistics import MAX_FEATURE_STRIDE, feature_expectations, feature_expectations_at

#: The strides ``auto`` chooses among, smallest first.
AUTO_STRIDES = (1, 2, 4, 8, 16)
#: The most a chosen stride may add to the variance of an episode's ψ sums (relative).
AUTO_STRIDE_NOISE = 0.05
#: The settings' ``feature_stride`` when the log chooses it.
AUTO = "auto"
#: Fewer logged episodes than this measure the noise too loosely: ``auto`` keeps m = 1.
AUTO_MIN_EPISODES = 10


def stride_setting(value: object, name: str = "value") -> int | str:
    """A user's stride (a flag's, a job file's, a keyword's) as the settings hold it:
    AUTO, or an integer in 1 … MAX_FEATURE_STRIDE; BadValue otherwise."""
    if value == "auto":
        return AUTO
    integer = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if integer and 1 <= value <= MAX_FEATURE_STRIDE:
        return int(value)  # numpy's integers too, as every integer setting takes them
    raise BadValue(name, value, f'"auto" or an integer in 1 … {MAX_FEATURE_STRIDE}')


def stride_noise(every: np.ndarray, strided: np.ndarray, policy: np.ndarray) -> float:
    """noise(m) of the module docstring for per-episode ψ sums ``every`` (m = 1) and
    ``strided`` (n, F), ``policy`` the logged policy of each episode; inf when no
    coordinate moves between the episodes of a policy."""
    policies = np.unique(policy)
    dof = every.shape[0] - policies.size
    centred = every.copy()
    for i in policies:
        centred[policy == i] -= every[policy == i].mean(axis=0)
    if dof < 1:
        return float("inf")
    spread = (centred**2).sum(axis=0) / dof
    moves = spread > 1e-12 * max(float(spread.max()), 1e-300)
    if not moves.any():
        return float("inf")
    added = ((strided - every) ** 2).mean(axis=0)
    return float(np.mean(added[moves] / spread[moves]))


def choose_stride(
    transitions, n_episodes: int, basis: RBFBasis, gamma: float, policy: np.ndarray
) -> tuple[int, np.ndarray, dict[int, float]]:
    """The stride for this log, its per-episode ψ sums (feature_expectations' bits at
    that stride) and each tried stride's noise."""
    if n_episodes < AUTO_MIN_EPISODES:
        return 1, feature_expectations(transitions, n_episodes, basis, gamma, 1), {}
    sums = feature_expectations_at(transitions, n_episodes, basis, gamma, AUTO_STRIDES)
    chosen, noise = 0, {}
    for i, m in enumerate(AUTO_STRIDES[1:], start=1):
        noise[m] = stride_noise(sums[0], sums[i], policy)
        if noise[m] > AUTO_STRIDE_NOISE:
            break
        chosen = i
    return AUTO_STRIDES[chosen], sums[chosen], noise
