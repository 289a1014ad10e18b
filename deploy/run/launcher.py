"""``shoreline run``: start the world and one agent process per robot, run the plan, shut down, summarise.

Topology (the embedded default): every process is a Zenoh *peer* on loopback. The world listens on a
fixed port that the launcher picks; agents and the launcher connect to it and listen themselves on an
OS-chosen port, and gossip scouting completes the mesh (ZENOH-NOTES). Processes are started with
``subprocess`` (never fork after ``zenoh.open``), each with its own log file in the run directory.
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from deploy.analysis.summary import verdict
from deploy.params import agent_params
from deploy.record.foxglove_layout import write_layout
from deploy.run.lifecycle import StopRequest, child_env, signal_point
from protocol.auth import KeyRing, Senders, generate_keys
from protocol.bus import Bus
from protocol.codec import Decoded
from protocol.keys import Keys
from protocol.messages import Clock, FaultRequest, RunControl, Telemetry
from protocol.rtsched import launcher_realtime, probe, restore_launcher
from protocol.scenario import Scenario, scenario_to_dict
from protocol.zenoh_config import free_tcp_port, make_config

WORLD_UP_TIMEOUT_S = 30.0
AGENTS_READY_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 10.0
STOPPED_WORLD_S = 3.0           # after a stop signal: how long the world may take to write its record
STOPPED_AGENTS_S = 1.0          # ... and the agents to exit on the run's stop, before SIGTERM
RECORDER_ROUTE_TIMEOUT_S = 10.0


@dataclass
class RunResult:
    run_dir: Path
    exit_code: int
    wall_s: float
    summary: dict | None
    recording: dict | None = None     # run.mcap: path, bytes, messages, channels (None with record=False)


class _Progress:
    def __init__(self, total_s: float, enabled: bool):
        self.total = total_s
        self.enabled = enabled and total_s > 2.0
        self.tty = sys.stderr.isatty()
        self.t_sim = 0.0
        self._last_print = 0.0
        self._last_quarter = -1
        self.wall0 = time.monotonic()

    def on_clock(self, d: Decoded) -> None:
        self.t_sim = max(self.t_sim, d.msg.t_us / 1e6)

    def draw(self, final: bool = False) -> None:
        if not self.enabled:
            return
        frac = min(1.0, self.t_sim / self.total) if self.total > 0 else 1.0
        wall = time.monotonic() - self.wall0
        if self.tty:
            now = time.monotonic()
            if not final and now - self._last_print < 0.2:
                return
            self._last_print = now
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            sys.stderr.write(f"\r[{bar}] {self.t_sim:6.1f}/{self.total:.1f} s sim  {wall:6.1f} s wall")
            if final:
                sys.stderr.write("\n")
            sys.stderr.flush()
        else:
            q = int(frac * 4)
            if q > self._last_quarter or final:
                self._last_quarter = q
                sys.stderr.write(f"progress: {self.t_sim:.1f}/{self.total:.1f} s sim, {wall:.1f} s wall\n")
                sys.stderr.flush()


def _spawn(args: list[str], log_path: Path) -> subprocess.Popen:
    """A child ``python -m deploy.cli ...`` in its own session (a terminal's Ctrl-C reaches the launcher,
    which stops the children in order) that ends when the launcher dies (``lifecycle.die_with_parent``)."""
    with open(log_path, "w", encoding="utf-8") as log:
        return subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True)


def _end(procs: list[subprocess.Popen], timeout_s: float, term_s: float = 3.0) -> None:
    """Wait up to ``timeout_s`` for the processes to exit by themselves, then SIGTERM what is left, and
    SIGKILL what has not exited ``term_s`` later; returns when every one has been waited for."""
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            break
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + term_s
    for p in procs:
        try:
            p.wait(max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _wait_alive(live, keys: list[str], timeout_s: float, stop: StopRequest, gone=None) -> bool:
    """``live.wait_for`` in slices, so that a stop request, or ``gone()`` turning true (the process that
    would declare the token has ended), ends the wait (False) within 0.1 s."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        if live.wait_for(keys, min(0.1, max(0.0, deadline - time.monotonic()))):
            return True
        if time.monotonic() >= deadline or (gone is not None and gone()):
            return False
    return False


def _last_line(path: Path) -> str:
    """The last non-empty line of a log (its error, for a process that died), or ''."""
    try:
        lines = [x.strip() for x in path.read_text(encoding="utf-8", errors="replace").splitlines() if x.strip()]
    except OSError:
        return ""
    return lines[-1][:300] if lines else ""


