"""The distributed service against the sequential reference: real router, real processes."""

import contextlib
import os
import re
import signal
import sqlite3
import subprocess
import time
from datetime import datetime

import pytest
from cluster import ABCRL, LONG_JOB, PLAN_JOB, SMALL, Cluster, Proc, same_answer, solve

EQUALITY_JOBS = {
    "pendulum": [
        "--env",
        "pendulum",
        "--ndat",
        "20",
        "--statistic",
        "utility",
        "--epsilon",
        "0.001",
        "--nsam",
        "200",
        "--seed",
        "2",
        *SMALL,
    ],
    "mountain-car": [
        "--env",
        "mountain-car",
        "--ndat",
        "10",
        "--statistic",
        "utility",
        "--nsam",
        "200",
        "--seed",
        "2",
        *SMALL,
    ],
}


@pytest.fixture(scope="module")
def reference():
    return {env: solve(args) for env, args in EQUALITY_JOBS.items()}


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    yield c
    c.stop()


@pytest.mark.parametrize("samplers", [1, 2, 3])
@pytest.mark.parametrize("env", ["pendulum", "mountain-car"])
def test_run_gives_the_answer_of_solve(env, samplers, reference, tmp_path):
    """The default local cluster (router + N samplers + 1 planner as child processes)."""
    proc = Proc(
        [*ABCRL, "run", "--json", "--samplers", str(samplers), *EQUALITY_JOBS[env]], tmp_path, "run"
    )
    result = proc.json()
    same_answer(result, reference[env])
    assert result["rounds"] > 1  # several ε levels crossed the wire
    assert sum(w["tickets"] for w in result["workers"].values()) == result["tickets_simulated"]
    assert len(result["workers"]) <= samplers
    assert result["dropped"] == {}


def test_sigkilled_sampler_changes_nothing(cluster):
    a, b = cluster.sampler("s-a"), cluster.sampler("s-b")
    cluster.planner("p-a")
    run = cluster.run(LONG_JOB)
    a.wait_for_line("job job-", timeout=60)
    time.sleep(1.0)  # mid-round: rounds last ~0.3 s here, the job several seconds
    a.signal(signal.SIGKILL)
    result = run.json()
    assert a.p.wait(timeout=5) == -signal.SIGKILL
    run.wait_for_line("sampler s-a gone")
    same_answer(result, solve(LONG_JOB))
    assert result["workers"]["s-b"]["tickets"] > 0
    assert b.p.poll() is None


def logged_at(line: str) -> float:
    """The time.time() of a service log line ("2026-12-14 18:24:11,913 role[name] ...")."""
    stamp = " ".join(line.split(" ", 2)[:2])
    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def wait_until_sent(sampler, ranges: list[range], timeout: float = 120.0) -> None:
    """Until ``sampler`` has logged sending every ticket of ``ranges``."""
    wanted = set().union(*ranges)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sent = set()
        for text in list(sampler.lines):
            for k0, k1 in re.findall(r"tickets \[(\d+), (\d+)\) sent", text):
                sent.update(range(int(k0), int(k1)))
        if wanted <= sent:
            return
        time.sleep(0.05)
    raise TimeoutError(f"{sampler.label} never sent all of {ranges}")


def stop_holding_a_lease(sampler, run, tries: int = 5) -> tuple[str, float, list[range]]:
    """SIGSTOP ``sampler`` until the coordinator's heartbeat finds it holding a lease: the
    coordinator's line, when it was stopped, the ranges pooled. A sampler holds none for
    a round trip between two leases; stopped then, it is let go and stopped again."""
    for attempt in range(1, tries + 1):
        stopped_at = time.time()
        sampler.signal(signal.SIGSTOP)
        line = run.wait_for_line(f"sampler {sampler.label} silent", timeout=10, nth=attempt)
        pooled = [range(int(k0), int(k1)) for k0, k1 in re.findall(r"\[(\d+), (\d+)\)", line)]
        if pooled:
            return line, stopped_at, pooled
        sampler.signal(signal.SIGCONT)
        run.wait_for_line(f"sampler {sampler.label} is beating", timeout=10, nth=attempt)
        time.sleep(0.5)
    raise AssertionError(f"{sampler.label} held no lease when stopped, {tries} times: {line}")


