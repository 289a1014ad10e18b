"""Scenario files (TOML): parse, validate and hold everything a run is a function of.

The format and every default are those of DESIGN.md ("Scenario"). Required: ``robots.positions_m``,
``robots.velocities_m_s`` and at least one ``[[plan]]`` segment; ``obstacle.points_m`` when
``obstacle.kind`` is ``"curve"`` or ``"polygon"``. Everything else has the DESIGN.md default.

Validation errors raise :class:`ScenarioError` with one line that names the field (``section.key``,
``plan[i].key``) and the allowed values or range. Unknown keys are errors (typo protection).

Shape variables (``plan[i].s``, 2N-3 entries) follow Fig. 1 of the paper, generalised as a fan
from robot 0 (the paper's robot 1): ``s = (|r1-r0|, |r2-r0|, angle(r1-r0 -> r2-r0),
|r3-r0|, angle(r2-r0 -> r3-r0), ...)`` — i.e. entries 0 and 1 are distances, then the pattern
(angle, distance) repeats, ending with an angle; angles are measured counter-clockwise. Distances
must be > 0 m and angles in (0, 2π) rad; see :func:`shape_variable_kinds`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .link import LinkModel, ring_k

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
    """:func:`segment_indices` of one time."""
    return int(segment_indices(starts, t_s))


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
# Section dataclasses (plain frozen containers; ``parse_scenario`` is what validates).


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

    seed: int = 7
    clock: str = "lockstep"
    direction: str = "ccw"
    duration_s: float | None = None
    plan_tolerance_pct: float = 2.0
    repeat: int = 1


@dataclass(frozen=True)
class ObstacleConfig:
    """``[obstacle]``, lab frame. "ellipse": ``center_m``, ``semi_axes_m`` (along the ellipse's own
    x and y axes), ``rotation_rad`` (of its x-axis from the lab x-axis, counter-clockwise).
    "curve": closed smooth curve (periodic spline) through ``points_m``; "polygon": closed polygon
    with vertices ``points_m``. ``segments``: polyline resolution used by physics and ray cast."""

    kind: str = "ellipse"
    center_m: tuple[float, float] = (0.0, 0.0)
    semi_axes_m: tuple[float, float] = (10.0, 5.0)
    rotation_rad: float = 0.0
    points_m: tuple[tuple[float, float], ...] | None = None
    segments: int = 2000


@dataclass(frozen=True)
class RobotsConfig:
    """``[robots]``, lab frame. ``positions_m``/``velocities_m_s``: one (x, y) per robot (robot
    index 0 = the paper's robot 1). ``sensor_heading_rad``: lab-frame angle of each robot's sensor
    x-axis at t = 0, None = random (see :meth:`Scenario.sensor_headings`). ``sensor_spin_rad_s``:
    rate at which each sensor frame turns in the lab frame, one per robot (a scalar in the file
    is expanded)."""

    positions_m: tuple[tuple[float, float], ...]
    velocities_m_s: tuple[tuple[float, float], ...]
    radius_m: float = 0.1
    sensor_heading_rad: tuple[float, ...] | None = None
    sensor_spin_rad_s: tuple[float, ...] = ()


@dataclass(frozen=True)
class SensorConfig:
    """``[sensor]``: ``rays`` per 360° scan (angle increment 2π/rays), scans at ``scan_hz``;
    returns closer than ``min_range_m`` or farther than ``max_range_m`` are no return; Gaussian
    noise sigmas on ranges (m) and on the speed (m/s). ``labels``: the world also sends what each
    ray hit (boundary, robot k) — a debugging and comparison option; the default (False) is a real
    scanner's ranges only, and the firmware finds and tells the robots apart itself
    (``agent.association``)."""

    rays: int = 360
    scan_hz: float = 50.0
    max_range_m: float = 30.0
    min_range_m: float = 0.1
    range_noise_m: float = 0.0
    speed_noise_m_s: float = 0.0
    labels: bool = False


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: pymunk step ``step_s``; world<->agent exchange at ``tick_hz`` (a speed is
    published and a command expected every tick); ``command_timeout_s`` (wall time) after which
    the motor driver's failsafe takes a silent agent's robot over. ``failsafe``: "brake" (default:
    the driver brakes the robot to rest at ``brake_decel_m_s2``) or "coast" (zero force: the paper's
    frictionless point mass). The failsafe also takes over a robot whose agent is gone, and a robot
    whose agent asks for it (a command in mode "brake")."""

    step_s: float = 0.002
    tick_hz: float = 50.0
    command_timeout_s: float = 0.2
    failsafe: str = "brake"
    brake_decel_m_s2: float = 2.0
    rt_priority: int = 60


@dataclass(frozen=True)
class AgentConfig:
    """``[agent]``: the firmware's loop rates (each must divide ``physics.tick_hz``) and input
    timeouts (s); ``rt_priority``: the firmware loop's SCHED_FIFO priority in real time (1–99, below
    ``physics.rt_priority``; 0: off, see :mod:`protocol.rtsched`). The firmware's parameter file carries
    this table as it is."""

    control_hz: float = 50.0
    estimator_hz: float = 50.0
    peer_hz: float = 50.0
    telemetry_hz: float = 10.0
    peer_timeout_s: float = 0.2
    scan_timeout_s: float = 0.2
    rt_priority: int = 50


SHAPE_DAMPING = ("kinetic", "euclidean")
SHAPE_CHARTS = ("auto", "paper")


@dataclass(frozen=True)
class GainsConfig:
    """``[gains]``: k1, k2, k3 of the control law (paper eqs. 17-20); k_w and k_s scale the
    barrier functions h̃(w) = k_w (w - w0)²/w and h_i(s) = k_s (s - s0)²/s; k_pair scales the
    extra pairwise collision barrier (0 disables it)."""

    k1: float = 2.0
    k2: float = 8.0
    k3: float = 6.0
    k_w: float = 10.0
    k_s: float = 3.0
    k_pair: float = 1.0
    shape_damping: str = "kinetic"   # "kinetic" (−k₃(vᵢ − v_c), scales) | "euclidean" (the paper's −k₃ ṡ)
    shape_chart: str = "auto"        # "auto" (fan root/baseline chosen for conditioning) | "paper" (robots 0, 1)


@dataclass(frozen=True)
class LinkConfig:
    """``[link]``: agent-to-agent link model (see :mod:`protocol.link`): fixed delay (s), uniform
    jitter in [0, jitter_s) (s), loss probability in [0, 1); ``burst_p_enter`` > 0 adds Gilbert-Elliott
    burst loss on every link for the whole run (per message: good -> bad with ``burst_p_enter``, bad ->
    good with ``burst_p_exit``; a bad link loses the message). ``topology``: ``"all"`` (every agent hears
    every other) or ``"ring:K"`` (each hears its K nearest neighbours by index each way, the rest relayed;
    :func:`protocol.link.relayed_origins`)."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    burst_p_enter: float = 0.0
    burst_p_exit: float = 0.3
    topology: str = "all"       # "all" or "ring:K" (protocol.link.TOPOLOGIES): who hears whom directly


@dataclass(frozen=True)
class Segment:
    """One ``[[plan]]`` entry, in force from ``t_start_s`` until the next segment's start:
    desired shape ``s`` (2N-3 entries, see the module doc) and desired distance ``dc_m`` from the
    formation's COM to the closest boundary point."""

    t_start_s: float
    s: tuple[float, ...]
    dc_m: float


FAULT_KINDS = ("kill", "pause", "restart", "scan_dropout", "scan_freeze", "speed_dropout", "speed_bias",
               "link_partition", "burst_loss", "world_kill")
"""Scheduled fault kinds (``[[fault]]``, DESIGN.md "Faults")."""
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


@dataclass(frozen=True)
class Fault:
    """One ``[[fault]]``: ``kind`` (FAULT_KINDS) at sim time ``t_s`` to ``robot`` (-1: none, for
    world_kill and link_partition), lasting ``duration_s`` (the kinds that last); ``value`` is the
    speed_bias (m/s); ``groups`` the link_partition's robot groups; ``p_enter``/``p_exit`` the
    burst_loss's Gilbert-Elliott per-message probabilities of entering / leaving the lossy state."""

    t_s: float
    kind: str
    robot: int = -1
    duration_s: float = 0.0
    value: float = 0.0
    groups: tuple[tuple[int, ...], ...] = ()
    p_enter: float = 0.1
    p_exit: float = 0.3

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
# Parsing helpers


_REQUIRED = object()


def _fmt(v: Any) -> str:
    """repr of an offending value, kept short so that the error stays one readable line."""
    r = " ".join(repr(v).split())
    return r if len(r) <= 60 else r[:57] + "..."


def _range_text(ge=None, gt=None, le=None, lt=None) -> str:
    if (ge is not None or gt is not None) and (le is not None or lt is not None):
        lo = f"[{ge:g}" if ge is not None else f"({gt:g}"
        hi = f"{le:g}]" if le is not None else f"{lt:g})"
        return f"in {lo}, {hi}"
    if ge is not None:
        return f">= {ge:g}"
    if gt is not None:
        return f"> {gt:g}"
    if le is not None:
        return f"<= {le:g}"
    if lt is not None:
        return f"< {lt:g}"
    return ""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_float(path: str, v: Any, ge=None, gt=None, le=None, lt=None, what: str = "a number",
                 range_text: str | None = None) -> float:
    rng = _range_text(ge, gt, le, lt) if range_text is None else range_text
    desc = f"must be {what}" + (f" {rng}" if rng else "")
    if not _is_number(v) or not math.isfinite(v):
        raise ScenarioError(f"{path}: {desc}, got {_fmt(v)}")
    v = float(v)
    if (ge is not None and v < ge) or (gt is not None and v <= gt) or (le is not None and v > le) or (lt is not None and v >= lt):
        raise ScenarioError(f"{path}: {desc}, got {_fmt(v)}")
    return v


def _check_int(path: str, v: Any, ge=None) -> int:
    desc = "must be an integer" + (f" >= {ge}" if ge is not None else "")
    if isinstance(v, bool) or not isinstance(v, int) or (ge is not None and v < ge):
        raise ScenarioError(f"{path}: {desc}, got {_fmt(v)}")
    return v


def _check_choice(path: str, v: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise ScenarioError(f"{path}: {_fmt(v)} is not one of {', '.join(map(repr, choices))}")
    return v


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


def _key_text(k: Any) -> str:
    """A key as it may appear in a one-line error: plain if it is a plain name, else its repr (cut)."""
    k = str(k)
    return k if k.isidentifier() else repr(k[:40])


RETIRED_AGENT_KEYS = ("diff_window", "diff_order")
"""``[agent]`` keys of the sliding-window differentiator the shared filter replaced: accepted and
ignored, so that scenario files written for earlier versions still run."""


class _Table:
    """A TOML table being read: typed getters with defaults, and a check for unknown keys."""

    def __init__(self, path: str, data: Any, allowed: tuple[str, ...], retired: tuple[str, ...] = ()):
        """``retired``: keys of earlier versions, still accepted (and ignored) so old files load."""
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{path}: must be a table, got {_fmt(data)}")
        self.path = path
        self.data = data
        self.allowed = allowed
        for k in data:
            if k not in allowed and k not in retired:
                raise ScenarioError(f"{path}.{_key_text(k)}: unknown key (allowed: {', '.join(allowed)})")

    def p(self, key: str) -> str:
        return f"{self.path}.{key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = _REQUIRED, hint: str = "") -> Any:
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise ScenarioError(f"{self.p(key)}: required{' (' + hint + ')' if hint else ''}")
        return default

    def float(self, key: str, default: Any = _REQUIRED, **bounds) -> float:
        if key not in self.data and default is not _REQUIRED:
            return default
        return _check_float(self.p(key), self.raw(key), **bounds)

    def int(self, key: str, default: Any = _REQUIRED, ge=None) -> int:
        if key not in self.data and default is not _REQUIRED:
            return default
        return _check_int(self.p(key), self.raw(key), ge=ge)

    def choice(self, key: str, default: str, choices: tuple[str, ...]) -> str:
        return _check_choice(self.p(key), self.data.get(key, default), choices)


def _check_bool(path: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(f"{path}: must be true or false, got {_fmt(v)}")
    return v


def _check_rate_divides(path: str, rate_hz: float, tick_hz: float) -> None:
    ratio = tick_hz / rate_hz
    r = round(ratio)
    if r < 1 or abs(ratio - r) > 1e-9 * max(1.0, ratio):
        raise ScenarioError(
            f"{path}: must divide physics.tick_hz = {tick_hz:g} Hz into an integer number of ticks "
            f"(e.g. {tick_hz:g}, {tick_hz / 2:g}, {tick_hz / 5:g}), got {rate_hz:g}"
        )


_SECTIONS = ("run", "obstacle", "robots", "sensor", "physics", "agent", "gains", "link", "plan", "fault")


def parse_scenario(data: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping (as loaded from TOML) and return the :class:`Scenario`.
    Raises :class:`ScenarioError` (one line naming the field) on the first problem found."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"scenario: must be a table, got {type(data).__name__}")
    for k in data:
        if k not in _SECTIONS:
            raise ScenarioError(f"{_key_text(k)}: unknown section (allowed: {', '.join(_SECTIONS)})")

    # [run]
    t = _Table("run", data.get("run"), ("seed", "clock", "direction", "duration_s", "plan_tolerance_pct",
                                            "repeat"))
    seed = t.int("seed", RunConfig.seed)
    if not -(2**63) <= seed < 2**63:
        raise ScenarioError(f"run.seed: must be a 64-bit integer, got {seed}")
    run_clock = t.choice("clock", RunConfig.clock, ("lockstep", "realtime"))
    direction = t.choice("direction", RunConfig.direction, ("ccw", "cw"))
    duration_s = t.float("duration_s", None, gt=0.0)
    tolerance_pct = t.float("plan_tolerance_pct", RunConfig.plan_tolerance_pct, gt=0.0, le=100.0)
    repeat = t.int("repeat", RunConfig.repeat, ge=1)

    # [obstacle]
    t = _Table("obstacle", data.get("obstacle"),
               ("kind", "center_m", "semi_axes_m", "rotation_rad", "points_m", "segments"))
    kind = t.choice("kind", ObstacleConfig.kind, ("ellipse", "curve", "polygon"))
    segments = t.int("segments", ObstacleConfig.segments, ge=16)
    if kind == "ellipse":
        if t.has("points_m"):
            raise ScenarioError("obstacle.points_m: only for kind 'curve' or 'polygon' (kind is 'ellipse')")
        center = _check_xy("obstacle.center_m", t.data["center_m"]) if t.has("center_m") else ObstacleConfig.center_m
        if t.has("semi_axes_m"):
            ax = _check_list("obstacle.semi_axes_m", t.data["semi_axes_m"], n=2, what="a list [a, b]")
            axes = tuple(_check_float(f"obstacle.semi_axes_m[{i}]", a, gt=0.0) for i, a in enumerate(ax))
        else:
            axes = ObstacleConfig.semi_axes_m
        rotation = t.float("rotation_rad", ObstacleConfig.rotation_rad)
        obstacle = ObstacleConfig(kind, center, axes, rotation, None, segments)  # type: ignore[arg-type]
    else:
        for k in ("center_m", "semi_axes_m", "rotation_rad"):
            if t.has(k):
                raise ScenarioError(f"obstacle.{k}: only for kind 'ellipse' (kind is {kind!r}; give points_m)")
        pts = _check_points("obstacle.points_m", t.raw("points_m", hint=f"list of [x, y] in metres for kind {kind!r}"), min_len=3)
        obstacle = ObstacleConfig(kind=kind, points_m=pts, segments=segments)

    # [robots]
    t = _Table("robots", data.get("robots"),
               ("radius_m", "positions_m", "velocities_m_s", "sensor_heading_rad", "sensor_spin_rad_s"))
    radius = t.float("radius_m", RobotsConfig.radius_m, gt=0.0)
    pos = _check_points("robots.positions_m", t.raw("positions_m", hint="list of [x, y] in metres, one per robot"))
    n = len(pos)
    if n < 3:
        raise ScenarioError(f"robots.positions_m: N >= 3 robots required, got {n}")
    if n > MAX_ROBOTS:
        raise ScenarioError(f"robots.positions_m: at most {MAX_ROBOTS} robots (int8 scan labels), got {n}")
    vel = _check_points("robots.velocities_m_s", t.raw("velocities_m_s", hint="list of [vx, vy] in m/s, one per robot"), n=n)
    for i in range(n):
        for j in range(i + 1, n):
            d = math.dist(pos[i], pos[j])
            if d < 2.0 * radius:
                raise ScenarioError(
                    f"robots.positions_m: robots {i} and {j} overlap (distance {d:g} m < 2 * radius_m = {2 * radius:g} m)")
    heading = None
    if t.has("sensor_heading_rad"):
        h = _check_list("robots.sensor_heading_rad", t.data["sensor_heading_rad"], what="a list of angles (one per robot)")
        if len(h) != n:
            raise ScenarioError(f"robots.sensor_heading_rad: must have {n} entries (one per robot), got {len(h)}")
        heading = tuple(_check_float(f"robots.sensor_heading_rad[{i}]", x) for i, x in enumerate(h))
    spin_raw = t.data.get("sensor_spin_rad_s", 0.0)
    if isinstance(spin_raw, (list, tuple)):
        if len(spin_raw) != n:
            raise ScenarioError(f"robots.sensor_spin_rad_s: must be a number or have {n} entries (one per robot), got {len(spin_raw)}")
        spin = tuple(_check_float(f"robots.sensor_spin_rad_s[{i}]", x) for i, x in enumerate(spin_raw))
    else:
        spin = (_check_float("robots.sensor_spin_rad_s", spin_raw, what="a number or a list (one per robot)"),) * n
    robots = RobotsConfig(pos, vel, radius, heading, spin)

    # [physics] (before the rates that must divide tick_hz)
    t = _Table("physics", data.get("physics"), ("step_s", "tick_hz", "command_timeout_s", "failsafe",
                                                "brake_decel_m_s2", "rt_priority"))
    step_s = t.float("step_s", PhysicsConfig.step_s, gt=0.0)
    tick_hz = t.float("tick_hz", PhysicsConfig.tick_hz, gt=0.0)
    cmd_to = t.float("command_timeout_s", PhysicsConfig.command_timeout_s, gt=0.0)
    failsafe = t.choice("failsafe", PhysicsConfig.failsafe, ("brake", "coast"))
    brake = t.float("brake_decel_m_s2", PhysicsConfig.brake_decel_m_s2, gt=0.0)
    q = 1.0 / (tick_hz * step_s)
    if round(q) < 1 or abs(q - round(q)) > 1e-6 * max(1.0, q):
        raise ScenarioError(
            f"physics.step_s: the tick period 1/physics.tick_hz = {1.0 / tick_hz:g} s must be an integer multiple of step_s, got {step_s:g}")
    world_prio = _check_priority("physics.rt_priority", t, PhysicsConfig.rt_priority)
    physics = PhysicsConfig(step_s, tick_hz, cmd_to, failsafe, brake, world_prio)

    # [sensor]
    t = _Table("sensor", data.get("sensor"),
               ("rays", "scan_hz", "max_range_m", "min_range_m", "range_noise_m", "speed_noise_m_s", "labels"))
    rays = t.int("rays", SensorConfig.rays, ge=8)
    scan_hz = t.float("scan_hz", SensorConfig.scan_hz, gt=0.0)
    _check_rate_divides("sensor.scan_hz", scan_hz, tick_hz)
    max_r = t.float("max_range_m", SensorConfig.max_range_m, gt=0.0)
    min_r = t.float("min_range_m", SensorConfig.min_range_m, ge=0.0)
    if min_r >= max_r:
        raise ScenarioError(f"sensor.min_range_m: must be < sensor.max_range_m = {max_r:g}, got {min_r:g}")
    sensor = SensorConfig(rays, scan_hz, max_r, min_r,
                          t.float("range_noise_m", SensorConfig.range_noise_m, ge=0.0),
                          t.float("speed_noise_m_s", SensorConfig.speed_noise_m_s, ge=0.0),
                          _check_bool("sensor.labels", t.raw("labels", SensorConfig.labels)))

    # [agent]
    t = _Table("agent", data.get("agent"),
               ("control_hz", "estimator_hz", "peer_hz", "telemetry_hz", "peer_timeout_s", "scan_timeout_s",
                "rt_priority"), retired=RETIRED_AGENT_KEYS)
    rates = {}
    for k in ("control_hz", "estimator_hz", "peer_hz", "telemetry_hz"):
        rates[k] = t.float(k, getattr(AgentConfig, k), gt=0.0)
        _check_rate_divides(f"agent.{k}", rates[k], tick_hz)
    agent = AgentConfig(**rates,
                        peer_timeout_s=t.float("peer_timeout_s", AgentConfig.peer_timeout_s, gt=0.0),
                        scan_timeout_s=t.float("scan_timeout_s", AgentConfig.scan_timeout_s, gt=0.0),
                        rt_priority=_check_priority("agent.rt_priority", t, AgentConfig.rt_priority))
    if agent.rt_priority and world_prio and not world_prio > agent.rt_priority:
        raise ScenarioError(f"physics.rt_priority: the world runs above the agents: must exceed agent.rt_priority = "
                            f"{agent.rt_priority}, got {world_prio}")

    # [gains]
    t = _Table("gains", data.get("gains"), ("k1", "k2", "k3", "k_w", "k_s", "k_pair", "shape_damping", "shape_chart"))
    gains = GainsConfig(**{k: t.float(k, getattr(GainsConfig, k), gt=0.0) for k in ("k1", "k2", "k3")},
                        **{k: t.float(k, getattr(GainsConfig, k), ge=0.0) for k in ("k_w", "k_s", "k_pair")},
                        shape_damping=t.choice("shape_damping", GainsConfig.shape_damping, SHAPE_DAMPING),
                        shape_chart=t.choice("shape_chart", GainsConfig.shape_chart, SHAPE_CHARTS))

    # [link]
    t = _Table("link", data.get("link"), ("delay_s", "jitter_s", "loss", "burst_p_enter", "burst_p_exit", "topology"))
    topology = t.raw("topology", LinkConfig.topology)
    try:
        ring_k(topology)
    except ValueError as exc:
        raise ScenarioError(f"link.topology: {exc}") from None
    link = LinkConfig(t.float("delay_s", 0.0, ge=0.0), t.float("jitter_s", 0.0, ge=0.0),
                      t.float("loss", 0.0, ge=0.0, lt=1.0), t.float("burst_p_enter", 0.0, ge=0.0, le=1.0),
                      t.float("burst_p_exit", LinkConfig.burst_p_exit, gt=0.0, le=1.0), topology)

    # [[plan]]
    raw_plan = data.get("plan")
    if raw_plan is None:
        raise ScenarioError("plan: required (at least one [[plan]] segment with t_start_s = 0)")
    if not isinstance(raw_plan, (list, tuple)) or not raw_plan:
        raise ScenarioError(f"plan: must be a non-empty array of tables ([[plan]]), got {_fmt(raw_plan)}")
    kinds = shape_variable_kinds(n)
    plan = []
    for i, seg in enumerate(raw_plan):
        st = _Table(f"plan[{i}]", seg, ("t_start_s", "s", "dc_m"))
        t0 = st.float("t_start_s", ge=0.0)
        if i == 0 and t0 != 0.0:
            raise ScenarioError(f"plan[0].t_start_s: the first segment must start at 0, got {t0:g}")
        if i > 0 and t0 <= plan[-1].t_start_s:
            raise ScenarioError(
                f"plan[{i}].t_start_s: segments must be sorted by strictly increasing start, got {t0:g} after {plan[-1].t_start_s:g}")
        s_raw = _check_list(f"plan[{i}].s", st.raw("s", hint=f"{2 * n - 3} shape variables"), what="a list of numbers")
        if len(s_raw) != 2 * n - 3:
            raise ScenarioError(f"plan[{i}].s: must have 2N-3 = {2 * n - 3} entries for N = {n} robots, got {len(s_raw)}")
        s = []
        for j, (x, kind_j) in enumerate(zip(s_raw, kinds)):
            if kind_j == "distance":
                s.append(_check_float(f"plan[{i}].s[{j}]", x, gt=0.0, what="a shape distance", range_text="> 0 m"))
            else:
                s.append(_check_float(f"plan[{i}].s[{j}]", x, gt=0.0, lt=TWO_PI, what="a shape angle",
                                        range_text="in (0, 2π) rad"))
        dc = st.float("dc_m", gt=0.0)
        z = formation_size(s)
        if not z < dc:
            raise ScenarioError(f"plan[{i}].dc_m: must exceed the formation size Z(s) = {z:.3f} m, got {dc}")
        plan.append(Segment(t0, tuple(s), dc))
    run_cfg = RunConfig(seed, run_clock, direction, duration_s, tolerance_pct, repeat)
    if repeat > 1:
        plan = _repeat_plan(plan, duration_s, repeat)
    end_s = (duration_s if duration_s is not None else plan[-1].t_start_s + DEFAULT_LAST_SEGMENT_S) * \
        (repeat if duration_s is not None else 1)
    faults = _parse_faults(data.get("fault"), n, end_s)
    return Scenario(run_cfg, obstacle, robots, sensor, physics, agent, gains, link, tuple(plan), faults)


def _check_priority(path: str, t: "_Table", default: int) -> int:
    v = t.int(path.split(".")[1], default, ge=0)
    if v > 99:
        raise ScenarioError(f"{path}: a SCHED_FIFO priority is 1–99 (0: off), got {v}")
    return v


def plan_cycle_s(plan: Sequence[Segment], duration_s: float | None) -> float:
    """One cycle of a plan: ``run.duration_s`` if given, else its last segment's start + 4 s."""
    return duration_s if duration_s is not None else plan[-1].t_start_s + DEFAULT_LAST_SEGMENT_S


def _repeat_plan(plan: list[Segment], duration_s: float | None, repeat: int) -> list[Segment]:
    """``run.repeat``: the plan's segments that start within one cycle, cycled ``repeat`` times."""
    cycle = plan_cycle_s(plan, duration_s)
    one = [seg for seg in plan if seg.t_start_s < cycle]
    return [Segment(m * cycle + seg.t_start_s, seg.s, seg.dc_m) for m in range(repeat) for seg in one]


def _parse_faults(raw: Any, n: int, end_s: float) -> tuple[Fault, ...]:
    """``[[fault]]`` entries, validated against N robots and the run's length; sorted by time."""
    if raw is None:
        return ()
    if not isinstance(raw, (list, tuple)):
        raise ScenarioError(f"fault: must be an array of tables ([[fault]]), got {_fmt(raw)}")
    out = []
    for i, f in enumerate(raw):
        t = _Table(f"fault[{i}]", f, ("t_s", "kind", "robot", "duration_s", "value", "groups", "p_enter", "p_exit"))
        kind = _check_choice(t.p("kind"), t.raw("kind", hint="one of " + ", ".join(FAULT_KINDS)), FAULT_KINDS)
        t_s = t.float("t_s", ge=0.0)
        if t_s >= end_s:
            raise ScenarioError(f"fault[{i}].t_s: must be before the end of the run ({end_s:g} s), got {t_s:g}")
        robot = -1
        if kind in _FAULT_NEEDS_ROBOT:
            robot = t.int("robot", ge=0)
            if robot >= n:
                raise ScenarioError(f"fault[{i}].robot: must be in 0..{n - 1} (N = {n}), got {robot}")
        elif t.has("robot"):
            raise ScenarioError(f"fault[{i}].robot: not used by kind {kind!r}")
        duration = 0.0
        if kind in LASTING_FAULTS:
            duration = t.float("duration_s", gt=0.0)
        elif t.has("duration_s"):
            raise ScenarioError(f"fault[{i}].duration_s: not used by kind {kind!r} (it does not last)")
        value = 0.0
        if kind == "speed_bias":
            value = t.float("value")
        elif t.has("value"):
            raise ScenarioError(f"fault[{i}].value: only for kind 'speed_bias'")
        groups: tuple[tuple[int, ...], ...] = ()
        if kind == "link_partition":
            g = _check_list(t.p("groups"), t.raw("groups", hint="e.g. [[0, 1], [2, 3]]"), min_len=2,
                            what="a list of robot groups")
            seen: set[int] = set()
            gs = []
            for a, grp in enumerate(g):
                grp = _check_list(f"{t.p('groups')}[{a}]", grp, min_len=1, what="a list of robot ids")
                ids = []
                for b, r in enumerate(grp):
                    r = _check_int(f"{t.p('groups')}[{a}][{b}]", r, ge=0)
                    if r >= n or r in seen:
                        raise ScenarioError(f"{t.p('groups')}[{a}][{b}]: robot {r} is out of 0..{n - 1} or in two groups")
                    seen.add(r)
                    ids.append(r)
                gs.append(tuple(ids))
            groups = tuple(gs)
        elif t.has("groups"):
            raise ScenarioError(f"fault[{i}].groups: only for kind 'link_partition'")
        p_enter, p_exit = Fault.p_enter, Fault.p_exit
        if kind == "burst_loss":
            p_enter = t.float("p_enter", Fault.p_enter, gt=0.0, le=1.0)
            p_exit = t.float("p_exit", Fault.p_exit, gt=0.0, le=1.0)
        else:
            for k in ("p_enter", "p_exit"):
                if t.has(k):
                    raise ScenarioError(f"fault[{i}].{k}: only for kind 'burst_loss'")
        out.append(Fault(t_s, kind, robot, duration, value, groups, p_enter, p_exit))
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
