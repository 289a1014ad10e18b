"""Message schemas: one frozen dataclass per message that crosses a process boundary.

Every message class carries ``TYPE`` (its name on the wire, in the envelope built by
:mod:`protocol.codec`) and ``VERSION``. Rules for changing a message:

* adding an optional field (with a default) keeps the version; old decoders ignore it;
* changing a unit, a frame or the meaning of a field means a new field name (never reuse a name);
* removing or retyping a field bumps ``VERSION``; decoders reject versions newer than theirs.

Conventions (see docs/design/processes.md): distances in metres, angles in radians, wire time in integer
microseconds (``t_us``, the publisher's clock: simulated time in lockstep, wall time in realtime),
``tick`` = the world's integer exchange tick. Robots are numbered 0..N-1.

Each class converts itself to a msgpack-ready *body* (``to_body``) and back (``from_body``).
``from_body`` raises ``ValueError`` naming the field on a missing or ill-typed field and ignores
fields it does not know (forward compatibility). Each field is declared once, in its class: its
annotation names its check (``int``, ``float``, ``bool``, ``str``, ``tuple[float, ...]``, ...) and
``_at_least``/``_one_of``/``_holding`` the check's bound; ``Message.__post_init__`` runs the checks,
cheaply, and normalises numeric types (numpy scalars -> Python ``int``/``float``) so that every message
can be packed as is. Arrays, maps and relations between fields are checked by the class's
``_check_more`` (the fields it names in ``CHECKED_BY_CLASS``).

Arrays held by messages are read-only numpy arrays (a read-only view of the caller's array when no
conversion was needed: copy the source first if you will keep mutating it).
"""

from __future__ import annotations

import math

from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar, Mapping

import numpy as np

from .schema import ClockMode

__all__ = [
    "Message",
    "Scan",
    "Speed",
    "ForceCommand",
    "PeerObservation",
    "Telemetry",
    "Clock",
    "GroundTruth",
    "RunControl",
    "MESSAGE_TYPES",
    "LABEL_NONE",
    "LABEL_BOUNDARY",
    "CLOCK_MODES",
    "RUN_COMMANDS",
]

LABEL_NONE = -1
"""Scan label of a ray with no return (its range is ``inf``)."""
LABEL_BOUNDARY = -2
"""Scan label of a ray that hit the obstacle boundary."""
CLOCK_MODES = tuple(ClockMode)   # the values of protocol.schema.ClockMode
RUN_COMMANDS = ("start", "stop")

_F32 = np.dtype("<f4")
_I8 = np.dtype("i1")


# --------------------------------------------------------------------------------------------
# Cheap field checks. They return the normalised value or raise ValueError naming the field.


def _int(cls_name: str, name: str, value: Any, minimum: int | None = None) -> int:
    if type(value) is int and (minimum is None or value >= minimum):    # (the decoder's ints: fast path)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{cls_name}.{name}: must be an int, got {type(value).__name__}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{cls_name}.{name}: must be >= {minimum}, got {value}")
    return value


def _float(cls_name: str, name: str, value: Any, _: None = None) -> float:
    if type(value) is float:
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{cls_name}.{name}: must be a float, got {type(value).__name__}")
    return float(value)


def _bool(cls_name: str, name: str, value: Any, _: None = None) -> bool:
    if type(value) is bool:
        return value
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{cls_name}.{name}: must be a bool, got {type(value).__name__}")
    return bool(value)


