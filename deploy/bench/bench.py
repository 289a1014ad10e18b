"""Per-tick cost of every stage, measured side by side in one process (``python -m deploy.bench.bench``).

Prints median and p90 wall time per call for: the world's ray cast and physics tick, the codec on a
360-ray scan and on a peer message, the agent's perception with its frame measurement, the shared
filter's tick (in order, and with one late tick replayed as in real time) and the control law, for
N = 3 (paper) and N = 10 (ring10), with σ = 1 cm range noise. The budget to compare against is the 20 ms tick at 50 Hz, shared by N + 1
processes on this machine's cores. Figures, not assertions: these machines are noisy.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.association import Perceiver, Track
from agent.core import AgentCore
from agent.fusion import FrameMeasurement
from agent.perception import LABEL_GATED, locate_robots
from deploy.bench.floor import measure
from deploy.params import agent_params, load_scenario_file
from deploy.run.engine import Engine, run_inprocess
from deploy.run.launcher import launch
from protocol.auth import KeyRing
from protocol.codec import Decoder, encode
from protocol.link import neighbours, relayed_origins
from protocol.messages import PeerObservation, RunControl, Scan
from world.node import CLOCK_EVERY, obstacle_from_scenario, sim_from_scenario


RESULTS_DIR = Path(__file__).resolve().parents[2] / "docs" / "performance"
"""Where the measured figures are kept (``--out``'s default): outside the packages, beside the docs."""


def _time(fn, n: int) -> tuple[float, float]:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1000.0)
    samples.sort()
    return statistics.median(samples), samples[int(0.9 * (len(samples) - 1))]


