"""Batched episodes: many rows, each with its own θ and random stream, in lockstep.

Rows are grouped: group j (rows ``j*g … (j+1)*g − 1``) draws every uniform it
needs from ``streams[j]``, in a fixed layout — reset uniforms first, then blocks
of ``CHUNK_STEPS`` steps of shape ``(CHUNK_STEPS, S, g)``. A row's episode is
therefore a function of its group's stream alone, whatever else is in the
batch, which is what makes ticket results independent of block splits.

Finished rows are frozen and masked; the arrays are compacted once a quarter of
the rows have finished, so long batches (mountain car) rarely copy and short
ones (pendulum) stop paying for dead rows.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from abcrl.envs.base import Simulator
from abcrl.policies import Policy
from abcrl.policy_mix import PolicyMix, PolicyPerGroup
from abcrl.statistics import psi_weights

#: Steps of uniforms drawn per stream at a time. Part of the reproducibility
#: contract: changing it changes every simulated number.
CHUNK_STEPS = 16


_PAUSE: contextvars.ContextVar[Callable[[], None] | None] = contextvars.ContextVar(
    "abcrl_rollout_pause", default=None
)


@contextlib.contextmanager
def pausing(hook: Callable[[], None]) -> Iterator[None]:
    """Call ``hook`` before each chunk of steps of every :func:`simulate` in this context.

    A sampler's way into one long ticket (a user's slow simulator): the hook hears a
    stop signal or a job gone, and raises to leave the work, or serves other jobs for a
    while. It must leave this simulation's arrays and streams alone; the numbers do not
    depend on when or whether it is called.
    """
    token = _PAUSE.set(hook)
    try:
        yield
    finally:
        _PAUSE.reset(token)


def horizon_for(gamma: float, tolerance: float = 0.01) -> int:
    """The smallest h with γ^h ≤ tolerance (459 for γ = 0.99, tolerance 0.01)."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma!r}")
    h = math.ceil(math.log(tolerance) / math.log(gamma))
    while gamma**h > tolerance:
        h += 1
    while h > 1 and gamma ** (h - 1) <= tolerance:
        h -= 1
    return h


def log_horizon(length: np.ndarray, terminated: np.ndarray, horizon: int) -> int:
    """The steps ABC's simulated episodes take to be compared with a log's: ``horizon``,
    or the one step count at which the log cut its episodes short (ended them before
    ``horizon`` without terminating). Simulated episodes run to one horizon; compared
    with logged ones cut at other lengths, every statistic would be biased, so a log
    cut at several step counts, or cut at L with other episodes running past L, is
    refused (ValueError)."""
    short = (~np.asarray(terminated, dtype=bool)) & (np.asarray(length) < horizon)
    if not short.any():
        return horizon
    steps = np.unique(np.asarray(length)[short])
    whole = f"log whole episodes (to their terminal state, or {horizon} steps)"
    if steps.size > 1:
        shown = ", ".join(str(int(s)) for s in steps[:3]) + (" …" if steps.size > 3 else "")
        raise ValueError(
            f"the log's episodes stop without terminating at {steps.size} different step "
            f"counts ({shown}), before H = {horizon}: ABC compares them with simulated "
            f"episodes of one length; cut every episode at one step count, or {whole}"
        )
    cut = int(steps[0])
    longer = np.flatnonzero(np.asarray(length) > cut)
    if longer.size:
        raise ValueError(
            f"the log cuts episodes at {cut} steps without terminating, but episode "
            f"{int(longer[0])} runs {int(np.asarray(length)[longer[0]])}: ABC compares them "
            f"with simulated episodes of one length; cut every episode at {cut} steps, or "
            f"{whole}"
        )
    return cut


def utility_range(reward_range: tuple[float, float], gamma: float, horizon: int) -> float:
    """U_range = (r_max − r_min)(1 − γ^H)/(1 − γ): the span of an episode's utility."""
    r_min, r_max = reward_range
    return (r_max - r_min) * (1.0 - gamma**horizon) / (1.0 - gamma)


