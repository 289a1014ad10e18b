"""Real time that survives a loaded host (issue 19): the scheduling module, the overrun rules of the world
and the firmware, the scenario's switches, and a run whose real-time policy the host refuses.

The world's stale-command rules and the firmware's overrun rule are driven through their step functions
on an in-memory bus, with the delay injected by publishing a command after its instant: no wall-clock
race decides these tests. The one multi-process run uses its own loopback port (the launcher picks it).
"""
from __future__ import annotations

import gc
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import rtsched
from protocol.rtsched import GcPacer, Histogram, cpu_plan

ROOT = Path(__file__).resolve().parents[3]
SHORT = ROOT / "tests" / "scenarios" / "short.toml"


# -- protocol.rtsched ----------------------------------------------------------------------------------
def test_histogram_percentiles_agree_with_numpy_to_one_bin_and_keep_the_exact_max():
    x = np.random.default_rng(3).exponential(3000.0, 20_000).astype(int)
    h = Histogram(resolution_us=10, range_us=50_000)
    for v in x:
        h.add(int(v))
    for q in (50, 90, 99):
        assert abs(h.percentile_us(q) - np.percentile(x, q)) <= 10 + 1e-9
    assert h.max_us == x.max() and h.n == x.size
    h.add(10**7)                                  # beyond the range: the overflow bin, the exact max
    assert h.percentile_us(100) == 10**7
    assert Histogram().percentile_us(99) is None


def test_histogram_memory_does_not_grow_with_the_samples():
    h = Histogram()
    size = h.counts.nbytes
    for v in range(100_000):
        h.add(v % 5000)
    assert h.counts.nbytes == size


def test_gc_pacer_keeps_collection_out_of_the_loop_until_between_ticks():
    pacer = GcPacer()
    try:
        pacer.start()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        junk = [[i] for i in range(3 * pacer.thresholds[0])]   # containers: gen-0 allocations
        assert gc.get_count()[0] >= pacer.thresholds[0]          # due, but nothing collected them
        pacer.between_ticks()
        assert gc.get_count()[0] < pacer.thresholds[0]
        assert sum(pacer.stats()["collections_by_generation"]) == 1
        del junk
    finally:
        pacer.stop()
        gc.unfreeze()
    assert gc.isenabled()


def test_cpu_plan_pins_only_when_every_timekeeper_has_a_cpu_and_one_is_spare():
    assert cpu_plan(2, 4, 0) is None            # this machine: paper = world + 3 agents on 2 CPUs
    assert cpu_plan(4, 4, 0) is None            # no CPU left for everything else
    assert [cpu_plan(8, 4, i) for i in range(4)] == [7, 6, 5, 4]
    assert cpu_plan(8, 4, 4) is None


def test_priority_zero_turns_everything_off():
    import logging
    st = rtsched.enter_realtime(0, 0, 4, logging.getLogger("t"))
    assert not st.granted and "turned off" in st.why and not st.memory_locked


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="setpriv (util-linux) not installed: cannot drop "
                    "CAP_SYS_NICE to see the refusal")
