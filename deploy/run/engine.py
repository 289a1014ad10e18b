"""``shoreline run --engine inprocess``: the world and the N real firmwares in one process, lockstep.

The same ``world.node.WorldNode`` and the same ``agent.node.Firmware`` objects as the multi-process
product, driven through their step functions (``WorldNode.tick_out``/``tick_in``, ``Firmware.tick_begin``/
``tick_share``/``tick_act``) instead of their Zenoh loops. They talk over :class:`MemoryNet`, an in-memory
network: every message is encoded and tagged by its sender's publisher exactly as over Zenoh, and every
delivery runs through ``protocol.bus.Bus.receiver`` (tag, decode, sender rule, replay guard) of the
receiving process's bus; the firmware's link layer (``protocol.link``: delay, loss, link faults) is the
firmware's own. Deliveries are synchronous (inside the ``put``); the handlers only store, as they must
over Zenoh.

Tick k, in the order the lockstep protocol fixes (docs/design/firmware.md, "Time"):

1. the world: the faults starting at k (process faults carried out here at once, see below), the
   sensors read and published to every robot's HAL, the ground-truth row of k written;
2. every live firmware starts tick k (its formation's members settled), then every one perceives and
   publishes its Algorithm-1 message (phase 1), then every one estimates, controls and sends its
   command (phase 2: every peer message due by k is in, as the lockstep firmware waits for);
3. the world applies the commands of tick k and steps the physics to k + 1.

So every firmware sees the inputs it sees in a multi-process lockstep run, in the same order once its
link layer has ordered them, and ``truth.csv`` is byte-identical to the multi-process run's
(tests/system/test_engine.py). Process faults are emulated here, where the launcher would act on processes:
``kill`` stops stepping the firmware and closes its bus (its liveliness token goes); ``restart`` builds
a fresh firmware that rejoins; ``pause`` in lockstep changes nothing but wall time (the world and the
peers wait for a paused agent), so it is recorded and otherwise ignored; ``world_kill`` ends the world
(its token goes, its record stops at the tick) and the firmwares see it gone. Link and sensor faults are
the world's and the link layer's, unchanged.

Real time is refused: it is about processes sharing CPUs and a network; run it on the processes.
"""
from __future__ import annotations

import ctypes
import glob
import json
import logging
import os
import secrets
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from protocol.auth import KeyRing, Senders, process_names
from protocol.bus import Bus, Liveliness
from protocol.codec import Decoded, encode
from protocol.keys import Keys
from protocol.messages import Clock, FaultRequest, RunControl, Telemetry
from protocol.scenario import Scenario, scenario_to_dict

ENGINES = ("processes", "inprocess")
_clock_ns = time.perf_counter_ns   # stage timers (the thread's CPU clock is a system call here: 3 µs)
log = logging.getLogger("shoreline.engine")


class EngineError(ValueError):
    """A run the in-process engine cannot do (one line naming why)."""


