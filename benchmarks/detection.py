"""Detection times: a sampler SIGKILLed or SIGSTOPped mid-job → its lease handed out again.

One router and two samplers as child processes; this script is the
coordinator. Each trial runs a mountain-car job that cannot finish (tiny ε,
every ticket simulated to the end), waits until the victim sampler holds a
lease, signals it, and times how long the coordinator takes to put that
lease back in the pool (the ``gone`` or ``silent`` log line, read from the
coordinator's own log records). A killed sampler is replaced, a stopped one
continued, before the next trial. Median and range over TRIALS per signal.

    python benchmarks/detection.py [--trials 20]
"""

from __future__ import annotations

import argparse
import logging
import signal
import statistics
import threading
import time

from _common import header

from abcrl import envs
from abcrl.net.session import client_config, open_session
from abcrl.rejection import AbcSettings, NoModelAccepted
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.services.coordinator.cluster import free_port, spawn, stop_all, wait_for_port
from abcrl.services.coordinator.errors import JobCancelled
from abcrl.services.coordinator.job import ClusterJob


class Released(logging.Handler):
    """Notes when the coordinator says a worker's leases went back to the pool."""

    def __init__(self) -> None:
        super().__init__()
        self.events: list[tuple[float, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if "back to the pool" in msg and "; 0 lease(s)" not in msg:
            self.events.append((time.monotonic(), msg))


def trial(session, endpoint, victim, sig: int, released: Released, log, seed: int) -> float:
    sim = envs.make("mountain-car")
    abc = AbcSettings(n_sam=1000, epsilon=1e-9, max_rounds=200, early_rejection=False)
    st = SolveSettings(n_dat=10, seed=seed, statistic="utility", abc=abc)
    data = observe(sim, 10, seed, horizon=st.horizon, gamma=st.gamma)
    cj = ClusterJob(session, ticket_job(sim, data, st), abc, log)
    done = threading.Event()

    def run() -> None:
        try:
            cj.sample()
        except (NoModelAccepted, JobCancelled):
            pass
        finally:
            done.set()

    threading.Thread(target=run, daemon=True).start()
    name = victim["name"]
    deadline = time.monotonic() + 30
    while not any(lease.worker == name for lease in list(cj.ledger.leases.values())):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{name} never got a lease")
        time.sleep(0.01)
    time.sleep(0.2)
    released.events.clear()
    t0 = time.monotonic()
    victim["proc"].send_signal(sig)
    while not any(name in m for _, m in released.events):
        if time.monotonic() - t0 > 30:
            raise RuntimeError("lease never released")
        time.sleep(0.002)
    t1 = next(t for t, m in released.events if name in m)
    cj.cancel()  # the benchmark needs no answer
    done.wait(10)
    cj.close()
    return t1 - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=20)
    args = p.parse_args()
    header("detection: signal to re-issued lease")
    log = logging.getLogger("coordinator")
    log.setLevel(logging.INFO)
    released = Released()
    log.addHandler(released)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(["router", "--listen", endpoint])
    procs = [router]
    results: dict[str, list[float]] = {"SIGKILL": [], "SIGSTOP": []}
    try:
        wait_for_port("127.0.0.1", port, 15, router)
        other = spawn(["sampler", "--connect", endpoint, "--name", "det-other"])
        procs.append(other)
        victim = {
            "name": "det-v0",
            "proc": spawn(["sampler", "--connect", endpoint, "--name", "det-v0"]),
        }
        procs.append(victim["proc"])
        time.sleep(2.0)
        with open_session(client_config([endpoint], lease_ms=None), endpoint) as session:
            for i in range(args.trials):
                for sig in (signal.SIGKILL, signal.SIGSTOP):
                    dt = trial(session, endpoint, victim, sig, released, log, seed=i)
                    results[sig.name].append(dt)
                    if sig == signal.SIGKILL:
                        victim["proc"].wait()
                        victim["name"] = f"det-v{i + 1}"
                        victim["proc"] = spawn(
                            ["sampler", "--connect", endpoint, "--name", victim["name"]]
                        )
                        procs.append(victim["proc"])
                        time.sleep(1.5)
                    else:
                        victim["proc"].send_signal(signal.SIGCONT)
                        time.sleep(1.0)
                print(
                    f"  trial {i + 1}: SIGKILL {results['SIGKILL'][-1] * 1000:.0f} ms, "
                    f"SIGSTOP {results['SIGSTOP'][-1] * 1000:.0f} ms",
                    flush=True,
                )
    finally:
        stop_all(procs)
    for name, xs in results.items():
        print(
            f"{name}: median {statistics.median(xs) * 1000:.0f} ms, "
            f"min {min(xs) * 1000:.0f}, max {max(xs) * 1000:.0f} ms over {len(xs)} trials"
        )
    print("(target: SIGSTOP re-issued within 3 s)")


if __name__ == "__main__":
    main()
