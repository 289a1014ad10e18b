"""Whole-stack tests: the real world process and one agent process per robot over Zenoh on loopback.

Every run picks its own free loopback port and its own run id (the first key segment), so runs never
hear each other; every process started is ended (the launcher kills what does not exit). Waits are on
conditions with deadlines (process exit, liveliness, a first message), never bare sleeps.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from protocol.bus import Bus
from protocol.codec import Decoded
from protocol.keys import Keys
from protocol.messages import Clock, PeerObservation
from protocol.zenoh_config import free_tcp_port, make_config
from processes import processes_mentioning
from realtime_host import skip_unless_kept_time
from judge import assert_meets_table_ii

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "deploy" / "scenarios" / "paper.toml"
SHORT = ROOT / "tests" / "scenarios" / "short.toml"
PAPER20 = ROOT / "tests" / "scenarios" / "paper20.toml"   # the paper's first three segments (0-20 s)
RUN_TIMEOUT_S = 240


def shoreline(*args: str, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_paper_demo_lockstep_meets_table_ii(paper_lockstep_run):
    s = json.loads((paper_lockstep_run / "summary.json").read_text())
    assert s["mode"] == "lockstep" and s["sim_s"] == pytest.approx(30.0)
    assert_meets_table_ii(s, rel=0.01, angle_tol=0.02)
    assert s["plan_met"] is True and s["verdict"] == "PLAN MET" and s["interrupted"] is False
    table = (paper_lockstep_run / "cli-stdout.txt").read_text().splitlines()
    assert table[table.index("PLAN MET") + 1].startswith("run.mcap:")    # the table's last line
    for name in ("truth.csv", "fig3.png", "fig4.png", "fig5.png", "world.log", "agent-0.log", "events.jsonl"):
        assert (paper_lockstep_run / name).stat().st_size > 0, name
    for k in range(3):      # each agent's loop statistics: every tick answered, and how long it took
        st = json.loads((paper_lockstep_run / f"agent-{k}.stats.json").read_text())
        assert st["robot_id"] == k and st["clock"] == "lockstep" and st["ticks"] == 1501
        assert 0 < st["tick_busy_ms"]["p50"] <= st["tick_busy_ms"]["p99"] <= st["tick_busy_ms"]["max"]
        assert st["period_jitter_ms_p99"] is not None and st["counters"]["late_scan"] == 0


# above this fraction of missed actuation instants the host did not keep real time for Table II's bars: the
# policy keeps a healthy host at 0.3 % (0.5 % beside a second suite), and on one core shared with the other
# worker 4.9 % missed (a few ticks skipped in the start-up, the filter reset 7 times) stretched segment 0's
# settling to 5.1 s (3.7 s in lockstep) against the bar of 5 s
REALTIME_OVERLOAD = 0.02


@pytest.mark.quiet_host
def test_paper_demo_in_real_time(tmp_path):
    """The plan met in real time. Under the real-time policy (SCHED_FIFO, issue 19) it is judged whatever
    normal-priority load the host carries. The world's count of commands that missed their actuation
    instant decides whether the host kept time: above 2 % (at normal priority two copies of this suite at
    once missed ~50 %; two real-time runs at once 33-79 %) the run says nothing about the firmware and the
    test skips, naming the figure and why."""
    out = tmp_path / "run"
    res = shoreline("run", str(PAPER20), "--clock", "realtime", "--out", str(out), "--no-progress", "--no-mcap",
                    "--no-figures")
    world = json.loads((out / "world.json").read_text())
    missed = world["stale_commands"] / max(1, 3 * 1000)
    skip_unless_kept_time(world, missed, REALTIME_OVERLOAD, "the plan in real time (Table II within 2 %)", out)
    assert res.returncode == 0, f"shoreline run failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "realtime"
    assert_meets_table_ii(s, rel=0.02, angle_tol=0.04)


def test_invalid_scenario_gets_one_line_naming_the_field_and_starts_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace('kind = "ellipse"', 'kind = "circle"'))
    out = tmp_path / "never"
    res = shoreline("run", str(bad), "--out", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "obstacle.kind" in lines[0] and "ellipse" in lines[0]
    assert not out.exists()


def test_plan_that_violates_z_below_dc_is_rejected(tmp_path):
    res = shoreline("run", "--set", "run.duration_s=31", "--out", str(tmp_path / "x"), "--no-progress",
                    "--set", "gains.k1=-1")
    assert res.returncode == 2 and "gains.k1" in res.stderr
    bad = tmp_path / "z.toml"
    bad.write_text(PAPER.read_text().replace("dc_m = 2.3", "dc_m = 1.9"))
    res = shoreline("run", str(bad), "--out", str(tmp_path / "y"))
    assert res.returncode == 2 and "plan[2].dc_m" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_unknown_flag_is_a_one_line_error(tmp_path):
    res = shoreline("run", "--frobnicate")
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "--frobnicate" in res.stderr


class ByHand:
    """World and agents started one by one (``shoreline world``/``shoreline agent``), as on several hosts."""

    def __init__(self, tmp: Path, scenario: Path, *extra: str):
        self.port = free_tcp_port()
        self.hub = f"tcp/127.0.0.1:{self.port}"
        self.run_id = f"t{os.getpid()}-{self.port}"
        self.keys = Keys(self.run_id)
        self.out = tmp
        common = ["--scenario", str(scenario), "--run-id", self.run_id, *extra]
        self.procs: list[subprocess.Popen] = []
        self.world = self._spawn(["world", *common, "--out", str(tmp), "--listen", self.hub, "--autostart"], "world")
        self.agents = [self._spawn(["agent", "--id", str(k), *common, "--connect", self.hub], f"agent-{k}")
                       for k in range(3)]

    def _spawn(self, args, name):
        log = open(self.out / f"{name}.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, stdout=log,
                             stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text()

    def end(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        assert all(p.poll() is not None for p in self.procs)


class Observer:
    """A test-side Zenoh session on a by-hand run that follows the world's clock."""

    def __init__(self, run: ByHand, name: str):
        self.bus = Bus(make_config(connect=[run.hub]), name)
        self._cond, self._last = threading.Condition(), -1
        self.bus.subscribe(run.keys.clock, Clock, self._on_clock)

    def _on_clock(self, d: Decoded) -> None:
        with self._cond:
            self._last = max(self._last, d.msg.tick)
            self._cond.notify_all()

    def wait_tick(self, tick: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._last < tick:
                left = deadline - time.monotonic()
                assert left > 0, f"no clock tick {tick} within {timeout_s} s (last {self._last})"
                self._cond.wait(left)

    def close(self) -> None:
        self.bus.close()


def test_malformed_messages_to_world_and_agents_are_counted_and_the_run_completes(tmp_path):
    run = ByHand(tmp_path, SHORT)
    obs = Observer(run, "fuzzer")
    heard, cond = set(), threading.Condition()

    def on_peer(d: Decoded) -> None:
        with cond:
            heard.add(d.msg.robot_id)
            cond.notify_all()

    obs.bus.subscribe(run.keys.peer_all, PeerObservation, on_peer)
    try:
        obs.wait_tick(20, 60)
        # the junk must reach every agent: wait for a message from each of them (in peer mode that
        # proves a direct link, hence a route for our puts), and for their liveliness tokens here
        with cond:
            assert cond.wait_for(lambda: heard >= {0, 1, 2}, 60), f"heard only {sorted(heard)}"
        assert obs.bus.liveliness(run.keys.alive_all).wait_for([run.keys.alive_agent(k) for k in range(3)], 60)
        junk = [b"", b"\xff\x00garbage", b"\x93\x01\x02\x03", b'\x85\xa4type\xa4scan\xa1v\x05\xa3src\xa1x\xa3seq\x00\xa4body\x80']
        for key in (run.keys.scan(0), run.keys.speed(1), run.keys.peer(2), run.keys.cmd(0), run.keys.control):
            for j in junk:
                obs.bus.session.put(key, j)
        # a well-formed peer message from a robot id that does not exist
        obs.bus.publisher(run.keys.peer(7)).put(PeerObservation(
            7, 30, 0, True, False, (0.0,) * 6, (1e-5,) * 3, 1e-5, 1e-5, 0.1, 0.01, 1.0, 29, (1.0, 0.0), True))
        assert run.world.wait(90) == 0
        for k, a in enumerate(run.agents):
            assert a.wait(30) == 0, run.log(f"agent-{k}")
    finally:
        obs.close()
        run.end()
    truth = (tmp_path / "truth.csv").read_text().splitlines()
    assert len(truth) == 6 * 50 + 2
    world = json.loads((tmp_path / "world.json").read_text())
    assert world["rejected_messages"] >= 2 * len(junk)          # cmd and control junk
    for k in (0, 1, 2):
        line = [x for x in run.log(f"agent-{k}").splitlines() if "rejected messages" in x][-1]
        rejected = json.loads(line.split("rejected messages: ", 1)[1])
        assert rejected["total"] >= len(junk), line
    assert "Traceback" not in run.log("world") and not any("Traceback" in run.log(f"agent-{k}") for k in range(3))


def test_killed_agent_is_noticed_and_the_others_finish(tmp_path):
    """Fault injection: kill -9 one agent mid-run; the lockstep world stops waiting for it (liveliness)."""
    run = ByHand(tmp_path, SHORT)
    obs = Observer(run, "observer")
    try:
        obs.wait_tick(100, 60)
        run.agents[2].kill()
        assert run.world.wait(90) == 0
        for a in run.agents[:2]:
            assert a.wait(30) == 0
    finally:
        obs.close()
        run.end()
    events = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "agent_lost" and e["robot"] == 2 for e in events)
    assert len((tmp_path / "truth.csv").read_text().splitlines()) == 6 * 50 + 2