class _FaultRunner:
    """Carries out the world's FaultRequests on the processes (the launcher owns them): SIGKILL, SIGSTOP
    for a while then SIGCONT, a fresh agent process, SIGKILL of the world. Requests arrive in a Zenoh
    callback and are queued; ``poll`` (the launcher's main loop) executes them. Repeats are ignored.
    Each action is appended to the run's events.jsonl (source "launcher")."""

    def __init__(self, run_dir: Path, spawn_agent, procs: dict):
        self.run_dir = run_dir
        self.spawn_agent = spawn_agent        # robot -> Popen
        self.procs = procs                    # "world" / robot -> Popen (updated on restart)
        self.queue: list[FaultRequest] = []
        self.lock = threading.Lock()
        self.done: set[tuple] = set()
        self.timers: list[threading.Timer] = []
        self.restarts: dict[int, int] = {}

    def on_request(self, d: Decoded) -> None:
        with self.lock:
            self.queue.append(d.msg)

    def _event(self, name: str, **kw) -> None:
        rec = {"wall_monotonic_s": round(time.monotonic(), 6), "source": "launcher", "event": name, **kw}
        with open(self.run_dir / "events.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")

    def poll(self) -> None:
        with self.lock:
            todo, self.queue = self.queue, []
        for req in todo:
            key = (req.action, req.robot_id, req.tick)
            if key in self.done:
                continue
            self.done.add(key)
            target = self.procs.get("world" if req.action == "world_kill" else req.robot_id)
            info = {"action": req.action, "robot": req.robot_id, "tick": req.tick, "t": req.t_us / 1e6}
            if req.action == "start":
                self.restarts[req.robot_id] = self.restarts.get(req.robot_id, 0) + 1
                self.procs[req.robot_id] = self.spawn_agent(req.robot_id, self.restarts[req.robot_id])
                self._event("fault_action", **info, pid=self.procs[req.robot_id].pid)
                continue
            if target is None or target.poll() is not None:
                self._event("fault_action", **info, note="process not running")
                continue
            if req.action in ("kill", "world_kill"):
                target.kill()
            elif req.action == "pause":
                os.kill(target.pid, signal.SIGSTOP)
                t = threading.Timer(req.duration_s, self._resume, (target, info))
                t.daemon = True
                t.start()
                self.timers.append(t)
            self._event("fault_action", **info, pid=target.pid)

    def _resume(self, proc: subprocess.Popen, info: dict) -> None:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            self._event("fault_action", **{**info, "action": "resume"}, pid=proc.pid)

    def resume_all(self) -> None:
        """SIGCONT every paused process (before shutting down: a stopped process cannot exit)."""
        for t in self.timers:
            t.cancel()
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass


def _realtime_launcher(sc: Scenario, mode: str) -> bool:
    """Whether the launcher now runs raised (``restore_launcher`` undoes it): only in real time with a
    real-time priority in the scenario, and only if the probe says the policy is granted."""
    if mode == "realtime" and (sc.physics.rt_priority or sc.agent.rt_priority):
        why = probe(max(sc.physics.rt_priority, sc.agent.rt_priority))
        if why is not None:   # once for the run (each process's log says it too)
            sys.stderr.write(f"shoreline: warning: real-time policy refused ({why}); the run keeps time at normal "
                             "priority\n")
        else:                 # this thread, its session and the recorder: above the load (protocol.rtsched)
            return launcher_realtime() is None
    return False