@dataclass
class Transitions:
    """(s, a, r, s', terminal) rows for LSPI; ``episode`` is the row that produced each."""

    state: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_state: np.ndarray
    terminal: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @classmethod
    def concat(cls, parts: Sequence[Transitions]) -> Transitions:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("state", "action", "reward", "next_state", "terminal", "episode")


@dataclass
class Episodes:
    """Per-episode results of one :func:`simulate` call."""

    utility: np.ndarray  # discounted (or geometric-mode) utility per row
    length: np.ndarray  # steps taken
    terminated: np.ndarray  # ended inside the model, not cut by the horizon
    transitions: Transitions | None = None
    #: (groups, 2, policies), when ``stop_groups`` was given: per group and policy of
    #: the mix, the bounds [lo, hi] on the mean utility of the policy's rows at the
    #: moment the group was stopped (NaN for groups that ran to the end; their rows'
    #: utilities are then exact).
    stopped: np.ndarray | None = None
    #: (n, F) with ``features``: (1 − γ) Σ_t γ^t ψ(s_t) per row.
    feature_sums: np.ndarray | None = None
    #: (n, D) with ``ends``: the state each row's episode ended in (its terminal
    #: state, or the state the horizon cut it at).
    end_state: np.ndarray | None = None
    #: For a logged history: the policies that produced it, and per episode the index
    #: of its policy among them (abcrl.files.datafile; empty/None: not recorded).
    policies: tuple = ()
    policy: np.ndarray | None = None
    #: (groups,), with the fast engine's early rejection by summaries: the least distance
    #: each stopped group could have ended at (NaN for groups that ran to the end).
    stopped_distance: np.ndarray | None = None