# ------------------------------------------------------------------------------------------- the bus
class MemoryNet:
    """One run's in-memory network: subscriptions by key expression, liveliness tokens and watchers.

    ``put`` hands the bytes to every matching subscription (in the order they were declared) at once;
    routes are cached per concrete key (``zenoh.KeyExpr.intersects`` decides, as Zenoh would)."""

    def __init__(self) -> None:
        self._subs: list[tuple[zenoh.KeyExpr, object, object, bool]] = []   # (key expr, bus, receive, remote_only)
        self._routes: dict[str, tuple] = {}
        self._tokens: dict[str, object] = {}                # key -> declaring bus
        self._watchers: list[tuple[zenoh.KeyExpr, Liveliness]] = []
        self.delivered = 0
        self.delivered_by_kind: dict[str, int] = {}   # deliveries by kind (peer, scan, cmd, ...)
        # the put being delivered and what its first checks gave, by (expected type, keyed): its receivers
        # share one tag check and one decoding of its bytes (MemoryBus._checked)
        self.checked: tuple[bytes | None, dict] = (None, {})
        self.put_ns: dict[str, int] = {}     # wall time in publishers' puts (encode, tag, every receiver's checks
                                             # and handler), by kind: scan, speed, cmd, peer, telemetry, ...

    def _route(self, key: str) -> tuple:
        r = self._routes.get(key)
        if r is None:
            ke = zenoh.KeyExpr(key)
            r = tuple((bus, receive, remote_only) for sub_ke, bus, receive, remote_only in self._subs
                      if sub_ke.intersects(ke))
            self._routes[key] = r
        return r

    def has_route(self, key: str) -> bool:
        return bool(self._route(key))

    def put(self, sender, key: str, data: bytes) -> None:
        outer = self.checked            # (a handler may put in turn: each put has its own)
        self.checked = (data, {})
        try:
            for bus, receive, remote_only in self._route(key):
                if remote_only and bus is sender:
                    continue
                self.delivered += 1
                receive(key, data)
        finally:
            self.checked = outer

    def subscribe(self, bus, key: str, receive, remote_only: bool) -> tuple:
        entry = (zenoh.KeyExpr(key), bus, receive, remote_only)
        self._subs.append(entry)
        self._routes.clear()
        return entry

    def unsubscribe(self, entry) -> None:
        if entry in self._subs:
            self._subs.remove(entry)
            self._routes.clear()

    def watch(self, key: str) -> Liveliness:
        live = Liveliness()
        ke = zenoh.KeyExpr(key)
        live.alive = {k for k in self._tokens if ke.intersects(zenoh.KeyExpr(k))}   # (history, as declared)
        self._watchers.append((ke, live))
        return live

    def unwatch(self, live: Liveliness) -> None:
        self._watchers = [(ke, w) for ke, w in self._watchers if w is not live]

    def _token_event(self, key: str, up: bool) -> None:
        ke = zenoh.KeyExpr(key)
        for wke, live in self._watchers:
            if wke.intersects(ke):
                with live.cond:
                    (live.alive.add if up else live.alive.discard)(key)
                    live.events.append((time.monotonic(), "up" if up else "down", key))
                    live.cond.notify_all()

    def declare_token(self, bus, key: str) -> None:
        self._tokens[key] = bus
        self._token_event(key, True)

    def undeclare_token(self, key: str) -> None:
        if self._tokens.pop(key, None) is not None:
            self._token_event(key, False)


class _MemoryPublisher:
    """``protocol.bus.Publisher`` over :class:`MemoryNet`: the same envelope, sequence and tag."""

    def __init__(self, bus: "MemoryBus", key: str):
        self._bus = bus
        self._src = bus.src
        self._seq = time.time_ns() // 1000       # (as over Zenoh: a restarted process continues above)
        self._keyring = bus.keyring
        self.key = key
        parts = key.split("/")
        self._kind = parts[-1] if parts[1:2] == ["robot"] else (parts + [key])[1]   # scan, speed, cmd, peer, ...

    def put(self, msg) -> int:
        seq = self._seq
        self._seq += 1
        net = self._bus.net
        if not net.has_route(self.key):          # nobody listens: Zenoh would send nothing either
            return seq
        t0 = _clock_ns()
        data = encode(msg, self._src, seq)
        before = net.delivered
        net.put(self._bus, self.key, data if self._keyring is None else self._keyring.sign(data))
        net.put_ns[self._kind] = net.put_ns.get(self._kind, 0) + _clock_ns() - t0
        net.delivered_by_kind[self._kind] = net.delivered_by_kind.get(self._kind, 0) + net.delivered - before
        return seq

    def seal(self, msg) -> bytes:
        """``protocol.bus.Publisher.seal``: the envelope, sequence and tag, not sent."""
        seq = self._seq
        self._seq += 1
        data = encode(msg, self._src, seq)
        return data if self._keyring is None else self._keyring.sign(data)

    def undeclare(self) -> None:
        pass


class _Token:
    def __init__(self, bus: "MemoryBus", key: str):
        self._bus, self.key = bus, key

    def undeclare(self) -> None:
        self._bus.net.undeclare_token(self.key)


class _Subscription:
    def __init__(self, net: MemoryNet, entry):
        self._net, self._entry = net, entry

    def undeclare(self) -> None:
        self._net.unsubscribe(self._entry)


class _Watch:
    def __init__(self, net: MemoryNet, live: Liveliness):
        self._net, self._live = net, live

    def undeclare(self) -> None:
        self._net.unwatch(self._live)


