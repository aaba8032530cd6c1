"""Resource limits: what one job, message or pass may ask of a process.

A job is refused before any work starts when its size alone would exhaust a
worker's or the coordinator's memory; the figures are per process and leave
room for the paper's settings many times over (defaults in brackets).
"""

from __future__ import annotations

#: Largest message any role decodes (a block of results is ~100 bytes a ticket).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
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
#: Simulated steps of one pass at most (substeps included, whole tickets): between
#: passes a sampler checks that the job still exists. Worst case ~N_trj × H of
#: one ticket.
MAX_PASS_STEPS = 1 << 23
#: Episode × feature cells of one pass of the features statistic (~30 bytes
#: each at the peak), and its number of summary coordinates 1 + k^D.
MAX_FEATURE_CELLS = 1 << 23
MAX_FEATURES = 1 + 4096
#: Messages waiting in a service's inbox; beyond this, new ones are refused.
MAX_INBOX = 10_000
#: Messages of one sender waiting in an inbox: no sender crowds out the others.
MAX_INBOX_PER_SENDER = 256
#: Leases one sampler may hold at once; asking for one more hands its oldest back
#: (an honest sampler asks only when its last block is done).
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
