"""Suite-wide set-up: one BLAS thread, the shared helpers importable, tests/system/ marked ``system``.

The helpers (``judge``, ``processes``, ``realtime_host``, ``synthetic_scan``, ``closed_loop``) and the
reference package (``reference``: tests only) stand in this folder; the tests import them by name from
tests/unit/<package>/ and tests/system/.
"""
import fcntl
import functools
import os
import sys
import tempfile
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")   # before numpy: see agent/__init__.py

import pytest

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

from once import once_per_suite, shoreline_cli  # noqa: E402  (tests/once.py, beside this file)


def pytest_collection_modifyitems(config, items):
    """Every test under tests/system/ is a ``system`` test (the product whole); the unit files' tests that
    start processes say so themselves."""
    system = TESTS / "system"
    for item in items:
        if system in Path(item.fspath).resolve().parents:
            item.add_marker(pytest.mark.system)


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Compile the firmware's numba kernels once (a fresh checkout has no cache), before any test starts
    agent processes that would otherwise each compile them at once and miss their start deadlines."""
    from agent import kernels
    kernels.warm()


@pytest.fixture(scope="session")
def paper_lockstep_run(tmp_path_factory) -> Path:
    """One default `shoreline run` (the paper demo, lockstep: the README's command 1 but for ``--out``), made
    once for the suite (:func:`once_per_suite`) and shared by the tests that read it; its standard output
    is kept as ``cli-stdout.txt``."""

    def make(folder: Path) -> None:
        res = shoreline_cli("run", "--out", str(folder / "run"), "--no-progress")
        assert res.returncode == 0, f"shoreline run failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
        (folder / "run" / "cli-stdout.txt").write_text(res.stdout)

    return once_per_suite(tmp_path_factory, "paper-lockstep", make) / "run"


REALTIME_LOCK = Path(tempfile.gettempdir()) / "shoreline-realtime-tests.lock"


@functools.cache
def _policy_refused() -> bool:
    """This host refuses the real-time policy (SCHED_FIFO: not root, no CAP_SYS_NICE)."""
    from protocol import rtsched
    return rtsched.probe(rtsched.AGENT_PRIORITY) is not None


@pytest.fixture(autouse=True)
def _host_share(request):
    """Under pytest-xdist (the suite runs on ``-n auto`` workers: pyproject.toml) the tests share the host.
    A test marked ``quiet_host`` (a real-time run judged on its timing) runs alone where the host refuses
    the real-time policy: at normal priority, with both vCPUs of this machine busy, each tick took ~1.6x
    longer and 19-74 % of the instants were missed. Where the policy is granted it runs beside the other
    worker's tests, as it does beside a second copy of the suite: that load is what the policy is for
    (measured beside a second suite copy: the paper in real time missed 0.47 % of its instants, bar 1 %).
    A readers-writer lock over two files: the turnstile lets a waiting ``quiet_host`` test in before the
    shared tests that come after it. Without xdist there is nothing to share.

    A test that runs processes under the real-time policy (``quiet_host``, or ``realtime_policy`` when its
    timing is not judged) also holds one host-wide lock, whatever suite it belongs to: two copies of the
    suite at once (issue 19) each keep their own tests apart, but their real-time runs would share the
    cores at the same real-time priority (two such runs at once missed 33-79 % of their instants). The
    other copy's normal-priority tests do run beside it: that load is what the real-time policy is for.
    The host-wide lock is taken first, so a test waiting for it holds nothing of its own suite."""
    quiet = request.node.get_closest_marker("quiet_host") is not None
    realtime = quiet or request.node.get_closest_marker("realtime_policy") is not None
    with open(REALTIME_LOCK, "a") as lock:
        if realtime:
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield from _suite_share(quiet and _policy_refused(), request)
        finally:
            if realtime:
                fcntl.flock(lock, fcntl.LOCK_UN)


def _suite_share(quiet: bool, request):
    """This suite's readers-writer lock (see ``_host_share``): yields once the test may run. Its files are
    in the folder the run's xdist workers share (pytest's own temporary folder, which it prunes)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        yield
        return
    base = request.getfixturevalue("tmp_path_factory").getbasetemp().parent / "suite-share"
    with open(f"{base}.turnstile", "a") as turnstile, open(f"{base}.host", "a") as host:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        if quiet:
            fcntl.flock(host, fcntl.LOCK_EX)
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        else:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
            fcntl.flock(host, fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(host, fcntl.LOCK_UN)