class MemoryBus(Bus):
    """One process's :class:`protocol.bus.Bus` on a :class:`MemoryNet` (no Zenoh session): publishers,
    subscriptions through ``Bus.receiver``, raw subscriptions, liveliness and tokens. ``close``
    undeclares everything, as a process that ends does (its token goes)."""

    def __init__(self, net: MemoryNet, src: str, keyring: KeyRing | None):
        self._init_state(src, keyring)     # (no session: deliberately not Bus.__init__)
        self.net = net
        self.session = None

    def publisher(self, key: str) -> _MemoryPublisher:
        return _MemoryPublisher(self, key)

    def _checked(self, raw, decoder, reject):
        """``Bus._checked``, done once per put for all its receivers that expect the same type: every one
        of them would decode the same bytes to the same message and check the same tag with the same
        sender's key (compared here, key for key). The sender rule, the replay guard and the handler stay
        each receiver's own; a rejection is not shared (each receiver finds and counts its own)."""
        data, done = self.net.checked
        if data is not raw:
            return super()._checked(raw, decoder, reject)
        keyring = self.keyring
        slot = (decoder.expect, keyring is None)
        hit = done.get(slot)
        if hit is not None:
            d, sender_key = hit
            if keyring is None or keyring.peers.get(d.src) == sender_key:
                return d
        d = super()._checked(raw, decoder, reject)
        if d is not None:
            done[slot] = (d, None if keyring is None else keyring.peers.get(d.src))
        return d

    def subscribe(self, key, expect, handler, allow=None, remote_only=False):
        sub = _Subscription(self.net, self.net.subscribe(self, key, self.receiver(key, expect, handler, allow),
                                                         remote_only))
        self._decl.append(sub)
        return sub

    def subscribe_raw(self, key, handler):
        sub = _Subscription(self.net, self.net.subscribe(self, key, handler, False))
        self._decl.append(sub)
        return sub

    def liveliness(self, key: str) -> Liveliness:
        live = self.net.watch(key)
        self._decl.append(_Watch(self.net, live))
        return live

    def token(self, key: str):
        self.net.declare_token(self, key)
        tok = _Token(self, key)
        self._decl.append(tok)
        return tok

    def close(self) -> None:
        for d in reversed(self._decl):
            d.undeclare()
        self._decl.clear()


# --------------------------------------------------------------------------------------------- logs
class _Who(logging.Filter):
    """Tags every log record with the emulated process that is running (``world``, ``agent3``)."""

    def __init__(self) -> None:
        super().__init__()
        self.who = "engine"

    def filter(self, record: logging.LogRecord) -> bool:
        record.who = self.who
        return True


_WHO = _Who()     # set by the engine to whichever part it is running


def single_thread_blas() -> None:
    """One OpenBLAS thread in this process even when numpy was loaded before ``deploy`` set
    ``OPENBLAS_NUM_THREADS`` (``deploy/__init__``: the processes' setting, which the engine must share for
    the same rounding)."""
    for path in glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so")):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(1)
                return


# ------------------------------------------------------------------------------------------- engine
@dataclass
class _Agent:
    fw: object          # agent.node.Firmware
    bus: MemoryBus
    exit_code: int | None = None


