"""Resource limits: what one job, message or pass may ask of a process.

A job is refused before any work starts when its size alone would exhaust a
worker's or the coordinator's memory; the figures are per process and leave
room for the paper's settings many times over (defaults in brackets).
"""

from __future__ import annotations

import math
import os

#: Largest message any role decodes (a block of results is ~100 bytes a ticket).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: zenoh's own receive limit on every role (transport/link/rx/max_message_size,
#: default 1 GiB): the largest payload plus room for its key and zenoh's headers.
#: A bigger message is dropped while zenoh reassembles it, before it costs memory;
#: one just over MAX_MESSAGE_BYTES still reaches the codec, which counts it.
MAX_ZENOH_MESSAGE_BYTES = MAX_MESSAGE_BYTES + 64 * 1024
#: Tickets in one lease or one result message (the coordinator leases ≤ 2000).
MAX_BLOCK = 10_000
#: Episode steps of one ticket, N_trj × H [100 × 459].
MAX_TICKET_STEPS = 10_000_000
#: Tickets a job may need, N_sam × max_rounds: the coordinator keeps θ and d for
#: each (~100 bytes a ticket) [1000 × 30].
MAX_JOB_TICKETS = 10_000_000
#: Transitions the planner records and fits, N_rol × H [2000 × 459]; ~300 bytes each.
MAX_PLAN_TRANSITIONS = 5_000_000
#: Grid value iteration's Q table, grid points × actions [101² × 3]: it travels in a
#: plan reply (8 bytes each, under MAX_MESSAGE_BYTES) and is kept with the result.
MAX_GRID_TABLE = 1 << 20
#: Values in a job's logged policies' plain forms (a grid policy's Q table, LSPI's
#: weights): the job spec carries them, ~9 bytes each, under MAX_MESSAGE_BYTES.
MAX_LOGGED_VALUES = 1_000_000
#: LSPI's weights, actions × (1 + K^D) [3 × 17]: A is their square (8 bytes each, 134
#: MB at the limit) and each iteration solves it (~2·10¹⁰ flops at the limit).
MAX_LSPI_WEIGHTS = 4096
#: LSPI's transitions × features, N_rol × H × (1 + K^D) [2000 × 459 × 17]: it keeps a
#: float32 copy of the successors' features (4 bytes a cell, 2 GiB at the limit) and
#: makes the features again in every iteration's changed rows.
MAX_LSPI_CELLS = 1 << 29
#: Models one plan may pool (--plan-models K): each is simulated in the plan.
MAX_PLAN_MODELS = 64
#: Transitions of the observed data, N_dat × H [100 × 459]: recorded and fitted by
#: the LSPI baseline as the planner's rollouts are, so the same limit.
MAX_DATA_TRANSITIONS = MAX_PLAN_TRANSITIONS
#: Steps of the episodes that judge a policy, run in lockstep: the evaluation's
#: episodes × horizon [1000 × 1000], --lspi-select's episodes × H [100 × 459].
MAX_JUDGE_STEPS = 100_000_000
#: Runs of one experiment, statistics × N_dat values × runs [1 × 10 × 100]: each is
#: a row of runs.csv and a pending task in memory.
MAX_EXPERIMENT_RUNS = 1_000_000
#: Seeds: a job file (TOML), the wire and the journal hold signed 64-bit integers.
MAX_SEED = 2**63 - 1
#: The longest --timeout or --plan-timeout: a day (a deadline far beyond that
#: overflows the clocks it is added to).
MAX_TIMEOUT_SECONDS = 86_400.0
#: Processes of one role in a local cluster, per core: more only thrash and take
#: minutes to start and stop.
WORKERS_PER_CORE = 4
#: Episodes a sampler simulates in one lockstep pass; a lease with more is
#: computed in several passes (the results do not depend on the split).
MAX_ROWS_PER_PASS = 1 << 18
#: Simulated steps of one pass at most (substeps included, whole tickets): between
#: passes a sampler checks that the job still exists. Worst case ~N_trj × H of
#: one ticket.
MAX_PASS_STEPS = 1 << 23
#: Episode × feature cells of one pass of the features statistic (~30 bytes
#: each at the peak), and its number of summary coordinates 1 + k^D.
MAX_FEATURE_CELLS = 1 << 23
MAX_FEATURES = 1 + 4096
#: Distinct policies of one log (each is simulated and compared on its own), and the
#: summary coordinates of the features statistic over all of them (a job spec's size).
MAX_LOGGED_POLICIES = 128
MAX_SUMMARY = 1 << 16
#: Messages waiting in a service's inbox; beyond this, new ones are refused.
MAX_INBOX = 10_000
#: Messages of one sender waiting in an inbox: no sender crowds out the others.
MAX_INBOX_PER_SENDER = 256
#: Payload bytes waiting in an inbox, and of one sender: counts alone would let
#: 10⁴ messages of 16 MiB wait (160 GiB). An honest result is ~100 bytes a ticket.
MAX_INBOX_BYTES = 16 * MAX_MESSAGE_BYTES
MAX_INBOX_BYTES_PER_SENDER = 4 * MAX_MESSAGE_BYTES
#: Leases one sampler may hold at once (an honest sampler asks for the next when it
#: has sent the last block's result, which may still be on its way).
MAX_LEASES_PER_WORKER = 2


