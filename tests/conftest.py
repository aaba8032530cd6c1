import logging
import os
import subprocess
import threading

import pytest
import zenoh

from abcrl import envs
from abcrl.net.session import client_config, open_session, router_config
from abcrl.services.coordinator.cluster import free_port

LOG = logging.getLogger("test.inprocess")


@pytest.fixture(autouse=True, scope="session")
def _journal_in_a_temporary_directory(tmp_path_factory):
    """`abcrl run` journals by default; the tests' runs go to a throwaway file."""
    path = tmp_path_factory.mktemp("journal") / "journal.sqlite"
    old = os.environ.get("ABCRL_JOURNAL")
    os.environ["ABCRL_JOURNAL"] = str(path)
    yield
    if old is None:
        os.environ.pop("ABCRL_JOURNAL", None)
    else:
        os.environ["ABCRL_JOURNAL"] = old


@pytest.fixture(autouse=True, scope="session")
def _fast_engine_through_numpy():
    """The fast engine's numpy kernels give its compiled kernels' numbers
    (tests/test_fast_engine.py checks it): the suite's processes use them, and do not
    each spend ~20 s compiling; the tests about compiling say so themselves."""
    old = os.environ.get("ABCRL_NO_NUMBA")
    os.environ["ABCRL_NO_NUMBA"] = "1"
    yield
    if old is None:
        os.environ.pop("ABCRL_NO_NUMBA", None)
    else:
        os.environ["ABCRL_NO_NUMBA"] = old


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs of its own, to fill (root only; the test is skipped where mounting fails)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], capture_output=True
    )
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.decode().strip()}")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=False)


@pytest.fixture
def inprocess():
    """A router in this process, and a function that starts a worker on a thread (the
    services as objects in one process: tests/test_services_inprocess.py)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    threads: list[threading.Thread] = []
    sessions: list[zenoh.Session] = []
    router = open_session(router_config([endpoint]), endpoint)

    def start(kind, name: str, allow: envs.Allow = envs.BUILT_INS):
        session = open_session(client_config([endpoint]), endpoint)
        sessions.append(session)
        worker = kind(session, name, LOG, allow)
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        threads.append(thread)
        return worker

    def coordinator() -> zenoh.Session:
        session = open_session(client_config([endpoint], lease_ms=None), endpoint)
        sessions.append(session)
        return session

    yield start, coordinator
    stop.set()
    for t in threads:
        t.join(timeout=10)
    for s in reversed(sessions):
        s.close()
    router.close()
    assert not any(t.is_alive() for t in threads), "a worker did not stop"