def _time_pair(fa, fb, n: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """``_time`` of two calls at once, alternating call by call (a ratio of the two is then measured under
    the same load)."""
    sa, sb = [], []
    for _ in range(n):
        for fn, samples in ((fa, sa), (fb, sb)):
            t0 = time.perf_counter_ns()
            fn()
            samples.append((time.perf_counter_ns() - t0) / 1000.0)
    out = []
    for samples in (sa, sb):
        samples.sort()
        out.append((statistics.median(samples), samples[int(0.9 * (len(samples) - 1))]))
    return out[0], out[1]


def core_config(sc, k: int):
    """Robot k's core configuration, through the firmware parameters the product hands its agents."""
    return agent_params(sc, k, "bench", "lockstep").core_config()


def _record_messages(sc, ticks: int):
    """Run the in-process loop for ``ticks`` ticks; every robot's outgoing message and speed per tick."""
    sim = sim_from_scenario(sc)
    N = sc.n_robots
    cores = [AgentCore(core_config(sc, k)) for k in range(N)]
    dt = 1.0 / sc.physics.tick_hz
    scans, msgs = [], []
    for tick in range(ticks):
        t_us = sim.t_us
        sc_t = [sim.scan(k) for k in range(N)]
        for c in cores:
            c.acknowledge(tick, tick - 1)
        out = [c.perceive(tick, t_us, *sc_t[k], sim.speed(k)) for k, c in enumerate(cores)]
        for k, c in enumerate(cores):
            for j in range(N):
                if j != k:
                    c.receive(j, tick, out[j])
            fe = c.estimate(tick)
            sim.set_force_body(k, *c.control(tick, t_us, t_us, fe.ok).force_body_n)
        scans.append((t_us, sc_t[0]))
        msgs.append(out)
        sim.step(dt)
    return sim, cores, scans, msgs


def bench(scenario: Path, n: int) -> list[tuple[str, str, float, float]]:
    """(key, label, median µs, p90 µs) per stage; keys are stable (``--json``)."""

    sc = load_scenario_file(scenario, ["sensor.range_noise_m=0.01", "sensor.speed_noise_m_s=0.01"])
    warm = 40
    sim, cores, scans, msgs = _record_messages(sc, warm + 2 * n + 2)
    rows = _world_rows(sc, sim, n)
    rows += _codec_rows(sc, scans[0], msgs[warm][1], n)
    rows += _perceive_rows(sc, scans, msgs, warm, n)
    rows += _filter_rows(sc, msgs, warm, n)
    return rows


def _world_rows(sc, sim, n: int) -> list[tuple[str, str, float, float]]:
    """The world's rows: the scan (all N robots cast together at a new physics state, per robot, sensor
    model included), pymunk's per-ray query where the world has it, and the physics tick."""
    N = sc.n_robots
    tick = 1.0 / sc.physics.tick_hz
    rows = []
    med, p90 = _time(sim.scan_all, n)
    rows.append(("scan_us", f"world: scan per robot, all {N} in one batch ({sc.sensor.rays} rays)", med / N, p90 / N))
    if hasattr(sim, "scan_pymunk"):
        rows.append(("scan_pymunk_us", f"world: scan 1 robot, pymunk per-ray query ({sc.sensor.rays} rays)",
                     *_time(lambda: sim.scan_pymunk(0), n)))
    rows.append(("physics_tick_us", f"world: physics tick ({sc.steps_per_tick} substeps, N={N})", *_time(lambda: sim.step(tick), n)))
    return rows


def _codec_rows(sc, first_scan, peer_msg, n: int) -> list[tuple[str, str, float, float]]:
    """The oracle's distances, the codec on the recorded run's first scan and on a peer message, and the
    peer message's tag and its check."""
    N = sc.n_robots
    rows = []
    t_us, (r, lab, a0, inc) = first_scan
    msg = Scan(0, 0, t_us, a0, inc, sc.sensor.max_range_m, r, lab)
    dec = Decoder(expect=Scan)
    obstacle = obstacle_from_scenario(sc)
    pts = np.random.default_rng(4).uniform(-15, 15, size=(1500 * (N + 1), 2))
    rows.append(("oracle_distances_us", f"oracle: distances of {len(pts)} points (30 s of truth)", *_time(lambda: obstacle.distances(pts), 3)))
    rows.append(("codec_scan_us", "codec: encode + decode a scan", *_time(lambda: dec.decode(encode(msg, "w", 0)), n)))
    pdec = Decoder(expect=PeerObservation)
    rows.append(("codec_peer_us", "codec: encode + decode a peer message",
                 *_time(lambda: pdec.decode(encode(peer_msg, "a", 0)), n)))
    keyring = KeyRing("agent/1", b"k" * 32, {"agent/1": b"k" * 32})
    env = encode(peer_msg, "agent/1", 0)
    tagged = keyring.sign(env)
    rows.append(("auth_sign_us", "auth: tag a peer message (HMAC-SHA256)", *_time(lambda: keyring.sign(env), n)))
    rows.append(("auth_verify_us", "auth: check a peer message's tag", *_time(lambda: keyring.verify(tagged, "agent/1"), n)))
    return rows


def _perceive_rows(sc, scans, msgs, warm: int, n: int) -> list[tuple[str, str, float, float]]:
    """The agent's perception: with the world's labels on the first scan, then without labels against with
    them on the scan after the warm-up (``_steady_perceiver``), and the wrong identities it gives there."""
    N = sc.n_robots
    rows = []
    t_us, (r, lab, a0, inc) = scans[0]
    core = AgentCore(core_config(sc, 0))
    rows.append(("agent_perceive_us", "agent: perception + frame measurement (perceive)",
                 *_time(lambda: core.perceive(0, t_us, r, lab, a0, inc, 1.0), n)))
    perceiver = _steady_perceiver(sc, scans, msgs, warm)
    t_w, (r_w, lab_w, a0_w, inc_w) = scans[warm]

    def unlabelled():
        run = perceiver.label(warm, t_w, r_w, a0_w, inc_w, tuple(range(N)))
        core.perceive(0, t_w, r_w, np.where(run >= -2, run, LABEL_GATED), a0_w, inc_w, 1.0)

    # side by side: the two alternate call by call, so that a change of load lands on both alike
    (u_med, u_p90), (l_med, l_p90) = _time_pair(unlabelled, lambda: core.perceive(0, t_w, r_w, lab_w, a0_w, inc_w, 1.0), n)
    rows.append(("agent_perceive_unlabelled_us", "agent: perception without labels (segment + identify + perceive)",
                 u_med, u_p90))
    rows.append(("agent_perceive_labelled_same_scan_us", "agent: perception with labels, the same scan", l_med, l_p90))
    rows.append(("agent_perceive_unlabelled_ratio", "agent: perception without labels / with (medians, interleaved)",
                 round(u_med / l_med, 3), round(u_med / l_med, 3)))
    got = perceiver.label(warm, t_w, r_w, a0_w, inc_w, tuple(range(N)))
    wrong = float(np.count_nonzero((got >= 0) & (lab_w >= 0) & (got != lab_w)))
    rows.append(("agent_unlabelled_wrong_ids", "agent: returns given a wrong robot id on that scan (count)", wrong, wrong))
    return rows


def _steady_perceiver(sc, scans, msgs, warm: int) -> Perceiver:
    """Robot 0's segmentation and identities (agent.association) in the steady state, for the scan without
    labels (the default): the tracks started from the recorded run's first scan (start-up, by the peers'
    messages, is timed by nothing here: it happens once) and followed over the warm-up scans, with the
    peers' messages heard as the firmware hears them (their reported places)."""
    N = sc.n_robots
    cfg = core_config(sc, 0)
    perceiver = Perceiver(0, N, cfg.radius_m, cfg.direction, cfg.range_noise_m)
    t0, (r0, lab0, a00, inc0) = scans[0]
    for j, c in locate_robots(r0, lab0, a00, inc0, cfg.radius_m).items():
        perceiver.tracks[j] = Track(np.asarray(c, dtype=float), np.zeros(2), t0)

    def hear(k: int) -> None:
        for j in range(1, N):
            m = msgs[k][j]
            perceiver.peer_position(j, scans[k][0], m.positions_tangent_m, m.valid, m.occluded)

    for k in range(1, warm):
        rk = scans[k][1]
        hear(k - 1)
        perceiver.label(k, scans[k][0], rk[0], rk[2], rk[3], tuple(range(N)))
    hear(warm - 1)
    return perceiver


def _filter_rows(sc, msgs, warm: int, n: int) -> list[tuple[str, str, float, float]]:
    """The shared filter's tick (the peers' messages in order, and one tick late as in real time), each on
    a core fed the warm-up ticks, then the control law on a core fed one more."""
    rows = []
    for key, label, late in (("agent_filter_tick_us", "agent: shared filter, 1 tick (N frames + N speeds)", False),
                             ("agent_filter_tick_replay_us",
                              "agent: shared filter, 1 tick + replay of 1 late tick (real time)", True)):
        c = _fresh_core(sc, msgs, warm)
        ks = iter(range(warm, warm + 2 * n + 2))

        def step():
            k = next(ks)
            _feed(c, msgs, k, late)
            return c.estimate(k)

        rows.append((key, label, *_time(step, n)))
    c = _fresh_core(sc, msgs, warm + 1)
    c.axes_body = np.eye(2)     # (set by perceive in the product)
    fe = c.fused
    if fe is not None and fe.state is not None:
        rows.append(("agent_control_us", "agent: control law (19), all N forces, + prediction", *_time(lambda: c.control(warm, 0, 0, True), n)))
    return rows


def _fresh_core(sc, msgs, upto: int) -> AgentCore:
    """Robot 0's core fed the recorded ticks before ``upto`` (in order), each estimated and controlled."""
    c = AgentCore(core_config(sc, 0))
    for k in range(upto):
        _feed(c, msgs, k, late=False)
        c.estimate(k)
        c.control(k, 0, 0, True)
    return c


def _feed(c, msgs, k, late):
    """Tick k's messages of every robot; with ``late`` the peers' arrive one tick late."""
    own = msgs[k][0]
    N = len(msgs[k])
    for j in range(1, N):
        if late:
            if k >= 1:
                c.receive(j, k - 1, msgs[k - 1][j])
        else:
            c.receive(j, k, msgs[k][j])
    _file_own(c, k, own, N)


def _file_own(c, k, own, N):
    """This robot's own message, as perceive files it."""
    if own.valid:
        c.filter.add_frame(FrameMeasurement(0, k, np.asarray(own.positions_tangent_m).reshape(N, 2),
                                            own.curvature_tangent_1_m, np.asarray(own.var_centre_m2),
                                            own.var_normal_rad2, own.var_distance_m2, own.var_curvature_1_m2))
    c.filter.add_speed(k, 0, own.speed_m_s)


def _cpu_s() -> float:
    """User + system CPU of this process and of its ended, waited-for children (the run's processes), s."""
    return sum(getattr(resource.getrusage(who), f) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
               for f in ("ru_utime", "ru_stime"))


def ab_runs(scenario: Path, pairs: int, option: str, labels: tuple[str, str]) -> list[tuple[str, float, float]]:
    """The lockstep run with the launcher option ``option`` on and off, interleaved ABBA (side by side in
    one session: the machine's load drifts): (label, wall s, CPU s of every process of the run) per run,
    ``labels`` = (on, off). The CPU figure is the firmer one on a loaded machine."""
    sc = load_scenario_file(scenario)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(pairs):
            # ABBA order (on, off, off, on, ...): a linear drift of the machine cancels out
            for on in ((True, False) if i % 2 == 0 else (False, True)):
                cpu0 = _cpu_s()
                res = launch(sc, Path(tmp) / f"run{i}-{on}", progress=False, **{option: on})
                cpu = _cpu_s() - cpu0
                summary = json.loads((res.run_dir / "summary.json").read_text())
                out.append((labels[0] if on else labels[1], float(summary["wall_s"]), cpu))
    return out


def auth_runs(scenario: Path, pairs: int) -> list[tuple[str, float, float]]:
    """With and without message authentication (``ab_runs``)."""
    return ab_runs(scenario, pairs, "auth", ("auth", "no auth"))


def mcap_runs(scenario: Path, pairs: int) -> list[tuple[str, float, float]]:
    """With and without the run.mcap recording (``ab_runs``)."""
    return ab_runs(scenario, pairs, "record", ("mcap", "no mcap"))


SCALING = (("paper", 3), ("hexagon6", 6), ("ring10", 10), ("ring20", 20))
"""The scenarios of the lockstep and real-time runs, by N (docs/performance/index.md, "Cost per stage")."""


def _scenario(name: str, overrides: list[str] = ()):
    return load_scenario_file(Path(__file__).resolve().parents[1] / "scenarios" / f"{name}.toml", list(overrides))


def _short(name: str, sim_s: float) -> list[str]:
    """Overrides that shorten a scenario to ``sim_s`` simulated seconds, unless its plan needs longer (the
    paper plan's last segment starts at 26 s: it always runs in full)."""
    sc = _scenario(name)
    return [f"run.duration_s={sim_s}"] if sim_s > max(p.t_start_s for p in sc.plan) else []


def _one_run(name: str, overrides: list[str], tmp: Path, record: bool) -> tuple[object, dict, dict, list[dict]]:
    """One launcher run (no figures): its scenario, summary, world.json and the agents' loop statistics."""
    sc = _scenario(name, overrides)
    res = launch(sc, tmp / name, progress=False, record=record, figures=False)
    world = json.loads((res.run_dir / "world.json").read_text())
    summary = json.loads((res.run_dir / "summary.json").read_text())
    stats = [json.loads(p.read_text()) for p in sorted(res.run_dir.glob("agent-*.stats.json"))]
    return sc, summary, world, stats


def lockstep_runs(short_s: float) -> dict:
    """Lockstep speed: the paper run as the README's first command runs it (30 s, recording run.mcap), then every scenario
    of ``SCALING`` for ``short_s`` simulated seconds without recording, for the cost per tick by N."""
    out: dict = {"sim_s_per_wall_s": {}, "wall_ms_per_tick_by_n": {}}
    with tempfile.TemporaryDirectory() as tmp:
        _, _, world, _ = _one_run("paper", [], Path(tmp) / "full", record=True)
        out["paper_full_run"] = {"sim_s": world["sim_s"], "wall_s": round(world["wall_s"], 2),
                                 "sim_s_per_wall_s": round(world["sim_s"] / world["wall_s"], 2)}
        for name, n in SCALING:
            sc, _, world, _ = _one_run(name, _short(name, short_s), Path(tmp), record=False)
            ticks = world["sim_s"] * sc.physics.tick_hz
            out["sim_s_per_wall_s"][name] = round(world["sim_s"] / world["wall_s"], 3)
            out["wall_ms_per_tick_by_n"][str(n)] = round(1e3 * world["wall_s"] / ticks, 2)
    return out


def plot_scaling(lockstep: dict, path: Path) -> Path:
    """The performance page's scaling figure: lockstep wall time per tick against N, with the linear and quadratic
    trends through N = 3 for reference."""
    # matplotlib only for the figure (its import costs a bench run's start a second)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend's choice
    by_n = sorted((int(n), ms) for n, ms in lockstep["wall_ms_per_tick_by_n"].items())
    ns = np.array([n for n, _ in by_n], dtype=float)
    ms = np.array([m for _, m in by_n])
    fig, ax = plt.subplots(figsize=(5.0, 3.4), dpi=120)
    ax.plot(ns, ms, "o-", label="lockstep, measured")
    ax.plot(ns, ms[0] * ns / ns[0], ":", label="linear in N (from N = 3)")
    ax.plot(ns, ms[0] * (ns / ns[0]) ** 2, "--", label="quadratic in N (from N = 3)")
    ax.set_xlabel("robots N (one agent process each)")
    ax.set_ylabel("wall time per tick (ms)")
    ax.set_xticks(ns)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Cost of a lockstep tick on 2 cores", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def start_load(k: int) -> list:
    """K busy processes at normal priority (a loaded host: one per core for K = cores), each a pure
    Python busy loop; end them with ``stop_load``."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
            for _ in range(k)]


def stop_load(procs: list) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def realtime_figures(sc, summary: dict, world: dict, stats: list[dict]) -> dict:
    """One real-time run's figures: missed actuation instants (stale commands and instants with no fresh
    command, of all N × ticks), the command latency, the agents' p99 period jitter and overruns, the
    policy granted, and every reached segment's finals (pair and d_c errors, fractions)."""
    instants = sc.n_robots * round(world["sim_s"] * sc.physics.tick_hz)
    missed = world["stale_commands"] + world.get("missed_no_command", 0)
    segs = [s for s in summary.get("segments") or [] if s.get("reached")]
    finals = [{"t_end": s["t_end"], "pair": round(s["pair_error_final"], 4),
               "dc": round(abs(s["dc_final"] / s["dc_desired"] - 1), 4)} for s in segs]
    jit = [s["period_jitter_ms_p99"] for s in stats if s.get("period_jitter_ms_p99") is not None]
    rt = world.get("realtime") or {}
    return {"n": sc.n_robots, "tick_hz": sc.physics.tick_hz, "instants": instants,
            "policy": "SCHED_FIFO" if rt.get("granted") else f"normal ({rt.get('why')})",
            "stale_pct": round(100.0 * world["stale_commands"] / max(instants, 1), 3),
            "missed_pct": round(100.0 * missed / max(instants, 1), 3),
            "late_ticks": world["late_ticks"], "slipped_ticks": world.get("slipped_ticks", 0),
            "watchdog_zeroed": world["watchdog_zeroed"],
            "command_latency_ms": world.get("command_latency_ms"),
            "period_jitter_ms_p99": round(max(jit), 2) if jit else None,
            "tick_overruns": sum(s["counters"].get("tick_overruns", 0) for s in stats),
            "ticks_skipped": sum(s["counters"].get("ticks_skipped", 0) for s in stats),
            "finals": finals,
            "worst_final": max((max(f["pair"], f["dc"]) for f in finals), default=None),
            "pair_error_final": finals[-1]["pair"] if finals else None,
            "dc_error_final": finals[-1]["dc"] if finals else None,
            "collisions": summary.get("collisions"), "min_robot_robot_m": summary.get("min_robot_robot"),
            "min_robot_boundary_m": summary.get("min_robot_boundary"), "plan_met": summary.get("plan_met")}