def test_a_stopped_sampler_is_noticed_by_heartbeat_and_its_late_results_ignored(cluster):
    job = [
        *LONG_JOB[: LONG_JOB.index("--nsam")],
        "--nsam",
        "1000",
        *LONG_JOB[LONG_JOB.index("--nsam") + 2 :],
    ]
    a = cluster.sampler("s-a")
    b = cluster.sampler("s-b", "--verbose")  # logs each block it sends
    cluster.planner("p")
    run = cluster.run(job)
    a.wait_for_line("job job-", timeout=60)
    time.sleep(1.0)  # both samplers busy
    try:
        line, stopped_at, pooled = stop_holding_a_lease(a, run)
        wait_until_sent(b, pooled)  # s-b redoes the stopped blocks first, however slow it is
    finally:
        a.signal(signal.SIGCONT)
    assert logged_at(line) - stopped_at < 3.0  # re-issued within 3 s (README: When things go wrong)
    run.wait_for_line("sampler s-a is beating again", timeout=10)
    result = run.json()
    same_answer(result, solve(job))
    assert result["dropped"].get("duplicate", 0) >= 1  # s-a's late block, ignored
    assert not any("sampler s-a gone" in x for x in run.lines)  # it never lost its session
    assert result["workers"]["s-a"]["tickets"] > 0