@pytest.mark.system
def test_refused_policy_warns_once_naming_why():
    code = ("import logging, sys; logging.basicConfig(stream=sys.stdout, format='%(levelname)s %(message)s');"
            "from protocol.rtsched import enter_realtime; st = enter_realtime(50, 1, 4, logging.getLogger('a'));"
            "print('granted', st.granted)")
    res = subprocess.run(["setpriv", "--bounding-set=-sys_nice", sys.executable, "-c", code], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    lines = res.stdout.strip().splitlines()
    warn = [x for x in lines if x.startswith("WARNING")]
    assert lines[-1] == "granted False" and len(warn) == 1, res.stdout + res.stderr
    assert "refused" in warn[0] and "CAP_SYS_NICE" in warn[0] and "RLIMIT_RTPRIO" in warn[0]


# -- the scenario's fields -----------------------------------------------------------------------------
def _load(*overrides):
    from deploy.params import load_scenario_file
    return load_scenario_file(SHORT, list(overrides))


def test_rt_priorities_default_world_above_agents_and_bad_values_name_the_field():
    from protocol.scenario import ScenarioError
    sc = _load()
    assert sc.physics.rt_priority > sc.agent.rt_priority > 0
    assert _load("physics.rt_priority=0", "agent.rt_priority=0").physics.rt_priority == 0
    for o, field in (("physics.rt_priority=40", "physics.rt_priority"), ("agent.rt_priority=100", "agent.rt_priority"),
                     ("physics.rt_priority=-1", "physics.rt_priority")):
        with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
            _load(o)


def test_repeat_cycles_the_plan_and_round_trips():
    from protocol.scenario import parse_scenario, scenario_to_dict
    one, three = _load(), _load("run.repeat=3")
    assert three.duration_s == 3 * one.duration_s and len(three.plan) == 3 * len(one.plan)
    assert [s.t_start_s for s in three.plan] == [m * one.duration_s + s.t_start_s for m in range(3) for s in one.plan]
    assert [(s.s, s.dc_m) for s in three.plan] == [(s.s, s.dc_m) for s in one.plan] * 3
    assert parse_scenario(scenario_to_dict(three)) == three
    assert three.n_ticks == 3 * one.n_ticks


# -- the world's stale-command handling, with an injected delay ----------------------------------------
class _Rig:
    """A real-time world on an in-memory bus with one bus per agent (no authentication), driven tick by
    tick; ``acked[r]`` is the ``applied_cmd_tick`` of robot r's newest reading. The world paces by the
    wall clock, so the test thread runs under the real-time policy where the host grants it (as the
    world does: a loaded host must not stall it past a command's timeout); ``close`` restores it."""

    def __init__(self, tmp: Path, *overrides: str):
        self.fifo = rtsched.set_fifo(0, rtsched.WORLD_PRIORITY) is None
        from deploy.run.engine import MemoryBus, MemoryNet
        from protocol.keys import Keys
        from protocol.messages import Scan, Speed
        from world.node import WorldNode
        self.sc = _load("run.clock=realtime", *overrides)
        self.keys = Keys("t")
        net = MemoryNet()
        self.agents = [MemoryBus(net, f"agent/{k}", None) for k in range(3)]
        self.acked: dict[int, int] = {}
        for k, bus in enumerate(self.agents):
            for key, typ in ((self.keys.scan(k), Scan), (self.keys.speed(k), Speed)):
                bus.subscribe(key, typ, lambda d: self.acked.__setitem__(d.msg.robot_id, d.msg.applied_cmd_tick))
            bus.token(self.keys.alive_agent(k))
        self.cmd_pubs = [bus.publisher(self.keys.cmd(k)) for k, bus in enumerate(self.agents)]
        self.world = WorldNode(self.sc, "t", tmp, MemoryBus(net, "world", None), "realtime")
        self.world.started.set()
        self.world.begin()

    def close(self) -> None:
        self.world.close()
        if self.fifo:
            rtsched.set_normal(0)

    def send(self, robot: int, tick: int, force=(1.0, 0.0)) -> None:
        from protocol.messages import ForceCommand
        self.cmd_pubs[robot].put(ForceCommand(robot, tick, tick * self.world.tick_us, force, "active"))

    def tick(self, k: int, before=(), after=()) -> None:
        """Tick k: its readings out, the commands of ``before`` (robot, tick) in before the actuation
        instant, the physics to t_(k+1), then those of ``after`` (late: after the instant)."""
        assert self.world.tick_out(k)
        for r, t in before:
            self.send(r, t)
        self.world.tick_in(k)
        for r, t in after:
            self.send(r, t)


def test_a_command_late_for_its_instant_is_held_for_the_next_counted_stale_and_acknowledged(tmp_path):
    rig = _Rig(tmp_path, "physics.command_timeout_s=5")     # (the watchdog: the next test)
    w = rig.world
    rig.tick(0, before=[(0, 0), (1, 0), (2, 0)])
    assert w.counters["stale_commands"] == 0
    # robot 0's command of tick 1 is delayed past instant 1: the driver still holds its tick-0 command
    rig.tick(1, before=[(1, 1), (2, 1)], after=[(0, 1)])
    assert w.counters["stale_commands"] == 1 and w.stale_by_robot == {0: 1}
    rig.tick(2, before=[(1, 2), (2, 2)], after=[(0, 0)])   # (and an older command arrives out of order)
    assert rig.acked == {0: 0, 1: 1, 2: 1}                # tick 2's readings: what acted from instant 1
    assert w.counters["stale_commands"] == 2 and w.stale_by_robot == {0: 2}   # instant 2: the late tick-1 one
    assert w.cmds[0].tick == 1                             # the out-of-order tick-0 command was ignored
    assert rig.world.tick_out(3) and rig.acked[0] == 1
    assert w.counters["watchdog_zeroed"] == 0 and w.counters["missed_no_command"] == 0
    rig.close()


def test_a_silent_robot_is_handed_to_the_failsafe_after_the_command_timeout(tmp_path):
    rig = _Rig(tmp_path, "physics.command_timeout_s=0.3", "physics.failsafe=brake")
    w = rig.world
    import time
    rig.tick(0, before=[(0, 0), (1, 0), (2, 0)])
    t_last = time.monotonic()                              # robot 0's last command went out before instant 0
    k = 1
    while w.counters["watchdog_zeroed"] == 0:              # robot 0 stops answering; 20 ms ticks in real time
        assert k < 50, "the watchdog never fired"
        rig.tick(k, before=[(1, k), (2, k)])
        k += 1
    assert time.monotonic() - t_last >= 0.3 and k - 1 <= 0.3 / 0.02 + 1   # the first instant past the timeout
    ev = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["robot"] for e in ev if e["event"] == "watchdog_zero"] == [0]
    assert w.sim.braking(0) and not w.sim.braking(1)
    assert rig.world.tick_out(k) and rig.acked[0] == -1 and rig.acked[1] == k - 1
    assert w.counters["missed_no_command"] >= 1
    rig.close()


