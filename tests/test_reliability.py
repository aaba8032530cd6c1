"""Failures no single client, job or message may turn into a hang, a dead worker or a lost job.

Real router, real worker processes, and hostile or broken clients speaking
zenoh from the test process. Each test failed on the code before the fix.
"""

import itertools
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cluster import ABCRL, LONG_JOB, PLAN_JOB, SMALL, Cluster, Proc, same_answer, solve

from abcrl import envs
from abcrl.code_id import code_id
from abcrl.net import keys
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import decode, encode
from abcrl.net.session import client_config, payload_bytes, put
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings, ticket_job

MOUNTAIN_CAR_PRIOR = {
    "x_max": (0.25, 0.5),
    "x_min": (-1.8, 2.2),  # up to 0.4: above x_max's 0.25
    "v_max": (0.035, 0.07),
    "v_min": (-0.105, 0.07),
    "accel": (0.0005, 0.001),
    "gravity": (0.00125, 0.0025),
    "noise": (0.1, 0.2),
}


def job_file(tmp_path: Path, simulator: str, prior: dict, name: str = "job.toml") -> Path:
    """A job file with a uniform(loc, scale) prior per parameter, or a table's text as given."""
    lines = [f'simulator = "{simulator}"', "n_dat = 5"]
    for param, spec in prior.items():
        lines.append(f"[prior.{param}]")
        if isinstance(spec, str):
            lines.append(spec)
        else:
            lines += ['dist = "uniform"', f"args = {{ loc = {spec[0]!r}, scale = {spec[1]!r} }}"]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    yield c
    c.stop()


@pytest.fixture
def client(cluster):
    with zenoh.open(client_config([cluster.endpoint], lease_ms=None)) as session:
        yield session


# -- 1. planning failures end the job within --timeout ------------------------


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP])
def test_the_only_planner_dying_or_hanging_mid_plan_fails_the_job_within_timeout(cluster, sig):
    cluster.sampler("s-a")
    planner = cluster.planner("p-1")
    run = cluster.run([*PLAN_JOB, "--timeout", "4"])
    planner.wait_for_line("planning job=", timeout=120)
    planner.signal(sig)
    try:
        assert run.finish(timeout=120) == 1
    finally:
        planner.signal(signal.SIGCONT)
    said = "".join(run.lines)
    assert "no planner answered job" in said, said[-2000:]
    assert "Traceback" not in said


def test_the_only_planner_hung_for_a_while_is_asked_again_once_it_beats(cluster):
    """Found by an attack: a planner stopped past its silence limit, then continued, was
    never asked again (its failure was kept while it stayed a member), and the job
    failed after --timeout, saying it had died."""
    cluster.sampler("s-a")
    planner = cluster.planner("p-1")
    run = cluster.run([*PLAN_JOB, "--timeout", "120"])
    planner.wait_for_line("planning job=", timeout=120)
    planner.signal(signal.SIGSTOP)
    try:
        run.wait_for_line("planner p-1 silent for", timeout=120)
    finally:
        planner.signal(signal.SIGCONT)
    same_answer(run.json(timeout=180), solve(PLAN_JOB))
    assert any("planner p-1 beats again: asking it again" in x for x in run.lines)


def test_a_plan_outliving_plan_timeout_is_cancelled_on_the_planner(cluster):
    cluster.sampler("s-a")
    planner = cluster.planner("p-1")
    run = cluster.run([*PLAN_JOB, "--plan-timeout", "0.05", "--timeout", "3"])
    assert run.finish(timeout=120) == 1
    assert any("no planner answered job" in line for line in run.lines)
    planner.wait_for_line("(abandoned)", timeout=60)  # cancelled, or dropped unstarted
    time.sleep(1.0)
    assert not any("planned job=" in line for line in planner.lines)
    # One request was sent, not one every half second; and the planner still works.
    assert sum("planning job=" in line for line in planner.lines) <= 1
    again = cluster.run(PLAN_JOB, "run-2")
    same_answer(again.json(timeout=180), solve(PLAN_JOB))


