"""Process life of `shoreline run` and `shoreline study` (issues 20 and 21): a stop signal at any moment
ends every process of the run and keeps what was recorded; a SIGKILLed launcher takes its children
with it; an interrupted study resumes.

Every run has its own run id, and its run directory is named after it, so that "no process of the run
is left" is checked in the process table by the run id (the world has it in its argv, every agent in
its parameter file's path). Each test waits on conditions with deadlines and ends what it starts.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.run.lifecycle import TEST_SIGNAL_ENV, StopRequest
from processes import kill_mentioning, processes_mentioning, wait_gone

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "scenarios" / "short.toml"       # 3 robots, 6 s (segments at 0 and 3 s)
GONE_WITHIN_S = 5.0
PDEATH_GONE_WITHIN_S = 15.0   # the children of a SIGKILLed launcher: 2 s did not hold on one loaded core


def start_run(tmp_path: Path, run_id: str, *extra: str, signal_at: str | None = None) -> tuple[subprocess.Popen, Path]:
    env = {k: v for k, v in os.environ.items() if k != TEST_SIGNAL_ENV}
    if signal_at is not None:
        env[TEST_SIGNAL_ENV] = signal_at
    out = tmp_path / run_id
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(SHORT), "--out", str(out), "--run-id", run_id,
                             "--no-mcap", "--no-figures", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    return proc, out


def wait_progress(proc: subprocess.Popen, sim_s: float, deadline_s: float = 90) -> None:
    """Until the launcher's (non-tty) progress line says the run has reached ``sim_s`` of sim time."""
    deadline = time.monotonic() + deadline_s
    for line in proc.stderr:     # "progress: 1.5/6.0 s sim, ..."
        if line.startswith("progress:") and float(line.split()[1].split("/")[0]) >= sim_s:
            return
        assert time.monotonic() < deadline, f"no progress to {sim_s} s within {deadline_s} s"
    pytest.fail(f"the run ended before {sim_s} s of sim time (exit {proc.wait()})")


def finish(proc: subprocess.Popen, run_id: str, timeout_s: float = 60) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        kill_mentioning(run_id)


def test_stop_request_keeps_the_first_signal_and_gives_its_exit_status():
    stop = StopRequest()
    assert not stop.is_set() and not stop.wait(0.0)
    stop.set(signal.SIGTERM)
    stop.set(signal.SIGINT)
    assert stop.is_set() and stop.signum == signal.SIGTERM and stop.exit_code == 143 and stop.name == "SIGTERM"
    assert StopRequest().exit_code == 130


def test_die_with_parent_exits_at_once_when_the_named_parent_is_gone():
    """A child whose named parent is not its parent (it died before the child asked for the signal) exits
    with 128 + SIGTERM; one started by its named parent stays."""
    code = "from deploy.run.lifecycle import die_with_parent; die_with_parent(); print('alive')"
    orphan = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30,
                            env=dict(os.environ, SHORELINE_PARENT_PID="1"))
    assert orphan.returncode == 143 and "alive" not in orphan.stdout
    child = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30,
                           env=dict(os.environ, SHORELINE_PARENT_PID=str(os.getpid())))
    assert child.returncode == 0 and "alive" in child.stdout


@pytest.mark.parametrize("point", ["world", "agent-1"])
def test_sigterm_during_the_start_up_ends_every_process_and_writes_an_interrupted_summary(tmp_path, point):
    """The launcher signals itself right after starting the world, or the second of three agents: no
    further process starts, exit 143, nothing of the run left, summary.json says interrupted."""
    run_id = f"lcs{os.getpid()}{point.replace('-', '')}"
    proc, out = start_run(tmp_path, run_id, signal_at=point)
    stdout, stderr = finish(proc, run_id)
    assert proc.returncode == 143, stderr
    assert not wait_gone(run_id, GONE_WITHIN_S)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    started = sorted(p.name for p in out.glob("agent-*.log"))
    assert started == {"world": [], "agent-1": ["agent-0.log", "agent-1.log"]}[point]
    codes = summary["exit_codes"]
    assert all(isinstance(codes[f"agent{k}"], int) for k in range(len(started))) and "agent2" not in codes
    for log in out.glob("*.log"):
        assert "Traceback" not in log.read_text(), log.name


def test_ctrl_c_at_a_terminal_during_the_start_up_leaves_no_traceback_in_any_log(tmp_path):
    """A terminal's Ctrl-C goes to the whole foreground process group: the launcher alone is in it (its
    children have their own sessions), so the agents being started end by the launcher's stop, quietly."""
    run_id = f"lcc{os.getpid()}"
    out = tmp_path / run_id
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(SHORT), "--out", str(out), "--run-id",
                             run_id, "--no-mcap", "--no-figures"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not (out / "agent-2.log").exists():       # the last agent has been started (it is importing)
            assert proc.poll() is None and time.monotonic() < deadline, "the agents were never started"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
    _, stderr = finish(proc, run_id)
    assert proc.returncode == 130, stderr
    assert not wait_gone(run_id, GONE_WITHIN_S)
    for log in out.glob("*.log"):
        assert "Traceback" not in log.read_text() and "KeyboardInterrupt" not in log.read_text(), log.name


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_stop_signal_mid_run_ends_every_process_and_summarises_what_was_recorded(tmp_path, sig, code):
    run_id = f"lcm{os.getpid()}{int(sig)}"
    proc, out = start_run(tmp_path, run_id)
    try:
        wait_progress(proc, 1.0)
    finally:
        proc.send_signal(sig)
    t_signal = time.monotonic()
    stdout, stderr = finish(proc, run_id)
    assert proc.returncode == code, stderr
    assert not wait_gone(run_id, max(0.0, GONE_WITHIN_S - (time.monotonic() - t_signal)))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and 1.0 <= summary["sim_s"] < 6.0
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "stopped_early" for e in events)
    for log in out.glob("*.log"):
        assert "Traceback" not in log.read_text(), log.name


