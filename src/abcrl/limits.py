"""Resource limits: what one job, message or pass may ask of a process.

A job is refused before any work starts when its size alone would exhaust a
worker's or the coordinator's memory; the figures are per process and leave
room for the paper's settings many times over (defaults in brackets).
"""

from __future__ import annotations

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
#: Episodes a sampler simulates in one lockstep pass; a lease with more is
#: computed in several passes (the results do not depend on the split).
MAX_ROWS_PER_PASS = 1 << 18
#: Episode × feature cells of one pass of the features statistic (~30 bytes
#: each at the peak), and its number of summary coordinates 1 + k^D.
MAX_FEATURE_CELLS = 1 << 23
MAX_FEATURES = 1 + 4096
#: Messages waiting in a service's inbox; beyond this, new ones are refused.
MAX_INBOX = 10_000


def check_job_size(*, n_trj: int, horizon: int, n_sam: int, max_rounds: int, n_rol: int) -> None:
    """Raise ValueError naming the product that is too large and the limit."""
    for what, value, limit in (
        ("N_trj × H (steps per ticket)", n_trj * horizon, MAX_TICKET_STEPS),
        ("N_sam × max_rounds (tickets per job)", n_sam * max_rounds, MAX_JOB_TICKETS),
        ("N_rol × H (planner transitions)", n_rol * horizon, MAX_PLAN_TRANSITIONS),
    ):
        if value > limit:
            raise ValueError(f"{what} = {value:,} exceeds the limit of {limit:,}")