# -- 2. one request or job never kills a worker -------------------------------


def _plan_request(theta: list[float], job: str = "job-attack") -> bytes:
    body = {
        "job": job,
        "simulator": "mountain-car",
        "theta": np.asarray(theta, dtype=np.float64),
        "n_rol": 50,
        "horizon": 50,
        "seed": 1,
        "lspi": {
            "gamma": 0.99,
            "max_iterations": 5,
            "tolerance": 1e-6,
            "ridge": 1e-6,
            "rbf_per_dim": 4,
            "select_episodes": 0,
        },
        "code": code_id(),
        "nonce": "0" * 32,
    }
    return encode("plan_request", body)


def _ask(session, key: str, payload: bytes) -> tuple[str, bytes]:
    for reply in session.get(key, payload=payload, timeout=30.0):
        if reply.ok is None:
            return "err", payload_bytes(reply.err)
        return "ok", payload_bytes(reply.ok)
    return "none", b""


def test_a_plan_request_for_an_empty_state_box_is_refused_and_the_planner_lives(cluster, client):
    planner = cluster.planner("p-1")
    key = keys.plan("p-1", "job-attack")
    empty_box = [-1.0, 0.5, 0.07, -0.07, 0.001, 0.0025, 0.2]  # x_max < x_min
    kind, why = _ask(client, key, _plan_request(empty_box))
    assert kind == "err" and b"x_min < x_max" in why, why
    kind, body = _ask(client, key, _plan_request([0.5, -1.2, 0.07, -0.07, 0.001, 0.0025, 0.2]))
    assert kind == "ok", body
    decode(body, "plan_reply")
    assert planner.p.poll() is None


@pytest.mark.parametrize(
    ("simulator", "prior", "says"),
    [
        ("mountain-car", MOUNTAIN_CAR_PRIOR, "needs x_min < x_max"),
        (
            "pendulum",
            {
                "m": (1.0, 2.0),
                "M": (4.0, 8.0),
                "l": (0.25, 0.5),
                "g": (4.9, 9.8),
                "noise": (0.005, 0.01),
                "dt": (1e-8, 1e-7),
            },
            "needs dt >= 1e-4",
        ),
        (
            "pendulum",  # valid, but 500 substeps a step: over the work a ticket may take
            {
                "m": (1.0, 2.0),
                "M": (4.0, 8.0),
                "l": (0.25, 0.5),
                "g": (4.9, 9.8),
                "noise": (0.005, 0.01),
                "dt": (2e-4, 1e-4),
            },
            "step cost",
        ),
    ],
)
@pytest.mark.parametrize("command", ["solve", "run"])
def test_a_prior_that_can_draw_a_non_model_is_refused_before_any_work(
    command, simulator, prior, says, tmp_path
):
    path = job_file(tmp_path, simulator, prior)
    proc = Proc([*ABCRL, command, "--samplers", "1", str(path)] if command == "run" else
                [*ABCRL, command, str(path)], tmp_path, command)  # fmt: skip
    assert proc.finish(timeout=60) == 2
    assert len(proc.lines) == 1 and says in proc.lines[0], proc.lines


