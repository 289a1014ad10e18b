"""Scheduled faults, end to end: the real world and agent processes over Zenoh, faults from the scenario's
``[[fault]]`` / ``--fault`` applied at sim time, judged on ground truth (truth.csv via summary.json).

Each test is one `shoreline run` (its own run id and free loopback port: the launcher picks them) that
waits for the processes to end with a deadline; the runs are shortened with run.duration_s to what each
criterion needs (the last segment must have time to settle).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.summary import read_truth_csv
from realtime_host import policy_refused, skip_unless_kept_time
from judge import assert_no_contact, assert_segment_met

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "deploy" / "scenarios"
PAPER20 = str(ROOT / "tests" / "scenarios" / "paper20.toml")   # the paper's first three segments, 20 s
SHORT = str(ROOT / "tests" / "scenarios" / "short.toml")       # 3 robots, 6 s
RUN_TIMEOUT_S = 300
REALTIME_OVERLOAD = 0.10     # real-time runs on a host missing more actuation instants than this say so


def run(tmp: Path, scenario: str, *args: str, expect: int | tuple[int, ...] = 0) -> tuple[dict, list[dict], Path]:
    out = tmp / "run"
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(SCEN / scenario), *args, "--out", str(out),
                          "--no-progress", "--no-mcap", "--no-figures"],   # (recording and figures: own tests)
                         cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    if summary is not None and "--clock" in args and "realtime" in args:
        faulted = tuple(int(a.split(":")[1]) for a in args if a.count(":") >= 2 and a.split(":")[1].isdigit())
        _skip_if_overloaded(summary, faulted, out)
    assert res.returncode in (expect if isinstance(expect, tuple) else (expect,)), f"exit {res.returncode}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    return summary, events, out


def _skip_if_overloaded(summary: dict, faulted: tuple[int, ...] = (), run_dir: Path | None = None) -> None:
    """A real-time run under the real-time policy is judged whatever normal-priority load the host
    carries. A run that missed over REALTIME_OVERLOAD of the actuation instants (policy refused, or
    another real-time load on the cores) measures the host, not the firmware: skipped, naming the figure
    and why (``tests/realtime_host.py``). The
    robots a fault hit are not counted (a paused agent's commands are late by design)."""
    w = summary.get("world") or {}
    ticks = max(1, round(summary["sim_s"] * 50))
    robots = [int(k.removeprefix("agent")) for k in summary["exit_codes"] if k.startswith("agent")]
    if "stale_by_robot" not in w and run_dir is not None:
        # no world record (a world_kill): the agents' own count of the ticks they could not keep measures it
        loops = [json.loads((run_dir / f"agent-{k}.stats.json").read_text())["loops"]["sensor"]
                 for k in robots if k not in faulted and (run_dir / f"agent-{k}.stats.json").exists()]
        frac = max((b["skipped"] / max(1, b["runs"] + b["skipped"]) for b in loops), default=0.0)
        skip_unless_kept_time(w, frac, REALTIME_OVERLOAD,
                              "the fault's real-time outcome (ticks the agents could not keep)", run_dir)
        return
    by = w.get("stale_by_robot", {})
    stale = sum(n for r, n in by.items() if int(r) not in faulted)
    skip_unless_kept_time(w, stale / (ticks * max(1, len(robots) - len(faulted))), REALTIME_OVERLOAD,
                          "the fault's real-time outcome (stale commands of the robots no fault hit)", run_dir)


def lost_events(events: list[dict]) -> list[tuple[str, int, float]]:
    return [(e["event"], e["robot"], e["t"]) for e in events if e.get("event") in ("agent_lost", "agent_back")]


def test_hexagon_survives_losing_robot_5_and_re_forms(tmp_path):
    """N − 1 = 5: the survivors target their places in the hexagon without robot 5 (lost within the tick
    it was killed); its braked body stays in the world and nobody touches it."""
    s, ev, _ = run(tmp_path, "hexagon6.toml", "--fault", "kill:5:6")
    assert s["verdict"] == "PLAN MET"      # (the kill's segment too: its 4 s left are enough to re-form)
    assert lost_events(ev) == [("agent_lost", 5, 6.0)]
    assert s["degraded"]["members_final"] == [0, 1, 2, 3, 4]
    assert_no_contact(s)
    assert len(s["segments"]) >= 2
    for g in s["segments"]:                # every segment ends after the kill: scored for the survivors
        assert g["members"] == [0, 1, 2, 3, 4]
        assert_segment_met(g)


def test_square_survives_losing_robot_0_with_the_fan_re_rooted(tmp_path):
    s, ev, _ = run(tmp_path, "square4.toml", "--fault", "kill:0:6", "--set", "run.duration_s=16")
    assert s["verdict"] == "PLAN MET"      # (the kill's segment too: its 4 s left are enough to re-form)
    assert lost_events(ev) == [("agent_lost", 0, 6.0)]
    assert_no_contact(s)
    g = s["segments"][-1]
    assert g["members"] == [1, 2, 3] and len(g["s_desired"]) == 3
    assert_segment_met(g)


def test_paper_pair_left_after_a_kill_holds_safely_off_the_boundary(tmp_path):
    """N − 1 = 2: no formation law for a pair; both brake to rest (their drivers' brake) and stay clear."""
    s, ev, out = run(tmp_path, PAPER20, "--fault", "kill:2:10", "--set", "run.duration_s=16")
    assert lost_events(ev) == [("agent_lost", 2, 10.0)]
    assert_no_contact(s)
    deg = s["degraded"]
    assert deg["members_final"] == [0, 1]
    assert 0.3 <= deg["survivors_min_boundary_m"] and deg["survivors_max_boundary_m"] <= 10.0
    t, P, V = read_truth_csv(out / "truth.csv")
    assert np.hypot(*V[-1, :2].T).max() < 1e-6          # at rest by the end
    assert np.hypot(*V[-1, 2]) < 1e-6                   # the killed robot too: its driver's failsafe brakes it
    assert np.hypot(*(P[t >= 10.0, 0] - P[t >= 10.0, 1]).T).min() > 0.3


def test_square_restarted_agent_rejoins_and_the_full_shape_resumes(tmp_path):
    s, ev, out = run(tmp_path, "square4.toml", "--fault", "restart:3:6:1", "--set", "run.duration_s=14")
    assert lost_events(ev) == [("agent_lost", 3, 6.0), ("agent_back", 3, 7.0)]
    assert_no_contact(s)
    g = s["segments"][-1]
    assert "members" not in g                            # scored as the full formation
    assert_segment_met(g)
    assert np.allclose(g["s_final"], g["s_desired"], rtol=0.02, atol=0.02), g
    assert (out / "agent-3.restart1.log").exists()
    assert any(e.get("source") == "launcher" and e.get("action") == "start" for e in ev)


@pytest.mark.quiet_host
def test_pause_in_real_time_is_ridden_out(tmp_path):
    """SIGSTOP of agent 1 for 1 s at 10 s, real time: its driver brakes it, the others hold (a pair),
    it comes back and the full formation meets the plan by the end."""
    # (the 8-14 s segment, where the pause falls, may or may not re-form within 2 % by 14 s: exit 0 or 4)
    s, ev, _ = run(tmp_path, PAPER20, "--clock", "realtime", "--fault", "pause:1:10:1", expect=(0, 4))
    assert any(e.get("action") == "pause" for e in ev) and any(e.get("action") == "resume" for e in ev)
    zeroed = [e for e in ev if e["event"] == "watchdog_zero"]   # the driver took the silent robot over
    assert [e["robot"] for e in zeroed] == [1] and 10.0 < zeroed[0]["t"] < 10.5, zeroed
    assert_no_contact(s)
    assert_segment_met(s["segments"][-1])


@pytest.mark.quiet_host
def test_world_kill_in_real_time_agents_fail_safe_and_exit_and_the_record_is_kept(tmp_path):
    s, ev, out = run(tmp_path, SHORT, "--clock", "realtime", "--fault", "world_kill::3")
    kill = [e for e in ev if e.get("source") == "launcher" and e.get("action") == "world_kill"]
    assert len(kill) == 1
    t, P, V = read_truth_csv(out / "truth.csv")
    # the record up to the kill: the world (real-time priority) keeps time until the launcher's SIGKILL lands,
    # and the launcher (normal class, nice -10) can take most of a second for it on a loaded host
    assert 2.5 < t[-1] < 4.0
    assert s["exit_codes"]["world"] == -9
    late = []
    for k in range(3):
        assert s["exit_codes"][f"agent{k}"] == 0
        log = (out / f"agent-{k}.log").read_text()
        m = re.search(r"world gone: token deleted at monotonic ([\d.]+) s, stopped at ([\d.]+) s", log)
        assert m, log[-2000:]
        stopped = float(m.group(2))
        if stopped - kill[0]["wall_monotonic_s"] > 3 * 0.02 + 0.05:
            late.append((k, stopped - kill[0]["wall_monotonic_s"]))
    # the bound is real time's: an agent that could not keep its ticks (skipped over 10 %) measures the host
    busy = {k: st["loops"]["sensor"] for k in range(3)
            if (st := json.loads((out / f"agent-{k}.stats.json").read_text()))}
    overloaded = {k: b["skipped"] for k, b in busy.items() if b["skipped"] > 0.1 * (b["runs"] + b["skipped"])}
    if late and overloaded and (why := policy_refused(s["world"], out)) is not None:
        pytest.skip(f"real-time policy refused ({why}) and the host overloaded (ticks skipped by agent: {overloaded}): "
                    f"could not check the world loss's detection time (seen after {late} s)")
    assert not late, late


@pytest.mark.quiet_host
def test_kill_is_detected_within_a_tick_in_lockstep_and_50ms_in_real_time(tmp_path):
    s, ev, out = run(tmp_path / "ls", SHORT, "--fault", "kill:2:3")
    assert lost_events(ev) == [("agent_lost", 2, 3.0)]      # the tick of the kill
    _, _, again = run(tmp_path / "ls2", SHORT, "--fault", "kill:2:3")   # a fault hits the same tick every run
    assert (again / "truth.csv").read_bytes() == (out / "truth.csv").read_bytes()
    s, ev, _ = run(tmp_path / "rt", SHORT, "--clock", "realtime", "--fault", "kill:2:3")
    kill = [e for e in ev if e.get("source") == "launcher" and e.get("action") == "kill"][0]
    lost = [e for e in ev if e.get("event") == "agent_lost"][0]
    detect_ms = 1e3 * (lost["wall_monotonic_s"] - kill["wall_monotonic_s"])
    print(f"kill -9 detection in real time: {detect_ms:.1f} ms")
    assert detect_ms <= 50.0