def test_a_sigkilled_launcher_takes_every_process_of_the_run_with_it(tmp_path):
    """SIGKILL cannot be handled: the world and the agents end by their parent-death signal (each ends
    cleanly on it, its Zenoh session closed: on one loaded core that took over 2 s, hence the deadline)."""
    run_id = f"lck{os.getpid()}"
    proc, out = start_run(tmp_path, run_id)
    try:
        wait_progress(proc, 0.5)
        children = [p for p in processes_mentioning(run_id) if p != proc.pid]
        assert len(children) == 4, children            # the world and three agents
        proc.kill()
        proc.wait(10)
        left = wait_gone(run_id, PDEATH_GONE_WITHIN_S)
        assert not left, f"still running {PDEATH_GONE_WITHIN_S:g} s after the launcher's SIGKILL: {left}"
    finally:
        finish(proc, run_id)


def test_a_study_interrupted_by_sigterm_resumes_where_it_stopped(tmp_path):
    """SIGTERM while the second of two grid points runs: exit 143, the first point is done, the second
    is not counted; run again, the first is not rerun and the second is."""
    out = tmp_path / f"lcstudy{os.getpid()}"
    argv = [sys.executable, "-m", "deploy.cli", "study", str(SHORT), "--set", "run.duration_s=4",
            "--vary", "link.loss=0,0.1", "--engine", "processes", "--out", str(out)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # the second point has its world running (its token is what the launcher waits for; its log is
        # opened just before it starts): the condition is "the first is done and the second has begun"
        while not ((out / "run00" / "outcome.json").exists() and (out / "run01" / "world.log").exists()):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the second grid point never started"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGTERM)
    stdout, stderr = finish(proc, str(out))
    assert proc.returncode == 143, stderr
    assert "resume" in stderr
    assert (out / "run00" / "outcome.json").exists() and not (out / "run01" / "outcome.json").exists()
    assert not wait_gone(str(out), GONE_WITHIN_S)
    again = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode in (0, 1, 4), again.stderr
    assert again.stdout.count("done before") == 1, again.stdout
    assert (out / "run01" / "outcome.json").exists()
    assert len((out / "study.csv").read_text().splitlines()) == 3


def test_a_short_paper_run_says_plan_missed_and_exits_4(tmp_path):
    """`shoreline run paper --set run.duration_s=2`: the bundled name works, the run is allowed, the
    segments not reached are left out with a note, the first (cut short at 2 s) is scored and missed.
    (At 4 s the law of "The law at scale" has the formation within 2 % already: PLAN MET.)"""
    out = tmp_path / "short"
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "paper", "--set", "run.duration_s=2", "--out",
                          str(out), "--no-progress", "--no-mcap", "--no-figures"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 4, res.stdout + res.stderr
    lines = res.stdout.splitlines()
    verdict = next(x for x in lines if x.startswith("PLAN "))
    assert verdict.startswith("PLAN MISSED: segment 0 (0-2 s)") and "tolerance 2 %" in verdict, verdict
    assert lines[lines.index(verdict) + 1].startswith("run directory:")
    assert any(x.startswith("note: segments 1, 2, 3, 4 (from 8 s) not reached in 2 s") for x in lines), lines
    s = json.loads((out / "summary.json").read_text())
    assert s["plan_met"] is False and s["verdict"] == verdict and s["interrupted"] is False
    assert [g["reached"] for g in s["segments"]] == [True, False, False, False, False]


def test_bundled_scenarios_are_listed_with_n_and_check_validates_without_running(tmp_path):
    from deploy.params import bundled_scenarios

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=60)

    res = cli("scenarios")
    assert res.returncode == 0, res.stderr
    rows = {line.split()[0]: line.split() for line in res.stdout.splitlines()[1:]}
    assert set(rows) == set(bundled_scenarios()) >= {"paper", "square4", "hexagon6", "ring10"}
    assert rows["paper"][1] == "3" and rows["hexagon6"][1] == "6" and rows["ring10"][1] == "10"
    assert all(len(r) > 3 for r in rows.values())        # a description on every line
    res = cli("check", "hexagon6")
    assert res.returncode == 0 and "6 robots" in res.stdout, res.stderr
    res = cli("check", str(SHORT), "--set", "run.duration_s=2")
    assert res.returncode == 0 and "2 s" in res.stdout, res.stderr
    for args, named in ((["hexagon6", "--set", "run.plan_tolerance_pct=-1"], "run.plan_tolerance_pct"),
                        (["nosuch"], "bundled: hexagon6, paper"),
                        ([str(tmp_path / "missing.toml")], "missing.toml")):
        res = cli("check", *args)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and named in lines[0], (args, res.stderr)
        assert lines[0].startswith("shoreline: error: ")
    assert not list(tmp_path.iterdir())                   # nothing was run or written