def test_a_stalled_world_slips_its_schedule_instead_of_bursting(tmp_path):
    import time
    rig = _Rig(tmp_path, "physics.command_timeout_s=5")
    w = rig.world
    rig.tick(0, before=[(0, 0), (1, 0), (2, 0)])
    n0, ms0 = w.counters["slipped_ticks"], w.counters["slipped_ms"]   # (a loaded host may have slipped already)
    w._wall0 -= 100_000_000            # as if the emulator had stalled for 100 ms: five periods behind
    t0 = time.monotonic()
    assert w.tick_out(1)
    assert w.counters["slipped_ticks"] == n0 + 1 and w.counters["slipped_ms"] - ms0 >= 80.0
    w.tick_in(1)
    assert w.tick_out(2)               # paced again: tick 2 starts a period after tick 1, not at once
    assert time.monotonic() - t0 >= 0.019
    rig.close()


# -- the firmware's overrun rule -------------------------------------------------------------------------
@pytest.mark.system
def test_an_overrun_tick_predicts_its_command_to_the_next_instant(monkeypatch):
    from agent.node import Firmware
    from deploy.run.engine import MemoryBus, MemoryNet
    from deploy.params import agent_params
    sc = _load("run.clock=realtime")
    fw = Firmware(agent_params(sc, 0, "t", "realtime"), MemoryBus(MemoryNet(), "agent/0", None))
    seen = []
    monkeypatch.setattr(fw.core, "control", lambda tick, now_us, t_world_us, **kw: seen.append(t_world_us - now_us)
                        or type("R", (), {"force_body_n": (0.0, 0.0), "forces_o": None})())
    fw.tick, fw.now_us = 5, 100_000
    fw._deadline_ns = None                                 # (lockstep, or no deadline known): this instant
    fw._task_control(fw.now_us)
    fw._deadline_ns = 0                                    # the deadline has passed: the next instant
    fw._task_control(fw.now_us)
    fw._deadline_ns = 2**62                                # well before it: this instant
    fw._task_control(fw.now_us)
    assert seen == [18_000, 38_000, 18_000] and fw.counters["tick_overruns"] == 1


@pytest.mark.system
def test_the_tick_start_is_the_earliest_arrival_so_a_late_wake_does_not_move_the_deadline():
    from agent.node import Firmware
    from deploy.run.engine import MemoryBus, MemoryNet
    from deploy.params import agent_params
    fw = Firmware(agent_params(_load("run.clock=realtime"), 0, "t", "realtime"), MemoryBus(MemoryNet(), "agent/0", None))
    base = 10**12                          # tick 0's reading arrived (and woke the loop) at base
    assert fw._tick_start_ns(base, 0) == base
    assert fw._tick_start_ns(base + 20_000_000 + 9_000_000, 20_000) == base + 20_000_000   # tick 1: woke 9 ms late
    assert fw._tick_start_ns(base + 40_000_000 - 200_000, 40_000) == base + 40_000_000 - 200_000   # a faster one


# -- a run on a host that refuses the policy -------------------------------------------------------------
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="setpriv (util-linux) not installed: cannot drop "
                    "CAP_SYS_NICE to see the refusal")