class _Launch:
    """One ``launch``: the run's files, its processes, the launcher's session, and the steps that start,
    run and end them. Every started process is in ``started`` from the moment its Popen returns; every
    start-up step checks ``stop`` first and every wait polls it (``_Stopped``)."""

    def __init__(self, sc: Scenario, run_dir: Path, stop: StopRequest, progress: bool, clock: str | None,
                 run_id: str | None, world_listen: str | None, auth: bool, connect: tuple[str, ...],
                 zenoh_config: Path | None):
        self.sc, self.run_dir, self.stop, self.connect, self.zenoh_config = sc, run_dir, stop, connect, zenoh_config
        run_dir.mkdir(parents=True, exist_ok=True)
        scen_path = run_dir / "scenario.json"
        scen_path.write_text(json.dumps(scenario_to_dict(sc), indent=2))
        self.run_id = run_id or f"run-{secrets.token_hex(4)}"
        self.keys = Keys(self.run_id)
        self.hub = world_listen or f"tcp/127.0.0.1:{free_tcp_port()}"
        self.mode = clock or sc.run.clock
        self.rt_launcher = _realtime_launcher(sc, self.mode)
        self.keyring, self.key_args = None, []
        if auth:
            key_dir = generate_keys(run_dir / "keys", sc.n_robots)
            self.keyring = KeyRing.load(key_dir, "launcher")
            self.key_args = ["--key-dir", str(key_dir)]
        self.zenoh_args = [a for ep in connect for a in ("--connect", ep)]
        if zenoh_config is not None:
            self.zenoh_args += ["--zenoh-config", str(zenoh_config)]
        self.common = ["--scenario", str(scen_path), "--run-id", self.run_id, "--clock", self.mode, *self.key_args,
                       *self.zenoh_args]
        self.world = None
        self.procs: dict = {}                  # "world" / robot -> the Popen (a restarted agent replaces its entry)
        self.started: list[subprocess.Popen] = []   # every process ever started, to end and wait for
        self.bus = None
        self.recorder = None
        self.telemetry_log = open(run_dir / "telemetry.jsonl", "w", encoding="utf-8")
        self.tel_lock = threading.Lock()
        self.last_tel: dict[int, dict] = {}
        self.prog = _Progress(sc.duration_s, progress)
        self.wall0 = time.monotonic()
        self.code = 0
        self.faults = None
        self.control = None

    def _check(self) -> None:
        if self.stop.is_set():
            raise _Stopped

    def on_tel(self, d: Decoded) -> None:
        m: Telemetry = d.msg
        rec = {"robot": m.robot_id, "tick": m.tick, "t": m.t_us / 1e6, "mode": m.mode, "estimates": m.estimates,
               "counters": m.counters, "loops": m.loops}
        with self.tel_lock:
            self.telemetry_log.write(json.dumps(rec) + "\n")
            if m.tick >= 0:
                self.last_tel[m.robot_id] = rec

    def spawn_agent(self, k: int, restart: int = 0) -> subprocess.Popen:
        # each agent gets only its firmware parameters (no lab-frame quantity), not the scenario
        params = self.run_dir / f"agent-{k}.params.json"
        if not restart:
            params.write_text(agent_params(self.sc, k, self.run_id, self.mode).to_json())
            if self.recorder is not None:
                self.recorder.attach(params.name, params.read_bytes())
        log_name = f"agent-{k}.log" if not restart else f"agent-{k}.restart{restart}.log"
        p = _spawn(["agent", "--params", str(params), "--connect", self.hub, *self.key_args, *self.zenoh_args,
                    *(["--rejoin"] if restart else [])], self.run_dir / log_name)
        self.started.append(p)
        return p

    def start_world(self) -> None:
        self._check()
        self.world = _spawn(["world", *self.common, "--out", str(self.run_dir), "--listen", self.hub],
                            self.run_dir / "world.log")
        self.started.append(self.world)
        self.procs["world"] = self.world
        signal_point("world")

    def open_session(self, record: bool):
        """The launcher's session, the recorder on it (``record``), the subscriptions and the run's control
        publisher; returns the liveliness of every process of the run."""
        keys, zenoh_config = self.keys, self.zenoh_config
        # with a config file its listen endpoints stay (port 0 only, checked by the CLI); else loopback, any port
        self.bus = Bus(make_config(listen=None if zenoh_config else ["tcp/127.0.0.1:0"],
                                   connect=[self.hub, *self.connect], config_file=zenoh_config),
                       "launcher", self.keyring)
        if record:
            # mcap and foxglove-sdk load only for a run that records
            from deploy.record.record import Recorder
            self.recorder = Recorder(self.run_dir / "run.mcap", self.run_id, self.sc,
                                     verify=self.keyring.verify if self.keyring else None, clock=self.mode)
            self.recorder.listen(self.bus)
        live = self.bus.liveliness(keys.alive_all)
        self.bus.subscribe(keys.clock, Clock, self.prog.on_clock, Senders.only("world"))
        self.bus.subscribe(keys.telemetry_all, Telemetry, self.on_tel, Senders.robot_agent())
        self.control = self.bus.publisher(keys.control)
        return live

    def wait_world_up(self, live) -> None:
        world = self.procs["world"]
        if not _wait_alive(live, [self.keys.alive_world], WORLD_UP_TIMEOUT_S, self.stop,
                           gone=lambda: world.poll() is not None):
            self._check()
            log = self.run_dir / "world.log"
            if world.poll() is not None:
                raise RuntimeError(f"the world exited ({world.returncode}) before it came up: {_last_line(log)} "
                                   f"(see {log})")
            raise RuntimeError(f"the world did not come up within {WORLD_UP_TIMEOUT_S:.0f} s (see {log})")

    def start_agents(self) -> None:
        """One agent process per robot, then the world's fault requests (the runner may restart agents)."""
        self.faults = _FaultRunner(self.run_dir, self.spawn_agent, self.procs)
        for k in range(self.sc.n_robots):
            self._check()
            self.procs[k] = self.spawn_agent(k)
            signal_point(f"agent-{k}")
        self.bus.subscribe(self.keys.fault, FaultRequest, self.faults.on_request, Senders.only("world"))

    def wait_agents_ready(self, live) -> None:
        n = self.sc.n_robots
        if not _wait_alive(live, [self.keys.alive_agent(k) for k in range(n)], AGENTS_READY_TIMEOUT_S, self.stop):
            self._check()
            dead = [k for k in range(n) if self.procs[k].poll() is not None]
            raise RuntimeError(f"agents not ready within {AGENTS_READY_TIMEOUT_S:.0f} s"
                               f" (exited: {dead}; see {self.run_dir}/agent-*.log)")

    def wait_recorder_routes(self) -> None:
        """Until the recorder has heard every agent (``RECORDER_ROUTE_TIMEOUT_S``; past it, a warning)."""
        if self.recorder is None:
            return
        by = time.monotonic() + RECORDER_ROUTE_TIMEOUT_S
        heard = False
        while not self.stop.is_set() and time.monotonic() < by and not heard:
            heard = self.recorder.wait_heard([f"agent/{k}" for k in range(self.sc.n_robots)], 0.1)
        self._check()
        if not heard:
            sys.stderr.write("shoreline: warning: the recorder has not heard every agent; run.mcap may miss "
                             "their first messages\n")

    def run_plan(self) -> None:
        """Start the run and carry out the faults until the world exits; the world's failure sets ``code``."""
        world, faults, prog = self.world, self.faults, self.prog
        self.control.put(RunControl("start", 0))
        while not self.stop.is_set():
            try:
                world.wait(0.02)
                break
            except subprocess.TimeoutExpired:
                faults.poll()
                prog.draw()
        self._check()
        prog.draw(final=True)
        world_killed = any(a == "world_kill" for a, _, _ in faults.done)
        if world.returncode != 0 and not world_killed:   # (a scheduled world_kill is not a failure)
            self.code = 1
        if world_killed:
            # the fault under test: the agents must see for themselves that the world is gone and stop;
            # a stop from here first would hide whether they do (a loaded host is slow to tell them)
            deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
            for p in _agents_of(self.procs):
                while p.poll() is None and time.monotonic() < deadline and not self.stop.is_set():
                    self.stop.wait(0.02)

    def shut_down(self) -> None:
        """World first (it writes its record), then the agents. A signal from here on only shortens the
        waits (no exception can cut the shutdown short)."""
        stop = self.stop
        if self.faults is not None:
            self.faults.poll()
            self.faults.resume_all()
        if self.control is not None:
            self.control.put(RunControl("stop", 0))
        if self.world is not None:
            _end([self.world], STOPPED_WORLD_S if stop.is_set() else SHUTDOWN_TIMEOUT_S)
        if self.control is not None:
            self.control.put(RunControl("stop", 0))
        _end(_agents_of(self.procs), STOPPED_AGENTS_S if stop.is_set() else SHUTDOWN_TIMEOUT_S)
        if self.recorder is not None:
            self.recorder.wait_quiet()   # every process has ended: let what is in flight arrive

    def close(self) -> dict | None:
        """Every process ever started killed if still running and waited for (also agents replaced by a
        restart), the session and the files closed; the recording (or None)."""
        for p in self.started:
            if p.poll() is None:
                p.kill()
            p.wait()
        if self.bus is not None:
            self.bus.close()
        self.telemetry_log.close()
        recording = self.recorder.close(self.run_dir / "events.jsonl") if self.recorder is not None else None
        if recording is not None:     # the Foxglove layout of this run's N, beside run.mcap
            recording["layout"] = str(write_layout(self.run_dir, self.sc.n_robots))
        if self.rt_launcher:
            restore_launcher()  # the summary and the figures: at normal priority
        return recording

    def result(self, recording: dict | None, figures: bool) -> RunResult:
        """summary.json (and the figures with ``figures``) and the run's exit status."""
        sc, world, procs = self.sc, self.world, self.procs
        wall_s = time.monotonic() - self.wall0
        interrupted = self.stop.is_set()
        exit_codes = {"world": None if world is None else world.returncode,
                      **{f"agent{k}": procs[k].returncode for k in range(sc.n_robots) if k in procs}}
        # matplotlib loads only once the run is over (report draws the figures)
        from deploy.analysis.report import write_report
        summary = write_report(self.run_dir, sc, wall_s=wall_s, mode=self.mode, telemetry=self.last_tel,
                               recording=recording, figures=figures, exit_codes=exit_codes, interrupted=interrupted)
        return RunResult(self.run_dir, run_exit_code(self.code, summary, self.stop), wall_s, summary, recording)