def check_job_size(*, n_trj: int, horizon: int, n_sam: int, max_rounds: int, n_rol: int) -> None:
    """Raise ValueError naming the product that is too large and the limit."""
    for what, value, limit in (
        ("N_trj × H (steps per ticket)", n_trj * horizon, MAX_TICKET_STEPS),
        ("N_sam × max_rounds (tickets per job)", n_sam * max_rounds, MAX_JOB_TICKETS),
        ("N_rol × H (planner transitions)", n_rol * horizon, MAX_PLAN_TRANSITIONS),
    ):
        if value > limit:
            raise ValueError(f"{what} = {value:,} exceeds the limit of {limit:,}")


def check_lspi_size(what: str, transitions: int, k: int, dim: int, n_actions: int) -> None:
    """ValueError naming the product too large for LSPI: ``transitions`` (at most) of
    ``what`` with 1 + K^D features per action (``k`` per dimension, ``dim`` of them)."""
    n_features = 1 + k**dim
    for name, value, limit, fix in (
        (f"LSPI's weights, actions × (1 + K^D) = {n_actions} × {n_features}",
         n_actions * n_features, MAX_LSPI_WEIGHTS, "a smaller lspi.rbf_per_dim (K)"),
        (f"LSPI's cells, {what} × (1 + K^D) = {transitions:,} × {n_features}",
         transitions * n_features, MAX_LSPI_CELLS, f"a smaller lspi.rbf_per_dim (K) or {what}"),
    ):  # fmt: skip
        if value > limit:
            raise ValueError(f"{name} = {value:,} exceeds the limit of {limit:,}: use {fix}")


#: Simulated steps a plan's rollouts may take, N_rol × H × substeps [2000 × 459 × 20].
MAX_PLAN_STEPS = 100_000_000


def check_simulated_work(what: str, episodes: int, horizon: int, step_cost: float, limit: int):
    """Raise ValueError when episodes × H × step cost (substeps included) exceeds ``limit``.

    Counting the simulator's substeps keeps a tiny integration step from turning
    an innocent-looking job into hours of work on every worker.
    """
    work = float(episodes) * float(horizon) * float(step_cost)
    if not work <= limit:
        raise ValueError(
            f"{what} × H × step cost = {episodes:,} × {horizon:,} × {step_cost:g} = {work:,.0f} "
            f"simulated steps exceeds the limit of {limit:,}"
        )


def _check_product(what: str, factors: tuple[int, ...], limit: int) -> None:
    value = math.prod(factors)
    if value > limit:
        shown = " × ".join(f"{f:,}" for f in factors)
        raise ValueError(f"{what} = {shown} = {value:,} exceeds the limit of {limit:,}")


def check_data_size(*, n_dat: int, horizon: int) -> None:
    """Raise ValueError if N_dat episodes of H steps are more transitions than a process holds."""
    _check_product("N_dat × H (observed transitions)", (n_dat, horizon), MAX_DATA_TRANSITIONS)


def check_judge_size(what: str, episodes: int, horizon: int) -> None:
    """Raise ValueError if judging a policy on ``episodes`` of ``horizon`` steps is too much.

    ``what`` names the product, e.g. "eval_episodes × eval_horizon".
    """
    _check_product(what, (episodes, horizon), MAX_JUDGE_STEPS)


def check_experiment_size(*, statistics: int, n_dats: int, runs: int) -> None:
    """Raise ValueError if an experiment has more runs than it can keep track of."""
    _check_product(
        "statistics × N_dat values × runs", (statistics, n_dats, runs), MAX_EXPERIMENT_RUNS
    )


def check_epsilon_doublings(epsilon0: float, max_rounds: int) -> None:
    """Raise ValueError unless the last round's ε, ε₀ · 2^(max_rounds − 1), is a finite number."""
    try:
        last = math.ldexp(epsilon0, max_rounds - 1)
    except OverflowError:
        last = math.inf
    if not math.isfinite(last):
        raise ValueError(
            f"ε₀ · 2^(max_rounds − 1) = {epsilon0:g} · 2^{max_rounds - 1} is not a finite "
            "number: lower max_rounds or epsilon"
        )


def check_seed_range(seed: int) -> None:
    """Raise ValueError for a seed outside 0 … MAX_SEED (the type is the caller's check)."""
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must be an integer in 0 … 2⁶³ − 1, got {seed}")


def check_timeout(what: str, seconds: float) -> None:
    """Raise ValueError unless 0 < seconds ≤ a day."""
    if not (isinstance(seconds, (int, float)) and 0 < seconds <= MAX_TIMEOUT_SECONDS):
        raise ValueError(
            f"{what} must be a number of seconds in (0, {MAX_TIMEOUT_SECONDS:g}] (a day), "
            f"got {seconds!r}"
        )


def max_local_workers() -> int:
    """How many processes of one role a local cluster may start on this machine."""
    return WORKERS_PER_CORE * (os.cpu_count() or 1)


def check_local_workers(what: str, n: int) -> None:
    """Raise ValueError unless 1 ≤ n ≤ max_local_workers()."""
    cap = max_local_workers()
    if not 1 <= n <= cap:
        raise ValueError(
            f"{what} must be in 1 … {cap} ({WORKERS_PER_CORE} per core on "
            f"{os.cpu_count() or 1} cores), got {n}"
        )
