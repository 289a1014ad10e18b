"""The world-emulator process: pymunk physics, sensors, actuation, the clock and the ground-truth record.

Per tick k (period 1/physics.tick_hz):
  1. every ``ticks_per_scan`` ticks publish each robot's Scan (its body frame), then every tick its Speed
     (speed only, and the tick of the newest scan so the agent can pair them);
  2. write the ground-truth row of tick k to ``truth.csv`` (lab frame; never published to agents —
     GroundTruth goes on ``Keys.truth``, which no agent subscribes to);
  3. lockstep: wait until every *live* agent has answered tick k with its ForceCommand;
     real time: at the tick's actuation instant (t_k + REALTIME_ACTUATION_PHASE / tick_hz) take the
     newest command of each robot (see "Stale commands" below);
  4. hold the forces (zero-order hold) and advance the physics by one tick of fixed substeps.

Stale commands (real time). The motor driver holds the newest command by tick (an older one arriving
after a newer is ignored). At instant k, for each robot:
  - its command of tick k: applied (fresh);
  - a command of an earlier tick j < k (tick k's missed its instant): still held and applied — it is the
    newest the driver has — and counted (``stale_commands``, ``stale_by_robot``); the next Speed reports
    ``applied_cmd_tick = j``, so the agent predicts with the force that really acted;
  - no command for ``physics.command_timeout_s`` of wall time: the watchdog hands the robot to the
    failsafe (brake or coast), logged once per episode (``watchdog_zeroed``, a ``watchdog_zero`` event),
    ``applied_cmd_tick = -1``; every such instant counts in ``missed_no_command``.
A late command is never applied "in between": forces switch only at actuation instants.

Overruns (real time). A tick that starts more than one period late (the world stalled) is counted in
``late_ticks`` and the schedule *slips* by the lateness (``slipped_ticks``, ``slipped_ms``): simulated
time stands still while the emulator could not run, instead of replaying the lost physics and
publishing its sensor readings in a burst. Lateness within a tick is caught up within that tick.
Real-time scheduling (SCHED_FIFO above the agents, memory locked, the garbage collector paced after the
actuation instant) is ``protocol.rtsched``'s; ``physics.rt_priority`` = 0 turns it off.

Lockstep runs are a pure function of scenario and seed: the world waits for agents, agents wait for the
world and for each other's previous-tick messages, nothing depends on wall time.
"""
from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from protocol.auth import Senders
from protocol.bus import Bus
from protocol.codec import Decoded
from protocol.keys import Keys
from protocol.messages import (REALTIME_ACTUATION_PHASE, Clock, FaultRequest, ForceCommand, GroundTruth, RunControl,
                               Scan, Speed)
from protocol.rtsched import GcPacer, Histogram, RtState, enter_realtime, thread_policies, tune_session_threads
from protocol.scenario import LASTING_FAULTS, SENSOR_FAULTS, Scenario
from protocol.schema import ClockMode
from protocol.signals import on_stop_signals
from world.geometry import Obstacle
from world.sim import WorldSim

log = logging.getLogger("shoreline.world")

LOCKSTEP_COMMAND_DEADLINE_S = 10.0
FAULT_EFFECT_DEADLINE_S = 30.0   # lockstep: how long the world waits for a process fault to take effect
RESTART_DEADLINE_S = 90.0       # ... and for a restarted agent to be ready
START_VIEW_S = 2.0              # at the start: how long to wait for this session to see every agent's token
TRUTH_PUBLISH_EVERY = 1   # ticks between GroundTruth messages: every tick, for the recorder's frames
# (with no recorder listening a put costs its encoding and tag, ~20 µs a tick: Zenoh sends nothing)
CLOCK_EVERY = 5           # ticks between Clock messages (progress, observers: no agent needs it)


def obstacle_from_scenario(sc: Scenario) -> Obstacle:
    """The scenario's ``[obstacle]`` as a lab-frame :class:`world.geometry.Obstacle` (the one
    definition: the physics, the ray cast and the oracles all use it)."""
    o = sc.obstacle
    if o.kind == "ellipse":
        return Obstacle.ellipse(o.center_m, o.semi_axes_m, o.rotation_rad, o.segments)
    if o.kind == "curve":
        return Obstacle.curve(o.points_m, o.segments)
    return Obstacle.polygon(o.points_m)