def realtime_runs(names: list[str], duration_s: float, load: int = 0, overrides: list[str] = ()) -> dict:
    """Real time: ``realtime_figures`` per scenario (``duration_s`` simulated seconds, no recording), with
    ``load`` busy processes beside each run (``start_load``) and the load average before it."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            busy = start_load(load)
            try:
                la = os.getloadavg()[0]
                sc, summary, world, stats = _one_run(name, ["run.clock=realtime", *_short(name, duration_s),
                                                            *overrides], Path(tmp), record=False)
            finally:
                stop_load(busy)
            out[name] = {"load": load, "loadavg_1min_before": round(la, 2), **realtime_figures(sc, summary, world, stats)}
    return out


RT_NOISE = ("sensor.range_noise_m=0.01", "sensor.speed_noise_m_s=0.01")
"""The acceptance runs' sensors (issue 19): σ = 1 cm on ranges and 1 cm/s on speeds."""


def realtime_matrix(name: str, load: int, pairs: int = 1, overrides: list[str] = RT_NOISE) -> list[dict]:
    """The real-time run of ``name`` (its whole plan for the paper), quiet and with ``load`` busy processes,
    with and without the real-time policy (``physics.rt_priority`` / ``agent.rt_priority`` = 0), all in one
    session and interleaved (ABBA over the four cases, ``pairs`` times: the machine's own load drifts);
    one row of ``realtime_figures`` per run, with the case and the load average before it."""
    cases = [(k, pol) for k in (0, load) for pol in (True, False)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(pairs):
            for j, (k, pol) in enumerate(cases if i % 2 == 0 else cases[::-1]):
                off = [] if pol else ["physics.rt_priority=0", "agent.rt_priority=0"]
                busy = start_load(k)
                try:
                    la = os.getloadavg()[0]
                    sc, summary, world, stats = _one_run(name, ["run.clock=realtime", *overrides, *off],
                                                         Path(tmp) / f"{i}-{j}", record=False)
                finally:
                    stop_load(busy)
                rows.append({"case": f"{'loaded' if k else 'quiet'} ({k} busy), policy {'on' if pol else 'off'}",
                             "load": k, "policy_on": pol, "loadavg_1min_before": round(la, 2),
                             **realtime_figures(sc, summary, world, stats)})
    return rows


def format_matrix_row(r: dict) -> str:
    lat = r["command_latency_ms"] or {}
    return (f"  {r['case']:34s} loadavg {r['loadavg_1min_before']:5.2f}  missed {r['missed_pct']:6.2f} % "
            f"(stale {r['stale_pct']:.2f} %)  latency p99 {lat.get('p99', float('nan')):5.1f} ms  jitter p99 "
            f"{r['period_jitter_ms_p99'] or float('nan'):5.1f} ms  overruns {r['tick_overruns']:4d}  skipped "
            f"{r['ticks_skipped']:4d}  worst final {100 * (r['worst_final'] or float('nan')):6.2f} %  collisions "
            f"{r['collisions']}  [{r['policy']}]")


ENGINE_CASES = (("paper", 0.0), ("ring20", 4.0))
"""``--engines``: the paper run in full, ring20 for 4 s (simulated), on both engines."""


def _timed_run(engine: str, sc, run_dir: Path) -> dict:
    """One lockstep run (no recording, no figures) on ``engine``: whole-run and loop wall time, CPU."""
    run = run_inprocess if engine == "inprocess" else launch
    cpu0, t0 = _cpu_s(), time.monotonic()
    run(sc, run_dir, progress=False, record=False, figures=False)
    wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
    world = json.loads((run_dir / "world.json").read_text())
    return {"run_wall_s": round(wall, 2), "loop_wall_s": round(world["wall_s"], 2), "cpu_s": round(cpu, 2),
            "sim_s": world["sim_s"], "sim_s_per_wall_s": round(world["sim_s"] / world["wall_s"], 2)}


def engine_runs(cases=ENGINE_CASES) -> dict:
    """Each case on the multi-process and the in-process engine, one after the other in this invocation:
    per engine its figures (``_timed_run``), then the speed ratios (processes / in process) of the tick
    loop (the world's wall time from start to end: what a study waits for per run, less the start-up)
    and of the whole run (start-up, loop, summary), and whether the two truth.csv are byte-identical."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, sim_s in cases:
            sc = _scenario(name, _short(name, sim_s) if sim_s else [])
            d = {engine: _timed_run(engine, sc, Path(tmp) / f"{name}-{engine}") for engine in ("processes", "inprocess")}
            p, i = d["processes"], d["inprocess"]
            d["speedup_loop"] = round(p["loop_wall_s"] / i["loop_wall_s"], 1)
            d["speedup_run"] = round(p["run_wall_s"] / i["run_wall_s"], 1)
            d["truth_identical"] = ((Path(tmp) / f"{name}-processes" / "truth.csv").read_bytes()
                                    == (Path(tmp) / f"{name}-inprocess" / "truth.csv").read_bytes())
            out[name] = d
    return out


PROFILE_CASES = (("paper", 3), ("ring10", 10), ("ring20", 20))
PER_ROBOT_CASES = ("ring10", "ring20")
PER_ROBOT_WARM_TICKS = 40       # past the filter's start and the first forces
PER_ROBOT_BLOCK_TICKS = 10


def _cpu_timed(fn, spent: list):
    def run(*a, **kw):
        t0 = time.thread_time_ns()
        try:
            return fn(*a, **kw)
        finally:
            spent[0] += time.thread_time_ns() - t0
    return run


def per_robot_cpu(rounds: int, cases=PER_ROBOT_CASES) -> dict:
    """Agent tick CPU per robot, side by side: one in-process engine per case, warmed up, then stepped in
    alternating blocks of PER_ROBOT_BLOCK_TICKS ticks (``rounds`` blocks each), so that the host's load
    falls on both alike. Per case: the median over blocks of the firmwares' CPU per tick divided by N
    (the firmwares' tick calls on the thread's CPU clock, with the handling of the messages they send:
    the world's sensing and physics excluded), and the whole process's CPU per robot-tick beside it;
    then the ratios of the last case to the first."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        engines = {}
        for name in cases:
            sc = _scenario(name)
            eng = Engine(sc, Path(tmp) / name, auth=True)
            spent = [0]
            for a in eng.agents.values():      # the firmwares' three tick calls, on the thread's CPU clock
                for attr in ("tick_begin", "tick_share", "tick_act"):
                    setattr(a.fw, attr, _cpu_timed(getattr(a.fw, attr), spent))
            eng._control.put(RunControl("start", 0))
            eng.world.begin()
            for k in range(PER_ROBOT_WARM_TICKS):
                eng.step(k)
            engines[name] = [eng, PER_ROBOT_WARM_TICKS, len(sc.robots.positions_m), [], [], spent]
        for _ in range(rounds):
            for name, e in engines.items():
                eng, k0, n, blocks, totals, spent = e
                a0, c0 = spent[0], time.process_time_ns()
                for k in range(k0, k0 + PER_ROBOT_BLOCK_TICKS):
                    eng.step(k)
                e[1] = k0 + PER_ROBOT_BLOCK_TICKS
                totals.append((time.process_time_ns() - c0) / PER_ROBOT_BLOCK_TICKS / n / 1e3)
                blocks.append((spent[0] - a0) / PER_ROBOT_BLOCK_TICKS / n / 1e3)
        for name, (_, _, n, blocks, totals, _) in engines.items():
            out[name] = {"n": n, "agent_us_per_robot_tick": round(statistics.median(blocks), 1),
                         "process_cpu_us_per_robot_tick": round(statistics.median(totals), 1), "blocks": rounds}
    first, last = out[cases[0]], out[cases[-1]]
    out["ratio_agent"] = round(last["agent_us_per_robot_tick"] / first["agent_us_per_robot_tick"], 2)
    out["ratio_process_cpu"] = round(last["process_cpu_us_per_robot_tick"] / first["process_cpu_us_per_robot_tick"], 2)
    return out


def engine_profile(name: str, sim_s: float, auth: bool = True) -> dict:
    """Where an in-process lockstep tick's time goes (wall µs per tick by stage, all robots together; the
    process's CPU time per tick beside it, the firmer figure on a shared machine): the world's
    sensing (ray casts, noise, faults) and physics; the firmwares' tasks (perception, estimator, control,
    telemetry: their own work) and the rest of their step (formation bookkeeping, peer task, supervisor,
    actuation); the messages (encode, tag, and every receiver's tag check, decode and handler) by kind."""
    sc = _scenario(name)
    n_ticks = min(sc.n_ticks, int(round(sim_s * sc.physics.tick_hz)))
    with tempfile.TemporaryDirectory() as tmp:
        eng = Engine(sc, Path(tmp), auth=auth)
        scan_ns = [0]
        scan_all = eng.world.sim.scan_all

        def timed_scan_all():
            t0 = time.perf_counter_ns()
            r = scan_all()
            scan_ns[0] += time.perf_counter_ns() - t0
            return r

        eng.world.sim.scan_all = timed_scan_all
        tasks: dict[str, int] = {}

        def timed(name, fn):
            def run(now_us):
                t0 = time.perf_counter_ns()
                fn(now_us)
                tasks[name] = tasks.get(name, 0) + time.perf_counter_ns() - t0
            return run

        for a in eng.agents.values():
            for e in a.fw.sched.entries:
                e.fn = timed(e.spec.name, e.fn)
        eng._control.put(RunControl("start", 0))
        eng.world.begin()
        t0, c0 = time.perf_counter_ns(), time.process_time_ns()
        for k in range(n_ticks):
            eng.step(k)
        wall, cpu = time.perf_counter_ns() - t0, time.process_time_ns() - c0
        ticks = max(eng.ticks_run, 1)
        msg = dict(eng.net.put_ns)
        stage, world_msgs = eng.stage_ns, sum(msg.get(k, 0) for k in ("scan", "speed", "truth", "clock"))
        us = {"world_sense_us": stage["world_out"] - world_msgs - scan_ns[0], "world_scan_us": scan_ns[0],
              "world_physics_us": stage["world_in"],
              "agent_perceive_us": tasks.get("sensor", 0), "agent_estimator_us": tasks.get("estimator", 0),
              "agent_control_us": tasks.get("control", 0),
              "agent_telemetry_us": tasks.get("telemetry", 0) - msg.get("telemetry", 0),
              "msg_world_us": world_msgs, "msg_peer_us": msg.get("peer", 0), "msg_cmd_us": msg.get("cmd", 0),
              "msg_telemetry_us": msg.get("telemetry", 0)}
        agents_total = stage["agents_begin"] + stage["agents_share"] + stage["agents_act"]
        us["agent_other_us"] = agents_total - sum(us[k] for k in ("agent_perceive_us", "agent_estimator_us",
                                                                    "agent_control_us", "agent_telemetry_us",
                                                                    "msg_peer_us", "msg_cmd_us", "msg_telemetry_us"))
        eng.close()
    out = {k: round(v / ticks / 1000, 1) for k, v in us.items()}
    out["tick_wall_us"] = round(wall / ticks / 1000, 1)
    out["tick_cpu_us"] = round(cpu / ticks / 1000, 1)
    out["n"] = sc.n_robots
    out["ticks"] = ticks
    out["sim_s_per_wall_s"] = round(ticks / sc.physics.tick_hz / (wall / 1e9), 2)
    return out


def messages_per_tick(sc) -> dict:
    """Zenoh deliveries per tick by design, without the recorder: the world's N sensor messages (a scan
    carrying the tick's speed, or the speed alone) and its clock every ``CLOCK_EVERY`` ticks (to N agents
    and the launcher); each agent's peer message to its direct neighbours (N − 1 under ``link.topology =
    "all"``, 2K under ``"ring:K"``) every tick_hz/peer_hz ticks, its command, its telemetry every
    tick_hz/telemetry_hz ticks (to the launcher). Recording adds one delivery of every message (and of the
    ground truth, published every tick but sent only when someone listens). ``peer``: the peer deliveries
    alone; ``relayed_per_message``: how many relayed envelopes a peer message carries at most (ring:K)."""
    n = sc.n_robots
    tel = sc.physics.tick_hz / sc.agent.telemetry_hz
    world = n + (n + 1) / CLOCK_EVERY
    topo = sc.link.topology
    peer = sum(len(neighbours(k, n, topo)) for k in range(n)) * sc.agent.peer_hz / sc.physics.tick_hz
    agents = peer + n + n / tel
    return {"world": round(world, 2), "agents": round(agents, 2), "total": round(world + agents, 2),
            "peer": round(peer, 2), "topology": topo,
            "relayed_per_message": max(len(relayed_origins(k, n, topo)) for k in range(n))}


def _parser() -> argparse.ArgumentParser:
    """``shoreline bench``'s flags (``main``)."""
    ap = argparse.ArgumentParser(prog="shoreline bench", description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1] / "scenarios"
    ap.add_argument("scenarios", nargs="*", type=Path, default=[root / "paper.toml", root / "ring10.toml"])
    ap.add_argument("-n", type=int, default=200, help="calls per stage")
    ap.add_argument("--json", action="store_true", help="print one JSON object (stable keys, µs) instead of tables")
    ap.add_argument("--auth-runs", type=int, default=0, metavar="PAIRS",
                    help="also run the first scenario in lockstep PAIRS times with and without authentication")
    ap.add_argument("--mcap-runs", type=int, default=0, metavar="PAIRS",
                    help="also run the first scenario in lockstep PAIRS times with and without recording run.mcap")
    ap.add_argument("--no-stages", action="store_true", help="skip the per-stage timings (only the run pairs)")
    ap.add_argument("--lockstep", type=float, default=0.0, metavar="SIM_S",
                    help="also time lockstep runs: the paper run in full, and paper/hexagon6/ring10/ring20 for SIM_S "
                         "simulated seconds each (cost per tick by N)")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR, metavar="DIR",
                    help="where --save and a relative --plot write (default: the source tree's docs/performance/)")
    ap.add_argument("--save", default=None, metavar="NAME.json",
                    help="also write the JSON result to DIR/NAME.json (--out)")
    ap.add_argument("--plot", type=Path, default=None, metavar="PNG",
                    help="with --lockstep: draw the cost per tick against N (the performance page's figure) to PNG")
    ap.add_argument("--floor", action="store_true",
                    help="also measure the lockstep protocol's floor (deploy/bench/floor.py: messages only) "
                         "for N = 3 and 10")
    ap.add_argument("--realtime", type=float, default=0.0, metavar="SIM_S",
                    help="also run paper, ring10 and ring20 in real time for SIM_S seconds each: miss rates, jitter")
    ap.add_argument("--load", type=int, default=0, metavar="K",
                    help="with --realtime or --rt-matrix: K busy processes at normal priority beside each run")
    ap.add_argument("--rt-matrix", type=int, default=0, metavar="PAIRS",
                    help="the paper's whole plan in real time (sigma 1 cm, 1 cm/s), quiet and with --load K busy "
                         "processes (default 2), with and without the real-time policy, interleaved PAIRS times in "
                         "one session: missed instants, latency and jitter p99, every final")
    ap.add_argument("--engines", action="store_true",
                    help="also run the paper (30 s) and ring20 (4 s) in lockstep on both engines, multi-process and "
                         "in process, side by side: wall times and the speed ratio")
    ap.add_argument("--per-robot", type=int, default=0, metavar="BLOCKS",
                    help="also measure the agent tick CPU per robot at N = 10 and 20 (ring10, ring20 in process), "
                         "stepped in alternating blocks of ticks, BLOCKS each: medians and the 20/10 ratio")
    ap.add_argument("--engine-profile", type=float, default=0.0, metavar="SIM_S",
                    help="also profile an in-process tick (paper, ring10, ring20: N = 3, 10, 20; their first SIM_S "
                         "simulated seconds each): µs per tick by stage")
    return ap


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The flags, with the combinations that make no sense refused (a one-line error, exit 2)."""
    ap = _parser()
    args = ap.parse_args(argv)
    if args.plot is not None and not args.lockstep:
        ap.error("--plot: needs --lockstep SIM_S (the runs it draws)")
    if args.load < 0 or args.rt_matrix < 0:
        ap.error("--load and --rt-matrix: must be >= 0")
    if args.load and not (args.realtime or args.rt_matrix):
        ap.error("--load: needs --realtime SIM_S or --rt-matrix PAIRS (the runs it loads)")
    return args


def _add_stages(args, out: dict) -> None:
    """``bench`` per scenario into ``out["scenarios"]``, with pymunk's speed-up and the message count."""
    for path in ([] if args.no_stages else args.scenarios):
        rows = bench(path, args.n)
        d = {key: round(med, 2) for key, _, med, _ in rows}
        if "scan_pymunk_us" in d and d.get("scan_us"):
            d["scan_speedup_vs_pymunk"] = round(d["scan_pymunk_us"] / d["scan_us"], 1)
        d["messages_per_tick"] = messages_per_tick(load_scenario_file(path))
        out["scenarios"][path.stem] = d
        if not args.json:
            print(f"\n{path.name}  (median / p90 µs per call; tick budget 20000 µs)")
            for _, name, med, p90 in rows:
                print(f"  {name:62s} {med:9.1f} {p90:9.1f}")
            if "scan_speedup_vs_pymunk" in d:
                print(f"  scan speed-up against pymunk's per-ray query: {d['scan_speedup_vs_pymunk']}x")
            print(f"  messages per tick: {d['messages_per_tick']}")


def _add_run_pairs(args, out: dict) -> None:
    """``--auth-runs`` and ``--mcap-runs``: each option's runs on and off, their wall and CPU costs."""
    for pairs, fn, key, (on, off), what in (
            (args.auth_runs, auth_runs, "auth_lockstep_wall_s", ("auth", "no auth"), "authentication"),
            (args.mcap_runs, mcap_runs, "mcap_lockstep_wall_s", ("mcap", "no mcap"), "recording run.mcap")):
        if not pairs:
            continue
        runs = fn(args.scenarios[0], pairs)
        a = [w for lab, w, _ in runs if lab == on]
        b = [w for lab, w, _ in runs if lab == off]
        ca = [c for lab, _, c in runs if lab == on]
        cb = [c for lab, _, c in runs if lab == off]
        out[key] = {on.replace(" ", "_"): a, off.replace(" ", "_"): b, "cost_pct": round(100 * (sum(a) / sum(b) - 1), 1),
                    "cpu_s": {on.replace(" ", "_"): ca, off.replace(" ", "_"): cb},
                    "cpu_cost_pct": round(100 * (sum(ca) / sum(cb) - 1), 1)}
        if not args.json:
            for label, wall, cpu in runs:
                print(f"  lockstep {args.scenarios[0].name}, {label:8s} wall {wall:7.2f} s  CPU {cpu:7.2f} s")
            print(f"  {what} cost: {out[key]['cost_pct']:+.1f} % of the lockstep wall time, "
                  f"{out[key]['cpu_cost_pct']:+.1f} % of the run's CPU time")


def _add_floor(args, out: dict) -> None:
    """``--floor``: the protocol's floor for N = 3 and 10."""
    out["protocol_floor"] = {str(n): measure(n, 600 if n <= 3 else 300) for n in (3, 10)}
    if not args.json:
        for n, d in out["protocol_floor"].items():
            print(f"  protocol floor, N = {n}: {d['ticks_per_s']} ticks/s ({d['sim_s_per_wall_s_at_50hz']}x real "
                  f"time at 50 Hz), CPU per tick µs {d['cpu_us_per_tick']}")


def _add_lockstep(args, out: dict) -> None:
    """``--lockstep`` (and ``--plot``): the lockstep runs' speed by N."""
    out["lockstep"] = lockstep_runs(args.lockstep)
    if args.plot is not None:
        plot_scaling(out["lockstep"], args.out / args.plot)
    if not args.json:
        print(f"  lockstep: {json.dumps(out['lockstep'])}")


def _add_realtime(args, out: dict) -> None:
    """``--realtime``: paper, ring10 and ring20 in real time."""
    out["realtime"] = realtime_runs(["paper", "ring10", "ring20"], args.realtime, load=args.load)
    if not args.json:
        for name, d in out["realtime"].items():
            print(f"  real time {name}: {json.dumps(d)}")


def _add_rt_matrix(args, out: dict) -> None:
    """``--rt-matrix``: the paper in real time, quiet and loaded, policy on and off."""
    out["rt_matrix"] = realtime_matrix("paper", args.load or 2, args.rt_matrix)
    if not args.json:
        print("  real time, paper (whole plan, sigma 1 cm / 1 cm/s): quiet vs loaded, policy on vs off")
        for r in out["rt_matrix"]:
            print(format_matrix_row(r))


def _add_engines(args, out: dict) -> None:
    """``--engines``: both engines side by side."""
    out["engines"] = engine_runs()
    if not args.json:
        for name, d in out["engines"].items():
            for engine in ("processes", "inprocess"):
                e = d[engine]
                print(f"  {name:7s} {engine:10s} run {e['run_wall_s']:7.2f} s wall, loop {e['loop_wall_s']:7.2f} s "
                      f"({e['sim_s_per_wall_s']:.2f}x real time), CPU {e['cpu_s']:.2f} s")
            print(f"  {name:7s} in process {d['speedup_loop']}x faster (loop), {d['speedup_run']}x (whole run); "
                  f"truth.csv {'byte-identical' if d['truth_identical'] else 'DIFFERS'}")


def _add_engine_profile(args, out: dict) -> None:
    """``--engine-profile``: an in-process tick's time by stage, one column per N."""
    out["engine_profile"] = {str(n): engine_profile(name, args.engine_profile) for name, n in PROFILE_CASES}
    if not args.json:
        rows = [k for k in next(iter(out["engine_profile"].values())) if k.endswith("_us")]
        print("  in-process tick, wall µs per tick by stage:" + "  ".join(f"N={n:>6s}" for n in out["engine_profile"]))
        for k in rows:
            print(f"  {k:42s}" + "  ".join(f"{d[k]:8.0f}" for d in out["engine_profile"].values()))


def _add_per_robot(args, out: dict) -> None:
    """``--per-robot``: the agent tick CPU per robot at N = 10 and 20, and its growth."""
    out["per_robot"] = d = per_robot_cpu(args.per_robot)
    if not args.json:
        for name in PER_ROBOT_CASES:
            r = d[name]
            print(f"  {name:7s} N={r['n']:<3d} agent tick per robot {r['agent_us_per_robot_tick']:8.1f} µs "
                  f"(process CPU per robot-tick {r['process_cpu_us_per_robot_tick']:8.1f} µs, median of "
                  f"{r['blocks']} blocks)")
        print(f"  per-robot growth N=10 -> 20: agent {d['ratio_agent']}x, process CPU {d['ratio_process_cpu']}x "
              f"(bar 1.5x)")


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    out: dict = {"unit": "microseconds per call (median)", "scenarios": {}}
    _add_stages(args, out)
    _add_run_pairs(args, out)
    if args.floor:
        _add_floor(args, out)
    if args.lockstep:
        _add_lockstep(args, out)
    if args.realtime:
        _add_realtime(args, out)
    if args.rt_matrix:
        _add_rt_matrix(args, out)
    if args.engines:
        _add_engines(args, out)
    if args.engine_profile:
        _add_engine_profile(args, out)
    if args.per_robot:
        _add_per_robot(args, out)
    if args.json:
        print(json.dumps(out, indent=2))
    if args.save is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / args.save).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
