"""Soak: many consecutive jobs on one running cluster; memory of every process, and failures.

A router, 2 samplers and 1 planner as child processes; this script is the
coordinator and runs JOBS small ABC-LSPI jobs one after another (pendulum,
N_dat 10, the rest of Fig. 3's settings scaled down so a job takes well under
a second), each with its own seed, and checks each answer against the
sequential ``solve`` for the first few. RSS (VmRSS) of every process is read
before the first job, after the first, and every 50 jobs. Most growth comes
in the first tens of jobs (allocator arenas, zenoh's buffer pools, the
first of everything); the target, < 10 % growth, is judged from job 50 to
the end, and the slope over those checkpoints (MiB per 100 jobs) says
whether anything still grows.

Then one Fig. 3 job on the same cluster (mountain car, N_dat 1000, the
paper's settings: ``SolveSettings`` defaults, ``features``), and every
process's peak RSS over the whole run (VmHWM: the kernel's high-water mark, so
no peak between two reads is missed); the target is ≤ 200 MiB a process.

    python benchmarks/soak.py [--jobs 300] [--fig3-ndat 1000]
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import numpy as np
from _common import header

from abcrl import envs
from abcrl.net.session import client_config, open_session
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings, solve
from abcrl.services.coordinator.api import solve_on_cluster
from abcrl.services.coordinator.cluster import free_port, spawn, stop_all, wait_for_port


def rss_mib(pid: int, field: str = "VmRSS") -> float:
    """A process's resident set (``VmHWM``: its peak so far), MiB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def settings(seed: int) -> SolveSettings:
    return SolveSettings(
        n_dat=10,
        seed=seed,
        statistic="utility",
        abc=AbcSettings(n_sam=200),
        n_rol=300,
        eval_episodes=50,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--jobs", type=int, default=300)
    p.add_argument("--check", type=int, default=5, help="jobs compared with solve")
    p.add_argument("--fig3-ndat", type=int, default=1000, help="0: no Fig. 3 job")
    args = p.parse_args()
    header(f"soak: {args.jobs} consecutive jobs on one cluster")
    log = logging.getLogger("soak")
    logging.basicConfig(level=logging.ERROR)
    sim = envs.make("pendulum")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(["router", "--listen", endpoint])
    procs = {"router": router}
    try:
        wait_for_port("127.0.0.1", port, 15, router)
        for i in range(2):
            procs[f"sampler-{i}"] = spawn(
                ["sampler", "--connect", endpoint, "--name", f"soak-s{i}"]
            )
        procs["planner"] = spawn(["planner", "--connect", endpoint, "--name", "soak-p"])
        time.sleep(2.0)
        pids = {name: pr.pid for name, pr in procs.items()} | {"coordinator": os.getpid()}
        cold = {n: rss_mib(pid) for n, pid in pids.items()}
        failures, mismatches, marks = [], 0, {}
        t0 = time.perf_counter()
        with open_session(client_config([endpoint], lease_ms=None), endpoint) as session:
            for j in range(args.jobs):
                s = settings(j)
                try:
                    res = solve_on_cluster(session, sim, s, log, timeout=30)
                except Exception as exc:  # a soak reports every failure and goes on
                    failures.append(f"job {j}: {type(exc).__name__}: {exc}")
                    continue
                if j < args.check:
                    ref = solve(sim, s)
                    same = res["accepted"] == ref["accepted"] and res["values"] == ref["values"]
                    mismatches += not same
                if j == 0 or (j + 1) % 50 == 0:
                    marks[j + 1] = {n: rss_mib(pid) for n, pid in pids.items()}
                    print(f"  {j + 1} jobs, {time.perf_counter() - t0:.0f} s", flush=True)
            wall = time.perf_counter() - t0
            end = {n: rss_mib(pid) for n, pid in pids.items()}
            fig3 = None
            if args.fig3_ndat:
                t1 = time.perf_counter()
                s = SolveSettings(n_dat=args.fig3_ndat, seed=1)
                res = solve_on_cluster(session, envs.make("mountain-car"), s, log, timeout=1800)
                fig3 = (time.perf_counter() - t1, res["values"]["abc_lspi"])
        peak = {n: rss_mib(pid, "VmHWM") for n, pid in pids.items()}
        dead = [n for n, pr in procs.items() if pr.poll() is not None]
    finally:
        stop_all(list(procs.values()))

    print(f"{args.jobs} jobs in {wall:.0f} s ({wall / args.jobs:.2f} s a job)")
    base = 50 if 50 in marks and args.jobs >= 100 else min(marks)
    late = sorted(k for k in marks if k >= base)
    print(
        f"{'process':12s} {'cold':>7s} {'job 1':>7s} {f'job {base}':>8s} {'end':>7s} "
        f"{f'{base}→end':>8s} {'MiB/100 jobs':>13s}   (MiB)"
    )
    worst = 0.0
    for n in pids:
        growth = 100 * (end[n] - marks[base][n]) / marks[base][n]
        worst = max(worst, growth)
        slope = np.polyfit(late, [marks[k][n] for k in late], 1)[0] * 100 if len(late) > 1 else 0
        print(
            f"{n:12s} {cold[n]:7.1f} {marks[1][n]:7.1f} {marks[base][n]:8.1f} {end[n]:7.1f} "
            f"{growth:7.1f} % {slope:13.2f}"
        )
    if base == 50:
        print(f"largest growth from job {base}: {worst:.1f} % (target < 10 %)")
    else:  # memory grows over the first tens of jobs: judged from job 50 on
        print(f"largest growth from job {base}: {worst:.1f} % (not judged: the target, "
              "< 10 % from job 50 to the end, needs --jobs ≥ 100)")  # fmt: skip
    print(f"failures: {len(failures)}; answers differing from solve: {mismatches}/{args.check}")
    if fig3 is not None:
        print(f"Fig. 3 job (mountain car, N_dat {args.fig3_ndat}, features): {fig3[0]:.0f} s, "
              f"ABC-LSPI {fig3[1]:.2f}")  # fmt: skip
    print("peak RSS (VmHWM) over the whole run, MiB: " + ", ".join(
        f"{n} {v:.0f}" for n, v in peak.items()))  # fmt: skip
    workers = {n: v for n, v in peak.items() if n != "coordinator"}
    print(f"largest worker peak: {max(workers.values()):.0f} MiB (target ≤ 200)")
    print(f"processes that died: {dead or 'none'}")
    for f in failures[:10]:
        print("  " + f)


if __name__ == "__main__":
    main()
