"""Scenario files (TOML): parse, validate and hold everything a run is a function of.

The format and every default are declared here (docs/scenario-reference.md is generated from it). Required: ``robots.positions_m``,
``robots.velocities_m_s`` and at least one ``[[plan]]`` segment; ``obstacle.points_m`` when
``obstacle.kind`` is ``"curve"`` or ``"polygon"``. Everything else has its declared default.

Validation errors raise :class:`ScenarioError` with one line that names the field (``section.key``,
``plan[i].key``) and the allowed values or range. Unknown keys are errors (typo protection).

Shape variables (``plan[i].s``, 2N-3 entries) follow Fig. 1 of the paper, generalised as a fan
from robot 0 (the paper's robot 1): ``s = (|r1-r0|, |r2-r0|, angle(r1-r0 -> r2-r0),
|r3-r0|, angle(r2-r0 -> r3-r0), ...)`` — i.e. entries 0 and 1 are distances, then the pattern
(angle, distance) repeats, ending with an angle; angles are measured counter-clockwise. Distances
must be > 0 m and angles in (0, 2π) rad; see :func:`shape_variable_kinds`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence

import numpy as np
from pydantic import AfterValidator

from .link import LinkModel, ring_k
from .schema import ClockMode, ClockModeField, check, doc, fmt, integer, key_text as _key_text, real, reference_table

__all__ = [
    "ScenarioError",
    "RunConfig",
    "ObstacleConfig",
    "RobotsConfig",
    "SensorConfig",
    "PhysicsConfig",
    "AgentConfig",
    "GainsConfig",
    "LinkConfig",
    "Segment",
    "Fault",
    "FAULT_KINDS",
    "parse_fault_flag",
    "Scenario",
    "load_scenario",
    "parse_scenario",
    "scenario_to_dict",
    "shape_variable_kinds",
    "MAX_ROBOTS",
    "DEFAULT_LAST_SEGMENT_S",
]

MAX_ROBOTS = 128
"""Scan labels are int8 on the wire, so robot ids are 0..127."""
DEFAULT_LAST_SEGMENT_S = 4.0
"""Length of the last plan segment when ``run.duration_s`` is not given (the paper's 26-30 s)."""
TWO_PI = 2.0 * math.pi


SEGMENT_TIME_TOL_S = 1e-9
"""Plan switches are taken this early: tick times are sums and products of floats."""


def segment_indices(starts: Sequence[float], t_s) -> np.ndarray:
    """Index of the plan segment in force at each time of ``t_s`` (s, array): the last segment whose
    start is ≤ t (with ``SEGMENT_TIME_TOL_S``); times before the first start belong to segment 0.
    The one definition of "which segment is active", used by the firmware, the oracles and the plots."""
    k = np.searchsorted(np.asarray(starts, dtype=float), np.asarray(t_s, dtype=float) + SEGMENT_TIME_TOL_S,
                        side="right") - 1
    return np.clip(k, 0, len(starts) - 1)


def segment_index(starts: Sequence[float], t_s: float) -> int:
    """:func:`segment_indices` of one time (the same float comparisons, by ``bisect``: no arrays for one
    time, the firmware asks twice a tick)."""
    k = bisect.bisect_right(starts, float(t_s) + SEGMENT_TIME_TOL_S) - 1
    return min(max(k, 0), len(starts) - 1)


def formation_size(s: Sequence[float]) -> float:
    """Z(s) = √Σ|r_j − r_c|² of the fan shape variables (Table II's "Size"; equal to
    ``agent.shape.size``, tested): what a plan's d⁰ must exceed (Theorem 4.1)."""
    s = np.asarray(s, dtype=float)
    n = (s.size + 3) // 2
    r = np.zeros((n, 2))
    r[1, 0] = s[0]
    for k in range(2, n):
        d, a = s[2 * k - 3], s[2 * k - 2]
        r[k] = d * np.cos(a), d * np.sin(a)
    with np.errstate(over="ignore", invalid="ignore"):   # absurd s (1e300) gives Z = inf: rejected, not warned
        return float(np.sqrt(np.sum((r - r.mean(axis=0)) ** 2)))


class ScenarioError(ValueError):
    """A scenario is invalid. The message is one line naming the field."""


# --------------------------------------------------------------------------------------------
# Section dataclasses: each field declared once (type, default, bounds, unit, doc; protocol.schema).
# ``parse_scenario`` checks each section against these declarations, then the rules between fields.


def _int64(v: int) -> int:
    if not -(2**63) <= v < 2**63:
        raise ValueError(f"must be a 64-bit integer, got {v}")
    return v


def _topology(v: str) -> str:
    ring_k(v)           # ValueError naming the allowed forms
    return v


Priority = Annotated[int, integer("", "SCHED_FIFO priority in real time, 1–99 (0: off; protocol.rtsched)",
                                  ge=0, le=99)]
Rate = Annotated[float, real("Hz", "loop rate; must divide physics.tick_hz", gt=0.0)]
Probability = Annotated[float, real("", "Gilbert-Elliott per-message probability", gt=0.0, le=1.0)]
XY = tuple[float, float]
# Declarations the firmware's parameter file shares (agent.node.AgentParams: the same field, one declaration)
RadiusM = Annotated[float, real("m", "robot radius", gt=0.0)]
TickHz = Annotated[float, real("Hz", "world<->agent exchange rate", gt=0.0)]
ScanHz = Annotated[float, real("Hz", "scan rate; must divide physics.tick_hz", gt=0.0)]
RangeNoiseM = Annotated[float, real("m", "Gaussian range noise σ", ge=0.0)]
SpeedNoiseMS = Annotated[float, real("m/s", "Gaussian speedometer noise σ", ge=0.0)]


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: ``seed`` owns every random draw of the run; ``clock`` "lockstep" (the world
    waits for every agent each tick: a run is a pure function of scenario + seed) or "realtime";
    ``direction`` of travel round the obstacle seen from outside, "ccw" or "cw"; ``duration_s``
    (None = end of the plan, see :attr:`Scenario.duration_s`; shorter than the plan is allowed: the
    segments it does not reach are left out of the verdict); ``plan_tolerance_pct``: the verdict's
    bar, % — the plan is met when every reached segment ends with its d_c and every pair distance
    within this of the plan's. ``repeat``: the plan cycled this many times (a soak): cycle m's segments
    start at m × the cycle's length (``duration_s`` if given, else the last segment's start + 4 s), and
    the run lasts ``repeat`` cycles; every segment of every cycle is judged."""

    seed: Annotated[int, integer("", "owns every random draw of the run (64-bit)"), AfterValidator(_int64)] = 7
    clock: Annotated[ClockModeField, doc("lockstep: the world waits for every agent each tick; realtime: wall clock")] = \
        ClockMode.LOCKSTEP
    direction: Annotated[Literal["ccw", "cw"], doc("travel round the obstacle, seen from outside")] = "ccw"
    duration_s: Annotated[float | None, real("s", "run length (absent: the plan's last start + 4 s)", gt=0.0)] = None
    plan_tolerance_pct: Annotated[float, real("%", "the verdict's bar on d_c and the pair distances",
                                              gt=0.0, le=100.0)] = 2.0
    repeat: Annotated[int, integer("", "the plan cycled this many times (a soak)", ge=1)] = 1


@dataclass(frozen=True)
class ObstacleConfig:
    """``[obstacle]``, lab frame. "ellipse": ``center_m``, ``semi_axes_m`` (along the ellipse's own
    x and y axes), ``rotation_rad`` (of its x-axis from the lab x-axis, counter-clockwise).
    "curve": closed smooth curve (periodic spline) through ``points_m``; "polygon": closed polygon
    with vertices ``points_m``. ``segments``: polyline resolution used by physics and ray cast."""

    kind: Annotated[Literal["ellipse", "curve", "polygon"], doc("the obstacle's shape")] = "ellipse"
    center_m: Annotated[XY, doc("ellipse centre, lab frame", "m")] = (0.0, 0.0)
    semi_axes_m: Annotated[XY, doc("ellipse semi-axes along its own x and y, each > 0", "m")] = (10.0, 5.0)
    rotation_rad: Annotated[float, real("rad", "ellipse x-axis from the lab x-axis, ccw")] = 0.0
    points_m: Annotated[tuple[XY, ...] | None, doc("curve/polygon: >= 3 [x, y] points, lab frame (required)",
                                                    "m")] = None
    segments: Annotated[int, integer("", "polyline resolution of physics and ray cast", ge=16)] = 2000


@dataclass(frozen=True)
class RobotsConfig:
    """``[robots]``, lab frame. ``positions_m``/``velocities_m_s``: one (x, y) per robot (robot
    index 0 = the paper's robot 1). ``sensor_heading_rad``: lab-frame angle of each robot's sensor
    x-axis at t = 0, None = random (see :meth:`Scenario.sensor_headings`). ``sensor_spin_rad_s``:
    rate at which each sensor frame turns in the lab frame, one per robot (a scalar in the file
    is expanded)."""

    positions_m: Annotated[tuple[XY, ...], doc(f"one [x, y] per robot, lab frame; 3..{MAX_ROBOTS} robots, "
                                               "no two closer than 2 radius_m", "m")]
    velocities_m_s: Annotated[tuple[XY, ...], doc("one [vx, vy] per robot, lab frame", "m/s")]
    radius_m: RadiusM = 0.1
    sensor_heading_rad: Annotated[tuple[float, ...] | None,
                                  doc("sensor x-axis in the lab frame at t = 0, one per robot (absent: "
                                      "random from run.seed)", "rad")] = None
    sensor_spin_rad_s: Annotated[tuple[float, ...], doc("sensor frame's turn rate in the lab frame: one "
                                                         "number or one per robot", "rad/s")] = ()


@dataclass(frozen=True)
class SensorConfig:
    """``[sensor]``: ``rays`` per 360° scan (angle increment 2π/rays), scans at ``scan_hz``;
    returns closer than ``min_range_m`` or farther than ``max_range_m`` are no return; Gaussian
    noise sigmas on ranges (m) and on the speed (m/s). ``labels``: the world also sends what each
    ray hit (boundary, robot k) — a debugging and comparison option; the default (False) is a real
    scanner's ranges only, and the firmware finds and tells the robots apart itself
    (``agent.association``)."""

    rays: Annotated[int, integer("", "rays per 360° scan", ge=8)] = 360
    scan_hz: ScanHz = 50.0
    max_range_m: Annotated[float, real("m", "farther is no return", gt=0.0)] = 30.0
    min_range_m: Annotated[float, real("m", "closer is no return; < max_range_m", ge=0.0)] = 0.1
    range_noise_m: RangeNoiseM = 0.0
    speed_noise_m_s: SpeedNoiseMS = 0.0
    labels: Annotated[bool, doc("the world also sends what each ray hit (debugging)", strict=True)] = False


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: pymunk step ``step_s``; world<->agent exchange at ``tick_hz`` (a speed is
    published and a command expected every tick); ``command_timeout_s`` (wall time) after which
    the motor driver's failsafe takes a silent agent's robot over. ``failsafe``: "brake" (default:
    the driver brakes the robot to rest at ``brake_decel_m_s2``) or "coast" (zero force: the paper's
    frictionless point mass). The failsafe also takes over a robot whose agent is gone, and a robot
    whose agent asks for it (a command in mode "brake"); a command in mode "stop" brakes at
    ``stop_decel_m_s2`` (the agent's start-up stop: ``agent.blink``)."""

    step_s: Annotated[float, real("s", "pymunk step; 1/tick_hz must be an integer multiple of it", gt=0.0)] = 0.002
    tick_hz: TickHz = 50.0
    command_timeout_s: Annotated[float, real("s", "wall time after which the failsafe takes a silent "
                                                  "agent's robot over", gt=0.0)] = 0.2
    failsafe: Annotated[Literal["brake", "coast"], doc("the motor driver's failsafe")] = "brake"
    brake_decel_m_s2: Annotated[float, real("m/s²", "the failsafe's braking", gt=0.0)] = 2.0
    stop_decel_m_s2: Annotated[float, real("m/s²", "the driver's stop when its agent asks for one (mode "
                                               "\"stop\": at start-up, before the robots have names)", gt=0.0)] = 20.0
    rt_priority: Priority = 60


@dataclass(frozen=True)
class AgentConfig:
    """``[agent]``: the firmware's loop rates (each must divide ``physics.tick_hz``) and input
    timeouts (s); ``rt_priority``: the firmware loop's SCHED_FIFO priority in real time (1–99, below
    ``physics.rt_priority``; 0: off, see :mod:`protocol.rtsched`). The firmware's parameter file carries
    this table as it is."""

    control_hz: Rate = 50.0
    estimator_hz: Rate = 50.0
    peer_hz: Rate = 50.0
    telemetry_hz: Rate = 10.0
    peer_timeout_s: Annotated[float, real("s", "a silent peer's timeout", gt=0.0)] = 0.2
    scan_timeout_s: Annotated[float, real("s", "a stale scan's timeout", gt=0.0)] = 0.2
    rt_priority: Priority = 50


SHAPE_DAMPING = ("kinetic", "euclidean")
SHAPE_CHARTS = ("auto", "paper")


@dataclass(frozen=True)
class GainsConfig:
    """``[gains]``: k1, k2, k3 of the control law (paper eqs. 17-20); k_w and k_s scale the
    barrier functions h̃(w) = k_w (w - w0)²/w and h_i(s) = k_s (s - s0)²/s; k_pair scales the
    extra pairwise collision barrier (0 disables it)."""

    k1: Annotated[float, real("", "control-law gain k1 (eqs. 17-20)", gt=0.0)] = 2.0
    k2: Annotated[float, real("", "control-law gain k2 (eqs. 17-20)", gt=0.0)] = 8.0
    k3: Annotated[float, real("", "control-law gain k3 (eqs. 17-20)", gt=0.0)] = 6.0
    k_w: Annotated[float, real("", "scale of the barrier h̃(w) = k_w (w - w0)²/w", ge=0.0)] = 10.0
    k_s: Annotated[float, real("", "scale of the barrier h_i(s) = k_s (s - s0)²/s", ge=0.0)] = 3.0
    k_pair: Annotated[float, real("", "scale of the pairwise collision barrier (0: off)", ge=0.0)] = 1.0
    shape_damping: Annotated[Literal["kinetic", "euclidean"],
                             doc("kinetic: −k₃(vᵢ − v_c), scales; euclidean: the paper's −k₃ ṡ")] = "kinetic"
    shape_chart: Annotated[Literal["auto", "paper"],
                           doc("auto: fan root/baseline chosen for conditioning; paper: robots 0, 1")] = "auto"


@dataclass(frozen=True)
class LinkConfig:
    """``[link]``: agent-to-agent link model (see :mod:`protocol.link`): fixed delay (s), uniform
    jitter in [0, jitter_s) (s), loss probability in [0, 1); ``burst_p_enter`` > 0 adds Gilbert-Elliott
    burst loss on every link for the whole run (per message: good -> bad with ``burst_p_enter``, bad ->
    good with ``burst_p_exit``; a bad link loses the message). ``topology``: ``"all"`` (every agent hears
    every other) or ``"ring:K"`` (each hears its K nearest neighbours by index each way, the rest relayed;
    :func:`protocol.link.relayed_origins`)."""

    delay_s: Annotated[float, real("s", "fixed delay of every message", ge=0.0)] = 0.0
    jitter_s: Annotated[float, real("s", "uniform extra delay in [0, jitter_s)", ge=0.0)] = 0.0
    loss: Annotated[float, real("", "independent loss probability", ge=0.0, lt=1.0)] = 0.0
    burst_p_enter: Annotated[float, real("", "burst loss all run: good -> bad per message (0: off)",
                                         ge=0.0, le=1.0)] = 0.0
    burst_p_exit: Annotated[float, real("", "burst loss: bad -> good per message", gt=0.0, le=1.0)] = 0.3
    topology: Annotated[str, doc("'all' or 'ring:K': who hears whom directly (protocol.link)", strict=True),
                        AfterValidator(_topology)] = "all"


StartS = Annotated[float, real("s", "start of the segment; the first starts at 0, then strictly increasing",
                               ge=0.0)]
DcM = Annotated[float, real("m", "desired distance from the formation's COM to the boundary; > Z(s)", gt=0.0)]
ShapeS = Annotated[tuple[Annotated[float, real("", "", gt=0.0)], ...], doc("desired shape: 2N-3 fan variables, distances > 0 m, angles in "
                                         "(0, 2π) rad (module doc)")]


@dataclass(frozen=True)
class Segment:
    """One ``[[plan]]`` entry, in force from ``t_start_s`` until the next segment's start:
    desired shape ``s`` (2N-3 entries, see the module doc) and desired distance ``dc_m`` from the
    formation's COM to the closest boundary point."""

    t_start_s: StartS
    s: ShapeS
    dc_m: DcM


FAULT_KINDS = ("kill", "pause", "restart", "scan_dropout", "scan_freeze", "speed_dropout", "speed_bias",
               "link_partition", "burst_loss", "world_kill")
"""Scheduled fault kinds (``[[fault]]``, docs/guide/faults.md)."""
_FAULT_NEEDS_ROBOT = ("kill", "pause", "restart", "scan_dropout", "scan_freeze", "speed_dropout", "speed_bias",
                      "burst_loss")
LASTING_FAULTS = ("pause", "restart", "scan_dropout", "scan_freeze", "speed_dropout", "speed_bias",
                  "link_partition", "burst_loss")
"""Fault kinds that last ``duration_s``."""
PROCESS_FAULTS = ("kill", "pause", "restart", "world_kill")
"""Faults the launcher carries out on the processes (at the world's request, at sim time)."""
SENSOR_FAULTS = ("scan_dropout", "scan_freeze", "speed_dropout", "speed_bias")
"""Faults the world applies to what it publishes."""
LINK_FAULTS = ("link_partition", "burst_loss")
"""Faults of the agent-to-agent links (the link layer, :mod:`protocol.link`)."""
FaultT = Annotated[float, real("s", "sim time of the fault; before the run's end", ge=0.0)]
FaultDuration = Annotated[float, real("s", "how long it lasts (the kinds that last; required for them)", gt=0.0)]
RobotId = Annotated[int, integer("", "robot index, 0..N-1", ge=0)]
Groups = Annotated[tuple[tuple[RobotId, ...], ...],
                   doc("link_partition: >= 2 groups of robot ids, each robot in one group at most")]
LinkFaultKind = Literal["link_partition", "burst_loss"]


@dataclass(frozen=True)
class Fault:
    """One ``[[fault]]``: ``kind`` (FAULT_KINDS) at sim time ``t_s`` to ``robot`` (-1: none, for
    world_kill and link_partition), lasting ``duration_s`` (the kinds that last); ``value`` is the
    speed_bias (m/s); ``groups`` the link_partition's robot groups; ``p_enter``/``p_exit`` the
    burst_loss's Gilbert-Elliott per-message probabilities of entering / leaving the lossy state."""

    t_s: FaultT
    kind: Annotated[Literal[FAULT_KINDS], doc("what happens (docs/guide/faults.md)")]
    robot: Annotated[int, integer("", "robot index, 0..N-1 (the kinds that need one; absent: none, -1)",
                                  ge=0)] = -1
    duration_s: FaultDuration = 0.0
    value: Annotated[float, real("m/s", "speed_bias only: the bias (required)")] = 0.0
    groups: Groups = ()
    p_enter: Annotated[Probability, doc("burst_loss only: good -> bad per message")] = 0.1
    p_exit: Annotated[Probability, doc("burst_loss only: bad -> good per message")] = 0.3

    def ticks(self, tick_hz: float) -> tuple[int, int]:
        """[first, end) world ticks the fault is in force (end = first + 1 for the instant kinds)."""
        k0 = int(round(self.t_s * tick_hz))
        return k0, (k0 + max(1, int(round(self.duration_s * tick_hz))) if self.kind in LASTING_FAULTS else k0 + 1)


def parse_fault_flag(text: str) -> dict:
    """``--fault KIND:ROBOT:T_S[:DURATION_S[:VALUE]]`` as a raw ``[[fault]]`` table (validated with the
    scenario). ROBOT is empty or ``-`` for world_kill; for link_partition it is the groups, e.g.
    ``0,1/2,3``. VALUE is the speed_bias in m/s, or ``P_ENTER,P_EXIT`` for burst_loss."""
    parts = str(text).split(":")
    if not 3 <= len(parts) <= 5:
        raise ScenarioError(f"--fault {text!r}: expected KIND:ROBOT:T_S[:DURATION_S[:VALUE]]")
    kind, robot, t = parts[0].strip(), parts[1].strip(), parts[2].strip()

    def num(what: str, v: str) -> float:
        try:
            return float(v)
        except ValueError:
            raise ScenarioError(f"--fault {text!r}: {what} must be a number, got {v!r}") from None

    out: dict = {"kind": kind, "t_s": num("T_S", t)}
    if kind == "speed_bias" and (len(parts) < 5 or not parts[4].strip()):
        raise ScenarioError(f"--fault {text!r}: speed_bias needs VALUE (the bias, m/s): KIND:ROBOT:T_S:DURATION_S:VALUE")
    if kind == "link_partition":
        try:
            out["groups"] = [[int(x) for x in g.split(",")] for g in robot.split("/")]
        except ValueError:
            raise ScenarioError(f"--fault {text!r}: link_partition groups must look like 0,1/2,3") from None
    elif robot not in ("", "-"):
        try:
            out["robot"] = int(robot)
        except ValueError:
            raise ScenarioError(f"--fault {text!r}: ROBOT must be an integer, got {robot!r}") from None
    if len(parts) >= 4 and parts[3].strip():
        out["duration_s"] = num("DURATION_S", parts[3].strip())
    if len(parts) == 5:
        if kind == "burst_loss":
            pe = parts[4].split(",")
            if len(pe) != 2:
                raise ScenarioError(f"--fault {text!r}: burst_loss VALUE must be P_ENTER,P_EXIT")
            out["p_enter"], out["p_exit"] = num("P_ENTER", pe[0]), num("P_EXIT", pe[1])
        else:
            out["value"] = num("VALUE", parts[4].strip())
    return out


@dataclass(frozen=True)
class Scenario:
    run: RunConfig
    obstacle: ObstacleConfig
    robots: RobotsConfig
    sensor: SensorConfig
    physics: PhysicsConfig
    agent: AgentConfig
    gains: GainsConfig
    link: LinkConfig
    plan: tuple[Segment, ...]
    faults: tuple[Fault, ...] = ()

    @property
    def n_robots(self) -> int:
        return len(self.robots.positions_m)

    @property
    def reached_segments(self) -> int:
        """How many plan segments the run reaches (those that start before ``duration_s``)."""
        return sum(1 for seg in self.plan if seg.t_start_s < self.duration_s)

    @property
    def duration_s(self) -> float:
        """Run length, s: ``run.duration_s`` if given, else the last segment's start + 4 s (with
        ``run.repeat`` = M: M cycles of that length, see :func:`plan_cycle_s`)."""
        if self.run.duration_s is not None:
            return self.run.duration_s * self.run.repeat
        return self.plan[-1].t_start_s + DEFAULT_LAST_SEGMENT_S

    @property
    def plan_cycle(self) -> tuple[Segment, ...]:
        """The plan as the file gives it: one cycle of ``run.repeat``."""
        return self.plan[:len(self.plan) // self.run.repeat]

    @property
    def n_ticks(self) -> int:
        """Number of world ticks in the run (rounded ``duration_s * tick_hz``)."""
        return int(round(self.duration_s * self.physics.tick_hz))

    @property
    def steps_per_tick(self) -> int:
        """Physics steps per world tick (validated to be an integer)."""
        return int(round(1.0 / (self.physics.tick_hz * self.physics.step_s)))

    def ticks_per(self, rate_hz: float) -> int:
        """World ticks per period of a loop running at ``rate_hz`` (a validated rate divides
        ``physics.tick_hz``; e.g. telemetry 10 Hz at 50 Hz ticks -> 5)."""
        return int(round(self.physics.tick_hz / rate_hz))

    @property
    def ticks_per_scan(self) -> int:
        return self.ticks_per(self.sensor.scan_hz)

    def segment_index_at(self, t_s: float) -> int:
        """Index of the plan segment in force at time ``t_s`` (the first one before 0)."""
        return segment_index([seg.t_start_s for seg in self.plan], t_s)

    def segment_at(self, t_s: float) -> Segment:
        """The plan segment in force at time ``t_s`` (segments hold until the next one starts)."""
        return self.plan[self.segment_index_at(t_s)]

    def sensor_headings(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """Lab-frame heading (rad) of each robot's sensor x-axis at t = 0, float64 (N,).

        ``robots.sensor_heading_rad`` if given; otherwise uniform in [0, 2π) drawn as
        ``rng.uniform(0, 2π, N)`` with ``rng = numpy.random.default_rng(run.seed)`` unless a
        generator is passed — so the world and an oracle calling this get the same angles.
        """
        if self.robots.sensor_heading_rad is not None:
            return np.array(self.robots.sensor_heading_rad, dtype=np.float64)
        if rng is None:
            rng = np.random.default_rng(self.run.seed)
        return rng.uniform(0.0, TWO_PI, self.n_robots)

    def link_model(self) -> LinkModel:
        """The :class:`protocol.link.LinkModel` of this run (``[link]`` + ``run.seed``)."""
        return LinkModel(self.link.delay_s, self.link.jitter_s, self.link.loss, self.run.seed)

    @property
    def shape_kinds(self) -> tuple[str, ...]:
        return shape_variable_kinds(self.n_robots)


def shape_variable_kinds(n_robots: int) -> tuple[str, ...]:
    """Kind of each of the 2N-3 shape variables: ``"distance"`` (m) or ``"angle"`` (rad).

    N = 3: ("distance", "distance", "angle") as in the paper's Fig. 1; N = 4 adds
    ("distance", "angle") and so on (fan from robot 0, see the module doc).
    """
    if n_robots < 3:
        raise ValueError(f"n_robots: must be >= 3, got {n_robots}")
    return ("distance", "distance", "angle") + ("distance", "angle") * (n_robots - 3)


# --------------------------------------------------------------------------------------------
# Parsing: each section checked against its declarations (protocol.schema.check), then the rules
# between fields and the lists whose length is N's, by hand below.


def _fmt(v: Any) -> str:
    return fmt(v)


def _check_float(path: str, v: Any, gt=None, lt=None, what: str = "a number", range_text: str = "") -> float:
    desc = f"must be {what}" + (f" {range_text}" if range_text else "")
    if not _is_number(v) or not math.isfinite(v) or (gt is not None and v <= gt) or (lt is not None and v >= lt):
        raise ScenarioError(f"{path}: {desc}, got {_fmt(float(v) if _is_number(v) else v)}")
    return float(v)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_list(path: str, v: Any, n: int | None = None, min_len: int | None = None, what: str = "a list") -> list:
    if not isinstance(v, (list, tuple)):
        raise ScenarioError(f"{path}: must be {what}, got {_fmt(v)}")
    if n is not None and len(v) != n:
        raise ScenarioError(f"{path}: must have {n} entries, got {len(v)}")
    if min_len is not None and len(v) < min_len:
        raise ScenarioError(f"{path}: must have at least {min_len} entries, got {len(v)}")
    return list(v)


def _check_xy(path: str, v: Any) -> tuple[float, float]:
    v = _check_list(path, v, what="a list [x, y]")
    if len(v) != 2:
        raise ScenarioError(f"{path}: must be a list [x, y] of 2 numbers, got {len(v)} entries")
    return (_check_float(f"{path}[0]", v[0]), _check_float(f"{path}[1]", v[1]))


def _check_points(path: str, v: Any, n: int | None = None, min_len: int | None = None) -> tuple[tuple[float, float], ...]:
    v = _check_list(path, v, what="a list of [x, y] pairs")
    if n is not None and len(v) != n:
        raise ScenarioError(f"{path}: must have {n} entries (one per robot), got {len(v)}")
    if min_len is not None and len(v) < min_len:
        raise ScenarioError(f"{path}: must have at least {min_len} [x, y] entries, got {len(v)}")
    return tuple(_check_xy(f"{path}[{i}]", p) for i, p in enumerate(v))


def _per_robot(path: str, v: Any, n: int, scalar_ok: bool) -> tuple[float, ...]:
    """One number per robot (or, with ``scalar_ok``, one number for all)."""
    if scalar_ok and not isinstance(v, (list, tuple)):
        return (_check_float(path, v, what="a number or a list (one per robot)"),) * n
    v = _check_list(path, v, what="a list of angles (one per robot)")
    if len(v) != n:
        raise ScenarioError(f"{path}: must {'be a number or ' if scalar_ok else ''}have {n} entries "
                            f"(one per robot), got {len(v)}")
    return tuple(_check_float(f"{path}[{i}]", x) for i, x in enumerate(v))


def _table(path: str, data: Any) -> Mapping[str, Any]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{path}: must be a table, got {_fmt(data)}")
    return data


def _required(path: str, t: Mapping[str, Any], key: str, hint: str) -> Any:
    if key not in t:
        raise ScenarioError(f"{path}.{key}: required ({hint})")
    return t[key]


def _section(cls: type, path: str, t: Mapping[str, Any], by_hand: tuple[str, ...] = (), **kw):
    """``t`` checked against ``cls``'s declarations, except the keys ``by_hand`` (checked by the caller)."""
    return check(cls, path, {k: v for k, v in t.items() if k not in by_hand} if by_hand else t, ScenarioError, **kw)


RETIRED_AGENT_KEYS = ("diff_window", "diff_order")
"""``[agent]`` keys of the sliding-window differentiator the shared filter replaced: accepted and
ignored, so that scenario files written for earlier versions still run."""


def check_rate_divides(path: str, rate_hz: float, tick_hz: float) -> None:
    """A loop rate must divide ``physics.tick_hz`` into an integer number of ticks (the parser and the
    firmware's parameter file both check this)."""
    ratio = tick_hz / rate_hz
    r = round(ratio) if math.isfinite(ratio) else 0      # a rate of 5e-324 Hz: no integer number of ticks
    if r < 1 or abs(ratio - r) > 1e-9 * max(1.0, ratio):
        raise ScenarioError(
            f"{path}: must divide physics.tick_hz = {tick_hz:g} Hz into an integer number of ticks "
            f"(e.g. {tick_hz:g}, {tick_hz / 2:g}, {tick_hz / 5:g}), got {rate_hz:g}"
        )


AGENT_RATES = ("control_hz", "estimator_hz", "peer_hz", "telemetry_hz")
_SECTIONS = ("run", "obstacle", "robots", "sensor", "physics", "agent", "gains", "link", "plan", "fault")
SECTIONS = {"run": RunConfig, "obstacle": ObstacleConfig, "robots": RobotsConfig, "sensor": SensorConfig,
            "physics": PhysicsConfig, "agent": AgentConfig, "gains": GainsConfig, "link": LinkConfig}
"""The scenario's tables and their declarations (``[[plan]]`` is :class:`Segment`, ``[[fault]]`` :class:`Fault`)."""


def parse_scenario(data: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping (as loaded from TOML) and return the :class:`Scenario`.
    Raises :class:`ScenarioError` (one line naming the field) on the first problem found, the sections
    checked in this order: run, obstacle, robots, physics (before the rates that must divide its tick_hz),
    sensor, agent, gains, link, plan, fault."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"scenario: must be a table, got {type(data).__name__}")
    for k in data:
        if k not in _SECTIONS:
            raise ScenarioError(f"{_key_text(k)}: unknown section (allowed: {', '.join(_SECTIONS)})")
    run = _section(RunConfig, "run", _table("run", data.get("run")))
    obstacle = _parse_obstacle(_table("obstacle", data.get("obstacle")))
    robots = _parse_robots(_table("robots", data.get("robots")))
    n = len(robots.positions_m)
    physics = _parse_physics(_table("physics", data.get("physics")))
    sensor = _parse_sensor(_table("sensor", data.get("sensor")), physics)
    agent = _parse_agent(_table("agent", data.get("agent")), physics)
    gains = _section(GainsConfig, "gains", _table("gains", data.get("gains")))
    link = _section(LinkConfig, "link", _table("link", data.get("link")))
    plan = _parse_plan(data.get("plan"), n)
    if run.repeat > 1:
        plan = _repeat_plan(plan, run.duration_s, run.repeat)
    end_s = (run.duration_s if run.duration_s is not None else plan[-1].t_start_s + DEFAULT_LAST_SEGMENT_S) * \
        (run.repeat if run.duration_s is not None else 1)
    faults = _parse_faults(data.get("fault"), n, end_s)
    return Scenario(run, obstacle, robots, sensor, physics, agent, gains, link, tuple(plan), faults)


def _parse_obstacle(t: Mapping[str, Any]) -> ObstacleConfig:
    """``[obstacle]``: the ellipse's centre and semi-axes, or the points (kind 'curve' or 'polygon'), by kind;
    a key of the other kind is an error."""
    obstacle = _section(ObstacleConfig, "obstacle", t, by_hand=("center_m", "semi_axes_m", "points_m"))
    if obstacle.kind == "ellipse":
        if "points_m" in t:
            raise ScenarioError("obstacle.points_m: only for kind 'curve' or 'polygon' (kind is 'ellipse')")
        center = _check_xy("obstacle.center_m", t["center_m"]) if "center_m" in t else obstacle.center_m
        axes = obstacle.semi_axes_m
        if "semi_axes_m" in t:
            ax = _check_list("obstacle.semi_axes_m", t["semi_axes_m"], n=2, what="a list [a, b]")
            axes = tuple(_check_float(f"obstacle.semi_axes_m[{i}]", a, gt=0.0, range_text="> 0") for i, a in enumerate(ax))
        return dataclasses.replace(obstacle, center_m=center, semi_axes_m=axes)
    for k in ("center_m", "semi_axes_m", "rotation_rad"):
        if k in t:
            raise ScenarioError(f"obstacle.{k}: only for kind 'ellipse' (kind is {obstacle.kind!r}; give points_m)")
    pts = _check_points("obstacle.points_m", _required("obstacle", t, "points_m", f"list of [x, y] in metres for "
                                                      f"kind {obstacle.kind!r}"), min_len=3)
    return dataclasses.replace(obstacle, points_m=pts)


def _parse_robots(t: Mapping[str, Any]) -> RobotsConfig:
    """``[robots]``: N (3 to ``MAX_ROBOTS``) from positions_m, the velocities and sensor headings one per
    robot, no two robots closer than 2 radii (m)."""
    radius = _section(RobotsConfig, "robots", {**t, "positions_m": (), "velocities_m_s": (), "sensor_heading_rad": None,
                                               "sensor_spin_rad_s": ()}).radius_m
    pos = _check_points("robots.positions_m", _required("robots", t, "positions_m", "list of [x, y] in metres, one per robot"))
    n = len(pos)
    if n < 3:
        raise ScenarioError(f"robots.positions_m: N >= 3 robots required, got {n}")
    if n > MAX_ROBOTS:
        raise ScenarioError(f"robots.positions_m: at most {MAX_ROBOTS} robots (int8 scan labels), got {n}")
    vel = _check_points("robots.velocities_m_s", _required("robots", t, "velocities_m_s", "list of [vx, vy] in m/s, "
                                                           "one per robot"), n=n)
    for i in range(n):
        for j in range(i + 1, n):
            d = math.dist(pos[i], pos[j])
            if d < 2.0 * radius:
                raise ScenarioError(
                    f"robots.positions_m: robots {i} and {j} overlap (distance {d:g} m < 2 * radius_m = {2 * radius:g} m)")
    heading = _per_robot("robots.sensor_heading_rad", t["sensor_heading_rad"], n, False) \
        if "sensor_heading_rad" in t else None
    spin = _per_robot("robots.sensor_spin_rad_s", t.get("sensor_spin_rad_s", 0.0), n, True)
    return RobotsConfig(pos, vel, radius, heading, spin)


def _parse_physics(t: Mapping[str, Any]) -> PhysicsConfig:
    """``[physics]``: the tick period 1/tick_hz (s) a whole number of integration steps step_s."""
    physics = _section(PhysicsConfig, "physics", t)
    period = physics.tick_hz * physics.step_s      # 5e-324 Hz × 0.002 s underflows to 0: not a whole number of steps
    q = 1.0 / period if period > 0.0 and math.isfinite(1.0 / period) else 0.0
    if round(q) < 1 or abs(q - round(q)) > 1e-6 * max(1.0, q):
        raise ScenarioError(f"physics.step_s: the tick period 1/physics.tick_hz = {1.0 / physics.tick_hz:g} s must be "
                            f"an integer multiple of step_s, got {physics.step_s:g}")
    return physics


def _parse_sensor(t: Mapping[str, Any], physics: PhysicsConfig) -> SensorConfig:
    """``[sensor]``: the scan rate divides ``physics.tick_hz``; min_range_m < max_range_m."""
    sensor = _section(SensorConfig, "sensor", t)
    check_rate_divides("sensor.scan_hz", sensor.scan_hz, physics.tick_hz)
    if sensor.min_range_m >= sensor.max_range_m:
        raise ScenarioError(f"sensor.min_range_m: must be < sensor.max_range_m = {sensor.max_range_m:g}, "
                            f"got {sensor.min_range_m:g}")
    return sensor


def _parse_agent(t: Mapping[str, Any], physics: PhysicsConfig) -> AgentConfig:
    """``[agent]`` (its retired keys ignored): every loop rate divides ``physics.tick_hz``, and with real-time
    priorities the world's is above the agents'."""
    agent = _section(AgentConfig, "agent", t, retired=RETIRED_AGENT_KEYS)
    for k in AGENT_RATES:
        check_rate_divides(f"agent.{k}", getattr(agent, k), physics.tick_hz)
    if agent.rt_priority and physics.rt_priority and not physics.rt_priority > agent.rt_priority:
        raise ScenarioError(f"physics.rt_priority: the world runs above the agents: must exceed agent.rt_priority = "
                            f"{agent.rt_priority}, got {physics.rt_priority}")
    return agent


def _parse_plan(raw: Any, n: int) -> list[Segment]:
    """``[[plan]]``: sorted segments from 0; the shape's 2N-3 entries by kind; d⁰ beyond the formation's size."""
    if raw is None:
        raise ScenarioError("plan: required (at least one [[plan]] segment with t_start_s = 0)")
    if not isinstance(raw, (list, tuple)) or not raw:
        raise ScenarioError(f"plan: must be a non-empty array of tables ([[plan]]), got {_fmt(raw)}")
    kinds = shape_variable_kinds(n)
    plan: list[Segment] = []
    for i, st in enumerate(raw):
        path = f"plan[{i}]"
        st = _table(path, st)
        seg = _section(Segment, path, {**st, "s": ()})
        if i == 0 and seg.t_start_s != 0.0:
            raise ScenarioError(f"plan[0].t_start_s: the first segment must start at 0, got {seg.t_start_s:g}")
        if i > 0 and seg.t_start_s <= plan[-1].t_start_s:
            raise ScenarioError(f"{path}.t_start_s: segments must be sorted by strictly increasing start, got "
                                f"{seg.t_start_s:g} after {plan[-1].t_start_s:g}")
        s_raw = _check_list(f"{path}.s", _required(path, st, "s", f"{2 * n - 3} shape variables"), what="a list of numbers")
        if len(s_raw) != 2 * n - 3:
            raise ScenarioError(f"{path}.s: must have 2N-3 = {2 * n - 3} entries for N = {n} robots, got {len(s_raw)}")
        s = tuple(_check_float(f"{path}.s[{j}]", x, gt=0.0, what="a shape distance", range_text="> 0 m")
                  if kind_j == "distance" else
                  _check_float(f"{path}.s[{j}]", x, gt=0.0, lt=TWO_PI, what="a shape angle", range_text="in (0, 2π) rad")
                  for j, (x, kind_j) in enumerate(zip(s_raw, kinds)))
        z = formation_size(s)
        if not z < seg.dc_m:
            raise ScenarioError(f"{path}.dc_m: must exceed the formation size Z(s) = {z:.3f} m, got {seg.dc_m}")
        plan.append(dataclasses.replace(seg, s=s))
    return plan


def plan_cycle_s(plan: Sequence[Segment], duration_s: float | None) -> float:
    """One cycle of a plan: ``run.duration_s`` if given, else its last segment's start + 4 s."""
    return duration_s if duration_s is not None else plan[-1].t_start_s + DEFAULT_LAST_SEGMENT_S


def _repeat_plan(plan: list[Segment], duration_s: float | None, repeat: int) -> list[Segment]:
    """``run.repeat``: the plan's segments that start within one cycle, cycled ``repeat`` times."""
    cycle = plan_cycle_s(plan, duration_s)
    one = [seg for seg in plan if seg.t_start_s < cycle]
    return [Segment(m * cycle + seg.t_start_s, seg.s, seg.dc_m) for m in range(repeat) for seg in one]


def _parse_faults(raw: Any, n: int, end_s: float) -> tuple[Fault, ...]:
    """``[[fault]]`` entries, validated against N robots and the run's length; sorted by time. Each
    field is checked by its declaration; which fields a kind needs, and N's bounds, here."""
    if raw is None:
        return ()
    if not isinstance(raw, (list, tuple)):
        raise ScenarioError(f"fault: must be an array of tables ([[fault]]), got {_fmt(raw)}")
    out = []
    for i, t in enumerate(raw):
        path = f"fault[{i}]"
        t = _table(path, t)
        if "kind" not in t:
            raise ScenarioError(f"{path}.kind: required (one of {', '.join(FAULT_KINDS)})")
        f = _section(Fault, path, t)
        if f.t_s >= end_s:
            raise ScenarioError(f"{path}.t_s: must be before the end of the run ({end_s:g} s), got {f.t_s:g}")
        uses = {"robot": f.kind in _FAULT_NEEDS_ROBOT, "duration_s": f.kind in LASTING_FAULTS,
                "value": f.kind == "speed_bias", "groups": f.kind == "link_partition",
                "p_enter": f.kind == "burst_loss", "p_exit": f.kind == "burst_loss"}
        for k, used in uses.items():
            if used and k not in t and k not in ("p_enter", "p_exit"):
                raise ScenarioError(f"{path}.{k}: required" + (" (e.g. [[0, 1], [2, 3]])" if k == "groups" else ""))
            if not used and k in t:
                raise ScenarioError(f"{path}.{k}: " + {"robot": f"not used by kind {f.kind!r}",
                                                       "duration_s": f"not used by kind {f.kind!r} (it does not last)",
                                                       "value": "only for kind 'speed_bias'",
                                                       "groups": "only for kind 'link_partition'"}.get(k, "only for kind 'burst_loss'"))
        if uses["robot"] and f.robot >= n:
            raise ScenarioError(f"{path}.robot: must be in 0..{n - 1} (N = {n}), got {f.robot}")
        if uses["groups"]:
            if len(f.groups) < 2 or not all(f.groups):
                raise ScenarioError(f"{path}.groups: must be at least 2 non-empty groups of robot ids, got {_fmt(t['groups'])}")
            seen: set[int] = set()
            for a, grp in enumerate(f.groups):
                for b, r in enumerate(grp):
                    if r >= n or r in seen:
                        raise ScenarioError(f"{path}.groups[{a}][{b}]: robot {r} is out of 0..{n - 1} or in two groups")
                    seen.add(r)
        out.append(f)
    return tuple(sorted(out, key=lambda f: f.t_s))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file. Errors (unreadable file, TOML syntax, invalid
    field) raise :class:`ScenarioError` with one line."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: invalid TOML: {' '.join(str(exc).split())}") from None
    return parse_scenario(data)


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The scenario as a TOML-ready mapping (lists, no None) that ``parse_scenario`` maps back to
    an equal :class:`Scenario`. Fields that do not apply (ellipse parameters of a polygon) and
    unset optional fields are left out."""
    out: dict[str, Any] = {}
    for f in fields(sc):
        if f.name in ("plan", "faults"):
            continue
        sec = {k: _plain(v) for k, v in asdict(getattr(sc, f.name)).items() if v is not None}
        out[f.name] = sec
    if sc.obstacle.kind != "ellipse":
        for k in ("center_m", "semi_axes_m", "rotation_rad"):
            out["obstacle"].pop(k, None)
    out["plan"] = [{"t_start_s": seg.t_start_s, "s": list(seg.s), "dc_m": seg.dc_m} for seg in sc.plan_cycle]
    if sc.faults:
        out["fault"] = [_fault_dict(f) for f in sc.faults]
    return out


def _fault_dict(f: Fault) -> dict[str, Any]:
    d: dict[str, Any] = {"t_s": f.t_s, "kind": f.kind}
    if f.robot >= 0:
        d["robot"] = f.robot
    if f.kind in LASTING_FAULTS:
        d["duration_s"] = f.duration_s
    if f.kind == "speed_bias":
        d["value"] = f.value
    if f.kind == "link_partition":
        d["groups"] = [list(g) for g in f.groups]
    if f.kind == "burst_loss":
        d["p_enter"], d["p_exit"] = f.p_enter, f.p_exit
    return d


def scenario_reference() -> str:
    """``docs/scenario-reference.md``: every scenario field as declared (type, default, range, unit, meaning),
    a table a section. Generated, never edited: ``python -m protocol.scenario docs/scenario-reference.md``
    (tests/unit/protocol/test_schema.py checks that the committed file is current)."""
    out = ["# Scenario reference", "",
           "Generated from the declarations in `protocol/scenario.py` by `python -m protocol.scenario "
           "docs/scenario-reference.md`; do not edit (a test checks that this file is current).", "",
           "A scenario is a TOML file; every key below is optional unless its default says *required*. "
           "Unknown keys are errors; every error is one line naming the field.", ""]
    tables = list(SECTIONS.items()) + [("plan[i]", Segment), ("fault[i]", Fault)]
    for name, cls in tables:
        head = name if name in SECTIONS else f"[{name[:-3]}]"
        out += [f"## `[{head}]`" if name in SECTIONS else f"## `[{head}]`", "",
                " ".join(cls.__doc__.split()).replace("``", "`"), ""]
        out += reference_table(name, cls) + [""]
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m protocol.scenario [OUT]``: write the scenario reference to OUT (default: stdout)."""
    import argparse  # reason: only the reference generator's command line needs it, not every process
    ap = argparse.ArgumentParser(prog="python -m protocol.scenario",
                                 description="Write the scenario reference (docs/scenario-reference.md).")
    ap.add_argument("out", nargs="?", type=Path, help="file to write (default: stdout)")
    args = ap.parse_args(argv)
    text = scenario_reference()
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