def _str(cls_name: str, name: str, value: Any, allowed: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{cls_name}.{name}: must be a str, got {type(value).__name__}")
    if allowed is not None and value not in allowed:
        raise ValueError(f"{cls_name}.{name}: {value!r} is not one of {', '.join(map(repr, allowed))}")
    return value


def _optional_float(cls_name: str, name: str, value: Any, _: None = None) -> float | None:
    return None if value is None else _float(cls_name, name, value)


def _readonly(a: np.ndarray) -> np.ndarray:
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


_PLAIN_FLOAT = frozenset((float,))
_SEQUENCES = (list, tuple)


def _not_a_list(value: Any) -> bool:
    """Not a list-like field value (a str, bytes or map, or no length). Lists and tuples, what the
    decoder and the firmware pass, skip the abstract-class check (its cost was most of a decode)."""
    if type(value) in _SEQUENCES:
        return False
    return isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__")


def _float_list(cls_name: str, name: str, value: Any, size: int | None = None) -> tuple[float, ...]:
    if _not_a_list(value):
        raise ValueError(f"{cls_name}.{name}: must be a list of floats, got {type(value).__name__}")
    out = tuple(value)
    if not set(map(type, out)) <= _PLAIN_FLOAT:      # (the decoder's floats: no element to convert or check)
        out = tuple(_float(cls_name, f"{name}[]", v) for v in out)
    if size is not None and len(out) != size:
        raise ValueError(f"{cls_name}.{name}: must hold {size} floats, got {len(out)}")
    return out


def _get(cls_name: str, body: Mapping[str, Any], name: str) -> Any:
    try:
        return body[name]
    except KeyError:
        raise ValueError(f"{cls_name}.{name}: missing") from None


def _bytes(cls_name: str, name: str, value: Any) -> bytes:
    if not isinstance(value, (bytes, bytearray, memoryview)):
        raise ValueError(f"{cls_name}.{name}: must be bytes, got {type(value).__name__}")
    return value


_FIELD_SPECS: dict[type, tuple] = {}   # message class -> ((field name, required, default), ...)

# --------------------------------------------------------------------------------------------
# Field declarations. A field's annotation names its check, and its ``field`` metadata the check's
# argument: each scalar or float-list field is declared once, in its class, and checked from there.

_CHECK_OF_TYPE = {   # annotation (a string: ``from __future__ import annotations``) -> (check, its default bound)
    "int": (_int, None),
    "float": (_float, None),
    "float | None": (_optional_float, None),
    "bool": (_bool, None),
    "str": (_str, None),
    "tuple[float, ...]": (_float_list, None),
    "tuple[float, float]": (_float_list, 2),
}


def _at_least(minimum: int, **kw: Any) -> Any:
    """An int field with a lower bound (``robot_id`` >= 0, tick markers >= -1 or -2)."""
    return field(metadata={"arg": minimum}, **kw)


def _one_of(allowed: tuple[str, ...]) -> Any:
    """A str field with a fixed set of values."""
    return field(metadata={"arg": allowed})


def _holding(size: int) -> Any:
    """A float-list field of a fixed length."""
    return field(metadata={"arg": size})


_CHECKS: dict[type, tuple] = {}   # message class -> ((field name, check, argument), ...)


def _declared_checks(cls: type) -> tuple:
    """The checks of ``cls``'s declared fields, in field order. A field whose annotation has no check
    (arrays, maps, envelopes) must be named in the class's ``CHECKED_BY_CLASS``, whose ``_check_more``
    then checks it: a new field cannot go unchecked by accident."""
    checks = []
    for f in fields(cls):
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        check, default = _CHECK_OF_TYPE.get(kind, (None, None))
        if check is None:
            if f.name not in cls.CHECKED_BY_CLASS:
                raise TypeError(f"{cls.__name__}.{f.name}: annotation {kind!r} has no check; "
                                "name it in CHECKED_BY_CLASS and check it in _check_more")
            continue
        checks.append((f.name, check, f.metadata.get("arg", default)))
    _CHECKS[cls] = tuple(checks)
    return _CHECKS[cls]


class Message:
    """Mixin shared by all message dataclasses: body conversion driven by the field list.

    Subclasses override ``to_body``/``from_body`` only for fields that need a wire encoding
    other than the plain value (arrays, tuples, int-keyed maps).
    """

    __slots__ = ()
    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1
    CHECKED_BY_CLASS: ClassVar[tuple[str, ...]] = ()   # fields that ``_check_more`` checks

    def __post_init__(self) -> None:
        """Check and normalise every declared field (numpy scalars -> ``int``/``float``, lists ->
        tuples), in field order, then the class's own checks; raise ValueError naming the field."""
        cls = type(self)
        checks = _CHECKS.get(cls)
        if checks is None:
            checks = _declared_checks(cls)
        n = cls.__name__
        s = object.__setattr__
        for name, check, arg in checks:
            s(self, name, check(n, name, getattr(self, name), arg))
        self._check_more(n)

    def _check_more(self, n: str) -> None:
        """Checks beyond the declared fields' own: arrays, maps, and relations between fields."""

    def to_body(self) -> dict[str, Any]:
        """Return the msgpack-ready body map (field name -> plain value)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_body(cls, body: Mapping[str, Any], version: int = 1):
        """Build the message from a decoded body; unknown keys are ignored.

        ``version`` is the sender's schema version (<= ``VERSION``); version 1 is the only one so
        far, so it is accepted as long as the fields are present.
        """
        n = cls.__name__
        spec = _FIELD_SPECS.get(cls)
        if spec is None:     # (once per class: ``fields`` is slow on every decode)
            spec = _FIELD_SPECS[cls] = tuple((f.name, f.default is MISSING, f.default)
                                             for f in fields(cls))  # type: ignore[arg-type]
        values = {}
        for name, required, default in spec:
            if name in body or required:
                values[name] = _get(n, body, name)
            else:
                values[name] = default   # an optional field a sender from before it was added leaves out
        return cls(**values)


def _array_eq(a: Any, b: Any) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b) and all(
            isinstance(v, float) for v in a + b):
        return bool(np.array_equal(np.array(a), np.array(b), equal_nan=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b, equal_nan=True)) if np.shape(a) == np.shape(b) else False
    return a == b


def _fields_eq(self: Any, other: Any) -> bool:
    if other.__class__ is not self.__class__:
        return NotImplemented
    return all(_array_eq(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))


# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, slots=True)
class Scan(Message):
    """One 360° range scan of robot ``robot_id``, in that robot's body (sensor) frame.

    Ray ``m`` has bearing ``angle_min_rad + m * angle_increment_rad`` from the body x-axis
    (counter-clockwise). ``ranges_m[m]`` is the distance in metres from the robot centre to the
    first hit, ``inf`` if nothing is within ``max_range_m``. ``labels[m]`` says what was hit:
    ``-1`` nothing (range ``inf``), ``-2`` the obstacle boundary, ``k >= 0`` robot ``k``.

    Wire encoding: ``ranges_m`` as little-endian float32 bytes (so ranges are float32 in Python
    too: a float64 input is rounded once, here, and then round-trips exactly), ``labels`` as int8
    bytes (robot ids are therefore limited to 0..127).
    ``tick`` is the world tick at which the scan was taken, ``t_us`` its sample time.

    Version 2 adds the speedometer reading of the same tick: ``speed_m_s`` (m/s; NaN: the driver
    reported no reading) and ``applied_cmd_tick`` (as in :class:`Speed`). A scan that carries them *is*
    that tick's :class:`Speed` (with ``scan_tick = tick``): the world sends one message per robot on a
    tick with a scan, not two (``speed_m_s`` None: no speed inside, a version-1 sender).
    
    Version 3 makes ``labels`` optional: ``None`` is a real scanner's scan, ranges only (the default,
    ``[sensor] labels = false``; the firmware finds the robots in the ranges itself). On the wire a
    scan without labels has no ``labels`` field; version-1 and -2 recordings always carry them and still
    decode as before.
    """

    TYPE: ClassVar[str] = "scan"
    VERSION: ClassVar[int] = 3

    CHECKED_BY_CLASS: ClassVar[tuple[str, ...]] = ("ranges_m", "labels")

    robot_id: int = _at_least(0)
    tick: int
    t_us: int
    angle_min_rad: float
    angle_increment_rad: float
    max_range_m: float
    ranges_m: np.ndarray
    labels: np.ndarray | None
    speed_m_s: float | None = None
    applied_cmd_tick: int = _at_least(-2, default=-2)

    def _check_more(self, n: str) -> None:
        s = object.__setattr__
        try:
            r = np.asarray(self.ranges_m, dtype=_F32)
        except (TypeError, ValueError):
            raise ValueError(f"{n}.ranges_m: must be a float array") from None
        if r.ndim != 1 or r.size == 0:
            raise ValueError(f"{n}.ranges_m: must be a non-empty 1-D array, got shape {r.shape}")
        lab = self.labels
        if lab is None:
            s(self, "ranges_m", _readonly(r))
            return
        if not isinstance(lab, np.ndarray) or lab.dtype != _I8:
            try:
                lab_any = np.asarray(lab)
            except (TypeError, ValueError):
                raise ValueError(f"{n}.labels: must be an int array") from None
            if lab_any.dtype.kind not in "iu":
                raise ValueError(f"{n}.labels: must be an int array, got dtype {lab_any.dtype}")
            if lab_any.size and (lab_any.min() < LABEL_BOUNDARY or lab_any.max() > 127):
                raise ValueError(f"{n}.labels: values must be in [-2, 127]")
            lab = lab_any.astype(_I8)
        if lab.shape != r.shape:
            raise ValueError(f"{n}.labels: shape {lab.shape} does not match ranges_m {r.shape}")
        s(self, "ranges_m", _readonly(r))
        s(self, "labels", _readonly(lab))

    __eq__ = _fields_eq

    @property
    def n_rays(self) -> int:
        """Number of rays M."""
        return int(self.ranges_m.shape[0])

    def bearings_rad(self) -> np.ndarray:
        """Bearing of every ray in the body frame, float64 array (M,)."""
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.n_rays)

    def to_body(self) -> dict[str, Any]:
        body = {
            "robot_id": self.robot_id,
            "tick": self.tick,
            "t_us": self.t_us,
            "angle_min_rad": self.angle_min_rad,
            "angle_increment_rad": self.angle_increment_rad,
            "max_range_m": self.max_range_m,
            "ranges_m": self.ranges_m.tobytes(),
            "speed_m_s": self.speed_m_s,
            "applied_cmd_tick": self.applied_cmd_tick,
        }
        if self.labels is not None:
            body["labels"] = self.labels.tobytes()
        return body

    @classmethod
    def from_body(cls, body: Mapping[str, Any], version: int = 1) -> "Scan":
        n = "Scan"
        rb = _bytes(n, "ranges_m", _get(n, body, "ranges_m"))
        # version ≤ 2: labels always there; version 3: absent = ranges only
        lb = _bytes(n, "labels", _get(n, body, "labels")) if version < 3 or "labels" in body else None
        if len(rb) % 4:
            raise ValueError(f"{n}.ranges_m: byte length {len(rb)} is not a multiple of 4")
        return cls(
            robot_id=_get(n, body, "robot_id"),
            tick=_get(n, body, "tick"),
            t_us=_get(n, body, "t_us"),
            angle_min_rad=_get(n, body, "angle_min_rad"),
            angle_increment_rad=_get(n, body, "angle_increment_rad"),
            max_range_m=_get(n, body, "max_range_m"),
            ranges_m=np.frombuffer(rb, dtype=_F32),
            labels=None if lb is None else np.frombuffer(lb, dtype=_I8),
            speed_m_s=body.get("speed_m_s"),                 # (a version-1 sender leaves both out)
            applied_cmd_tick=body.get("applied_cmd_tick", -2),
        )

    def speed(self) -> "Speed | None":
        """The speed reading this scan carries, as the :class:`Speed` of its tick (None: none inside)."""
        if self.speed_m_s is None:
            return None
        return Speed(self.robot_id, self.tick, self.t_us, self.speed_m_s, self.tick, self.applied_cmd_tick)


@dataclass(frozen=True, slots=True)
class Speed(Message):
    """Speed of robot ``robot_id`` (what an odometer gives: the magnitude of the velocity, m/s).

    Published by the world on every tick whose reading no scan carries (a tick without a scan, or a
    robot whose scan dropped out; see :class:`Scan` version 2), so that ``scan_tick`` — the tick of the newest scan published for this robot at or before ``tick``
    (-1 if none yet) — lets the agent pair a speed with the scan it belongs to.

    ``applied_cmd_tick``: the motor driver's acknowledgement: the tick of the command it has held since
    the last actuation instant before this reading (-1: none, zero force; -2: not reported). In real
    time a command that missed its instant is applied one instant late, and the firmware must know.
    """

    TYPE: ClassVar[str] = "speed"
    VERSION: ClassVar[int] = 1

    robot_id: int = _at_least(0)
    tick: int
    t_us: int
    speed_m_s: float
    scan_tick: int = _at_least(-1)
    applied_cmd_tick: int = _at_least(-2, default=-2)


REALTIME_ACTUATION_PHASE = 0.9
"""Real-time clock: the world applies every robot's newest command at the same instant of each tick,
t_k + REALTIME_ACTUATION_PHASE / tick_hz (synchronous actuation). All robots' forces then switch
together, as under lockstep (where they switch at t_k), and the agents know when: the estimator's input
compensation depends on it. A command that misses the instant waits for the next tick's (counted)."""


