"""TLS + mTLS with the router's access-control list (deploy/tls/make_tls.py)."""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from cluster import ABCRL, LONG_JOB, Proc, free_port, same_answer, solve, wait_port
from test_cluster import EQUALITY_JOBS

from abcrl.net import keys
from abcrl.net.messages import decode, encode
from abcrl.net.session import client_config

ROOT = Path(__file__).resolve().parents[1]
MAKE_TLS = ROOT / "deploy" / "tls" / "make_tls.py"
IMPOSTOR = Path(__file__).with_name("impostor.py")
NAMES = ["--sampler", "s-1", "--sampler", "s-2", "--planner", "p-1"]
NAMES += ["--coordinator", "c-1", "--coordinator", "c-2", "--observer", "o-1"]


def make_tls(out: Path) -> Path:
    subprocess.run(
        [sys.executable, str(MAKE_TLS), str(out), "--router-host", "127.0.0.1", *NAMES],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    return make_tls(tmp_path_factory.mktemp("pki"))


class TlsCluster:
    def __init__(self, pki: Path, log_dir: Path) -> None:
        self.pki, self.log_dir = pki, log_dir
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.procs: list[Proc] = []
        self.start(["router", "--config", str(pki / "router.json5"), "--listen", self.endpoint])
        wait_port(self.port)

    def start(self, args: list[str], label: str | None = None) -> Proc:
        self.procs.append(Proc([*ABCRL, *args], self.log_dir, label or args[0]))
        return self.procs[-1]

    def worker(self, role: str, name: str) -> Proc:
        conf = str(self.pki / f"{name}.json5")
        return self.start(
            [role, "--config", conf, "--connect", self.endpoint, "--name", name], name
        )

    def run(self, job: list[str], name: str = "c-1") -> Proc:
        conf = str(self.pki / f"{name}.json5")
        args = ["run", "--config", conf, "--connect", self.endpoint, "--json", "--verbose", *job]
        return self.start(args, "run")

    def stop(self) -> None:
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture
def tls(pki, tmp_path):
    c = TlsCluster(pki, tmp_path)
    yield c
    c.stop()


def test_a_two_sampler_job_over_mtls_gives_the_answer_of_solve(tls):
    workers = [tls.worker("sampler", "s-1"), tls.worker("sampler", "s-2")]
    workers.append(tls.worker("planner", "p-1"))
    for w in workers:  # both samplers serve from the start, however slowly the host runs
        w.wait_for_line("ready", timeout=60)
    job = EQUALITY_JOBS["mountain-car"]
    result = tls.run(job).json()
    same_answer(result, solve(job))
    assert result["workers"]["s-1"]["tickets"] > 0 and result["workers"]["s-2"]["tickets"] > 0


def test_a_coordinator_certificate_cannot_answer_or_end_another_coordinators_jobs(tls):
    """Found by an attack: any coordinator's certificate could serve every job's spec
    (a forged spec's results were dropped, and the victim stalled) and say any job was
    done. Job ids now go under their coordinator's name (c-1~job-…), and the ACL lets a
    coordinator serve, end and plan only its own."""
    tls.worker("sampler", "s-1").wait_for_line("ready", timeout=60)
    tls.worker("planner", "p-1")
    asked: list[str] = []
    rival = client_config([tls.endpoint], config_file=str(tls.pki / "c-2.json5"), lease_ms=None)
    with zenoh.open(rival) as c2:
        forged = [  # declared before the job: every spec or lease query would reach them
            c2.declare_queryable(keys.spec("*"), lambda q: asked.append(str(q.key_expr))),
            c2.declare_queryable(keys.lease("*"), lambda q: asked.append(str(q.key_expr))),
        ]
        time.sleep(0.5)
        run = tls.run(EQUALITY_JOBS["pendulum"])
        job = run.job_id()
        assert job.startswith("c-1~job-"), job
        c2.put(keys.done(job), encode("done", {"job": job, "ticket": -1}))  # denied: not its
        result = run.json()
        for q in forged:
            q.undeclare()
    same_answer(result, solve(EQUALITY_JOBS["pendulum"]))
    assert asked == [], asked[:3]
    assert "spec" not in result["dropped"]


def test_a_samplers_refusal_reaches_its_coordinator_through_the_acl(tls, monkeypatch):
    """Found by an attack: the ACL let no sampler say why it refused a job, so a job of a
    simulator no sampler allowed waited out --timeout instead of failing at once."""
    tls.worker("sampler", "s-1").wait_for_line("ready", timeout=60)
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))  # the run only
    run = tls.run(["--env", "plugins.drift:DriftWalk", "--ndat", "5", "--statistic", "utility",
                   "--no-journal", "--timeout", "120"])  # fmt: skip
    assert run.finish(timeout=90) == 1  # well before its 120 s
    assert any("every sampler refused job" in x and "not allowed here" in x for x in run.lines)


