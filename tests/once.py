"""Runs made once for the whole suite and shared by the tests that read them (``once_per_suite``), and the
tests' way to call the command line (``shoreline_cli``)."""
from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def once_per_suite(tmp_path_factory, name: str, make) -> Path:
    """A folder made by ``make(folder)`` once for the whole suite, whatever worker asks first (pytest-xdist
    spreads a module's tests over the workers, so a module fixture would run once per worker): the first to
    ask makes it under a file lock in the folder the workers share, the others wait for it. What ``make``
    writes is read, never changed, by the tests that share it. A ``make`` that raises leaves nothing done:
    the next test to ask makes it again (and fails with its own message)."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                if folder.exists():
                    shutil.rmtree(folder)
                folder.mkdir()
                make(folder)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return folder


def shoreline_cli(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    """``python -m deploy.cli ARGS`` from the repository (the tests' way to run the command line)."""
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=TESTS.parent, capture_output=True,
                          text=True, timeout=timeout)