@pytest.mark.system
def test_a_real_time_run_where_the_policy_is_refused_still_runs_and_warns_once(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run(["setpriv", "--bounding-set=-sys_nice", sys.executable, "-m", "deploy.cli", "run", str(SHORT),
                          "--clock", "realtime", "--set", "run.duration_s=2", "--out", str(out), "--no-progress",
                          "--no-mcap", "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    # the run completes and judges itself: any verdict (0 met, 4 missed, 3 a collision). At normal priority
    # on a loaded host the short plan can be missed (a second copy of the suite beside it), and on one core
    # shared with the other worker's tests the formation collided (93 % of the instants missed): that is the
    # load, not the refusal, which this test is about
    assert res.returncode in (0, 3, 4), res.stdout[-2000:] + res.stderr[-2000:]
    assert (out / "summary.json").is_file()
    warn = [x for x in res.stderr.splitlines() if "real-time policy refused" in x]
    assert len(warn) == 1 and "CAP_SYS_NICE" in warn[0], res.stderr
    world = json.loads((out / "world.json").read_text())
    assert world["realtime"]["granted"] is False and "CAP_SYS_NICE" in world["realtime"]["why"]
    assert world["sim_s"] == pytest.approx(2.0)
    for k in range(3):
        log = (out / f"agent-{k}.log").read_text()
        assert log.count("real-time policy refused") == 1
        assert json.loads((out / f"agent-{k}.stats.json").read_text())["realtime"]["granted"] is False


def test_the_real_time_world_writes_truth_csv_off_the_tick_thread_in_order(tmp_path):
    from world.node import BackgroundFile
    f = BackgroundFile(open(tmp_path / "t.csv", "w", encoding="utf-8"))
    assert f._thread.is_alive() and f._thread is not __import__("threading").current_thread()
    for i in range(2000):
        f.write(f"{i}\n")
        if i == 1000:
            f.flush()
    f.close()
    assert (tmp_path / "t.csv").read_text().split() == [str(i) for i in range(2000)]
    assert not f._thread.is_alive()


# -- the soak's judgements --------------------------------------------------------------------------------
def _samples(rss_growth_kb: int = 0, fd_jump: bool = False, mcap_kink: bool = False) -> list[dict]:
    out = []
    for m in range(6):       # one a minute; the run's processes and the launcher (judged from minute 1: 102 MB)
        procs = {role: {"rss_kb": 100_000 + (rss_growth_kb * m if role == "agent-0" else 0),
                        "fds": 26 + (1 if fd_jump and role == "world" and m == 4 else 0)}
                 for role in ("launcher", "world", "agent-0")}
        sim = 40.0 * m
        size = int(300_000 * sim * (1.5 if mcap_kink and m >= 4 else 1.0))
        out.append({"wall_s": 60.0 * m, "sim_s": sim, "processes": procs, "bytes": {"run.mcap": size}})
    out.append({"wall_s": 360.0, "sim_s": 240.0, "processes": {"launcher": {"rss_kb": 500_000, "fds": 20}},
                "bytes": {"run.mcap": 72_000_000}})   # the end's sample: the run's processes gone (not judged)
    return out


def _summary(worst: float = 0.01, stale: int = 0) -> dict:
    seg = {"reached": True, "t_start": 0.0, "pair_error_final": worst, "dc_final": 2.0, "dc_desired": 2.0}
    return {"segments": [seg, dict(seg, t_start=8.0, pair_error_final=0.001)], "plan_tolerance_pct": 2.0,
            "sim_s": 240.0, "world": {"stale_commands": stale, "missed_no_command": 0}}


def test_soak_judges_growth_descriptors_linearity_segments_and_missed_instants():
    from deploy.bench.soak import judge
    ok = judge(_samples(), _summary(), "realtime", 5.0, 2.0, 0.5, 50.0, 3)
    assert all(v["ok"] for v in ok.values()), ok
    assert ok["mcap"]["bytes_per_sim_s"] == 300_000 and ok["missed_instants"]["instants"] == 3 * 12_000
    bad = judge(_samples(rss_growth_kb=2_000, fd_jump=True, mcap_kink=True), _summary(worst=0.03, stale=200),
                "realtime", 5.0, 2.0, 0.5, 50.0, 3)
    assert not any(v["ok"] for v in bad.values()), bad
    assert bad["rss"]["by_process"]["agent-0"]["growth_pct"] == 7.84 and bad["segments"]["missed"][0]["t_start"] == 0.0
    assert bad["fds"]["by_process"]["world"]["values"] == [26, 27]
    assert "missed_instants" not in judge(_samples(), _summary(), "lockstep", 5.0, 2.0, 0.5, 50.0, 3)
    short = judge(_samples()[:2], _summary(), "lockstep", 5.0, 2.0, 0.5, 50.0, 3)
    assert short["samples"]["ok"] is False and "too short" in short["samples"]["why"]