class Engine:
    """The run in one process: the world, the N firmwares and the launcher's part (control, telemetry,
    the process faults), each on its own :class:`MemoryBus` of one :class:`MemoryNet`."""

    def __init__(self, sc: Scenario, run_dir: Path, run_id: str | None = None, auth: bool = True,
                 record: bool = False, clock: str | None = None):
        # lazy: deploy.cli imports this module (ENGINES) in every process; these load for an in-process run only
        from agent.node import Firmware
        from deploy.params import agent_params
        from world.node import WorldNode
        if (clock or sc.run.clock) != "lockstep":
            raise EngineError("--engine inprocess: lockstep only (real time needs the processes: --engine processes)")
        single_thread_blas()
        self.sc = sc
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "scenario.json").write_text(json.dumps(scenario_to_dict(sc), indent=2))
        self.run_id = run_id or f"run-{secrets.token_hex(4)}"
        self.keys = Keys(self.run_id)
        self.net = MemoryNet()
        keys = {name: secrets.token_bytes(32) for name in process_names(sc.n_robots)} if auth else None
        self._keyring = (lambda me: KeyRing(me, keys[me], dict(keys))) if auth else (lambda me: None)
        self._Firmware = Firmware
        self.params = [agent_params(sc, k, self.run_id, "lockstep") for k in range(sc.n_robots)]
        self.launcher = MemoryBus(self.net, "launcher", self._keyring("launcher"))
        self.recorder = None
        if record:
            # lazy: deploy.cli imports this module (ENGINES) in every process; these load for an in-process run only
            from deploy.record.record import Recorder
            self.recorder = Recorder(self.run_dir / "run.mcap", self.run_id, sc, clock="lockstep",
                                     verify=self.launcher.keyring.verify if auth else None)
            self.recorder.listen(self.launcher)
        self.last_tel: dict[int, dict] = {}
        self._tel_log = open(self.run_dir / "telemetry.jsonl", "w", encoding="utf-8")
        self.launcher.subscribe(self.keys.telemetry_all, Telemetry, self._on_tel, Senders.robot_agent())
        self.launcher.subscribe(self.keys.fault, FaultRequest, self._on_fault, Senders.only("world"))
        self.t_sim = 0.0
        self.launcher.subscribe(self.keys.clock, Clock, self._on_clock, Senders.only("world"))
        self._control = self.launcher.publisher(self.keys.control)
        self.world_bus = MemoryBus(self.net, "world", self._keyring("world"))
        self.world = WorldNode(sc, self.run_id, self.run_dir, self.world_bus, "lockstep")
        self.agents: dict[int, _Agent] = {}
        self.dead: list[_Agent] = []      # killed firmwares (no longer stepped)
        self.restarts: dict[int, int] = {}
        self.world_killed = False
        self._done: set[tuple] = set()
        for k in range(sc.n_robots):
            a = self._new_agent(k)
            if self.recorder is not None:
                self.recorder.attach(f"agent-{k}.params.json", self.params[k].to_json().encode())
            a.fw.announce()      # its readiness hello and token: every peer is heard at once here
        self.stopped = False
        self.stage_ns: dict[str, int] = {}
        self.ticks_run = 0

    def _new_agent(self, k: int) -> _Agent:
        bus = MemoryBus(self.net, f"agent/{k}", self._keyring(f"agent/{k}"))
        a = _Agent(self._Firmware(self.params[k], bus), bus)
        self.agents[k] = a
        return a

    # the launcher's part ---------------------------------------------------------------------------
    def _on_tel(self, d: Decoded) -> None:
        m: Telemetry = d.msg
        rec = {"robot": m.robot_id, "tick": m.tick, "t": m.t_us / 1e6, "mode": m.mode, "estimates": m.estimates,
               "counters": m.counters, "loops": m.loops}
        self._tel_log.write(json.dumps(rec) + "\n")
        if m.tick >= 0:
            self.last_tel[m.robot_id] = rec

    def _on_clock(self, d: Decoded) -> None:
        self.t_sim = max(self.t_sim, d.msg.t_us / 1e6)

    def _event(self, name: str, **kw) -> None:
        rec = {"wall_monotonic_s": round(time.monotonic(), 6), "source": "engine", "event": name, **kw}
        self.world.events.write(json.dumps(rec) + "\n")
        self.world.events.flush()

    def _on_fault(self, d: Decoded) -> None:
        """The world's FaultRequest, carried out at once (inside the world's put: the world then finds
        the effect, e.g. the token gone, without waiting)."""
        req: FaultRequest = d.msg
        key = (req.action, req.robot_id, req.tick)
        if key in self._done:
            return
        self._done.add(key)
        info = {"action": req.action, "robot": req.robot_id, "tick": req.tick, "t": req.t_us / 1e6}
        if req.action == "world_kill":
            self.world_killed = True
            self.world.stop.set()
            self.world_bus.close()          # its token goes: the firmwares see the world gone
            self._event("fault_action", **info)
            return
        a = self.agents.get(req.robot_id)
        if req.action == "start":
            self.restarts[req.robot_id] = self.restarts.get(req.robot_id, 0) + 1
            self._new_agent(req.robot_id).fw.rejoin_now()
            self._event("fault_action", **info)
            return
        if a is None or a.exit_code is not None:
            self._event("fault_action", **info, note="process not running")
            return
        if req.action == "kill":
            a.bus.close()                   # it stops stepping; its token goes
            a.exit_code = -9
            del self.agents[req.robot_id]
            self.dead.append(a)
        elif req.action == "pause":        # lockstep: everyone waits for a paused agent; only wall time passes
            self._event("fault_action", **info, note="lockstep in process: no effect but wall time")
            return
        self._event("fault_action", **info)

    # the run ---------------------------------------------------------------------------------------
    def step(self, k: int) -> bool:
        """Tick k (see the module docstring); False when the world has stopped. The wall time of each
        stage is added up in ``stage_ns``."""
        world = self.world
        ns = self.stage_ns
        t0 = _clock_ns()
        _WHO.who = "world"
        if not world.tick_out(k):
            return False
        t1 = _clock_ns()
        live = [(f"agent{r}", a) for r, a in sorted(self.agents.items())]
        speeds = []
        for _, a in live:
            sp = a.fw.hal.latest_speed()
            if sp is None or sp.tick != k:
                raise RuntimeError(f"engine: agent {a.fw.me} has no speed of tick {k}")
            speeds.append(sp)
        for (who, a), sp in zip(live, speeds):
            _WHO.who = who
            a.fw.tick_begin(sp)
        t2 = _clock_ns()
        for who, a in live:
            _WHO.who = who
            a.fw.tick_share()
        t3 = _clock_ns()
        for who, a in live:
            _WHO.who = who
            a.fw.tick_act()
        t4 = _clock_ns()
        _WHO.who = "world"
        if k < self.sc.n_ticks:
            world.tick_in(k)
        t5 = _clock_ns()
        for name, dt in (("world_out", t1 - t0), ("agents_begin", t2 - t1), ("agents_share", t3 - t2),
                         ("agents_act", t4 - t3), ("world_in", t5 - t4)):
            ns[name] = ns.get(name, 0) + dt
        self.ticks_run += 1
        return True

    def run(self, progress=None) -> int:
        """Start, every tick, stop; the world's exit status (0)."""
        self._control.put(RunControl("start", 0))
        self.world.begin()
        k = 0
        for k in range(self.sc.n_ticks + 1):
            if not self.step(k):
                break
            if progress is not None and progress(k) is False:    # (a stop request)
                break
        if self.world_killed:
            self.world._truth.close()       # (a killed world writes no world.json)
            for a in self.agents.values():
                a.fw._world_gone()
        else:
            self.world.finish()
        self._control.put(RunControl("stop", 0))
        self.stopped = True
        return 0

    def close(self) -> dict | None:
        """Every bus closed, the agents' loop statistics written; the recording's figures (or None)."""
        for k, a in self.agents.items():
            (self.run_dir / f"agent-{k}.stats.json").write_text(json.dumps(a.fw.loop_stats(), indent=1))
            a.bus.close()
            if a.exit_code is None:
                a.exit_code = 0
        self.world.close()
        self.world_bus.close()
        self._tel_log.close()
        rec = None
        if self.recorder is not None:
            self.recorder.wait_quiet(0.0)
            rec = self.recorder.close(self.run_dir / "events.jsonl")
        self.launcher.close()
        return rec

    def exit_codes(self) -> dict:
        codes = {"world": None if self.world_killed else 0}
        for k in range(self.sc.n_robots):
            a = self.agents.get(k)
            codes[f"agent{k}"] = a.exit_code if a is not None else -9
        return codes


