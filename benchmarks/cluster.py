"""The distributed service on this machine: scaling, overhead, and wall time against solve.

1. Tickets/s with 1 and 2 samplers on a running cluster, at Fig. 3 settings
   (N_trj 100, H 459, mountain car), for a job forced through many ε levels.
   This script is the coordinator (``ClusterJob``), so its own CPU time during
   ABC is the coordinator's; the router's and samplers' come from /proc.
   Beside it, the machine's own ceiling: the same engine work (mountain car,
   100 tickets × 100 episodes, reference engine) in one process, then in two
   processes at once, no cluster at all. Two samplers cannot scale past it.
2. ``abcrl run`` (default local cluster, start-up included) against
   ``abcrl solve`` for the same job, N_dat = 100, both domains.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

from _common import header

from abcrl import envs
from abcrl.net.session import client_config, open_session
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.services.coordinator.cluster import free_port, spawn, stop_all, wait_for_port
from abcrl.services.coordinator.job import ClusterJob

TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def real_sampler(endpoint: str, name: str) -> subprocess.Popen:
    return spawn(["sampler", "--connect", endpoint, "--name", name])


def scaling(
    n_samplers: int,
    abc: AbcSettings,
    log: logging.Logger,
    *,
    start_sampler: Callable[[str, str], subprocess.Popen] = real_sampler,
    max_block: int | None = None,
) -> dict:
    """One job on a fresh router and ``n_samplers`` samplers; its rate and every process's
    CPU. ``start_sampler(endpoint, name)`` starts one (coordinator_capacity.py: synthetic
    ones); ``max_block`` caps the lease size."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(["router", "--listen", endpoint])
    procs = [router]
    try:
        wait_for_port("127.0.0.1", port, 15, router)
        samplers = [start_sampler(endpoint, f"bench-{i}") for i in range(n_samplers)]
        procs += samplers
        sim = envs.make("mountain-car")
        settings = SolveSettings(n_dat=10, seed=1, statistic="utility", abc=abc)
        data = observe(sim, 10, 1, horizon=459, gamma=0.99)
        job = ticket_job(sim, data, settings)
        with open_session(client_config([endpoint], lease_ms=None), endpoint) as session:
            cj = ClusterJob(session, job, abc, log)
            if max_block is not None:
                cj.ledger.max_block = max_block
                cj.ledger.first_block = min(cj.ledger.first_block, max_block)
            while _alive_samplers(session) < n_samplers:  # start the clock once all are up
                time.sleep(0.05)
            cpu0 = {p.pid: cpu_seconds(p.pid) for p in procs}
            me0, t0 = time.process_time(), time.perf_counter()
            res = cj.sample()
            wall = time.perf_counter() - t0
            me = time.process_time() - me0
            cpu = {p.pid: cpu_seconds(p.pid) - cpu0[p.pid] for p in procs}
            cj.close()
    finally:
        stop_all(procs)
    sampler_cpu = sum(cpu[p.pid] for p in samplers)
    return {
        "samplers": n_samplers,
        "tickets": res.tickets_simulated,
        "wall": wall,
        "rate": res.tickets_simulated / wall,
        "coordinator_cpu": me,
        "router_cpu": cpu[router.pid],
        "sampler_cpu": sampler_cpu,
        "ticket": res.ticket,
    }


def engine_rate(_: int = 0) -> float:
    """Mountain-car env-steps/s of the reference engine, 100 tickets × 100 episodes."""
    import numpy as np

    from abcrl.policies import RandomPolicy
    from abcrl.rollout import simulate
    from abcrl.seeding import Purpose, stream

    sim = envs.make("mountain-car")
    theta = np.repeat(sim.theta_star_array()[None], 100 * 100, axis=0)
    streams = [stream(0, Purpose.TICKET, k) for k in range(100)]
    simulate(sim, theta, RandomPolicy(3), streams, horizon=459, gamma=0.99)  # warm-up
    t0, steps = time.perf_counter(), 0
    for _ in range(3):
        streams = [stream(0, Purpose.TICKET, k) for k in range(100)]
        steps += int(simulate(sim, theta, RandomPolicy(3), streams, horizon=459,
                              gamma=0.99).length.sum())  # fmt: skip
    return steps / (time.perf_counter() - t0)