def _per_robot(values, n: int) -> np.ndarray:
    v = np.asarray(values if values is not None and len(values) else [0.0], dtype=float).reshape(-1)
    return np.full(n, v[0]) if v.size == 1 else v


def sim_from_scenario(sc: Scenario) -> WorldSim:
    n = sc.n_robots
    s = sc.sensor
    return WorldSim(obstacle_from_scenario(sc), sc.robots.positions_m, sc.robots.velocities_m_s,
                    radius_m=sc.robots.radius_m, sensor_heading_rad=sc.sensor_headings(),
                    sensor_spin_rad_s=_per_robot(sc.robots.sensor_spin_rad_s, n), rays=s.rays,
                    max_range_m=s.max_range_m, min_range_m=s.min_range_m, range_noise_m=s.range_noise_m,
                    speed_noise_m_s=s.speed_noise_m_s, step_s=sc.physics.step_s, seed=sc.run.seed)


def truth_header(n_robots: int) -> list[str]:
    """Column names of truth.csv: ``t, x0, y0, vx0, vy0, …, x{N-1}, …`` (robots numbered from 0, as everywhere)."""
    cols = ["t"]
    for i in range(n_robots):
        cols += [f"x{i}", f"y{i}", f"vx{i}", f"vy{i}"]
    return cols