@contextmanager
def _engine_log(run_dir: Path):
    """The ``shoreline`` loggers into ``run_dir/engine.log`` at INFO while the run lasts, each line headed by
    the part that logged it (``_WHO``); their level and handlers as before afterwards."""
    handler = logging.FileHandler(run_dir / "engine.log", mode="w", encoding="utf-8")
    handler.addFilter(_WHO)
    handler.setFormatter(logging.Formatter("%(who)s %(levelname)s %(message)s"))
    root = logging.getLogger("shoreline")
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()


def _drive(eng: Engine, prog, stop) -> int:
    """``eng.run`` with the progress bar (``prog``, a ``deploy.run.launcher._Progress``) redrawn every 25
    ticks and ``stop`` polled every tick; 130 after a Ctrl-C, else 0."""
    code = 0

    def tick(k: int) -> bool:
        if prog.enabled and k % 25 == 0:
            prog.t_sim = eng.t_sim
            prog.draw()
        return stop is None or not stop.is_set()

    try:
        eng.run(tick)
    except KeyboardInterrupt:
        code = 130
    prog.t_sim = eng.t_sim
    prog.draw(final=True)
    return code


def _summarise(run_dir: Path, sc: Scenario, eng: Engine | None, recording: dict | None, figures: bool,
               wall_s: float, interrupted: bool) -> dict | None:
    """The Foxglove layout beside run.mcap (into ``recording``), and summary.json as the launcher's plus
    ``engine`` and the in-memory network's deliveries per tick; the summary (None without a record)."""
    summary = None
    if recording is not None:     # the Foxglove layout of this run's N, beside run.mcap
        # lazy: deploy.cli imports this module (ENGINES) in every process; these load for an in-process run only
        from deploy.record.foxglove_layout import write_layout
        recording["layout"] = str(write_layout(run_dir, sc.n_robots))
    if (run_dir / "truth.csv").exists() or interrupted:
        # lazy: deploy.cli imports this module (ENGINES) in every process; these load for an in-process run only
        from deploy.analysis.report import write_report
        summary = write_report(run_dir, sc, wall_s=wall_s, mode="lockstep", telemetry=eng.last_tel if eng else None,
                               recording=recording, figures=figures,
                               exit_codes=eng.exit_codes() if eng else {}, interrupted=interrupted)
    if summary is not None:
        summary_path = run_dir / "summary.json"
        data = json.loads(summary_path.read_text())
        data["engine"] = summary["engine"] = "inprocess"
        if eng is not None and eng.t_sim > 0:     # what the in-memory network carried, per tick by kind
            ticks = eng.t_sim * sc.physics.tick_hz
            data["deliveries_per_tick"] = summary["deliveries_per_tick"] = {
                k: round(v / ticks, 3) for k, v in sorted(eng.net.delivered_by_kind.items())}
        summary_path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return summary