def launch(sc: Scenario, run_dir: Path, progress: bool = True, clock: str | None = None, run_id: str | None = None,
           world_listen: str | None = None, auth: bool = True, record: bool = True, connect: tuple[str, ...] = (),
           zenoh_config: Path | None = None, figures: bool = True, stop: StopRequest | None = None) -> RunResult:
    """Run the scenario with one world and N agent processes; returns when all have ended.

    ``run_id`` and ``world_listen`` (the world's endpoint) let other processes join the run; ``auth``
    (default) generates the run's keys in ``run_dir/keys`` (0600) and authenticates every message;
    ``record`` (default) writes ``run_dir/run.mcap`` (``deploy.record.record``) from this process's session.
    ``connect``: endpoints every process of the run (world, agents, launcher) also connects to, e.g. a
    recorder's or a viewer's listener, or this host's router. ``zenoh_config``: a JSON5 file used as
    every process's base config instead of the embedded default; the world still listens on
    ``world_listen`` and everyone still connects to it (see ``deploy.cli.check_run_zenoh_config``).

    ``stop`` (``deploy.run.lifecycle``; the CLI's signal handlers set it): checked before every process is
    started and in every wait. Once set, no further process starts; the run is stopped (the world
    writes its record), every started process is ended and waited for, the summary is written with
    ``interrupted: true``, and the exit status is 128 + the signal."""
    # numba (about a second to load) only once a run starts, not for the launcher's import
    from agent import kernels
    kernels.warm()          # a fresh checkout compiles the firmware's kernels here once, not in every agent
    stop = stop if stop is not None else StopRequest()
    run = _Launch(sc, run_dir, stop, progress, clock, run_id, world_listen, auth, connect, zenoh_config)
    try:
        try:
            run.start_world()
            live = run.open_session(record)
            run.wait_world_up(live)
            run.start_agents()
            run.wait_agents_ready(live)
            run.wait_recorder_routes()
            run.run_plan()
        except KeyboardInterrupt:     # launch() called without the CLI's handlers: Ctrl-C
            stop.set(signal.SIGINT)
        except _Stopped:
            pass
        except RuntimeError as exc:
            run.code = 1
            sys.stderr.write(f"shoreline: error: run: {exc}\n")
        if stop.is_set():
            sys.stderr.write(f"\ninterrupted ({stop.name}): stopping the world and the agents\n")
        run.shut_down()
    except KeyboardInterrupt:   # a second Ctrl-C (no CLI handlers): the finally ends everyone
        stop.set(signal.SIGINT)
    finally:
        recording = run.close()
    return run.result(recording, figures)


def run_exit_code(code: int, summary: dict | None, stop: StopRequest | None) -> int:
    """A run's exit status, for either engine: 128 + the signal when stopped, else the run's own
    failure (``code`` ≠ 0), else the verdict's (0 met, 4 missed, 3 collision or formation lost: said on
    stderr; a missed plan is the table's last line)."""
    if stop is not None and stop.is_set():
        return stop.exit_code
    if code == 0 and summary is not None:
        code, reason = verdict(summary)
        if code == 3:
            sys.stderr.write(f"shoreline: error: {reason}\n")
    return code


class _Stopped(Exception):
    """A stop request seen during the start-up or the run (not raised by a signal handler)."""


def _agents_of(procs: dict) -> list[subprocess.Popen]:
    """The current agent processes, by robot (a restarted agent's newest process)."""
    return [p for _, p in sorted((k, p) for k, p in procs.items() if k != "world")]
