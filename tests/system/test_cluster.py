"""`shoreline study --dask`: a study through a real Dask cluster (a scheduler and two workers, each its
own process on loopback ports), against the same study run locally with `--jobs 2`."""
from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip(
    "distributed", reason="the [cluster] extra is not installed (pip install -e '.[cluster]'): no Dask to run a study on")

ROOT = Path(__file__).resolve().parents[2]
SHORT = str(ROOT / "tests" / "scenarios" / "short.toml")
STUDY = ("--set", "run.duration_s=2", "--seeds", "2")
START_DEADLINE_S = 120.0      # a worker's imports on a loaded 2-core machine take seconds, not minutes


def _stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM each process group (a worker's nanny and its worker process), SIGKILL what outlives 15 s."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 15.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def _wait_for(what: str, check, procs: list[subprocess.Popen], logs: Path, deadline_s: float = START_DEADLINE_S):
    """Poll ``check()`` until it returns a value; fail naming ``what`` (with the logs) at the deadline
    or when one of ``procs`` has exited."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        value = check()
        if value:
            return value
        dead = [p.args for p in procs if p.poll() is not None]
        if dead:
            break
        time.sleep(0.1)
    text = "\n".join(f"--- {f.name}\n{f.read_text()[-2000:]}" for f in sorted(logs.glob("*.log")))
    pytest.fail(f"{what}: not within {deadline_s:g} s (exited: {dead if dead else 'none'})\n{text}")


@pytest.fixture(scope="module")
def scheduler_address(tmp_path_factory):
    """A scheduler and two single-threaded workers on free loopback ports (port 0; the scheduler's
    address read from its scheduler file), ended when the module's tests are done, pass or fail."""
    d = tmp_path_factory.mktemp("cluster")
    dask = [sys.executable, "-m", "dask"]
    procs: list[subprocess.Popen] = []

    def start(name: str, args: list[str]) -> None:
        with open(d / f"{name}.log", "w") as log:
            procs.append(subprocess.Popen(dask + args, cwd=d, stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True))

    try:
        start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                            "--scheduler-file", str(d / "scheduler.json")])

        def address():
            try:
                return json.loads((d / "scheduler.json").read_text())["address"]
            except (OSError, ValueError, KeyError):
                return None

        addr = _wait_for("the scheduler's address file", address, procs, d)
        for k in (1, 2):
            start(f"worker{k}", ["worker", addr, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard",
                                 "--local-directory", str(d / f"worker{k}"), "--death-timeout", "60"])
        with distributed.Client(addr, timeout=30, set_as_default=False) as client:
            _wait_for("two workers registered", lambda: len(client.nthreads()) == 2, procs, d)
        yield addr
    finally:
        _stop(procs)


def study(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", "study", SHORT, *STUDY, "--out", str(out), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_two_seed_study_on_two_workers_equals_jobs_2_resumes_and_refuses_a_worker_address(scheduler_address, tmp_path):
    t0 = time.monotonic()
    on_cluster = study(tmp_path / "dask", "--dask", scheduler_address)
    t_dask = time.monotonic() - t0
    assert on_cluster.returncode == 0, on_cluster.stdout + on_cluster.stderr
    assert "2 workers" in on_cluster.stdout
    t0 = time.monotonic()
    local = study(tmp_path / "jobs", "--jobs", "2")
    t_jobs = time.monotonic() - t0
    assert local.returncode == 0, local.stderr
    print(f"2-seed study: --dask with 2 workers {t_dask:.1f} s, --jobs 2 {t_jobs:.1f} s")

    a, b = tmp_path / "dask", tmp_path / "jobs"
    assert (a / "study_summary.csv").read_bytes() == (b / "study_summary.csv").read_bytes()
    rows_a, rows_b = _rows(a / "study.csv"), _rows(b / "study.csv")
    assert [r["run"] for r in rows_a] == ["run00", "run01"]
    for r in rows_a + rows_b:
        r.pop("wall_s")                                     # the only measurement of the machine in a row
    assert rows_a == rows_b
    for run in ("run00", "run01"):                          # the run directories came back whole
        assert sorted(p.name for p in (a / run).iterdir()) == sorted(p.name for p in (b / run).iterdir())
        assert (a / run / "truth.csv").read_bytes() == (b / run / "truth.csv").read_bytes()
        assert json.loads((a / run / "outcome.json").read_text())["run"] == run

    # resume on the cluster: a point without its outcome.json runs again there, the other is kept
    kept = (a / "run00" / "truth.csv").stat().st_mtime_ns
    (a / "run01" / "outcome.json").unlink()
    (a / "run01" / "truth.csv").unlink()
    again = study(a, "--dask", scheduler_address)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "run00  (done before: not run again)" in again.stdout and again.stdout.count("done before") == 1
    assert (a / "run00" / "truth.csv").stat().st_mtime_ns == kept
    assert (a / "run01" / "truth.csv").read_bytes() == (b / "run01" / "truth.csv").read_bytes()
    assert (a / "study_summary.csv").read_bytes() == (b / "study_summary.csv").read_bytes()

    # a worker's address is not a scheduler's: one line (on this cluster: one cluster for the module's
    # tests, which pytest-xdist could otherwise start once per worker)
    with distributed.Client(scheduler_address, timeout=30, set_as_default=False) as client:
        worker = next(iter(client.nthreads()))
    res = study(tmp_path / "s", "--dask", worker)
    assert res.returncode == 2 and "that is a Worker, not a scheduler" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, says", [
    ("tcp://127.0.0.1:FREE_PORT", "nothing listens there"),      # (the port picked in the test: test ids are
    ("127.0.0.1", "not a scheduler address"),                    # the same in every pytest-xdist worker)
    ("bogus://127.0.0.1:8786", "not a scheduler address"),
])
def test_a_bad_scheduler_address_is_one_line_and_touches_nothing(tmp_path, address, says):
    address = address.replace("FREE_PORT", str(_free_port()))
    res = study(tmp_path / "s", "--dask", address, "--dask-timeout-s", "5")
    assert res.returncode == 2, res.stdout + res.stderr
    assert says in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "s").exists()


def test_a_port_that_never_answers_is_one_line_not_a_hang(tmp_path):
    # distributed's own client waits for ever on the handshake of a port that accepts and stays silent;
    # the study's probe gives up at --dask-timeout-s (a hang would be study()'s 300 s subprocess timeout)
    with socket.socket() as silent:                        # listens, never accepts, never speaks
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        res = study(tmp_path / "s", "--dask", f"tcp://127.0.0.1:{silent.getsockname()[1]}", "--dask-timeout-s", "2")
    assert res.returncode == 2 and "no Dask scheduler answered within 2 s" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "s").exists()


def test_jobs_with_dask_is_refused_in_one_line(tmp_path):
    res = study(tmp_path / "s", "--dask", "tcp://127.0.0.1:8786", "--jobs", "2")
    assert res.returncode == 2 and "--jobs" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_a_worker_with_other_code_refuses_the_task(tmp_path):
    from deploy.run.cluster import ClusterError, code_fingerprint, run_point_task
    assert len(code_fingerprint()) == 16
    with pytest.raises(ClusterError, match="differ from the client's"):
        run_point_task(None, "run00", [], None, "inprocess", "0" * 16)