def run_inprocess(sc: Scenario, run_dir: Path, progress: bool = True, clock: str | None = None,
                  run_id: str | None = None, auth: bool = True, record: bool = True, figures: bool = True,
                  stop=None, **processes_only):
    """``shoreline run --engine inprocess``: ``deploy.run.launcher.launch``'s call, the run in one process; a
    ``deploy.run.launcher.RunResult`` (the run directory as the launcher's: truth.csv, summary.json,
    events.jsonl, world.json, telemetry.jsonl, agent-K.stats.json, engine.log; run.mcap with ``record``).
    ``auth=False`` skips the tags (no signing, no checks). ``stop`` (``deploy.run.lifecycle.StopRequest``):
    once set (a signal), the run ends after the current tick, what was recorded is summarised with
    ``interrupted: true``, and the exit status is 128 + the signal, as the launcher's. ``processes_only``:
    the launcher's Zenoh options (``world_listen``, ``connect``, ``zenoh_config``), refused when given."""
    given = [k for k, v in processes_only.items() if v]
    if given:
        raise EngineError(f"--engine inprocess: {given[0]}: the in-process engine has no Zenoh session")
    # lazy: deploy.cli imports this module (ENGINES) in every process; these load for an in-process run only
    from agent import kernels
    from deploy.run.launcher import RunResult, _Progress, run_exit_code
    kernels.warm()
    wall0 = time.monotonic()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    eng = None
    code = 0
    recording = None
    with _engine_log(run_dir):
        try:
            eng = Engine(sc, run_dir, run_id=run_id, auth=auth, record=record, clock=clock)
            code = _drive(eng, _Progress(sc.duration_s, progress), stop)
        finally:
            if eng is not None:
                recording = eng.close()
    wall_s = time.monotonic() - wall0
    interrupted = stop is not None and stop.is_set()
    summary = _summarise(run_dir, sc, eng, recording, figures, wall_s, interrupted)
    return RunResult(run_dir, run_exit_code(code, summary, stop), wall_s, summary, recording)