def machine_ceiling() -> float:
    """The aggregate rate of two engine processes at once over that of one."""
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        one = max(pool.apply(engine_rate) for _ in range(2))  # the second warm
        two = sum(pool.map(engine_rate, [0, 1]))
    return two / one


def _alive_samplers(session) -> int:
    return sum(
        1
        for r in session.liveliness().get("abcrl/v1/alive/sampler/*", timeout=1.0)
        if r.ok is not None
    )


def cli_wall(cmd: str, env: str, seeds: int) -> float:
    walls = []
    for seed in range(seeds):
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "abcrl",
                cmd,
                "--env",
                env,
                "--ndat",
                "100",
                "--seed",
                str(seed),
                "--json",
            ],
            check=True,
            capture_output=True,
        )
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--nsam", type=int, default=1000)
    p.add_argument("--epsilon", type=float, default=1e-6, help="small: many ε levels")
    p.add_argument("--seeds", type=int, default=3, help="of part 2; 0 skips it")
    p.add_argument("--repeats", type=int, default=3, help="of part 1, each 1 and 2 samplers")
    p.add_argument(
        "--no-early-rejection",
        action="store_true",
        help="simulate every ticket to the end (the full per-ticket cost)",
    )
    args = p.parse_args()
    header("abcrl cluster on this machine")
    log = logging.getLogger("bench")
    abc = AbcSettings(
        n_sam=args.nsam, epsilon=args.epsilon, early_rejection=not args.no_early_rejection
    )
    print(f"early rejection: {'off' if args.no_early_rejection else 'on'}")
    print("\n1. tickets/s at Fig. 3 settings (mountain car, N_trj 100, H 459), running cluster")
    print(
        f"{'repeat':>6s} {'samplers':>8s} {'tickets':>8s} {'wall s':>7s} {'tickets/s':>10s} "
        f"{'coord CPU %':>11s} {'router CPU %':>12s} {'samplers busy %':>15s}"
    )
    speedups, ceilings = [], []
    for repeat in range(args.repeats):  # 1 then 2, then 2 then 1: drift hits both sides
        order = (1, 2) if repeat % 2 == 0 else (2, 1)
        rows = {n: scaling(n, abc, log) for n in order}
        for n in (1, 2):  # CPU % of the samplers' CPU; busy: their CPU over samplers × wall
            r = rows[n]
            print(
                f"{repeat:6d} {r['samplers']:8d} {r['tickets']:8d} {r['wall']:7.2f} "
                f"{r['rate']:10.0f} {100 * r['coordinator_cpu'] / r['sampler_cpu']:11.2f} "
                f"{100 * r['router_cpu'] / r['sampler_cpu']:12.2f} "
                f"{100 * r['sampler_cpu'] / (r['samplers'] * r['wall']):15.1f}"
            )
        assert rows[1]["ticket"] == rows[2]["ticket"]
        speedups.append(rows[2]["rate"] / rows[1]["rate"])
        ceilings.append(machine_ceiling())
        print(
            f"       speed-up 1 → 2 samplers {speedups[-1]:.2f}×, the machine's ceiling "
            f"{ceilings[-1]:.2f}×; accepted ticket {rows[1]['ticket']} both times"
        )
    print(
        f"speed-up 1 → 2 samplers, median of {args.repeats}: {statistics.median(speedups):.2f}× "
        f"(range {min(speedups):.2f} – {max(speedups):.2f}; target ≥ 1.9×)"
    )
    print(
        f"the machine's ceiling, the same engine work in 2 processes at once against 1, "
        f"no cluster, median: {statistics.median(ceilings):.2f}× "
        f"(range {min(ceilings):.2f} – {max(ceilings):.2f})"
    )
    if args.seeds == 0:
        return
    print(f"\n2. wall time, N_dat = 100, Fig. 3 settings, median of {args.seeds} seeds")
    print(f"{'env':13s} {'solve s':>8s} {'run s':>8s} {'run/solve':>9s}")
    for env in ("pendulum", "mountain-car"):
        a, b = cli_wall("solve", env, args.seeds), cli_wall("run", env, args.seeds)
        print(f"{env:13s} {a:8.2f} {b:8.2f} {b / a:9.2f}")
    print("(run includes starting and stopping its local router, 2 samplers and 1 planner)")


if __name__ == "__main__":
    main()