def test_ctrl_c_stops_everything_cleanly_and_keeps_the_record(tmp_path):
    """SIGINT to `shoreline run` mid-run: the world stops early and still writes its record, every
    process ends, and the summary is written from what was recorded."""
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(SHORT), "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        for line in p.stderr:  # non-tty progress lines: "progress: 1.5/6.0 s sim, ..."
            if line.startswith("progress:") and float(line.split()[1].split("/")[0]) >= 1.0:
                break
            assert time.monotonic() < deadline, "no progress within 60 s"
        p.send_signal(signal.SIGINT)
        assert p.wait(60) == 130
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert processes_mentioning(str(out)) == []
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "stopped_early" for e in events) and any(e["event"] == "end" for e in events)
    summary = json.loads((out / "summary.json").read_text())
    assert 1.0 <= summary["sim_s"] < 6.0
    assert len((out / "truth.csv").read_text().splitlines()) >= 52


def test_study_sweeps_a_link_grid_and_tabulates_each_run(tmp_path):
    import csv
    out = tmp_path / "study"
    res = shoreline("study", str(SHORT), "--vary", "link.loss=0,0.5", "--set", "run.duration_s=4", "--out", str(out),
                    "--engine", "processes")     # (the multi-process study; tests/unit/deploy/test_study.py runs in process)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader((out / "study.csv").open()))
    assert [r["overrides"] for r in rows] == ["link.loss=0", "link.loss=0.5"]
    assert int(rows[0]["link_lost"]) == 0 and int(rows[1]["link_lost"]) > 0
    assert all(r["exit_code"] == "0" and float(r["min_dc_minus_Z_m"]) > 0 for r in rows)
    assert (out / "run00" / "truth.csv").exists() and (out / "run01" / "summary.json").exists()
    assert (out / "run00" / "world.log").exists() and not (out / "run00" / "engine.log").exists()


def test_study_with_an_invalid_grid_value_starts_nothing(tmp_path):
    res = shoreline("study", str(SHORT), "--vary", "link.loss=0,1.5", "--out", str(tmp_path / "s"))
    assert res.returncode == 2 and "link.loss" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