def test_a_prior_whose_draws_overflow_is_refused_and_the_samplers_serve_the_next_job(
    cluster, tmp_path
):
    prior = dict(
        MOUNTAIN_CAR_PRIOR,
        x_min=(-1.8, 1.0),  # valid now: x_min ≤ −0.8 < 0.25 ≤ x_max
        gravity='dist = "lognorm"\nargs = { s = 1000.0 }',  # exp(1000·z): inf half the time
    )
    path = job_file(tmp_path, "mountain-car", prior)
    samplers = [cluster.sampler("s-a"), cluster.sampler("s-b")]
    cluster.planner("p")
    bad = cluster.run([str(path), "--timeout", "20"], "bad")  # refused before any work
    assert bad.finish(timeout=120) == 2
    assert "the prior drew an invalid model" in bad.lines[-1] and "finite" in bad.lines[-1]
    # From a client that does not check first, the samplers refuse it and live on.
    import logging

    from abcrl import envs
    from abcrl.files.jobfile import load_job
    from abcrl.net.session import client_config, open_session
    from abcrl.services.coordinator.api import solve_on_cluster
    from abcrl.services.coordinator.errors import JobRefused

    job = load_job(path)
    conf = client_config([cluster.endpoint], config_file=None, lease_ms=None)
    with open_session(conf, cluster.endpoint) as session, pytest.raises(JobRefused) as refused:
        solve_on_cluster(session, envs.make("mountain-car"), job.settings,
                         logging.getLogger("t"), prior=job.prior, timeout=20)  # fmt: skip
    assert "every sampler refused" in str(refused.value) and "finite" in str(refused.value)
    good = cluster.run(LONG_JOB, "good")
    same_answer(good.json(timeout=180), solve(LONG_JOB))
    assert all(s.p.poll() is None for s in samplers)
    oneline = Proc([*ABCRL, "solve", str(path)], tmp_path, "solve")
    assert oneline.finish(timeout=60) == 2
    assert [line for line in oneline.lines if "abcrl solve:" in line], oneline.lines
    assert "Traceback" not in "".join(oneline.lines)


def test_coordinators_that_never_answer_take_no_time_from_a_real_job(cluster, client):
    """20 fake jobs: a token and spec/lease queryables that never reply (a hung or
    hostile coordinator). Asked at 5 s a query, they held the sampler ~100 s a round."""
    cluster.sampler("s-a")
    cluster.planner("p")
    job = [*LONG_JOB, "--no-journal"]
    started = time.monotonic()
    alone = cluster.run(job, "alone").json(timeout=300)
    seconds_alone = time.monotonic() - started
    held, declared = [], []
    for i in range(20):
        name = f"job-fake{i}"
        declared.append(client.liveliness().declare_token(keys.alive("job", name)))
        declared.append(client.declare_queryable(keys.spec(name), held.append))
        declared.append(client.declare_queryable(keys.lease(name), held.append))
    try:
        started = time.monotonic()
        beside = cluster.run(job, "beside").json(timeout=600)
        seconds_beside = time.monotonic() - started
    finally:
        for d in declared:
            d.undeclare()
    assert held, "the sampler never asked the fake jobs"
    same_answer(beside, alone)
    assert seconds_beside < 2 * seconds_alone + 5, (seconds_alone, seconds_beside)


def test_one_long_ticket_holds_the_sampler_from_no_other_job_nor_from_its_stop(
    cluster, monkeypatch
):
    """Other jobs and SIGTERM were heard only between passes, and a pass is one ticket
    at least: one ticket of a slow simulator (459 steps at 50 ms here, 23 s) held the
    sampler that long. Both are now heard between two chunks of its steps."""
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))
    monkeypatch.setenv("ABCRL_TEST_STEP_SECONDS", "0.05")
    sampler = cluster.sampler("s-a", "--allow", "plugins", "--verbose")
    monkeypatch.delenv("ABCRL_TEST_STEP_SECONDS")  # the planner and the data: full speed
    cluster.planner("p", "--allow", "plugins")
    stuck = cluster.run(["--env", "plugins.drift:StuckWalk", "--ndat", "2", "--nsam", "50",
                         "--statistic", "utility", "--no-early-rejection"], "stuck")  # fmt: skip
    job = stuck.job_id()
    sampler.wait_for_line(f"job {job}: stuck-walk", timeout=60)
    time.sleep(1.0)  # inside its first ticket
    quick = cluster.run(["--env", "mountain-car", "--ndat", "5", "--nsam", "50", *SMALL], "quick")
    abc_seconds = quick.json(timeout=120)["seconds"]["abc"]
    assert abc_seconds < 12, abc_seconds  # waiting for the stuck ticket: ≥ 20 s
    sent = time.monotonic()
    sampler.signal(signal.SIGTERM)
    assert sampler.finish(timeout=60) == 0
    took = time.monotonic() - sent
    assert any("abandoned (this sampler stops)" in x for x in sampler.lines), sampler.lines[-5:]
    assert took < 12, took  # the rest of the ticket: ≥ 15 s
    stuck.signal(signal.SIGTERM)