class WorldNode:
    def __init__(self, sc: Scenario, run_id: str, out_dir: Path, bus: Bus, clock: str | None = None):
        self.sc = sc
        self._acked: dict[int, int] = {}   # robot -> tick of the command applied at the last actuation instant
        self.mode = clock or sc.run.clock
        self.keys = Keys(run_id)
        self.bus = bus
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.sim = sim_from_scenario(sc)
        self.n = sc.n_robots
        self.tick_us = int(round(1e6 / sc.physics.tick_hz))
        self._cond = threading.Condition()
        self.cmds: dict[int, ForceCommand] = {}
        self.cmd_rx_ns: dict[int, int] = {}
        self.started = threading.Event()
        self.stop = threading.Event()
        self.counters = {"late_ticks": 0, "command_waits_timed_out": 0, "watchdog_zeroed": 0, "stale_commands": 0,
                         "missed_no_command": 0}
        if self.mode == ClockMode.REALTIME:
            self.counters.update(slipped_ticks=0, slipped_ms=0.0)
        self.rt = RtState()       # what the host granted (run_world fills it in)
        self.gc = GcPacer()
        self.scan_pubs = [bus.publisher(self.keys.scan(k)) for k in range(self.n)]
        self.speed_pubs = [bus.publisher(self.keys.speed(k)) for k in range(self.n)]
        self.clock_pub = bus.publisher(self.keys.clock)
        self.truth_pub = bus.publisher(self.keys.truth)
        self.live = bus.liveliness(self.keys.alive_agents)
        bus.subscribe(self.keys.cmd_all, ForceCommand, self._on_cmd, Senders.robot_agent())
        bus.subscribe(self.keys.control, RunControl, self._on_control, Senders.only("launcher"))
        bus.token(self.keys.alive_world)
        open(self.out / "events.jsonl", "w").close()   # (appended to: the launcher records its fault actions too)
        self.events = open(self.out / "events.jsonl", "a", encoding="utf-8")
        self._n_collisions_logged = 0
        self._applied: dict[int, tuple] = {}   # robot → the command whose force is being held
        self._zeroed: set[int] = set()          # robots whose force the watchdog holds at zero
        self._tick_now = -1
        self._was_alive: set[int] = set()
        self._lost: set[int] = set()
        self._tick_wall_ns = 0
        self._latency = Histogram()   # command arrival after its tick's sensors went out (µs; constant memory)
        self._act_substep = int(round(REALTIME_ACTUATION_PHASE * sc.steps_per_tick))
        hz = sc.physics.tick_hz
        self._faults = [(f, *f.ticks(hz)) for f in sc.faults]
        self._fault_pub = bus.publisher(self.keys.fault)
        self._last_scan: dict[int, tuple] = {}      # robot -> (tick, ranges, labels, amin, inc) last published
        self.fault_log: list[dict] = []               # what each fault did, for world.json
        self.stale_by_robot: dict[int, int] = {}      # real time: commands that missed their instant, per robot

    # zenoh callbacks: store only
    def _on_cmd(self, d: Decoded) -> None:
        m: ForceCommand = d.msg
        if not 0 <= m.robot_id < self.n:
            return
        with self._cond:
            old = self.cmds.get(m.robot_id)
            if old is None or m.tick >= old.tick:
                self.cmds[m.robot_id] = m
                now = time.monotonic_ns()
                self.cmd_rx_ns[m.robot_id] = now
                if m.tick == self._tick_now:
                    self._latency.add((now - self._tick_wall_ns) // 1000)
            self._cond.notify_all()

    def _on_control(self, d: Decoded) -> None:
        if d.msg.command == "start":
            self.started.set()
        elif d.msg.command == "stop":
            self.stop.set()
            self.started.set()
        with self._cond:
            self._cond.notify_all()

    def event(self, t_s: float, name: str, **kw) -> None:
        rec = {"t": round(t_s, 6), "source": "world", "event": name, **kw}
        self.events.write(json.dumps(rec) + "\n")
        self.events.flush()

    def live_agents(self) -> list[int]:
        live = self.live.snapshot()
        alive = [k for k in range(self.n) if self.keys.alive_agent(k) in live]
        if self.started.is_set():
            for k in sorted(set(alive) - self._was_alive):
                if k in self._lost:
                    self._lost.discard(k)
                    self.event(self.sim.t_s, "agent_back", robot=k)
                    log.warning("agent %d back (liveliness token)", k)
            for k in sorted(self._was_alive - set(alive)):
                self._lost.add(k)
                self.event(self.sim.t_s, "agent_lost", robot=k, tick=self._tick_now,
                           wall_monotonic_s=round(time.monotonic(), 6))
                log.warning("agent %d lost (liveliness token gone); motor-driver failsafe: %s", k,
                            self.sc.physics.failsafe)
                self.failsafe(k)
                self.cmds.pop(k, None)
                self._applied.pop(k, None)
            self._was_alive = set(alive)
        return alive

    def failsafe(self, r: int) -> None:
        """The motor driver's failsafe on robot r (no valid command): brake to rest or coast."""
        if self.sc.physics.failsafe == "brake":
            if not self.sim.braking(r):
                self.sim.brake(r, self.sc.physics.brake_decel_m_s2)
        else:
            self.sim.clear_force(r)

    # scheduled faults
    def _sensor_faults(self, r: int, k: int) -> dict[str, float]:
        """The sensor faults in force on robot r at tick k: kind -> value."""
        out = {}
        for f, k0, k1 in self._faults:
            if f.kind in SENSOR_FAULTS and f.robot == r and k0 <= k < k1:
                out[f.kind] = f.value
        return out

    def _request(self, action: str, robot: int, k: int, duration_s: float = 0.0) -> FaultRequest:
        req = FaultRequest(action, robot, k, self.sim.t_us, duration_s)
        self._fault_pub.put(req)
        return req

    def _wait_token(self, robot: int, alive: bool, deadline_s: float, req: FaultRequest) -> float | None:
        """Lockstep: wait until agent ``robot``'s token is (not) alive, re-sending ``req`` every second
        (the launcher ignores repeats); the wall seconds it took, or None past the deadline."""
        key = self.keys.alive_agent(robot)
        t0 = time.monotonic()
        last = t0
        while not self.stop.is_set():
            if (key in self.live.snapshot()) == alive:
                return time.monotonic() - t0
            now = time.monotonic()
            if now - t0 > deadline_s:
                return None
            if now - last > 1.0:
                self._fault_pub.put(req)
                last = now
            with self.live.cond:
                self.live.cond.wait(0.02)
        return None

    def apply_faults(self, k: int) -> None:
        """The faults that start (or, for a restart, end) at tick k: sensor faults are logged (applied
        in sample_sensors); process faults are requested from the launcher. In lockstep the world waits
        for a kill to take effect (the agent's liveliness token gone) and for a restarted agent to be
        ready, so a fault hits the same tick in every run."""
        lockstep = self.mode == ClockMode.LOCKSTEP
        for f, k0, k1 in self._faults:
            if k == k0:
                rec = {"kind": f.kind, "robot": f.robot, "tick": k, "duration_s": f.duration_s}
                self.event(self.sim.t_s, "fault", **rec, **({"value": f.value} if f.kind == "speed_bias" else {}),
                           **({"groups": [list(g) for g in f.groups]} if f.groups else {}))
                log.warning("fault at t=%.3f: %s robot %d (%.3g s)", self.sim.t_s, f.kind, f.robot, f.duration_s)
                if f.kind in ("kill", "restart"):
                    req = self._request("kill", f.robot, k)
                    if lockstep:
                        took = self._wait_token(f.robot, False, FAULT_EFFECT_DEADLINE_S, req)
                        rec["token_gone_after_ms"] = None if took is None else round(1e3 * took, 2)
                        self.live_agents()
                elif f.kind == "pause":
                    self._request("pause", f.robot, k, f.duration_s)
                elif f.kind == "world_kill":
                    req = self._request("world_kill", -1, k)
                    if lockstep:   # the launcher kills this process: wait for it (a deadline, then go on)
                        self.stop.wait(FAULT_EFFECT_DEADLINE_S)
                self.fault_log.append(rec)
            if k == k1 and f.kind in LASTING_FAULTS:
                self.event(self.sim.t_s, "fault_end", kind=f.kind, robot=f.robot, tick=k)
                if f.kind == "restart":
                    req = self._request("start", f.robot, k)
                    if lockstep:
                        took = self._wait_token(f.robot, True, RESTART_DEADLINE_S, req)
                        self.fault_log.append({"kind": "restart_ready", "robot": f.robot, "tick": k,
                                               "ready_after_s": None if took is None else round(took, 3)})
                        self.live_agents()

    # one tick's outputs
    def sample_sensors(self, k: int) -> list:
        """What every robot's sensors read at tick k (the physics must be at t_k): a scan carrying the
        tick's speed when a scan is due, else the speed alone. Sampling is separate from publishing so
        that in real time the ray casts run as soon as the physics reaches t_k, and the readings go out
        at t_k itself."""
        t_us = self.sim.t_us
        scan_now = k % self.sc.ticks_per_scan == 0
        scan_tick = k if scan_now else (k // self.sc.ticks_per_scan) * self.sc.ticks_per_scan
        out = []
        scans = self.sim.scan_all() if scan_now else None   # every robot, faults or not: one noise stream
        for r in range(self.n):
            fx = self._sensor_faults(r, k) if self._faults else {}
            r_scan_tick = scan_tick
            scan = None
            if scan_now:
                ranges, labels, amin, inc = scans[r]
                if "scan_dropout" in fx:
                    r_scan_tick = self._last_scan.get(r, (-1,))[0]
                else:
                    if "scan_freeze" in fx and r in self._last_scan:
                        _, ranges, labels, amin, inc = self._last_scan[r]
                    self._last_scan[r] = (k, ranges, labels, amin, inc)
                    scan = (amin, inc, ranges, labels)
            elif fx.get("scan_dropout") is not None:
                r_scan_tick = self._last_scan.get(r, (-1,))[0]
            speed = float(self.sim.speed(r))          # (drawn every tick: the noise stream stays put)
            if "speed_dropout" in fx:
                speed = float("nan")                  # the driver reports no reading
            elif "speed_bias" in fx:
                speed += fx["speed_bias"]
            acked = self._acked.get(r, -1)
            if scan is not None:                      # one message: the scan with the tick's speed inside
                amin, inc, ranges, labels = scan
                out.append((self.scan_pubs[r], Scan(r, k, t_us, amin, inc, self.sc.sensor.max_range_m, ranges,
                                                    labels if self.sc.sensor.labels else None, speed, acked)))
            else:
                out.append((self.speed_pubs[r], Speed(r, k, t_us, speed, r_scan_tick, acked)))
        if k % CLOCK_EVERY == 0:
            out.append((self.clock_pub, Clock(k, t_us, self.mode)))
        return out

    @staticmethod
    def publish(readings: list) -> None:
        for pub, msg in readings:
            pub.put(msg)

    def truth_row(self, k: int) -> str:
        P, V = self.sim.positions(), self.sim.velocities()
        if k % TRUTH_PUBLISH_EVERY == 0:
            self.truth_pub.put(GroundTruth(k, self.sim.t_us, P, V, tuple(self.sim.headings())))
        vals = [repr(self.sim.t_us / 1e6)]
        for i in range(self.n):
            vals += [repr(float(P[i, 0])), repr(float(P[i, 1])), repr(float(V[i, 0])), repr(float(V[i, 1]))]
        return ",".join(vals)

    def wait_commands(self, k: int) -> None:
        deadline = time.monotonic() + LOCKSTEP_COMMAND_DEADLINE_S
        with self._cond:
            while not self.stop.is_set():
                missing = [r for r in self.live_agents() if self.cmds.get(r) is None or self.cmds[r].tick < k]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    self.counters["command_waits_timed_out"] += 1
                    self.event(self.sim.t_s, "command_timeout", tick=k, robots=missing)
                    log.warning("tick %d: no command from %s within %.0f s", k, missing, LOCKSTEP_COMMAND_DEADLINE_S)
                    return
                self._cond.wait(min(left, 0.05))

    def apply_commands(self, k: int, watchdog: bool) -> None:
        """Hold each robot's newest command (zero-order hold). With ``watchdog`` (real time) a command
        older than physics.command_timeout_s zeroes the robot's force, logged once per episode."""
        timeout_ns = int(self.sc.physics.command_timeout_s * 1e9)
        now = time.monotonic_ns()
        with self._cond:
            cmds = dict(self.cmds)
            rx = dict(self.cmd_rx_ns)
        for r in range(self.n):
            c = cmds.get(r)
            self._acked[r] = -1 if c is None else c.tick
            if c is None or (watchdog and now - rx.get(r, 0) > timeout_ns):
                self._acked[r] = -1
                if watchdog:
                    self.counters["missed_no_command"] += 1   # an actuation instant with no fresh command
                if c is not None and r not in self._zeroed:
                    self.counters["watchdog_zeroed"] += 1
                    self.event(self.sim.t_s, "watchdog_zero", robot=r, last_tick=c.tick)
                    log.warning("watchdog: robot %d command stale (last tick %d); failsafe %s", r, c.tick,
                                self.sc.physics.failsafe)
                    self._zeroed.add(r)
                if c is not None or r in self._lost:
                    self.failsafe(r)          # (a lost agent's robot stays in its driver's failsafe)
                else:
                    self.sim.clear_force(r)
                self._applied.pop(r, None)
                continue
            self._zeroed.discard(r)
            if watchdog and c.tick < k:
                self.counters["stale_commands"] += 1   # missed this tick's actuation instant
                self.stale_by_robot[r] = self.stale_by_robot.get(r, 0) + 1
            key = (c.tick, c.t_us, c.force_body_n, c.mode)
            if self._applied.get(r) != key:
                if c.mode == "brake":                          # the agent asks its driver to brake
                    if not self.sim.braking(r):
                        self.sim.brake(r, self.sc.physics.brake_decel_m_s2)
                elif c.mode == "stop":                         # ... or to stop (start-up, no names yet)
                    if not self.sim.braking(r):
                        self.sim.brake(r, self.sc.physics.stop_decel_m_s2)
                else:
                    self.sim.set_force_body(r, *c.force_body_n)   # body frame at the moment it is applied
                self._applied[r] = key

    def _pace(self, wall0_ns: int, t_us: int) -> int:
        """Sleep until wall time wall0 + t; returns how late we already were (µs, ≤ 0 if on time)."""
        lag_ns = time.monotonic_ns() - (wall0_ns + t_us * 1000)
        if lag_ns < 0:
            self.stop.wait(-lag_ns / 1e9)
        return lag_ns // 1000

    def log_collisions(self) -> None:
        for ev in self.sim.collisions[self._n_collisions_logged:]:
            self.event(ev.t_s, "collision", kind=ev.kind, i=ev.i, j=ev.j)
            log.warning("collision at t=%.3f: %s %d-%d", ev.t_s, ev.kind, ev.i, ev.j)
        self._n_collisions_logged = len(self.sim.collisions)

    def run(self, start_timeout_s: float = 120.0, autostart: bool = False) -> int:
        """Wait for 'start' (or, with autostart, for every agent alive), then run the whole plan."""
        deadline = time.monotonic() + start_timeout_s
        while not self.started.is_set():
            if autostart and len(self.live_agents()) == self.n:
                self.started.set()
                break
            if time.monotonic() > deadline:
                log.error("no start within %.0f s (agents alive: %s)", start_timeout_s, self.live_agents())
                return 1
            # keep announcing tick -1 time so agents can see the world before the start
            self.clock_pub.put(Clock(0, 0, self.mode))
            self.started.wait(0.1)
        # the launcher starts once it has seen every agent's token; this session may see them a moment later
        view_by = time.monotonic() + START_VIEW_S
        while len(self.live_agents()) < self.n and time.monotonic() < view_by and not self.stop.is_set():
            self.stop.wait(0.01)
        if self.stop.is_set():
            return 0
        if self.rt.granted:
            tune_session_threads(self.rt)   # every agent is linked: the session's threads exist
            self.gc.start()                 # start-up is over (module docstring of protocol.rtsched)
        try:
            self.begin()
            for k in range(self.sc.n_ticks + 1):
                if not self.tick_out(k):
                    break
                if k == self.sc.n_ticks:
                    if self.mode == ClockMode.LOCKSTEP:
                        # the last tick is answered too, as in process (no physics after it): an agent stopped
                        # before its last command would end its run one tick short
                        self.wait_commands(k)
                    break
                self.tick_in(k)
        finally:
            self.gc.stop()
        self.rt.threads_at_end = thread_policies()
        self.finish()
        return 0

    # -- the run as step functions: ``run`` (over Zenoh) and ``deploy.run.engine`` (in process) drive them --
    def begin(self) -> None:
        """The run starts (after 'start'): the start event, truth.csv opened with its header."""
        self._was_alive = set(self.live_agents())
        self.event(0.0, "start", mode=self.mode, ticks=self.sc.n_ticks, agents=sorted(self._was_alive))
        log.info("start: %s, %d ticks, agents alive %s", self.mode, self.sc.n_ticks, self.live_agents())
        self._wall0 = time.monotonic_ns()
        self._truth = open(self.out / "truth.csv", "w", encoding="utf-8", newline="\n")
        if self.mode == ClockMode.REALTIME:     # no file I/O on the tick thread (a write can block in the kernel)
            self._truth = BackgroundFile(self._truth)
        self._truth.write(",".join(truth_header(self.n)) + "\n")

    def tick_out(self, k: int) -> bool:
        """Tick k's outputs (the physics at t_k): the faults that start, the sensors read and published,
        the ground-truth row written; False (and nothing done) once stopped."""
        if self.stop.is_set():
            self.event(self.sim.t_s, "stopped_early", tick=k)
            return False
        if self._faults:
            self.apply_faults(k)
            if self.stop.is_set():     # (stopped while a fault took effect: the record ends before this row)
                self.event(self.sim.t_s, "stopped_early", tick=k)
                return False
        self.live_agents()   # logs agents that went away
        readings = self.sample_sensors(k)
        if self.mode == ClockMode.REALTIME:
            lag_us = self._pace(self._wall0, k * self.tick_us)
            if lag_us > self.tick_us:       # stalled: slip the schedule, no burst (module docstring)
                self.counters["late_ticks"] += 1
                self.counters["slipped_ticks"] += 1
                self.counters["slipped_ms"] = round(self.counters["slipped_ms"] + lag_us / 1000.0, 3)
                self._wall0 += lag_us * 1000
        self._tick_wall_ns = time.monotonic_ns()
        self._tick_now = k
        self.publish(readings)
        self._truth.write(self.truth_row(k) + "\n")
        if self._faults:
            self._truth.flush()    # a world_kill must not lose the record up to it
        return True

    def tick_in(self, k: int) -> None:
        """Tick k's inputs and the physics to t_(k+1): lockstep waits for every live agent's command of
        tick k and applies them; real time runs every substep at its wall time and applies the newest
        commands at the tick's actuation instant (protocol.messages.REALTIME_ACTUATION_PHASE)."""
        if self.mode == ClockMode.LOCKSTEP:
            self.wait_commands(k)
            self.apply_commands(k, watchdog=False)
            self.sim.step(self.tick_us / 1e6)
        else:
            for j in range(self.sc.steps_per_tick):
                if j:
                    self._pace(self._wall0, k * self.tick_us + j * self.sim.step_us)
                if j == self._act_substep:
                    self.apply_commands(k, watchdog=True)
                self.sim.step_substeps(1)
                if j == self._act_substep:
                    self.gc.between_ticks()   # the commands are in: the slack before the next readings
        self.log_collisions()

    def finish(self) -> dict:
        """The run's end: truth.csv closed, world.json and the end event written; returns world.json."""
        self._truth.close()
        wall_s = (time.monotonic_ns() - self._wall0) / 1e9
        info = {"rejected_messages": self.bus.rejected_total(), "rejected_by_reason": dict(self.bus.reasons),
                "authenticated": self.bus.keyring is not None, "rejected_last": self.bus.last_reject,
                "sim_s": self.sim.t_s, "wall_s": wall_s, "mode": self.mode, "seed": self.sc.run.seed,
                "collisions": len(self.sim.collisions), "min_robot_robot_m": self.sim.min_robot_robot_m,
                "min_robot_boundary_m": self.sim.min_robot_boundary_m, **self.counters}
        if self.fault_log:
            info["faults"] = self.fault_log
        if self.mode == ClockMode.REALTIME:
            info["realtime"] = self.rt.as_dict() | {"gc": self.gc.stats()}
        if self.stale_by_robot:
            info["stale_by_robot"] = {str(r): n for r, n in sorted(self.stale_by_robot.items())}
        if self._latency.n:
            lat = self._latency
            info["command_latency_ms"] = {q: lat.percentile_us(v) / 1000 for q, v in (("p50", 50), ("p90", 90), ("p99", 99))} \
                | {"max": lat.max_us / 1000}
        (self.out / "world.json").write_text(json.dumps(info, indent=2))
        self.event(self.sim.t_s, "end", **{k: v for k, v in info.items() if k != "mode"})
        log.info("done: %s", info)
        return info

    def close(self) -> None:
        self.events.close()


class BackgroundFile:
    """A text file written by a thread of its own (real time): ``write`` and ``flush`` only queue, so the
    tick thread never blocks in the kernel on a busy host; the thread writes in order. It runs at the
    tick thread's own policy (inherited): it takes the GIL, and a writer below the agents' priority,
    preempted by them while holding it, kept the world (above them) waiting: a priority inversion
    that slipped the world's schedule 113 times in a 5-minute real-time soak (14 without the thread).
    ``close`` writes what is queued, then closes."""

    def __init__(self, f):
        self._f = f
        self._q: collections.deque = collections.deque()
        self._wake = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="truth-writer", daemon=True)
        self._thread.start()

    def write(self, text: str) -> None:
        self._q.append(text)
        if len(self._q) >= 50:
            self._wake.set()

    def flush(self) -> None:
        self._q.append(None)          # (None: flush here)
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait(0.5)
            self._wake.clear()
            while self._q:
                item = self._q.popleft()
                if item is None:
                    self._f.flush()
                else:
                    self._f.write(item)
            if self._closing and not self._q:
                return

    def close(self) -> None:
        self._closing = True
        self._wake.set()
        self._thread.join()
        self._f.close()


def run_world(sc: Scenario, run_id: str, out_dir: Path, config, clock: str | None = None,
              autostart: bool = False, keyring=None) -> int:
    rt = RtState()
    if (clock or sc.run.clock) == ClockMode.REALTIME:   # before the session opens: its threads inherit the policy
        rt = enter_realtime(sc.physics.rt_priority, 0, 1 + sc.n_robots, log)
    bus = Bus(config, "world", keyring)
    node = None
    try:
        node = WorldNode(sc, run_id, out_dir, bus, clock)
        node.rt = rt
        on_stop_signals(lambda _sig: (node.stop.set(), node.started.set()))   # (no lock in the handler)
        return node.run(autostart=autostart)
    finally:
        if node is not None:
            node.close()
        bus.close()