#: Decides, from each group's bounds (lo, hi) on the mean utility of each policy's rows
#: (arrays of shape (groups, policies)), which groups need not be simulated further.
#: Called every CHUNK_STEPS steps.
StopGroups = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: Early rejection with features: from bounds (low, high) on each group's mean summaries
#: (groups, policies, 1 + F: utility and ψ sums), which groups are certainly rejected
#: and the least distance each can end at.
StopSummaries = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def simulate(
    sim: Simulator,
    theta: np.ndarray,
    policy: Policy | PolicyMix,
    streams: Sequence[np.random.Generator],
    *,
    horizon: int,
    gamma: float,
    start: str = "reset",
    geometric: bool = False,
    record: bool = False,
    stop_groups: StopGroups | None = None,
    features: Callable[[np.ndarray], np.ndarray] | None = None,
    ends: bool = False,
    feature_stride: int = 1,
    stop_summaries: StopSummaries | None = None,
) -> Episodes:
    """Run one episode per row of ``theta`` (shape ``(n, P)``).

    ``start="reset"`` uses the simulator's start distribution, ``"uniform"`` draws
    the start state uniformly over the model's state bounds (planner rollouts).
    ``geometric=True`` is the optional episode model
    (docs/algorithm.md#utility-and-episodes): stop after each step with
    probability 1 − γ and sum rewards undiscounted.

    ``policy`` is one policy for every row or a PolicyMix, which splits every group's
    rows between several (a ticket re-simulating each logged policy).

    ``stop_groups`` lets ABC skip the rest of a ticket whose verdict is already
    certain: every CHUNK_STEPS steps the mean utility of each policy's rows in each
    group is bounded using
    the simulator's reward range for the steps still to come, and the groups it
    returns are stopped. The bounds of a group depend on its own rows only and
    are summed in a fixed order, so the decision is the same in any batch.

    ``features`` (a basis's ψ) adds each row's discounted feature expectation
    (1 − γ) Σ_t γ^t ψ(s_t) over the states it visits, for statistics that
    see more of an episode than its utility (docs/algorithm.md#features), or with
    ``feature_stride`` m, (1 − γ^m) Σ γ^t ψ(s_t) over t = 0, m, 2m, …; ``ends`` the
    state each episode ended in. ``stop_summaries`` is early rejection with features,
    as the fast engine's (abcrl.kernels.engine.simulate_fast): the groups it stops get
    their proven distances in ``Episodes.stopped_distance``.
    """
    theta = np.asfortranarray(theta, dtype=np.float64)
    n = theta.shape[0]
    if features is not None and (geometric or record or stop_groups is not None):
        raise ValueError("features go with the discounted episode model alone")
    if stop_summaries is not None and (features is None or ends):
        raise ValueError("stop_summaries bounds the utility and ψ sums, with features alone")
    n_groups = len(streams)
    if n_groups == 0 or n % n_groups:
        raise ValueError(f"{n} rows cannot be split evenly over {n_groups} streams")
    if start not in ("reset", "uniform"):
        raise ValueError(f"start must be 'reset' or 'uniform', got {start!r}")
    g = n // n_groups
    mix = policy if isinstance(policy, PolicyMix) else PolicyMix((policy,), (g,))
    if mix.group_size != g:
        raise ValueError(f"the policy mix splits {mix.group_size} rows per group, not {g}")
    if isinstance(mix, PolicyPerGroup) and (n_groups != len(mix.policies) or stop_groups):
        raise ValueError("a PolicyPerGroup needs one stream per policy and no stop_groups")
    pa, ps = mix.n_uniforms, sim.step_uniforms
    n_u = pa + ps + int(geometric)

    n_reset = sim.reset_uniforms if start == "reset" else sim.state_dim
    u0 = np.empty((n_reset, n))
    for j, rng in enumerate(streams):
        u0[:, j * g : (j + 1) * g] = rng.random((n_reset, g))
    if start == "reset":
        state = np.asfortranarray(sim.reset(theta, u0.T))
    else:
        low, high = sim.state_bounds(theta)
        state = np.asfortranarray(low + (high - low) * u0.T)

    utility = np.zeros(n)
    n_feat = 0 if features is None else features(state[:1]).shape[1]
    feature_sums = np.zeros((n, n_feat)) if features is not None else None
    facc = np.zeros((n, n_feat), order="F")  # as ψ comes: adding it runs down columns
    length = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)

    rows = np.arange(n)
    th = theta
    live = np.ones(n, dtype=bool)
    acc = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    ended_inside = np.zeros(n, dtype=bool)
    end_state = np.zeros((n, sim.state_dim)) if ends else None
    eacc = np.zeros((n, sim.state_dim)) if ends else None
    compacted = False
    stop_p = 1.0 - gamma
    disc = 1.0
    recorded: list[tuple[np.ndarray, ...]] = []
    stopping = stop_groups is not None or stop_summaries is not None
    stopped = np.full((n_groups, 2, len(mix.counts)), np.nan) if stopping else None
    stopped_distance = np.full(n_groups, np.nan) if stop_summaries is not None else None
    if stop_summaries is not None:  # ψ's weight at each step as the loop makes it
        discounts = np.cumprod(np.r_[1.0, np.full(horizon - 1, gamma)])
        psi_weight = psi_weights(discounts, np.arange(horizon), feature_stride, gamma)

    def flush(mask: np.ndarray) -> None:
        utility[rows[mask]] = acc[mask]
        if feature_sums is not None:
            feature_sums[rows[mask]] = facc[mask]
        length[rows[mask]] = steps[mask]
        terminated[rows[mask]] = ended_inside[mask]
        if end_state is not None:
            end_state[rows[mask]] = eacc[mask]

    # An episode that ends early adds nothing more, so 0 is always in reach.
    r_min, r_max = min(0.0, sim.reward_range[0]), max(0.0, sim.reward_range[1])

    def stop_now() -> np.ndarray:
        """Rows of the groups ``stop_groups`` or ``stop_summaries`` stops now (their bounds
        go into ``stopped``, their proven distances into ``stopped_distance``)."""
        if geometric:  # undiscounted, at most horizon − t more rewards
            left = float(horizon - t)
        else:  # Σ_{τ=t}^{H−1} γ^τ
            left = disc * (1.0 - gamma ** (horizon - t)) / (1.0 - gamma)
        span = (r_min * left, r_max * left)
        if stop_summaries is None:
            partial = utility.copy()  # rows already flushed hold their final utility
            partial[rows] = acc
            return stop_groups_now(stop_groups, partial, rows[live], mix, span, stopped)[rows // g]
        totals = summary_totals(utility, feature_sums, rows, acc, facc, live, mix, n_groups)
        rest = psi_rest(psi_weight, t, left, gamma, feature_stride)
        spans = (span, (0.0, rest))
        now = stop_by_summaries(stop_summaries, totals, mix, spans, stopped, stopped_distance)
        return now[rows // g]

    draws = _UniformChunks(streams, g, n_u)
    compact_below = sim.compact_below
    pause = _PAUSE.get()
    n_live = n
    t = 0
    # Finished rows keep stepping until compaction and may overflow: harmless, masked.
    with np.errstate(all="ignore"):
        while t < horizon and rows.size:
            if pause is not None:
                pause()
            if stopped is not None and t:
                cut = stop_now()
                if cut.any():
                    steps[cut & live] = t
                    live &= ~cut
                    n_live = int(np.count_nonzero(live))
                    if not n_live:
                        break
            uniforms = draws.next(rows if compacted else None)
            for tc in range(min(CHUNK_STEPS, horizon - t)):
                u = uniforms[tc].T
                action = mix.act(state, u[:, :pa], rows)
                # ψ of the state the step starts from (live rows), if the stride takes it
                if features is not None and (w := psi_weights(disc, t, feature_stride, gamma)):
                    psi = features(state)  # a row's ψ depends on its state alone
                    psi *= w
                    if n_live < live.size:  # finished rows add +0: their sums keep their bits
                        psi[~live] = 0.0
                    facc += psi
                nxt, reward, term = sim.step(th, state, action, u[:, pa : pa + ps])
                if record:
                    recorded.append(
                        (state[live], action[live], reward[live], nxt[live], term[live], rows[live])
                    )
                # Finished rows keep stepping until compaction; np.where keeps whatever
                # they compute (even NaN) out of the sums.
                if n_live == live.size:
                    acc += disc * reward
                else:
                    acc += np.where(live, disc * reward, 0.0)
                ended = term | (u[:, -1] < stop_p) if geometric else term
                newly = ended & live
                if newly.any():
                    hit = np.flatnonzero(newly)
                    steps[hit] = t + 1
                    ended_inside[hit] = term[hit]
                    if eacc is not None:
                        eacc[hit] = nxt[hit]
                    live[hit] = False
                if not geometric:
                    disc *= gamma
                t += 1
                n_live = int(np.count_nonzero(live))
                state = nxt
                if n_live < compact_below * live.size:
                    flush(~live)
                    rows, th, acc, steps = rows[live], th[live], acc[live], steps[live]
                    facc = np.asfortranarray(facc[live])
                    ended_inside = ended_inside[live]
                    eacc = eacc[live] if eacc is not None else None
                    th, state = np.asfortranarray(th), np.asfortranarray(state[live])
                    uniforms = uniforms[:, :, live]  # the rest of this chunk
                    live = np.ones(rows.size, dtype=bool)
                    compacted = True
                    if not rows.size:
                        break
    steps[live] = t  # rows the horizon cut
    if eacc is not None:
        eacc[live] = state[live]
    flush(np.ones(rows.size, dtype=bool))

    transitions = None
    if record:
        if recorded:
            transitions = _joined(recorded)
        else:
            d = sim.state_dim
            transitions = Transitions(
                np.empty((0, d)),
                np.empty(0, np.int64),
                np.empty(0),
                np.empty((0, d)),
                np.empty(0, bool),
                np.empty(0, np.int64),
            )
    return Episodes(
        utility, length, terminated, transitions, stopped, feature_sums, end_state=end_state,
        stopped_distance=stopped_distance,
    )  # fmt: skip


def _joined(recorded: list[tuple[np.ndarray, ...]]) -> Transitions:
    """The recorded steps as one Transitions, emptying ``recorded``: a field's pieces are
    freed once it is joined, so the steps are held about once, not twice, at the peak
    (a mountain-car plan records 40 MB of them)."""
    columns = [list(col) for col in zip(*recorded, strict=True)]
    recorded.clear()
    joined = []
    for col in columns:
        joined.append(np.concatenate(col))
        col.clear()
    return Transitions(*joined)


def stop_groups_now(
    stop_groups: StopGroups,
    partial: np.ndarray,
    alive: np.ndarray,
    mix: PolicyMix,
    span: tuple[float, float],
    stopped: np.ndarray,
) -> np.ndarray:
    """Which groups ``stop_groups`` stops now, from every row's utility so far
    (``partial``), the rows still running (``alive``) and the least and most the rest of
    one episode can add (``span``); the bounds of the groups stopped go into ``stopped``."""
    total, running = segment_totals(partial, alive, mix, stopped.shape[0])
    seg_rows = np.asarray(mix.counts, dtype=np.float64)
    lo = (total + running * span[0]) / seg_rows
    hi = (total + running * span[1]) / seg_rows
    now = np.asarray(stop_groups(lo, hi), dtype=bool) & (running.sum(axis=1) > 0)
    stopped[now, 0], stopped[now, 1] = lo[now], hi[now]
    return now


def stop_by_summaries(
    stop: StopSummaries,
    totals: tuple[np.ndarray, np.ndarray],
    mix: PolicyMix,
    spans: tuple[tuple[float, float], tuple[float, float]],
    stopped: np.ndarray,
    stopped_distance: np.ndarray,
) -> np.ndarray:
    """Which groups ``stop`` stops now, from each group's summed summaries so far and
    its running rows per policy (``totals``: (groups, policies, 1 + F) and (groups,
    policies)), and what one episode's rest can add to its utility and to each ψ sum
    (``spans``; ψ is in [0, 1]). Both engines' early rejection with features."""
    total, running = totals
    running = running[:, :, None]
    rows = np.asarray(mix.counts, dtype=np.float64)[None, :, None]
    add_lo = np.r_[spans[0][0], np.full(total.shape[2] - 1, spans[1][0])]
    add_hi = np.r_[spans[0][1], np.full(total.shape[2] - 1, spans[1][1])]
    low, high = (total + running * add_lo) / rows, (total + running * add_hi) / rows
    now, floor = stop(low, high)
    now = np.asarray(now, dtype=bool) & (running.sum(axis=(1, 2)) > 0)
    stopped[now, 0], stopped[now, 1] = low[now, :, 0], high[now, :, 0]
    stopped_distance[now] = floor[now]
    return now


def summary_totals(
    utility: np.ndarray,
    feature_sums: np.ndarray,
    rows: np.ndarray,
    ret: np.ndarray,
    psi: np.ndarray,
    live: np.ndarray,
    mix: PolicyMix,
    n_groups: int,
) -> tuple[np.ndarray, np.ndarray]:
    """segment_totals of every row's [utility, ψ sums] so far, numpy's way for both
    engines' checks with features: the batch's rows (``rows``, their ``ret`` and ψ sums
    ``psi`` (rows, F)) are written into ``utility`` and ``feature_sums`` first (their
    final flush writes them again), then the groups with a running row are summed, the
    others left 0 (with no running row they cannot be stopped). Each group's rows are
    added in row order, whatever the batch: a group's sums are the same in any block."""
    utility[rows], feature_sums[rows] = ret, psi
    g = mix.group_size
    alive = rows[live]
    busy = np.unique(alive // g)
    idx = (busy[:, None] * g + np.arange(g)).reshape(-1)
    summaries = np.column_stack([utility[idx], feature_sums[idx]])
    alive_in_busy = np.searchsorted(busy, alive // g) * g + alive % g
    total_busy, running_busy = segment_totals(summaries, alive_in_busy, mix, busy.size)
    total = np.zeros((n_groups, *total_busy.shape[1:]))
    running = np.zeros((n_groups, running_busy.shape[1]), dtype=running_busy.dtype)
    total[busy], running[busy] = total_busy, running_busy
    return total, running


def psi_rest(weights: np.ndarray, t: int, left: float, gamma: float, stride: int) -> float:
    """What the rest of an episode from step ``t`` can add to a ψ sum (ψ ≤ 1): the sum
    of ψ's ``weights`` (psi_weights, per step) still to come; for stride 1 the closed
    form (1 − γ)·``left``, ``left`` being Σ_{τ ≥ t} γ^τ to the horizon."""
    return (1.0 - gamma) * left if stride == 1 else float(weights[t:].sum())


def segment_totals(
    partial: np.ndarray, alive: np.ndarray, mix: PolicyMix, n_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per group and policy of the mix: the sum of its rows' ``partial`` values (n, …),
    shape (groups, policies, …), and how many of its rows are among ``alive``."""
    g, n_seg = mix.group_size, len(mix.counts)
    per_group = partial.reshape(n_groups, g, *partial.shape[1:])
    segments = zip(mix.starts(), mix.counts, strict=True)
    total = np.stack([per_group[:, a : a + c].sum(axis=1) for a, c in segments], axis=1)
    running = np.bincount(
        (alive // g) * n_seg + mix.segment_of_rows(alive), minlength=n_groups * n_seg
    ).reshape(n_groups, n_seg)
    return total, running


class _UniformChunks:
    """Draws the next CHUNK_STEPS steps of uniforms for the live rows.

    Only groups with a live row draw (a finished group's stream is never read
    again). Buffers are reused across chunks: fresh 10 MB arrays would cost
    more in page faults than the draws themselves.
    """

    def __init__(self, streams: Sequence[np.random.Generator], g: int, n_u: int) -> None:
        self.streams, self.g, self.n_u = streams, g, n_u
        self.drawn = np.empty((len(streams), CHUNK_STEPS, n_u, g))
        self.chunk = np.empty((CHUNK_STEPS, n_u, len(streams), g))

    def next(self, rows: np.ndarray | None) -> np.ndarray:
        """Shape ``(CHUNK_STEPS, n_u, len(rows))``, columns following ``rows`` (None: all)."""
        g = self.g
        groups = np.arange(len(self.streams)) if rows is None else np.unique(rows // g)
        drawn, chunk = self.drawn[: groups.size], self.chunk[:, :, : groups.size]
        for i, j in enumerate(groups):
            self.streams[j].random(out=drawn[i])
        np.copyto(chunk, drawn.transpose(1, 2, 0, 3))
        flat = chunk.reshape(CHUNK_STEPS, self.n_u, groups.size * g)
        if rows is None:
            return flat
        pos = np.searchsorted(groups, rows // g) * g + rows % g
        return np.take(flat, pos, axis=2)


def episodes_in_model(
    sim: Simulator,
    theta: np.ndarray,
    n: int,
    policy: Policy,
    rng: np.random.Generator,
    **kwargs,
) -> Episodes:
    """``n`` episodes of one model θ (shape ``(P,)``) from a single stream."""
    rows = np.broadcast_to(np.asarray(theta, dtype=np.float64), (n, sim.n_params))
    return simulate(sim, rows, policy, [rng], **kwargs)


def episodes_in_models(
    sim: Simulator, models: np.ndarray, n: int, policy: Policy, rng: np.random.Generator, **kw
) -> Episodes:
    """``n`` episodes from one stream, episode i in model i mod K of ``models`` ``(K, P)``
    (one model: :func:`episodes_in_model`'s episodes, number for number)."""
    if models.shape[0] == 1:
        return episodes_in_model(sim, models[0], n, policy, rng, **kw)
    return simulate(sim, models[np.arange(n) % models.shape[0]], policy, [rng], **kw)
