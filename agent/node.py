"""The agent firmware process: one per robot.

Shell around the pure cores: the HAL brings scans and speeds, the link layer brings peers' Algorithm-1
messages, the task table runs sensor (+ perception) → peer → estimator → control → telemetry at their
rates, the supervisor decides whether the control output may reach the motors.

Time base. The world's Speed message of tick k *is* the clock (t = k·Δt, the world's timestamps serve as
a synchronised clock, as PTP would give a real robot). Each tick runs in two phases: perceive and
publish this robot's Algorithm-1 message; then estimate, control and answer. Under lockstep the firmware
waits (with deadlines) for the scan the Speed announces and, between the phases, for every live peer's
message that can be due, and always answers tick k (the world waits for it). In real time it waits only
briefly for the scan and uses the peers' newest arrived messages; the world applies the command at the
tick's actuation instant, which the law is evaluated for (actuation-delay compensation).

Overruns in real time (as firmware handles them). The loop always takes the world's newest Speed: ticks
that came while it was busy are skipped and counted (``ticks_skipped``), never replayed in a burst. A
tick whose command cannot reach the world before its actuation instant (the tick's start, estimated
from the arrivals as the earliest seen over a window, + REALTIME_ACTUATION_PHASE of the period −
ACTUATION_MARGIN_US) is an overrun (``tick_overruns``): its command is predicted to the *next* instant,
when it will act, with the force that really acts until then (the one held, confirmed by the world's
``applied_cmd_tick``: ``AgentCore.acknowledge``). A command that still leaves after its instant's
deadline is counted as ``late_commands``. Real-time scheduling (SCHED_FIFO, memory locking, the garbage
collector paced between ticks) is ``protocol.rtsched``'s; ``agent.rt_priority`` = 0 turns it off.

Parameters come in as :class:`AgentParams`, which holds nothing lab-frame: no initial positions, no
sensor headings, no obstacle geometry.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import AfterValidator

from agent import kernels
from agent.association import LABEL_UNASSIGNED, Perceiver
from agent.blink import AT_REST_M_S, STARTUP_BRAKE_S, STARTUP_WAIT_S, Blinker
from agent.control import Gains, lyapunov
from agent.core import AgentCore, CoreConfig
from agent.fusion import FusedEstimate
from agent.hal import EmulatorHAL
from agent.membership import from_wire, label_lookup, outsiders_seen, reduced_plan, to_wire
from agent.perception import LABEL_GATED
from agent.supervisor import ACTIVE, STOPPED, WARMUP, Inputs, Supervisor
from agent.tasks import Scheduler, task_table
from protocol.auth import KeyRing, Senders, split
from protocol.bus import Bus
from protocol.codec import Decoded, Decoder
from protocol.keys import Keys
from protocol.link import LinkFault, LinkModel, LinkReceiver, neighbours, relayed_origins, ring_k
from protocol.messages import REALTIME_ACTUATION_PHASE, ForceCommand, PeerObservation, RunControl, Telemetry
from protocol.rtsched import GcPacer, Histogram, RtState, enter_realtime, thread_policies, tune_session_threads
from protocol.scenario import (AGENT_RATES, DcM, FaultDuration, FaultT, Groups, LinkFaultKind, Probability, RadiusM,
                               RangeNoiseM, ScanHz, ShapeS, SpeedNoiseMS, StartS, TickHz, AgentConfig, LinkConfig,
                               check_rate_divides)
from protocol.signals import on_stop_signals
from protocol.schema import ClockMode, ClockModeField, check, declarations, doc, integer, real

log = logging.getLogger("shoreline.agent")

LOCKSTEP_INPUT_DEADLINE_S = 5.0   # how long a lockstep tick waits for a scan or a peer before going on
READY_HELLO_PERIOD_S = 0.1
REALTIME_SCAN_WAIT_S = 0.005
REALTIME_PEER_WAIT_S = 0.0        # real time: no wait for peers (their newest arrived message is used)
ACTUATION_MARGIN_US = 1_000   # real time: a command's flight to the world, kept free before its actuation instant
ANCHOR_WINDOW_TICKS = 50      # ... the tick's start = the earliest arrival over this many ticks (two windows)
PEER_LOST_S = 0.5     # real time: a peer silent this long (or whose token is gone) leaves the formation
RX_GAP_S = 0.1        # ... a gap this long between its messages ends a stretch of talking
REJOIN_HOLD_S = 0.3   # ... and it rejoins after talking again, without a gap, this long
PHASE_1 = ("sensor", "peer")
PHASE_2 = ("estimator", "control")
AFTER_ACTUATION = ("telemetry",)    # off the critical path: after the command has gone


def _direction(v: int) -> int:
    if v not in (1, -1):
        raise ValueError(f"must be 1 or -1, got {v!r}")
    return v


Direction = Annotated[int, integer("", "+1 ccw, −1 cw round the obstacle"), AfterValidator(_direction)]
PlanEntry = tuple[StartS, ShapeS, DcM]
LinkFaultEntry = tuple[LinkFaultKind, FaultT, FaultDuration,
                       Annotated[int, integer("", "robot index (-1: every link)", ge=-1)], Groups, Probability,
                       Probability]


@dataclass(frozen=True)
class AgentParams:
    """Everything the firmware is configured with (robot frame / formation level only). Each field is
    declared once (``protocol.schema``); the tables and the fields it shares with the scenario carry the
    scenario's declarations, so that the firmware and the scenario parser take the same values."""

    run_id: Annotated[str, doc("the run's id, first segment of every key", strict=True, min_length=1)]
    robot_id: Annotated[int, integer("", "this robot's index, 0..n_robots-1", ge=0)]
    n_robots: Annotated[int, integer("", "formation size N", ge=3)]
    radius_m: RadiusM
    direction: Direction                # +1 ccw, −1 cw round the obstacle
    clock: Annotated[ClockModeField, doc("the run's clock (run.clock)")]
    tick_hz: TickHz
    sensor_hz: ScanHz
    agent: AgentConfig                  # the scenario's [agent] table as it is: rates and timeouts
    gains: Gains                        # the scenario's [gains]
    link: LinkConfig                    # the scenario's [link]: delay, jitter, loss
    plan: Annotated[tuple[PlanEntry, ...], doc("(t_start_s, s⁰, d⁰) of each segment", min_length=1)]
    link_seed: Annotated[int, integer("", "the link model's seed (derived from the run seed, not it)", ge=0)] = 0
    link_faults: Annotated[tuple[LinkFaultEntry, ...],
                           doc("scheduled link faults, the link layer's emulation (not the firmware's): "
                               "(kind, t_s, duration_s, robot, groups, p_enter, p_exit)")] = ()
    max_force_n: Annotated[float, real("N", "actuator saturation (norm)", gt=0.0)] = 50.0
    range_noise_m: RangeNoiseM = 0.0          # the LIDAR's datasheet range noise (σ): sizes the boundary fit
    speed_noise_m_s: SpeedNoiseMS = 0.0       # the speedometer's datasheet noise (σ): weights its readings

    def core_config(self) -> CoreConfig:
        """What the per-tick core (``agent.core``) needs of these parameters."""
        return CoreConfig(
            robot_id=self.robot_id, n_robots=self.n_robots, radius_m=self.radius_m, direction=self.direction,
            tick_s=1.0 / self.tick_hz, control_s=1.0 / self.agent.control_hz,
            actuation_phase=0.0 if self.clock == ClockMode.LOCKSTEP else REALTIME_ACTUATION_PHASE,
            gains=self.gains, plan=self.plan, max_force_n=self.max_force_n, range_noise_m=self.range_noise_m,
            speed_noise_m_s=self.speed_noise_m_s)

    def to_json(self) -> str:
        """The firmware's parameter file: what a robot is configured with, nothing lab-frame."""
        d = dataclasses.asdict(self)
        return json.dumps(d, indent=2)

    @classmethod
    def from_json(cls, text: str) -> "AgentParams":
        """Parse a parameter file, checked against the declarations; a missing, unknown or bad field
        raises ValueError naming it (``agent parameters: gains.k1: must be a number > 0, got 0.0``)."""
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ValueError(f"agent parameters: not valid JSON ({str(exc).splitlines()[0]})") from None
        if not isinstance(d, dict):
            raise ValueError(f"agent parameters: must be a JSON object, got {type(d).__name__}")
        decls = declarations(cls)
        unknown = sorted(set(d) - set(decls))
        if unknown:
            raise ValueError(f"agent parameters: unknown field {str(unknown[0])[:40]!r}")
        for name, f in decls.items():
            if name not in d and f.default is dataclasses.MISSING:
                raise ValueError(f"agent parameters: missing field {name!r}")
        for name, table in _TABLES.items():     # the tables come whole: no default taken for a missing key
            names = set(declarations(table))
            if not isinstance(d[name], dict) or set(d[name]) != names:
                raise ValueError(f"agent parameters: {name}: must be an object with exactly {sorted(names)}")
        p = check(cls, "", d, error=_ParamError)
        if not p.robot_id < p.n_robots:
            raise ValueError(f"agent parameters: robot_id {p.robot_id} of n_robots {p.n_robots} (N >= 3)")
        if any(len(s0) != 2 * p.n_robots - 3 for _, s0, _ in p.plan):
            raise ValueError(f"agent parameters: plan: every s must have 2N-3 = {2 * p.n_robots - 3} entries")
        try:
            check_rate_divides("sensor_hz", p.sensor_hz, p.tick_hz)
            for k in AGENT_RATES:
                check_rate_divides(f"agent.{k}", getattr(p.agent, k), p.tick_hz)
        except ValueError as exc:
            raise ValueError(f"agent parameters: {exc}") from None
        return p