@dataclass(frozen=True, slots=True)
class ForceCommand(Message):
    """Agent -> world: the force to apply to robot ``robot_id``, in newtons, in the robot's body
    (sensor) frame — the frame of its scans; the world rotates it into the lab frame.

    ``tick`` is the world tick this command answers (the tick of the speed/scan it was computed
    from); ``mode`` is the agent's supervisor mode when it computed the command (free text such as
    "follow", "failsafe"; the world logs it and may treat non-nominal modes specially).
    """

    TYPE: ClassVar[str] = "force_command"
    VERSION: ClassVar[int] = 1

    robot_id: int = _at_least(0)
    tick: int
    t_us: int
    force_body_n: tuple[float, float]
    mode: str

    def to_body(self) -> dict[str, Any]:
        return {
            "robot_id": self.robot_id,
            "tick": self.tick,
            "t_us": self.t_us,
            "force_body_n": list(self.force_body_n),
            "mode": self.mode,
        }


@dataclass(frozen=True, eq=False, slots=True)
class PeerObservation(Message):
    """Agent k -> every agent, each tick: what k measured, for the formation's shared filter
    (``agent.fusion``), and the force k applied. Frame-free: positions are in k's own estimate of
    the tangent frame of the boundary point closest to the COM (x_o along the direction of travel),
    which is defined by the boundary, not by k's sensor.

    * ``valid``: the frame measurement is present (k saw every robot and an unoccluded boundary).
    * ``occluded``: k's boundary fix was hidden (by a robot, a no-return ray or a depth jump).
    * ``positions_tangent_m``: 2N floats, robot j at [2j, 2j+1] (m); NaN for robots k did not see.
    * ``var_centre_m2``: N floats, variance of each fitted robot centre (m²).
    * ``var_normal_rad2``, ``var_distance_m2``: variance of k's boundary normal (rad²) and of the
      COM's distance to the boundary (m²), from the fit and the range noise.
    * ``curvature_tangent_1_m``: κ at r_o, signed w.r.t. y_o; ``var_curvature_1_m2`` its variance.
    * ``speed_m_s``: k's speedometer reading of this tick (NaN if none).
    * ``force_tick``, ``force_tangent_n``: the force k applied from tick ``force_tick`` on, in the
      tangent axes of its estimate of that tick (N); ``force_valid`` False when there is none.

    * ``relayed``: under a ``ring:K`` topology (:func:`protocol.link.relayed_origins`), the newest
      messages of robots that k relays, each its sender's envelope byte for byte (its own tag: a relay
      cannot alter what it forwards, only drop it); at most ``MAX_RELAYED`` of them. Empty under ``"all"``.

    Version 2 replaced version 1's Algorithm-1 candidate (d_min and angles to each recipient); version 3
    added ``relayed`` (a version-2 message has none).
    """

    TYPE: ClassVar[str] = "peer_observation"
    VERSION: ClassVar[int] = 3
    MAX_RELAYED: ClassVar[int] = 64

    CHECKED_BY_CLASS: ClassVar[tuple[str, ...]] = ("relayed",)

    robot_id: int = _at_least(0)
    tick: int
    t_us: int
    valid: bool
    occluded: bool
    positions_tangent_m: tuple[float, ...]
    var_centre_m2: tuple[float, ...]
    var_normal_rad2: float
    var_distance_m2: float
    curvature_tangent_1_m: float
    var_curvature_1_m2: float
    speed_m_s: float
    force_tick: int
    force_tangent_n: tuple[float, ...] = _holding(2)
    force_valid: bool
    relayed: tuple[bytes, ...] = ()

    def _check_more(self, n: str) -> None:
        if 2 * len(self.var_centre_m2) != len(self.positions_tangent_m):
            raise ValueError(f"{n}.positions_tangent_m: must hold 2 floats per var_centre_m2 entry, got "
                             f"{len(self.positions_tangent_m)} for {len(self.var_centre_m2)}")
        r = self.relayed
        if _not_a_list(r):
            raise ValueError(f"{n}.relayed: must be a list of envelopes (bytes), got {type(r).__name__}")
        if len(r) > self.MAX_RELAYED:
            raise ValueError(f"{n}.relayed: at most {self.MAX_RELAYED} envelopes, got {len(r)}")
        object.__setattr__(self, "relayed", tuple(bytes(_bytes(n, "relayed[]", e)) for e in r))

    __eq__ = _fields_eq

    @classmethod
    def from_body(cls, body: Mapping[str, Any], version: int = 3) -> "PeerObservation":
        if version < 2:
            raise ValueError(f"PeerObservation: version {version} (Algorithm-1 candidate) is no longer understood")
        return super(PeerObservation, cls).from_body(body, version)

    def to_body(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        for f in ("positions_tangent_m", "var_centre_m2", "force_tangent_n", "relayed"):
            d[f] = list(d[f])
        return d


def _check_telemetry_maps(n: str, estimates: Any, loops: Any, counters: Any):
    if not isinstance(estimates, Mapping):
        raise ValueError(f"{n}.estimates: must be a dict[str, float | list[float]]")
    # (plain str keys, floats and ints pass as they are; a field's name is formatted only for the check of
    # a value that needs one: formatting every name was most of a telemetry message's cost)
    est: dict[str, float | list[float]] = {}
    for k, v in estimates.items():
        if type(k) is not str:
            _str(n, "estimates key", k)
        if isinstance(v, (list, tuple, np.ndarray)):
            est[k] = [x if type(x) is float else _float(n, f"estimates[{k!r}][]", x) for x in v]
        else:
            est[k] = v if type(v) is float else _float(n, f"estimates[{k!r}]", v)
    if not isinstance(loops, Mapping):
        raise ValueError(f"{n}.loops: must be a dict[str, dict[str, int]]")
    lp: dict[str, dict[str, int]] = {}
    for k, v in loops.items():
        if type(k) is not str:
            _str(n, "loops key", k)
        if not isinstance(v, Mapping):
            raise ValueError(f"{n}.loops[{k!r}]: must be a dict[str, int]")
        lp[k] = {kk if type(kk) is str else _str(n, f"loops[{k!r}] key", kk):
                 vv if type(vv) is int else _int(n, f"loops[{k!r}][{kk!r}]", vv) for kk, vv in v.items()}
    if not isinstance(counters, Mapping):
        raise ValueError(f"{n}.counters: must be a dict[str, int]")
    ct = {k if type(k) is str else _str(n, "counters key", k): v if type(v) is int else _int(n, f"counters[{k!r}]", v)
          for k, v in counters.items()}
    return est, lp, ct


@dataclass(frozen=True, slots=True)
class Telemetry(Message):
    """Agent -> recorder: a snapshot of robot ``robot_id``'s state, for logs and plots only.

    * ``mode``: supervisor mode ("follow", "failsafe", ...).
    * ``estimates``: named estimates with units in the names (``"d_c_m"``, ``"phi_c_rad"``,
      ``"s"`` as a list, ...): float or list of floats.
    * ``loops``: per scheduled loop, its perf counters (e.g. ``{"control": {"runs": 500,
      "overruns": 0, "skipped": 0, "max_us": 812}}``).
    * ``counters``: other named event counts (decoder errors, link losses, timeouts, ...).
    """

    TYPE: ClassVar[str] = "telemetry"
    VERSION: ClassVar[int] = 1

    CHECKED_BY_CLASS: ClassVar[tuple[str, ...]] = ("estimates", "loops", "counters")

    robot_id: int = _at_least(0)
    tick: int
    t_us: int
    mode: str
    estimates: dict[str, float | list[float]]
    loops: dict[str, dict[str, int]]
    counters: dict[str, int]

    def _check_more(self, n: str) -> None:
        s = object.__setattr__
        est, lp, ct = _check_telemetry_maps(n, self.estimates, self.loops, self.counters)
        s(self, "estimates", est)
        s(self, "loops", lp)
        s(self, "counters", ct)


@dataclass(frozen=True, slots=True)
class Clock(Message):
    """World -> everyone: the world's tick and time.

    In ``"lockstep"`` mode ``t_us`` is simulated time (= tick / tick_hz) and the world advances
    only when every agent has answered the tick; in ``"realtime"`` mode ``t_us`` is the world's
    monotonic wall time and the world never waits.
    """

    TYPE: ClassVar[str] = "clock"
    VERSION: ClassVar[int] = 1

    tick: int
    t_us: int
    mode: str = _one_of(CLOCK_MODES)


@dataclass(frozen=True, eq=False, slots=True)
class GroundTruth(Message):
    """World -> recorder only (no agent subscribes): every robot's lab-frame state at ``tick``.

    ``positions_lab_m`` and ``velocities_lab_m_s`` are float64 arrays (N, 2), row i = robot i,
    lab frame. Wire encoding: nested lists of floats (exact for float64).

    ``sensor_headings_lab_rad`` (optional, added for the recorder's sensor frames): robot i's sensor
    x-axis angle from the lab x-axis at ``tick``, N floats; empty when the sender leaves it out.
    """

    TYPE: ClassVar[str] = "ground_truth"
    VERSION: ClassVar[int] = 1

    CHECKED_BY_CLASS: ClassVar[tuple[str, ...]] = ("positions_lab_m", "velocities_lab_m_s")

    tick: int
    t_us: int
    positions_lab_m: np.ndarray
    velocities_lab_m_s: np.ndarray
    sensor_headings_lab_rad: tuple[float, ...] = ()

    def _check_more(self, n: str) -> None:
        s = object.__setattr__
        arrs = []
        for name in ("positions_lab_m", "velocities_lab_m_s"):
            try:
                a = np.asarray(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{n}.{name}: must be a float array (N, 2)") from None
            if a.ndim != 2 or a.shape[1] != 2:
                raise ValueError(f"{n}.{name}: must have shape (N, 2), got {a.shape}")
            arrs.append(_readonly(a))
        if arrs[0].shape != arrs[1].shape:
            raise ValueError(f"{n}.velocities_lab_m_s: shape {arrs[1].shape} does not match positions_lab_m {arrs[0].shape}")
        s(self, "positions_lab_m", arrs[0])
        s(self, "velocities_lab_m_s", arrs[1])
        h = self.sensor_headings_lab_rad
        if h and len(h) != arrs[0].shape[0]:
            raise ValueError(f"{n}.sensor_headings_lab_rad: must hold one float per robot ({arrs[0].shape[0]}), got {len(h)}")

    __eq__ = _fields_eq

    def to_body(self) -> dict[str, Any]:
        return {
            "tick": self.tick,
            "t_us": self.t_us,
            "positions_lab_m": self.positions_lab_m.tolist(),
            "velocities_lab_m_s": self.velocities_lab_m_s.tolist(),
            "sensor_headings_lab_rad": list(self.sensor_headings_lab_rad),
        }

    @classmethod
    def from_body(cls, body: Mapping[str, Any], version: int = 1) -> "GroundTruth":
        n = "GroundTruth"
        p = _get(n, body, "positions_lab_m")
        v = _get(n, body, "velocities_lab_m_s")
        for name, x in (("positions_lab_m", p), ("velocities_lab_m_s", v)):
            if not isinstance(x, list) or not all(
                isinstance(row, list) and len(row) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in row)
                for row in x
            ):
                raise ValueError(f"{n}.{name}: must be a list of [x, y] floats")
        return cls(
            tick=_get(n, body, "tick"),
            t_us=_get(n, body, "t_us"),
            positions_lab_m=np.array(p, dtype=np.float64).reshape(-1, 2),
            velocities_lab_m_s=np.array(v, dtype=np.float64).reshape(-1, 2),
            sensor_headings_lab_rad=body.get("sensor_headings_lab_rad", ()),
        )


@dataclass(frozen=True, slots=True)
class RunControl(Message):
    """Launcher -> world and agents: ``"start"`` once every process is up (liveliness seen),
    ``"stop"`` to end the run (processes then close their sessions and exit).
    ``t_us`` is the launcher's wall time."""

    TYPE: ClassVar[str] = "run_control"
    VERSION: ClassVar[int] = 1

    command: str = _one_of(RUN_COMMANDS)
    t_us: int


FAULT_ACTIONS = ("kill", "pause", "start", "world_kill")


@dataclass(frozen=True, slots=True)
class FaultRequest(Message):
    """World -> launcher: carry out a scheduled process fault now (the world applies faults at sim
    time; the launcher owns the processes). ``action`` "kill" (SIGKILL of agent ``robot_id``),
    "pause" (SIGSTOP for ``duration_s`` of wall time, then SIGCONT), "start" (a fresh agent process
    for ``robot_id``: the second half of a restart), "world_kill" (SIGKILL of the world; ``robot_id``
    -1). ``tick``/``t_us``: the world tick it belongs to."""

    TYPE: ClassVar[str] = "fault_request"
    VERSION: ClassVar[int] = 1

    action: str = _one_of(FAULT_ACTIONS)
    robot_id: int = _at_least(-1)
    tick: int
    t_us: int
    duration_s: float

    def _check_more(self, n: str) -> None:
        d = self.duration_s
        if not (d >= 0.0 and math.isfinite(d)):
            raise ValueError(f"{n}.duration_s: must be a finite number >= 0, got {d!r}")


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.TYPE: c for c in (Scan, Speed, ForceCommand, PeerObservation, Telemetry, Clock, GroundTruth, RunControl,
                        FaultRequest)
}
"""Wire type name -> message class; the codec's registry."""