def test_a_planner_stops_inside_rollouts_a_slow_simulator_makes_long(cluster, monkeypatch):
    """SIGTERM was heard between LSPI iterations alone: the rollouts before the first
    (459 steps at 50 ms here, 23 s) held the planner that long."""
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))
    cluster.sampler("s-a", "--allow", "plugins")
    monkeypatch.setenv("ABCRL_TEST_STEP_SECONDS", "0.05")
    planner = cluster.planner("p", "--allow", "plugins", "--verbose")
    monkeypatch.delenv("ABCRL_TEST_STEP_SECONDS")
    stuck = cluster.run(["--env", "plugins.drift:StuckWalk", "--ndat", "2", "--nsam", "20",
                         "--nrol", "20", "--statistic", "utility"], "stuck")  # fmt: skip
    planner.wait_for_line("planning job=", timeout=120)
    time.sleep(1.0)  # inside its rollouts
    sent = time.monotonic()
    planner.signal(signal.SIGTERM)
    assert planner.finish(timeout=60) == 0
    took = time.monotonic() - sent
    assert took < 12, took  # the rest of the rollouts: ≥ 20 s
    stuck.signal(signal.SIGTERM)


def test_a_job_of_slow_tickets_yields_the_sampler_to_another_job_between_passes(
    cluster, monkeypatch
):
    """A simulator at 20 ms a step makes a lease of 4 tickets last ~10 s or more:
    the other job's tickets go through between its passes, not after it."""
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))
    sampler = cluster.sampler("s-a", "--allow", "plugins", "--verbose")
    cluster.planner("p", "--allow", "plugins")
    slow = cluster.run(["--env", "plugins.drift:SlowWalk", "--ndat", "5", "--nsam", "50",
                        "--statistic", "utility", "--no-early-rejection"], "slow")  # fmt: skip
    slow_job = slow.job_id()
    sampler.wait_for_line(f"job {slow_job}: slow-walk", timeout=60)
    quick_args = ["--env", "mountain-car", "--ndat", "5", "--nsam", "50", *SMALL]
    quick = cluster.run(quick_args, "quick")
    quick_job = quick.job_id()
    same_answer(quick.json(timeout=300), solve(quick_args))
    sent = [x for x in sampler.lines if "tickets [" in x and " sent" in x]
    first_slow = next((i for i, x in enumerate(sent) if slow_job in x), len(sent))
    assert any(quick_job in x for x in sent[:first_slow]), sent[:5]
    slow.signal(signal.SIGTERM)