def without_client_certificate(pki: Path, out: Path) -> Path:
    conf = json.loads((pki / "s-1.json5").read_text())
    tls = conf["transport"]["link"]["tls"]
    del tls["connect_private_key"], tls["connect_certificate"]
    out.write_text(json.dumps(conf))
    return out


@pytest.mark.parametrize("client", ["no certificate", "another CA's certificate", "plain tcp"])
def test_a_client_without_a_valid_certificate_cannot_connect(tls, tmp_path, client):
    endpoint, conf = tls.endpoint, None
    if client == "no certificate":
        conf = without_client_certificate(tls.pki, tmp_path / "nocert.json5")
    elif client == "another CA's certificate":
        conf = make_tls(tmp_path / "rogue") / "s-1.json5"  # same names, another CA
    else:
        endpoint = f"tcp/127.0.0.1:{tls.port}"
    args = [*ABCRL, "run", "--connect", endpoint, "--env", "pendulum", "--ndat", "5"]
    args += ["--no-journal", "--timeout", "3"] + (["--config", str(conf)] if conf else [])
    proc = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert f"cannot open a zenoh session to {endpoint}" in proc.stderr


def test_a_sampler_certificate_cannot_publish_done_policy_or_anothers_results(tls):
    s1, s2 = tls.worker("sampler", "s-1"), tls.worker("sampler", "s-2")
    tls.worker("planner", "p-1")
    heard: queue.SimpleQueue = queue.SimpleQueue()
    observer = client_config([tls.endpoint], config_file=str(tls.pki / "o-1.json5"), lease_ms=None)
    with zenoh.open(observer) as o:
        subs = [
            o.declare_subscriber(keys.policy("*"), lambda x: heard.put(("policy", x))),
            o.declare_subscriber(keys.done("*"), lambda x: heard.put(("done", x))),
        ]
        run = tls.run(LONG_JOB)
        job = run.job_id()
        stolen = str(tls.pki / "s-1.json5")
        impostor = subprocess.run(
            [sys.executable, str(IMPOSTOR), stolen, tls.endpoint, job, "s-1", "s-2", "3"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert impostor.returncode == 0, impostor.stderr
        assert int(impostor.stdout) > 50
        result = run.json()
        time.sleep(0.5)
        got = []
        while not heard.empty():
            kind, sample = heard.get()
            got.append((kind, decode(sample.payload.to_bytes(), kind)[1]))
        for s in subs:
            s.undeclare()
    same_answer(result, solve(LONG_JOB))
    # The observer heard the coordinator's done and policy, and nothing forged.
    assert sorted(k for k, _ in got) == ["done", "policy"]
    assert all(m["job"] == job for _, m in got)
    assert dict(got)["policy"]["ticket"] == result["accepted"]["ticket"]
    # Nothing reached the coordinator under s-2's name; under its own, it did.
    assert result["dropped"].get("malformed", 0) >= 1  # the impostor's own-name garbage
    assert not any("results/s-2" in x or "forged" in x for x in run.lines)
    for s in (s1, s2):
        assert not any("(malformed): done" in x for x in s.lines), s.label  # no forged done


def test_a_sampler_named_other_than_its_certificate_exits_at_start_saying_why(tls):
    """The ACL would drop its token and results, silently: it checks and exits 1 first."""
    conf = str(tls.pki / "s-1.json5")
    wrong = tls.start(
        ["sampler", "--config", conf, "--connect", tls.endpoint, "--name", "s-2"], "s-wrong"
    )
    assert wrong.finish(timeout=120) == 1
    assert any("is --name the common name of its certificate" in x for x in wrong.lines)
    assert not any("ready" in x for x in wrong.lines), wrong.lines
    # The same certificate under its own name passes the check and works.
    tls.start(["sampler", "--config", conf, "--connect", tls.endpoint, "--name", "s-1"], "s-1")
    tls.worker("planner", "p-1").wait_for_line("ready")
    job = ["--env", "pendulum", "--ndat", "5", "--nsam", "200", "--nrol", "100"]
    job += ["--eval-episodes", "10"]
    same_answer(tls.run(job).json(timeout=240), solve(job))