def wait_until_journaled(journal, job_id: str, more_than: int, timeout: float = 120.0) -> None:
    """Until the journal holds more than ``more_than`` of the job's tickets."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(sqlite3.OperationalError):  # the writer holds the lock
            with sqlite3.connect(journal, timeout=1) as db:
                query = "SELECT COUNT(*) FROM tickets WHERE job = ?"
                if db.execute(query, (job_id,)).fetchone()[0] > more_than:
                    return
        time.sleep(0.05)
    raise TimeoutError(f"{journal} never held {more_than} tickets of {job_id}")


def killed_once_journaled(cluster, job, journal, part, more_than: int) -> tuple[Proc, str, int]:
    """Run ``job`` on two samplers, journaled, and SIGKILL its coordinator once the journal
    holds more than ``more_than`` tickets of the job ``part(job_id)``: the killed run, its job
    id and the tickets the journal holds."""
    cluster.sampler("s-a")
    cluster.sampler("s-b")
    cluster.planner("p")
    first = cluster.run([*job, "--journal", str(journal)], "run-1")
    job_id = first.job_id()
    wait_until_journaled(journal, part(job_id), more_than)
    first.signal(signal.SIGKILL)
    assert first.p.wait(timeout=10) == -signal.SIGKILL
    with sqlite3.connect(journal) as db:
        (journaled,) = db.execute("SELECT COUNT(*) FROM tickets").fetchone()
    return first, job_id, journaled


def test_a_crashed_coordinator_resumes_without_simulating_journaled_tickets(cluster, tmp_path):
    journal = tmp_path / "journal.sqlite"
    first, job_id, journaled = killed_once_journaled(
        cluster, LONG_JOB, journal, lambda job_id: job_id, 500
    )  # several ε levels recorded, however slow
    # The resume it names finds this journal, not the default one.
    assert any(f"abcrl run --resume {job_id} --journal {journal})" in x for x in first.lines)
    assert journaled > 500

    second = cluster.run(["--resume", job_id, "--journal", str(journal)], "run-2")
    result = second.json()
    same_answer(result, solve(LONG_JOB))
    assert result["job"] == job_id
    assert result["journal"]["resumed_tickets"] == journaled
    assert result["journal"]["resimulated_tickets"] == 0  # no journaled ticket leased again
    said = f"abcrl run: job {job_id} resumed: {journaled} journaled tickets loaded"
    assert any(said in x for x in second.lines), second.lines  # its own line, not a WARNING
    assert not any("WARNING" in x and "resumed" in x for x in second.lines)
    fresh = sum(w["tickets"] for w in result["workers"].values())
    assert fresh + journaled == result["tickets_simulated"]

    again = cluster.run(["--resume", job_id, "--journal", str(journal)], "run-3").json()
    assert again["accepted"] == result["accepted"]  # a finished job answers from the journal


SMC_JOB = [
    *["--env", "mountain-car", "--ndat", "10", "--statistic", "utility", *SMALL],
    *["--sampler", "smc", "--smc-population", "100", "--smc-generations", "3"],
]


def test_an_smc_run_resumes_every_generation_from_the_journal(cluster, tmp_path):
    """Generation 0 is the job --resume names; generation g ≥ 1 is journaled as ID-gG."""
    journal = tmp_path / "journal.sqlite"
    _, job_id, journaled = killed_once_journaled(
        cluster, SMC_JOB, journal, lambda job_id: f"{job_id}-g1", 0
    )  # into generation 1, however slow
    refused = subprocess.run(
        [*ABCRL, "run", "--resume", f"{job_id}-g1", "--journal", str(journal)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert refused.returncode == 2
    said = f"resume the run, abcrl run --resume {job_id} --journal {journal}"
    assert f"generation 1 of the ABC-SMC run {job_id}: {said}" in refused.stderr

    result = cluster.run(["--resume", job_id, "--journal", str(journal)], "run-2").json()
    same_answer(result, solve(SMC_JOB))
    assert result["smc"] == solve(SMC_JOB)["smc"]
    assert result["job"] == job_id
    assert result["journal"]["resumed_tickets"] == journaled > 0
    assert result["journal"]["resimulated_tickets"] == 0
    again = cluster.run(["--resume", job_id, "--journal", str(journal)], "run-3").json()
    assert again["accepted"] == result["accepted"]  # a finished run answers from the journal


def test_resume_of_an_unknown_job_or_a_missing_journal_exits_2(tmp_path):
    from abcrl.files.journal import Journal

    path = tmp_path / "j.sqlite"
    resume = [*ABCRL, "run", "--resume", "job-000000000000", "--journal", str(path)]
    proc = subprocess.run(resume, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "no journal at" in proc.stderr and not path.exists()  # none made as a side effect
    Journal(path).close()
    proc = subprocess.run(resume, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "no job 'job-000000000000' in the journal" in proc.stderr


def test_a_router_restart_mid_job_changes_nothing(cluster):
    cluster.sampler("s-a")
    cluster.sampler("s-b")
    cluster.planner("p")
    run = cluster.run(LONG_JOB)
    run.wait_for_line("sampler s-b joined", timeout=60)
    time.sleep(1.0)
    cluster.router.signal(signal.SIGKILL)
    cluster.router.p.wait(timeout=10)
    run.wait_for_line("sampler s-a gone", timeout=10)
    time.sleep(1.0)
    cluster.router = cluster._start(["router", "--listen", cluster.endpoint], "router-2")
    result = run.json()
    same_answer(result, solve(LONG_JOB))
    log = "".join(run.lines)
    for name in ("s-a", "s-b", "p"):
        assert re.search(rf"(sampler|planner) {name} is back after \d", log), name
    assert " left" not in log  # the restart was debounced: nobody left the job
    assert all(w["tickets"] > 0 for w in result["workers"].values())


def test_killed_planner_is_replaced(cluster):
    cluster.sampler("s-a")
    first, second = cluster.planner("p-1"), cluster.planner("p-2")
    job = PLAN_JOB
    run = cluster.run(job)
    first.wait_for_line("planning job=", timeout=60)
    first.signal(signal.SIGKILL)
    result = run.json()
    second.wait_for_line("planned job=")
    assert not any("planned job=" in line for line in first.lines)
    same_answer(result, solve(job))


def test_a_sampler_that_joins_late_gets_work(cluster):
    cluster.sampler("s-early")
    cluster.planner("p")
    run = cluster.run(LONG_JOB)
    run.wait_for_line("sampler s-early joined", timeout=60)
    time.sleep(0.5)
    cluster.sampler("s-late")
    result = run.json()
    assert result["workers"]["s-late"]["tickets"] > 0
    assert result["workers"]["s-early"]["tickets"] > 0
    same_answer(result, solve(LONG_JOB))


def test_two_jobs_at_once_keep_their_own_results(cluster):
    cluster.sampler("s-a")
    cluster.sampler("s-b")
    cluster.planner("p")
    job_a = EQUALITY_JOBS["mountain-car"]
    job_b = [*EQUALITY_JOBS["pendulum"][: -len(SMALL)], "--seed", "5", *SMALL]
    ra, rb = cluster.run(job_a, "run-a"), cluster.run(job_b, "run-b")
    res_a, res_b = ra.json(), rb.json()
    assert res_a["job"] != res_b["job"]
    same_answer(res_a, solve(job_a))
    same_answer(res_b, solve(job_b))
    assert res_a["dropped"] == {} and res_b["dropped"] == {}


def test_an_unreachable_endpoint_fails_fast_and_clearly():
    t0 = time.monotonic()
    proc = subprocess.run(
        [*ABCRL, "run", "--connect", "tcp/127.0.0.1:1", "--env", "pendulum", "--ndat", "5"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert time.monotonic() - t0 < 10
    assert proc.returncode == 1
    assert "cannot open a zenoh session to tcp/127.0.0.1:1" in proc.stderr
    for role in ("sampler", "planner"):
        t0 = time.monotonic()
        proc = subprocess.run(
            [*ABCRL, role, "--connect", "tcp/127.0.0.1:1"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert proc.returncode == 1 and "cannot open a zenoh session" in proc.stderr
        assert time.monotonic() - t0 < 10


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "pendulum"], "give exactly one of --ndat N (draw the data) and --data FILE"),
        (
            ["--env", "pendulum", "--ndat", "5", "--samplers", "0"],
            "--samplers: must be an integer ≥ 1",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--timeout", "soon"],
            "--timeout: must be a number of seconds > 0, got 'soon'",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--timeout", "-1"],
            "--timeout: must be a number of seconds > 0",
        ),
        (["--env", "pendulum", "--data", "/nonexistent.npz"], "/nonexistent.npz: no such file"),
        (
            ["--env", "pendulum", "--ndat", "5", "--ntrj", "1000000"],
            "N_trj × H (steps per ticket) = 459,000,000 exceeds the limit of 10,000,000",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--nsam", "10000000"],
            "N_sam × max_rounds (tickets per job) = 300,000,000 exceeds the limit",
        ),
        (
            ["--ndat", "5"],
            "the following arguments are required: --env (or a job file, or --resume)",
        ),
        (["--resume", "job-1", "--env", "pendulum"], "--resume JOB_ID takes the job's own"),
    ],
)
def test_bad_run_arguments_exit_2(args, message):
    proc = subprocess.run([*ABCRL, "run", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr


def children_of(pid: int) -> set[int]:
    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.add(int(entry))
    return found


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# A shell's background job (`abcrl run … &` in a script, or a test suite run that
# way) starts with SIGINT ignored, and Python then installs no handler for it: the
# run must still stop on SIGINT. So the run starts here as such a job would.
IGNORING_SIGINT = [
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])",
]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_stops_cleanly_on_a_signal_leaving_no_child(sig, tmp_path):
    run = [ABCRL[0], *IGNORING_SIGINT, *ABCRL[1:], "run", "--json", "--verbose", *LONG_JOB]
    proc = Proc(run, tmp_path, "run")
    proc.wait_for_line("joined", timeout=60)
    kids = children_of(proc.p.pid)
    assert len(kids) == 4  # router, 2 samplers, 1 planner
    proc.signal(sig)
    rc = proc.finish(timeout=30)
    assert rc == 130
    assert proc.stdout == ""
    deadline = time.monotonic() + 10
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(k) for k in kids)


@pytest.mark.parametrize("role", ["router", "sampler", "planner"])
def test_every_worker_exits_cleanly_on_sigterm(role, cluster):
    proc = {
        "router": lambda: cluster.router,
        "sampler": lambda: cluster.sampler("s"),
        "planner": lambda: cluster.planner("p"),
    }[role]()
    time.sleep(0.3)
    proc.signal(signal.SIGTERM)
    assert proc.p.wait(timeout=10) == 0


@pytest.mark.parametrize("suffix", [".npz", ".jsonl"])
def test_run_reads_a_logged_history(suffix, tmp_path):
    from abcrl import envs
    from abcrl.files.datafile import save_history
    from abcrl.sequential import observe

    job = EQUALITY_JOBS["pendulum"]
    path = tmp_path / f"history{suffix}"
    save_history(path, observe(envs.make("pendulum"), 20, 2, horizon=459, gamma=0.99))
    args = [a for a in job if a not in ("--ndat", "20")]
    proc = Proc(
        [*ABCRL, "run", "--json", "--samplers", "1", "--data", str(path), *args], tmp_path, "run"
    )
    result = proc.json()
    ref = solve(job)  # the same episodes, drawn in-process
    assert result["n_dat"] == 20 and result["data_utility"] == ref["data_utility"]
    assert result["accepted"] == ref["accepted"]
    assert result["policy"]["weights"] == ref["policy"]["weights"]


def test_a_malformed_history_exits_2(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text(
        '{"states": [[0, 0], [0.1, 0]], "actions": [7], "rewards": [1], "terminal": true}\n'
    )
    proc = subprocess.run(
        [*ABCRL, "run", "--env", "pendulum", "--data", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "bad.jsonl:1: action 7 at step 0; allowed 0 … 2" in proc.stderr


def test_a_job_without_samplers_waits_then_gives_up(cluster):
    run = cluster.run(["--env", "pendulum", "--ndat", "5", "--timeout", "2.5"])
    assert run.finish(timeout=60) == 1
    assert any("no sampler alive; waiting up to 2.5 s" in line for line in run.lines)
    assert any("no sampler alive for 2.5 s" in line for line in run.lines)


VALUE_ITERATION_OVER_3_MODELS = [
    *["--planner", "value-iteration", "--grid-cells", "41"],
    *["--plan-models", "3", "--accept", "3", "--epsilon", "0.1"],
]


SMC = ["--sampler", "smc", "--smc-population", "30", "--smc-generations", "3"]

FQI_OVER_2_MODELS = [
    *["--planner", "fqi", "--fqi-samples", "2000", "--fqi-trees", "4", "--fqi-refits", "2"],
    *["--plan-models", "2", "--accept", "2", "--epsilon", "0.1"],
]


FAST_ENGINE = ["--engine", "fast"]


@pytest.mark.parametrize(
    "options",
    [["--lspi-select", "50"], VALUE_ITERATION_OVER_3_MODELS, SMC, FQI_OVER_2_MODELS, FAST_ENGINE],
    ids=["lspi", "value-iteration-over-3-models", "smc", "fqi-over-2-models", "fast-engine"],
)
def test_run_passes_planner_and_sampler_options_through(options, tmp_path):
    job = [*EQUALITY_JOBS["pendulum"], *options]
    if options is SMC:  # the rejection sampler's --epsilon and --nsam are refused with it
        job = [a for i, a in enumerate(job) if "--epsilon" not in job[i - 1 : i + 1]]
        job = [a for i, a in enumerate(job) if "--nsam" not in job[i - 1 : i + 1]]
    proc = Proc([*ABCRL, "run", "--json", "--samplers", "2", *job], tmp_path, "run")
    result = proc.json()
    ref = solve(job)
    same_answer(result, ref)
    assert result.get("plan_models") == ref.get("plan_models")
    assert result.get("smc") == ref.get("smc") and result["posterior"] == ref["posterior"]
    if options is SMC:  # three generations, each a job of the cluster's own
        assert [g["accepted"] for g in result["smc"]["generations"]] == [30, 30, 30]
        assert len(result["posterior"]["weight"]) == 30
        return
    if options is VALUE_ITERATION_OVER_3_MODELS:
        assert result["policy"]["kind"] == "grid-greedy"
        assert len(result["plan_models"]["tickets"]) == 3
        assert result["plan_models"]["tickets"] == result["posterior"]["ticket"]
    elif options is FQI_OVER_2_MODELS:
        assert result["policy"]["kind"] == "forest-greedy"
        assert len(result["policy"]["forest"]["roots"]) == 4
        assert len(result["plan_models"]["tickets"]) == 2
    elif options is FAST_ENGINE:  # the engine travelled with the job: not the reference answer
        assert result["accepted"] != solve(EQUALITY_JOBS["pendulum"])["accepted"]
    else:
        assert "kind" not in result["policy"] and "plan_models" not in result


def test_run_keeps_the_same_posterior_sample_as_solve(cluster):
    cluster.sampler("s-a")
    cluster.sampler("s-b")
    cluster.planner("p")
    job = [*EQUALITY_JOBS["pendulum"], "--accept", "5", "--epsilon", "0.1"]
    result = cluster.run(job).json()
    ref = solve(job)
    same_answer(result, ref)
    assert result["posterior"] == ref["posterior"]
    assert len(ref["posterior"]["ticket"]) == 5
    assert ref["posterior"]["ticket"][0] == ref["accepted"]["ticket"]


def test_local_workers_import_what_their_parent_imports(tmp_path, monkeypatch):
    """A folder named ``abcrl`` in the working directory shadowed the package in every
    ``python -m abcrl`` child (the router exited, and run gave a traceback), while the
    console script's own imports were fine. A module beside the parent's first path
    entry (a script's folder) still loads in the children."""
    import shutil
    import sys
    from pathlib import Path

    from abcrl.services.coordinator.cluster import spawn

    (tmp_path / "abcrl").mkdir()
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(Path(__file__).parent / "plugins" / "drift.py", mine / "besidemine.py")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [str(mine), *sys.path])  # as `python mine/job.py`
    monkeypatch.delenv("PYTHONPATH", raising=False)
    for args in (["--version"], ["envs", "--check", "besidemine:DriftWalk"]):
        assert spawn(args).wait(timeout=60) == 0, args



def test_a_local_router_that_cannot_start_is_a_connect_error(tmp_path):
    """It was a RuntimeError, so run gave its traceback; a ConnectError is run's one line."""
    import sys

    from abcrl.net.session import ConnectError
    from abcrl.services.coordinator.cluster import free_port, wait_for_port

    router = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    router.wait(timeout=60)
    with pytest.raises(ConnectError, match="the local router exited with code 3 before"):
        wait_for_port("127.0.0.1", free_port(), 30.0, router)