def test_a_job_whose_coordinator_answers_slowly_still_gets_its_share_beside_slow_tickets(
    cluster, client, monkeypatch, tmp_path
):
    """On a loaded host a lease query can take longer than the sampler used to wait
    for it between two passes (0.1 s): the other job then got one lease per pass of
    the slow job. Here a coordinator answering in 0.4 s, in the test process, must
    get several leases per 1-s-or-longer pass of a SlowWalk lease."""
    marker = tmp_path / "slow-walk-stepping"
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))
    monkeypatch.setenv("ABCRL_TEST_STEP_MARKER", str(marker))
    sampler = cluster.sampler("s-a", "--allow", "plugins", "--verbose")
    cluster.planner("p", "--allow", "plugins")
    abc = AbcSettings(n_sam=100_000, epsilon=1e-9)
    settings = SolveSettings(n_dat=5, statistic="utility", seed=3, abc=abc)
    spec = job_to_wire("job-patient", ticket_job(envs.make("mountain-car"), -50.0, settings))
    start = threading.Event()  # leases once a SlowWalk lease is being computed
    leased = itertools.count()

    def answer_spec(query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode("job_spec", spec))

    def answer_lease(query: zenoh.Query) -> None:
        time.sleep(0.4)
        body = {"job": "job-patient", "status": "wait", "lease": 0, "k0": 0, "k1": 0}
        if start.is_set():
            k = next(leased)
            body.update(status="lease", lease=k + 1, k0=k, k1=k + 1)
        query.reply(query.key_expr, encode("lease", body))

    declared = [
        client.liveliness().declare_token(keys.alive("job", "job-patient")),
        client.declare_queryable(keys.spec("job-patient"), answer_spec),
        client.declare_queryable(keys.lease("job-patient"), answer_lease),
        client.declare_subscriber(keys.results_all("job-patient"), lambda sample: None),
    ]
    try:
        sampler.wait_for_line("job job-patient: mountain-car", timeout=60)
        slow = cluster.run(["--env", "plugins.drift:SlowWalk", "--ndat", "5", "--nsam", "50",
                            "--statistic", "utility", "--no-early-rejection"], "slow")  # fmt: skip
        slow_job = slow.job_id()
        deadline = time.monotonic() + 120
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert marker.exists(), "the slow job's tickets never ran"
        start.set()
        sampler.wait_for_line(f"job {slow_job}: tickets [", timeout=300)
        sent = [x for x in sampler.lines if "tickets [" in x and " sent" in x]
        first_slow = next(i for i, x in enumerate(sent) if slow_job in x)
        served = sum("job-patient" in x for x in sent[:first_slow])
        # 3 turns between the 4 passes of the slow job's first lease [0, 4), each as long
        # as a pass (≥ 1 s): ≥ 2 leases a turn at 0.4 s an answer (the old wait: ≤ 1).
        assert served >= 6, sent[: first_slow + 1]
        slow.signal(signal.SIGTERM)
    finally:
        for d in declared:
            d.undeclare()


# -- 5. leases only for live samplers ---------------------------------------


def test_lease_requests_under_made_up_names_get_nothing(cluster, client):
    cluster.sampler("s-a")
    cluster.planner("p")
    run = cluster.run(LONG_JOB)
    job = run.job_id()
    leased = []

    def flood() -> None:
        for i in range(600):
            if run.p.poll() is not None:
                return
            request = encode("lease_request", {"job": job, "worker": f"fake-{i}", "sent": 0})
            kind, body = _ask(client, keys.lease(job), request)
            if kind == "ok" and decode(body, "lease")[1]["status"] == "lease":
                leased.append(i)

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    result = run.json(timeout=180)
    t.join(timeout=30)
    assert leased == []
    assert set(result["workers"]) == {"s-a"}
    same_answer(result, solve(LONG_JOB))


# -- 6. a forged done, and no progress whatever the reason --------------------


def test_a_forged_done_does_not_stall_the_job(cluster, client):
    cluster.sampler("s-a")
    cluster.sampler("s-b")
    cluster.planner("p")
    run = cluster.run([*LONG_JOB, "--timeout", "30"])
    job = run.job_id()
    stop = threading.Event()

    def forge() -> None:
        while not stop.is_set():
            put(client, keys.done(job), encode("done", {"job": job, "ticket": 0}))
            stop.wait(0.05)

    t = threading.Thread(target=forge, daemon=True)
    t.start()
    try:
        result = run.json(timeout=180)
    finally:
        stop.set()
        t.join(timeout=5)
    same_answer(result, solve(LONG_JOB))


def test_a_job_whose_live_samplers_never_deliver_fails_after_timeout(cluster, client):
    """A sampler that is alive and beating but never works (hung in a job, say)."""
    token = client.liveliness().declare_token(keys.alive("sampler", "s-idle"))
    stop = threading.Event()

    def beat() -> None:
        seq = 0
        while not stop.is_set():
            body = {"worker": "s-idle", "seq": seq}
            put(client, keys.heartbeat("sampler", "s-idle"), encode("heartbeat", body))
            seq += 1
            stop.wait(0.2)

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    try:
        run = cluster.run(["--env", "pendulum", "--ndat", "5", "--timeout", "3"])
        assert run.finish(timeout=90) == 1
    finally:
        stop.set()
        t.join(timeout=5)
        token.undeclare()
    assert any("no ticket result for 3 s although 1 sampler(s) are alive" in x for x in run.lines)