class _ParamError(ValueError):
    """A parameter-file field's one-line error, in the parameter file's own form."""

    def __init__(self, message: str):
        super().__init__("agent parameters: " + message.lstrip("."))


def link_faults(p: AgentParams) -> tuple[LinkFault, ...]:
    """The parameters' link faults as :class:`protocol.link.LinkFault` s (windows in ticks)."""
    out = []
    for kind, t_s, dur, robot, groups, pe, px in p.link_faults:
        k0 = int(round(t_s * p.tick_hz))
        out.append(LinkFault(kind, k0, k0 + max(1, int(round(dur * p.tick_hz))), robot,
                             tuple(tuple(g) for g in groups), pe, px))
    return tuple(out)


_TABLES = {"gains": Gains, "agent": AgentConfig, "link": LinkConfig}


def _under_control(m: PeerObservation) -> bool:
    """The sender is under law (19): it applied a force, and not zero (warming up, braked or making its
    identification moves, a robot's message carries a zero force)."""
    return bool(m.force_valid) and any(f != 0.0 for f in m.force_tangent_n)


class Firmware:
    def __init__(self, p: AgentParams, bus: Bus):
        """Robot ``p.robot_id``'s firmware on ``bus``. The parts are set up in this order, which is also the order
        of its bus declarations (the HAL's, the relay receiver, the publishers, the subscriptions)."""
        self.p = p
        self.bus = bus
        self.keys = Keys(p.run_id)
        self.me = p.robot_id
        self.hal = EmulatorHAL(bus, self.keys, self.me)
        self._init_perception(p)
        self._init_tasks(p)
        self._init_link(p, bus)
        self._init_counters(p)
        self._init_state(p)
        self._init_io(p, bus)

    def _init_perception(self, p: AgentParams) -> None:
        """The unlabelled scan's perception (``agent.association``) and identification by motion (``agent.blink``),
        the start-up flags, and the formation of all ``p.n_robots`` with its core."""
        # a scan without labels (a real scanner's): robots found and told apart here, in the run's ids
        self.perceiver = Perceiver(self.me, p.n_robots, p.radius_m, p.direction, p.range_noise_m)
        # start-up without identities (a symmetric formation that the ranges cannot name): brake, then say
        # who this robot is by moving (agent.blink)
        self.blinker = Blinker(self.me, p.n_robots, p.tick_hz, max(1, round(p.tick_hz / p.sensor_hz)),
                               p.range_noise_m)
        self.perceiver.blinker = self.blinker
        self._unlabelled = False       # the scans come without labels
        self._ever_active = False      # this robot has been under law (19)
        self._peer_active = False      # a peer is under law (19) (a non-zero applied force): not a start-up
        self._identifying = False      # last control tick: start-up identification (brake, moves)
        self._brake = False            # this tick's command asks the driver to brake
        self._hint_tick = -1
        self._accel_body: dict[int, np.ndarray] = {}   # members' accelerations relative to this robot (law (19))
        self.members: tuple[int, ...] = tuple(range(p.n_robots))
        self.core: AgentCore | None = None
        self._lut = None
        self._set_members(self.members, tick=-1)
        self.member_log: list[tuple[int, tuple[int, ...]]] = []

    def _init_tasks(self, p: AgentParams) -> None:
        """The peers' arrival times (monotonic s), the supervisor (every input's timeout ``agent.scan_timeout_s``)
        and the task table at its rates."""
        self._rx_wall: dict[int, float] = {}      # peer → monotonic s of its newest message
        self._t_first_tick = 0.0
        self._talk_since: dict[int, float] = {}    # peer → monotonic s since it has talked without a gap
        t_us = int(p.agent.scan_timeout_s * 1e6)
        self.sup = Supervisor(scan_timeout_us=t_us, speed_timeout_us=t_us, estimate_timeout_us=t_us)
        self.sched = Scheduler(task_table(p.sensor_hz, p.agent.estimator_hz, p.agent.peer_hz, p.agent.control_hz, p.agent.telemetry_hz), {
            "sensor": self._task_sensor, "estimator": self._task_estimator, "peer": self._task_peer,
            "control": self._task_control, "telemetry": self._task_telemetry})

    def _init_link(self, p: AgentParams, bus: Bus) -> None:
        """The link model applied to the peers' messages (``protocol.link``: delay, jitter, loss, faults, one
        seed) and the ``[link]`` topology's neighbours and relays, with the receiver of relayed envelopes."""
        self.link = LinkReceiver(LinkModel(p.link.delay_s, p.link.jitter_s, p.link.loss, p.link_seed), self.me,
                                 clock=p.clock, tick_hz=p.tick_hz, faults=link_faults(p))
        self._link_lock = threading.Lock()
        self.heard: dict[int, int] = {}          # peer → newest tick seen arriving (before the link model)
        # [link] topology: the robots heard directly, and those whose messages this robot relays (ring:K)
        self.nbrs = frozenset(neighbours(self.me, p.n_robots, p.link.topology))
        self._relay_for = frozenset(relayed_origins(self.me, p.n_robots, p.link.topology))
        self._relayed_by_nbrs = any(self.me in relayed_origins(j, p.n_robots, p.link.topology) for j in self.nbrs)
        self._relay_out: dict[int, bytes] = {}    # origin → its newest envelope, for this robot's next message
        self._relay_raw: dict[tuple[int, int], bytes] = {}   # (neighbour, tick) → its envelope, until delivered
        self._relay_seq: dict[int, int] = {}      # origin → newest envelope seq taken in (relayed)
        self._relay_rx = bus.receiver(self.keys.peer_all, PeerObservation, self._on_relayed,
                                      lambda src, m: 0 <= m.robot_id < p.n_robots and src == f"agent/{m.robot_id}")
        self._relay_dec = Decoder(expect=PeerObservation)
        self._heard_cond = threading.Condition()

    def _init_counters(self, p: AgentParams) -> None:
        """The run's stop event and counters (real time adds the skipped ticks, overruns and late commands),
        the real-time state (what the host granted, the GC pacer, the arrival anchor of the actuation
        deadline, ns) and the estimator's status counts."""
        self.stop_event = threading.Event()
        self.world_seen = False
        self.counters = {"late_scan": 0, "late_peer": 0, "est_fail": 0, "lyapunov_increase": 0, "ticks": 0}
        if p.clock == ClockMode.REALTIME:
            self.counters.update(ticks_skipped=0, tick_overruns=0, late_commands=0)
        self.rt = RtState()                  # what the host granted (run_agent fills it in)
        self.gc = GcPacer()
        self._deadline_ns: int | None = None   # real time: the latest a command can leave to make its instant
        self._anchor = [None, None]            # (window minimum, previous window's) of arrival − world time, ns
        self._anchor_n = 0
        self.est_status: dict[str, int] = {}

    def _init_state(self, p: AgentParams) -> None:
        """The latest inputs and outputs, the tick's time (µs) and the loop's timing histograms (µs)."""
        # latest inputs/outputs
        self.scan = None
        self.speed = None
        self._scan_tick_done = -1
        self._speed_tick_done = -1
        self.est: FusedEstimate | None = None
        self.out: PeerObservation | None = None
        self.last_ok_us: int | None = None
        self.force_body = (0.0, 0.0)
        self._monitor = False
        self.tick = -1
        self.now_us = 0
        self._tick_busy = Histogram()          # speed arrival → command sent, per tick (µs; constant memory)
        self._jitter = Histogram()             # |spacing of consecutive ticks' arrivals − the period| (µs)
        self._last_rx: tuple[int, int] | None = None   # (tick, monotonic ns of its speed's arrival)
        self._act_offset_us = int(round(REALTIME_ACTUATION_PHASE * 1e6 / p.tick_hz))
        self._v_prev: tuple[int, float] | None = None
        self.v_a = float("nan")
        self._ran: list[str] = []                # the tick's tasks run so far (phase 1)
        self._sent_peer: PeerObservation | None = None
        self._sent_tel: Telemetry | None = None

    def _init_io(self, p: AgentParams, bus: Bus) -> None:
        """This robot's publishers and liveliness, and its subscriptions: the peers it hears (ring:K: only the
        neighbours' keys) and the launcher's run control."""
        self._peer_pub = bus.publisher(self.keys.peer(self.me))
        self._tel_pub = bus.publisher(self.keys.telemetry(self.me))
        self.live = bus.liveliness(self.keys.alive_all)
        n = p.n_robots
        allow = lambda src, m: 0 <= m.robot_id < n and src == f"agent/{m.robot_id}"   # noqa: E731
        if len(self.nbrs) == n - 1:
            bus.subscribe(self.keys.peer_all, PeerObservation, self._on_peer, allow, remote_only=True)
        else:   # ring:K: only the neighbours' keys, so that Zenoh routes N·2K messages a round, not N(N−1)
            for j in sorted(self.nbrs):
                bus.subscribe(self.keys.peer(j), PeerObservation, self._on_peer, allow, remote_only=True)
        bus.subscribe(self.keys.control, RunControl, self._on_control, Senders.only("launcher"))

    # -- the formation's members -----------------------------------------------------------------
    def _set_members(self, members: tuple[int, ...], tick: int) -> None:
        """A new formation: the core rebuilt for these robots (reduced plan, fresh filter: it warms up
        again); fewer than 3 members: no formation law, the robot holds (its driver brakes it)."""
        self.members = members
        self._lut = label_lookup(self.p.n_robots, members)
        if len(members) < 3:
            self.core = None
            return
        cfg = dataclasses.replace(self.p.core_config(), robot_id=members.index(self.me), n_robots=len(members),
                                  plan=reduced_plan(self.p.plan, members))
        self.core = AgentCore(cfg)
        self._scan_tick_done = -1
        self._speed_tick_done = -1
        self.out = None
        self.est = None

    def _update_members(self, tick: int) -> None:
        """At the start of a tick: a member is lost when it is gone (liveliness) or silent — in lockstep,
        its message of the previous tick never came and its token is gone (both settled before this tick
        could start, so every survivor decides at the same tick); in real time, no message for
        ``agent.peer_timeout_s``. A robot that is alive and talking again rejoins."""
        live = set(self.peers_alive())
        lockstep = self.p.clock == ClockMode.LOCKSTEP
        now = time.monotonic()
        timeout = self.p.agent.peer_timeout_s

        def talking(j: int, back: bool = False) -> bool:
            if lockstep:
                return self.heard.get(j, -10) >= tick - 1
            if back:   # rejoin: talking again, without a gap, for REJOIN_HOLD_S
                return now - self._rx_wall.get(j, -1e9) <= RX_GAP_S and now - self._talk_since.get(j, now) >= REJOIN_HOLD_S
            return now - max(self._rx_wall.get(j, -1e9), self._t_first_tick) <= max(timeout, PEER_LOST_S)

        new = []
        for j in range(self.p.n_robots):
            if j == self.me:
                new.append(j)
            elif j in self.members:
                if lockstep:
                    if j in live or talking(j):
                        new.append(j)
                elif j in live and talking(j):
                    new.append(j)
            elif j in live and talking(j, back=True) and self.heard.get(j, -10) >= 0:
                new.append(j)
        new = tuple(new)
        if new != self.members:
            lost = sorted(set(self.members) - set(new))
            back = sorted(set(new) - set(self.members))
            log.warning("tick %d: formation %s -> %s (lost %s, back %s)", tick, list(self.members), list(new), lost, back)
            self.member_log.append((tick, new))
            self.counters["formation_changes"] = self.counters.get("formation_changes", 0) + 1
            self._set_members(new, tick)

    # -- inputs (zenoh callback threads: store only) -------------------------------------------
    def _on_peer(self, d: Decoded) -> None:
        m: PeerObservation = d.msg
        src = m.robot_id
        if src == self.me or src >= self.p.n_robots or src not in self.nbrs:
            return
        if src in self._relay_for and m.tick >= 0 and m.relayed:
            with self._link_lock:
                self._relay_raw[(src, m.tick)] = m.relayed[0]   # its plain envelope, relayed once delivered
        if m.tick >= 0:   # (tick < 0: a readiness hello)
            sent = m.tick if self.p.clock == ClockMode.LOCKSTEP else time.monotonic_ns() // 1000
            # the link model's per-message key is the sender's tick, not the envelope seq: the number of
            # readiness hellos before the start (hence the seq) depends on process timing, the tick does
            # not. Offered before it counts as heard: a tick that waited for it must find it in the link.
            with self._link_lock:
                self.link.offer(src, m.tick, sent, m)
        with self._heard_cond:
            self.heard[src] = max(self.heard.get(src, -10), m.tick)
            if m.tick >= 0:
                now = time.monotonic()
                if now - self._rx_wall.get(src, -1e9) > RX_GAP_S:
                    self._talk_since[src] = now
                self._rx_wall[src] = now
            self._heard_cond.notify_all()

    def _on_control(self, d: Decoded) -> None:
        if d.msg.command == "stop":
            self.stop_event.set()

    def world_alive(self) -> bool:
        return self.keys.alive_world in self.live.snapshot()

    def peers_alive(self) -> list[int]:
        live = self.live.snapshot()
        return [j for j in range(self.p.n_robots) if j != self.me and self.keys.alive_agent(j) in live]

    # -- tasks ---------------------------------------------------------------------------------
    def _task_sensor(self, now_us: int) -> None:
        """Newest scan and speed. A new scan is perceived at once (Algorithm 1 steps 1–5 and this
        robot's frame measurement), so that the peer task can publish it before the estimator fuses
        the peers'; a speed without a new scan is filed alone."""
        self.scan = self.hal.latest_scan()
        self.speed = self.hal.latest_speed()
        sc, sp = self.scan, self.speed
        core = self.core
        if core is None:
            return
        speed = sp.speed_m_s if sp is not None and sp.tick == self.tick else None
        if speed is not None and not math.isfinite(speed):
            speed = None                                # the driver reported no reading
        if sp is not None and sp.tick != self._speed_tick_done:
            core.acknowledge(sp.tick, sp.applied_cmd_tick)
        if sc is not None and sc.tick != self._scan_tick_done:
            self._scan_tick_done = sc.tick
            if sc.labels is None:
                labels = self._core_labels(self._perceive_unlabelled(sc))
            else:
                self.perceiver.note_labels(sc.tick, sc.labels)
                labels = self._lut[np.asarray(sc.labels, dtype=np.int64) + 2]
            self.out = core.perceive(self.tick, sc.t_us, sc.ranges_m, labels, sc.angle_min_rad,
                                     sc.angle_increment_rad, speed, measure=not self.blinker.taking_part(sc.tick))
        elif sp is not None and sp.tick != self._speed_tick_done:
            self.out = core.perceive(self.tick, sp.t_us, None, None, 0.0, 0.0, speed)
        if sp is not None:
            self._speed_tick_done = sp.tick

    def _perceive_unlabelled(self, sc) -> np.ndarray:
        """Run-id labels of a ranges-only scan (``agent.association``), with the shared estimate of the
        last tick as the gate for members without a track. Times are the world ticks' (one clock with
        the peers' messages in both clock modes)."""
        core = self.core
        fused, axes = None, None
        if core is not None and core.fused is not None and core.fused.x is not None:
            n = core.cfg.n_robots
            q = core.fused.x[:2 * n].reshape(n, 2)
            fused = {j: q[i] for i, j in enumerate(self.members)}
            axes = core.axes_body
        self._unlabelled = True
        sp = self.speed
        at_rest = sp is not None and math.isfinite(sp.speed_m_s) and sp.speed_m_s < AT_REST_M_S
        start_up = self._identifying and not self._peer_active
        lab = self.perceiver.label(sc.tick, self._tick_us(sc.tick), sc.ranges_m, sc.angle_min_rad,
                                   sc.angle_increment_rad, self.members, fused, axes, self._accel_body,
                                   identifying=start_up and at_rest, decode=not self._peer_active)
        self._hint_tick = self.tick
        return lab

    def _core_labels(self, run_labels: np.ndarray) -> np.ndarray:
        """Run-id labels → the core's (member indices, outsiders, −3 for gated returns and unassigned discs)."""
        lab = np.asarray(run_labels, dtype=np.int64)
        out = self._lut[np.clip(lab, -2, self.p.n_robots - 1) + 2]
        out[(lab == LABEL_GATED) | (lab == LABEL_UNASSIGNED)] = LABEL_GATED
        return out

    def _tick_us(self, tick: int) -> int:
        return int(round(tick * 1e6 / self.p.tick_hz))

    def _drain_link(self) -> None:
        now = self.tick if self.p.clock == ClockMode.LOCKSTEP else time.monotonic_ns() // 1000
        with self._link_lock:
            due = self.link.pop_due(now)
        for src, _, m in due:
            self.perceiver.peer_position(m.robot_id, self._tick_us(m.tick), m.positions_tangent_m, m.valid,
                                        m.occluded)
            self._peer_active = self._peer_active or _under_control(m)
        if self.core is None:
            return
        for src, _, m in due:
            if self._relay_for:
                raw = self._relay_raw.pop((src, m.tick), None)
                if raw is not None:
                    self._relay_out[src] = raw
            local = from_wire(m, self.members, self.p.n_robots)
            if local is not None:
                self.core.receive(local.robot_id, m.tick, local)
            for env in m.relayed[1:]:      # ring:K: the messages this neighbour relays, as their senders signed them
                self._take_relayed(env)
        if self._relay_raw:                # (messages the link lost are never relayed)
            with self._link_lock:
                for key in [k for k in self._relay_raw if k[1] < self.tick - 64]:
                    del self._relay_raw[key]

    def _take_relayed(self, env: bytes) -> None:
        """A relayed envelope: the newest of its sender only (it may come by two ways round the ring), then
        the subscription's checks (its sender's tag, the sender rule), then as if heard from its sender."""
        head = self._relay_dec.envelope(env if self.bus.keyring is None else split(env))
        if head is None:
            self.counters["relayed_malformed"] = self.counters.get("relayed_malformed", 0) + 1
            return
        src_id, seq = head[2], head[3]
        origin = int(src_id.split("/")[1]) if isinstance(src_id, str) and src_id.startswith("agent/") and src_id[6:].isdigit() else -1
        if origin == self.me or origin in self.nbrs or not 0 <= origin < self.p.n_robots:
            return
        if not isinstance(seq, int) or seq <= self._relay_seq.get(origin, -1):
            self.counters["relayed_stale"] = self.counters.get("relayed_stale", 0) + 1
            return
        self._relay_seq[origin] = seq
        self._relay_rx(self.keys.peer(origin), env)
        if origin in self._relay_for:
            self._relay_out[origin] = env

    def _on_relayed(self, d: Decoded) -> None:
        m: PeerObservation = d.msg
        if m.relayed:                      # a relayed message carries no relays (they would nest without end)
            self.counters["relayed_malformed"] = self.counters.get("relayed_malformed", 0) + 1
            return
        self.counters["relayed_in"] = self.counters.get("relayed_in", 0) + 1
        with self._heard_cond:
            self.heard[m.robot_id] = max(self.heard.get(m.robot_id, -10), m.tick)
            self._rx_wall[m.robot_id] = time.monotonic()
        if m.tick < 0:
            return
        # (a relayed frame-free message names its sender's disc as a direct one does: ring:K without labels)
        self.perceiver.peer_position(m.robot_id, self._tick_us(m.tick), m.positions_tangent_m, m.valid,
                                        m.occluded)
        self._peer_active = self._peer_active or _under_control(m)
        if self.core is None:
            return
        local = from_wire(m, self.members, self.p.n_robots)
        if local is not None:
            self.core.receive(local.robot_id, m.tick, local)

    def _task_estimator(self, now_us: int) -> None:
        self._drain_link()
        if self.core is None:
            self.est = None
            return
        est = self.core.estimate(self.tick)
        self.est = est
        if est.ok:
            self.last_ok_us = now_us
        else:
            self.est_status[est.status] = self.est_status.get(est.status, 0) + 1
            if est.status not in ("warming", "no_data"):
                self.counters["est_fail"] += 1

    def _task_peer(self, now_us: int) -> None:
        if self.core is None:      # holding: still say that this robot is here (no measurement)
            out = PeerObservation(self.me, self.tick, now_us, False, False, (float("nan"),) * (2 * self.p.n_robots),
                                  (1.0,) * self.p.n_robots, 1.0, 1.0, 0.0, 1.0, float("nan"), -1, (0.0, 0.0), False)
        else:
            out = self.out if self.out is not None and self.out.tick == self.tick else self.core.outgoing(self.tick, now_us)
            out = to_wire(out, self.members, self.p.n_robots)
            hint = self.perceiver.hint_tangent_m if not out.valid and self._hint_tick == self.tick else None
            if hint is not None:
                # no frame measurement (no identities yet): say at least where this robot is relative to the
                # COM of what it sees, on its own estimate of the tangent axes, so that the peers can tell
                # which of their discs it is
                pos = list(out.positions_tangent_m)
                pos[2 * self.me:2 * self.me + 2] = [float(hint[0]), float(hint[1])]
                out = dataclasses.replace(out, positions_tangent_m=tuple(pos),
                                          occluded=out.occluded or self.perceiver.hint_occluded)
        if self._relayed_by_nbrs:
            # ring:K: this robot's message as itself signed it, without relays, first (for the neighbours
            # that pass it on: a relayed message never carries relays of its own), then the newest of the
            # robots this one relays
            own = self._peer_pub.seal(out)
            out = dataclasses.replace(out, relayed=(own, *(self._relay_out[j] for j in sorted(self._relay_out))))
            self.counters["relayed_out"] = self.counters.get("relayed_out", 0) + len(self._relay_out)
            self._relay_out = {}
        self._peer_pub.put(out)
        self._sent_peer = out

    def _supervise(self, now_us: int) -> str:
        last_scan = self.scan.t_us if self.scan is not None else None
        last_speed = self.speed.t_us if self.speed is not None else None
        mode = self.sup.step(Inputs(now_us=now_us, world_alive=self.world_alive() or self.p.clock == ClockMode.LOCKSTEP,
                                    peers_alive=True, ticking=self.tick >= 0, stop=self.stop_event.is_set(),
                                    last_scan_us=last_scan, last_speed_us=last_speed,
                                    last_estimate_ok_us=self.last_ok_us))
        while self.sup.events:
            t, a, b, why = self.sup.events.pop(0)
            log.info("t=%.3f mode %s -> %s (%s)", t * 1e-6, a, b, why)
        return mode

    def _task_control(self, now_us: int) -> None:
        mode = self._supervise(now_us)
        # when the world starts applying this command: at the tick under lockstep, at the tick's
        # actuation instant in real time (the core evaluates the law for that instant)
        t_world = now_us if self.p.clock == ClockMode.LOCKSTEP else now_us + self._act_offset_us
        if self._deadline_ns is not None and time.monotonic_ns() > self._deadline_ns:
            # overrun: this instant is lost; the command acts from the next one, and the force held
            # until then is the one acting now (the prediction's held force)
            t_world += int(round(1e6 / self.p.tick_hz))
            self.counters["tick_overruns"] += 1
        self._monitor = False
        if self.core is None:
            self.force_body = (0.0, 0.0)
            return
        obs = self.core.obs
        avoid = [c for _, c in outsiders_seen(obs.centres_body)] if obs is not None else []
        was_launching = self.core.launching
        # a robot taking part in an identification cycle finishes it before law (19) moves it: half a code
        # would name it as another robot (agent.blink)
        hold = self.blinker.taking_part(self.tick)
        res = self.core.control(self.tick, now_us, t_world, active=mode == ACTIVE and not hold, avoid_body=avoid)
        self.force_body = res.force_body_n
        self._startup_identification(mode, now_us, hold)
        axes, f = self.core.axes_body, res.forces_o
        me_i = self.members.index(self.me)
        self._accel_body = ({} if f is None or axes is None else
                            {j: axes @ (f[i] - f[me_i]) for i, j in enumerate(self.members) if j != self.me})
        if self.core.launching != was_launching:
            log.info("t=%.3f %s", now_us * 1e-6, "start-up: formation (nearly) at rest, moving it off along the "
                     "boundary before law (19) takes over" if self.core.launching else
                     "start-up done: law (19) in control")
        self._monitor = res.forces_o is not None and not self.core.launching

    def _startup_identification(self, mode: str, now_us: int, hold: bool) -> None:
        """Start-up without identities (``agent.blink``): a robot that is still warming up and has not named
        every peer ``STARTUP_BRAKE_S`` (+ twice the link's delay: the peers' first messages) into a run
        whose robots are none of them under control yet (or has, but has no estimate ``STARTUP_WAIT_S``
        later), on scans without labels, asks its driver to brake (it does not
        know which way it moves, the driver does), and once at rest moves in its slots of the
        identification cycles. A cycle it takes part in it finishes (``hold``: law (19) waits); after that,
        with an estimate or a peer under control, it takes no part in another."""
        self._brake = False
        if mode == ACTIVE and not hold:
            self._ever_active = True
        t0_us = (STARTUP_BRAKE_S + 2.0 * self.p.link.delay_s) * 1e6
        named = set(self.members) - {self.me} <= self.perceiver.last_named
        start_up = (self._unlabelled and mode == WARMUP and not self._ever_active and not self._peer_active
                    and now_us >= t0_us and (not named or now_us >= t0_us + STARTUP_WAIT_S * 1e6))
        self._identifying = start_up or hold
        if not self._identifying:
            return
        f = self.blinker.own_force(self.tick, self.perceiver.last_discs_m)
        if f is None:
            self.force_body = (0.0, 0.0)
            self._brake = True
        else:
            self.force_body = f
        self.counters["identifying_ticks"] = self.counters.get("identifying_ticks", 0) + 1

    def _monitor_lyapunov(self, now_us: int) -> None:
        """Diagnostics of the tick's control (after its command has gone): V_A along the estimate, and a
        count of the ticks where it rose within a plan segment."""
        est = self.est
        if not self._monitor or self.core is None or est is None or est.state is None:
            return
        seg, target = self.core.cfg.target_at(now_us * 1e-6)
        v = lyapunov(est.state, target, self.p.gains)
        if self._v_prev is not None and self._v_prev[0] == seg and v > self._v_prev[1] + 1e-3 * max(1.0, abs(v)):
            self.counters["lyapunov_increase"] += 1
        self._v_prev = (seg, v)
        self.v_a = v

    def _task_telemetry(self, now_us: int) -> None:
        est = self.est
        e: dict = {"V_A": self.v_a if np.isfinite(self.v_a) else -1.0}
        if est is not None and est.state is not None:
            st = est.state
            e.update(s=list(map(float, st.kin.s)), s_dot=list(map(float, st.kin.s_dot)), d_c=st.d_c_m,
                     phi_c=st.phi_c_rad, kappa_c=st.kappa_1_m, gamma_c=st.gamma_c_m_s, omega=st.kin.omega,
                     upsilon=st.kin.upsilon, sigma_n_c_m=est.sigma_n_c_m, sigma_along_m_s=est.sigma_along_m_s)
        counters = dict(self.counters)
        counters.update({f"est_{k}": v for k, v in self.est_status.items()})
        counters.update({f"link_{k}": v for k, v in self.link.counters.items()})
        if self.core is not None:
            counters.update({f"filter_{k}": v for k, v in self.core.filter.counters.items()})
            counters.update(self.core.counters)
        e["members"] = list(self.members)
        if self.perceiver.last_tick >= 0:      # what this robot took each return of its last scan for
            e["assoc_tick"] = float(self.perceiver.last_tick)
            e["assoc_runs"] = list(self.perceiver.last_runs)
            counters.update({f"assoc_{k}": v for k, v in self.perceiver.counters.items()})
        counters["rejected"] = self.bus.rejected_total()
        self._sent_tel = Telemetry(robot_id=self.me, tick=self.tick, t_us=now_us, mode=self.sup.mode,
                                   estimates=e, loops=self.sched.stats(), counters=counters)
        self._tel_pub.put(self._sent_tel)

    # -- boot: wait for world and peers ----------------------------------------------------------
    def wait_ready(self, timeout_s: float) -> bool:
        """Say hello until the world is alive and every peer has been heard directly, then declare this
        agent's liveliness token: the token means "ready", and the launcher starts the run when all are."""
        deadline = time.monotonic() + timeout_s
        peers = [j for j in range(self.p.n_robots) if j != self.me]
        hello = self.core.outgoing(-1, 0)
        declared = False
        while not self.stop_event.is_set():
            self._peer_pub.put(hello)
            if not declared and self.world_alive() and all(j in self.heard for j in self.nbrs):
                self.bus.token(self.keys.alive_agent(self.me))
                declared = True
            if declared and len(self.peers_alive()) == len(peers):
                return True  # every peer heard everyone: the mesh is complete
            if time.monotonic() > deadline:
                return False
            self.stop_event.wait(READY_HELLO_PERIOD_S)
        return False

    def _rejoin(self, timeout_s: float) -> int:
        """A restarted agent joins the run in progress: ready once the world's and at least one peer's
        tokens are seen (their sessions are linked to this one), the formation = this robot and the
        live peers; the run loop picks up at the world's current tick."""
        deadline = time.monotonic() + timeout_s
        while not (self.world_alive() and self.peers_alive()):
            if self.stop_event.is_set() or time.monotonic() > deadline:
                log.error("rejoin: world or peers not seen within %.0f s", timeout_s)
                return 1
            self.stop_event.wait(0.02)
        self.rejoin_now()
        self.run_loop()
        log.info("stopped at tick %d; counters %s", self.tick, self.counters)
        return 0

    def announce(self) -> None:
        """Ready at once (an in-process driver, where every peer is linked from the start): one readiness
        hello, then this agent's token."""
        self._peer_pub.put(self.core.outgoing(-1, 0))
        self.bus.token(self.keys.alive_agent(self.me))

    def rejoin_now(self) -> None:
        """Join the run in progress now (the world's and the live peers' tokens seen): the formation =
        this robot and the live peers, then this agent's token."""
        members = tuple(sorted({self.me, *self.peers_alive()}))
        if members != self.members:
            self._set_members(members, -1)
        self.bus.token(self.keys.alive_agent(self.me))
        log.info("rejoined: formation %s", list(members))

    # -- main loops ------------------------------------------------------------------------------
    def _wait_peers(self, tick: int, timeout_s: float) -> None:
        """Wait until every live peer's newest message that can be due at ``tick`` has arrived: with the
        link model's minimum delay of d ticks, the one sent at the last peer tick ≤ tick − d."""
        period = max(1, int(round(self.p.tick_hz / self.p.agent.peer_hz)))
        expect = ((tick - self.link.min_delay_ticks()) // period) * period
        if expect < 0:
            return
        deadline = time.monotonic() + timeout_s
        with self._heard_cond:
            while not self.stop_event.is_set():     # (a stop ends the wait: the run is over)
                live = [j for j in self.peers_alive() if j in self.members and j in self.nbrs]
                missing = [j for j in live if self.heard.get(j, -10) < expect]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    self.counters["late_peer"] += 1
                    if self.p.clock == ClockMode.LOCKSTEP:
                        log.warning("tick %d: no message of tick %d from peers %s within %.1f s", tick, expect,
                                    missing, timeout_s)
                    return
                self._heard_cond.wait(min(left, 0.05))

    def _wait_scan(self, tick: int, timeout_s: float) -> bool:
        """The HAL's wait for the scan of ``tick``, in slices, so that a stop (a signal, the world gone)
        ends it: a world killed between a tick's speed and its scan left the agents waiting the whole
        lockstep deadline (5 s) after their launcher's SIGKILL."""
        end = time.monotonic() + timeout_s
        while not self.stop_event.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            if self.hal.wait_scan(tick, min(left, 0.05)):
                return True
        return False

    # -- one tick as a step function: the drivers (run_loop over Zenoh, deploy.run.engine in process) --
    def tick_begin(self, sp) -> None:
        """Start the tick that the world's Speed ``sp`` announces: bookkeeping and the formation's members
        (settled before anyone's message of this tick counts)."""
        rx_ns = time.monotonic_ns()
        if self._last_rx is not None and sp.tick == self._last_rx[0] + 1:
            self._jitter.add(abs(rx_ns - self._last_rx[1] - 1e9 / self.p.tick_hz) / 1000)
        self._last_rx = (sp.tick, rx_ns)
        if not self.world_seen:
            self._t_first_tick = time.monotonic()
        self.world_seen = True
        self._update_members(sp.tick)
        if self.p.clock == ClockMode.LOCKSTEP and self.tick >= 0 and sp.tick != self.tick + 1:
            log.warning("lockstep: tick jumped %d -> %d", self.tick, sp.tick)
        self.tick, self.now_us = sp.tick, sp.t_us

    def tick_share(self) -> PeerObservation | None:
        """Phase 1 (the tick's scan, if announced, must be in): perceive and publish this tick's
        Algorithm-1 message; returns the message sent (None when the peer task was not due)."""
        self._sent_peer = None
        self._ran = self.sched.run_due(self.now_us, only=PHASE_1)
        return self._sent_peer

    def tick_act(self, t_rx_ns: int | None = None) -> tuple[ForceCommand | None, Telemetry | None]:
        """Phase 2 (in lockstep every live peer's message due by now must be in): estimate and control,
        the command goes out, then the diagnostics and telemetry; returns (command, telemetry) sent."""
        lockstep = self.p.clock == ClockMode.LOCKSTEP
        ran = self._ran + self.sched.run_due(self.now_us, only=PHASE_2)
        cmd = None
        if lockstep or "control" in ran:
            mode = self.sup.mode
            if self.core is None and mode != STOPPED:
                mode = "brake"      # too few robots left for a formation: the driver brakes to rest
            elif self._brake and mode != STOPPED:
                mode = "stop"       # start-up without identities: at rest before the moves (agent.blink)
            cmd = self.hal.actuate(self.tick, self.now_us, self.force_body, mode)
            self.counters["ticks"] += 1
            if self._deadline_ns is not None and time.monotonic_ns() > self._deadline_ns:
                self.counters["late_commands"] += 1
            if t_rx_ns is not None:
                self._tick_busy.add((time.monotonic_ns() - t_rx_ns) // 1000)
        if "control" in ran:
            self._monitor_lyapunov(self.now_us)
        self._sent_tel = None
        self.sched.run_due(self.now_us, only=AFTER_ACTUATION)
        return cmd, self._sent_tel

    def run_loop(self) -> None:
        """Tick-driven main loop over Zenoh, both clocks (see the module docstring): the waits and their
        deadlines around the step functions. In real time a tick that arrives while the previous one is
        still being processed is skipped (counted by the scheduler)."""
        lockstep = self.p.clock == ClockMode.LOCKSTEP
        last = -1
        period_s = 1.0 / self.p.tick_hz
        while not self.stop_event.is_set():
            sp = self.hal.wait_speed_after(last, period_s)
            if sp is None:
                if self.world_seen and not self.world_alive():
                    self._world_gone()
                    break
                continue
            t_rx = time.monotonic_ns()
            if not lockstep:
                if last >= 0 and sp.tick > last + 1:
                    self.counters["ticks_skipped"] += sp.tick - last - 1   # never replayed
                self._deadline_ns = self._tick_start_ns(t_rx, sp.t_us) + self._act_offset_us * 1000 \
                    - ACTUATION_MARGIN_US * 1000
            self.tick_begin(sp)
            last = sp.tick
            # the Speed announces the scan of its tick: wait for it (it is already in flight)
            deadline = LOCKSTEP_INPUT_DEADLINE_S if lockstep else REALTIME_SCAN_WAIT_S
            if sp.scan_tick == sp.tick and not self._wait_scan(sp.tick, deadline):
                self.counters["late_scan"] += 1
            # phase 1: perceive and publish this tick's Algorithm-1 message; then the peers' (lockstep:
            # all of them, so the run is deterministic; real time: a short bounded wait); phase 2: estimate
            # and control; the command goes out; then the diagnostics and telemetry
            self.tick_share()
            if lockstep or REALTIME_PEER_WAIT_S > 0:
                self._wait_peers(sp.tick, LOCKSTEP_INPUT_DEADLINE_S if lockstep else REALTIME_PEER_WAIT_S)
            self.tick_act(t_rx)
            self.gc.between_ticks()     # (no-op unless paced: real time with the policy)

    def _tick_start_ns(self, t_rx_ns: int, t_us: int) -> int:
        """The wall time (monotonic ns) at which the world started the tick of time ``t_us``: its arrival
        less the smallest transport delay seen over the last one to two windows of ANCHOR_WINDOW_TICKS
        (a late loop wakes after the arrival; the earliest arrival is the transport's floor)."""
        off = t_rx_ns - t_us * 1000
        cur, prev = self._anchor
        cur = off if cur is None else min(cur, off)
        self._anchor_n += 1
        if self._anchor_n >= ANCHOR_WINDOW_TICKS:
            prev, cur, self._anchor_n = cur, None, 0
        self._anchor = [cur, prev]
        best = min(x for x in (cur, prev, off) if x is not None)
        return t_us * 1000 + best

    def loop_stats(self) -> dict:
        """The loop's figures: tick processing (speed arrival → command sent) and period jitter (the
        spacing of consecutive ticks' arrivals against the tick period; meaningful in real time)."""
        busy, jit = self._tick_busy, self._jitter
        return {"robot_id": self.me, "clock": self.p.clock, "ticks": busy.n,
                "tick_busy_ms": {q: (busy.percentile_us(v) or 0.0) / 1000 for q, v in (("p50", 50), ("p99", 99))}
                | {"max": busy.max_us / 1000},
                "period_jitter_ms_p99": jit.percentile_us(99) / 1000 if jit.n else None,
                "loops": self.sched.stats(), "counters": dict(self.counters),
                "realtime": self.rt.as_dict() | {"gc": self.gc.stats()},
                "perception": dict(self.perceiver.counters)}

    def _world_gone(self) -> None:
        """The world's token is gone: fail safe (STOPPED: no more commands) and stop. Logs how long after
        the token's deletion reached this process (monotonic clock, comparable across processes)."""
        down = [t for t, what, key in list(self.live.events) if what == "down" and key == self.keys.alive_world]
        now = time.monotonic()
        self.sup.step(Inputs(now_us=self.now_us, world_alive=False, peers_alive=True, ticking=True,
                             stop=False, last_scan_us=None, last_speed_us=None, last_estimate_ok_us=None))
        log.warning("world gone: token deleted at monotonic %.6f s, stopped at %.6f s (+%.1f ms); mode %s",
                    down[-1] if down else float("nan"), now, 1e3 * (now - down[-1]) if down else float("nan"),
                    self.sup.mode)

    def run(self, ready_timeout_s: float = 60.0, rejoin: bool = False) -> int:
        if rejoin:
            return self._rejoin(ready_timeout_s)
        if not self.wait_ready(ready_timeout_s):
            if self.stop_event.is_set():
                return 0
            log.error("world or peers not ready within %.0f s (alive: %s, heard: %s)", ready_timeout_s,
                      sorted(self.live.snapshot()), sorted(self.heard))
            return 1
        log.info("ready: world and %d peers", len(self.peers_alive()))
        if self.rt.granted:
            tune_session_threads(self.rt)   # every link is up: the session's threads exist
            self.gc.start()      # start-up is over: what exists is frozen, collections only between ticks
        try:
            self.run_loop()
        finally:
            self.gc.stop()
            self.rt.threads_at_end = thread_policies()
        st = self.loop_stats()
        log.info("stopped at tick %d; tick processing ms p50 %.2f p99 %.2f max %.2f; period jitter p99 %.2f ms; "
                 "loops %s; counters %s", self.tick, st["tick_busy_ms"]["p50"], st["tick_busy_ms"]["p99"],
                 st["tick_busy_ms"]["max"], st["period_jitter_ms_p99"] or 0.0, st["loops"], st["counters"])
        log.info("rejected messages: %s", json.dumps({"total": self.bus.rejected_total(), "by_key": self.bus.rejected,
                                                      "by_reason": self.bus.reasons, "last": self.bus.last_reject}))
        return 0


def run_agent(p: AgentParams, config, ready_timeout_s: float = 60.0, keyring: KeyRing | None = None,
              rejoin: bool = False, stats_path=None) -> int:
    """Open the session, run the firmware until stop, close everything in the main flow; with
    ``stats_path`` the loop's figures (``Firmware.loop_stats``) are written there as JSON at the end."""
    rt = RtState()
    if p.clock == ClockMode.REALTIME:    # before the session opens: its threads inherit the policy
        kernels.warm()           # the kernels loaded at boot, not in the first tick (≈ 0.4 s: the watchdog's)
        rt = enter_realtime(p.agent.rt_priority, 1 + p.robot_id, 1 + p.n_robots, log)
    bus = Bus(config, f"agent/{p.robot_id}", keyring)
    fw = None
    try:
        fw = Firmware(p, bus)
        fw.rt = rt
        on_stop_signals(lambda _sig: fw.stop_event.set())      # (no lock in the handler: protocol.signals)
        return fw.run(ready_timeout_s, rejoin=rejoin)
    finally:
        bus.close()
        if fw is not None and stats_path is not None:
            try:
                stats_path.write_text(json.dumps(fw.loop_stats(), indent=1))
            except OSError as exc:
                log.error("loop statistics not written to %s: %s", stats_path, exc)
