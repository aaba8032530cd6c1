import os
import subprocess

import pytest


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
