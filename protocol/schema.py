"""Parameters declared once (PX4's ``params_*.yaml``): type, default, bounds, unit and one line of doc.

A parameter is a field of a frozen dataclass whose annotation carries its declaration::

    k1: Annotated[float, real("1/s", "the law's velocity gain (eq. 17)", gt=0.0)] = 2.0

The type and the default are the dataclass's; bounds, unit and doc are a ``pydantic.Field`` (pydantic
validates stdlib dataclasses as they are, so ``dataclasses.asdict`` and equality stay plain). From these
declarations come the scenario parser's checks (``protocol.scenario``), the firmware's parameter-file
check (``agent.node.AgentParams``), the ``--set`` override's key check and the scenario reference
table (``docs/scenario-reference.md``). Errors are one line naming the field, written here from the
declaration (``gains.k1: must be a number > 0, got 0.0``), not pydantic's own text.

``ClockMode`` is the run's clock mode, declared once; a ``StrEnum``, so it compares, formats, and encodes
(JSON, msgpack) as its plain string value.
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import math
import types
import typing
from typing import Annotated, Any, Literal, Mapping

from pydantic import BeforeValidator, Field, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

__all__ = ["ClockMode", "ClockModeField", "real", "integer", "doc", "check", "declarations", "Decl", "message",
           "reference_table", "fmt", "range_text", "key_text"]


class ClockMode(enum.StrEnum):
    """The run's clock: the world waits for every agent each tick (``lockstep``: a run is a pure function
    of scenario + seed), or ticks on the wall clock (``realtime``)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


def _plain_str(v: Any) -> Any:
    if not isinstance(v, str):
        raise ValueError("not a string")       # reported as "is not one of" (``message``)
    return v


ClockModeField = Annotated[ClockMode, BeforeValidator(_plain_str)]
"""A :class:`ClockMode` field: only its string values are taken (not bytes, not numbers)."""


def real(unit: str, text: str, **bounds) -> FieldInfo:
    """A finite number (an integer is taken as a float; a bool is not) with bounds ``ge gt le lt``."""
    return Field(strict=True, allow_inf_nan=False, description=text, json_schema_extra={"unit": unit}, **bounds)


def integer(unit: str, text: str, **bounds) -> FieldInfo:
    """An integer (not a bool, not a float) with bounds ``ge gt le lt``."""
    return Field(strict=True, description=text, json_schema_extra={"unit": unit}, **bounds)


def doc(text: str, unit: str = "", **kw) -> FieldInfo:
    """Unit and doc only: a choice (``Literal``, enum), a flag, a string or a structured field."""
    return Field(description=text, json_schema_extra={"unit": unit}, **kw)


@dataclasses.dataclass(frozen=True)
class Decl:
    """One declared parameter, as read back from its annotation."""

    name: str
    hint: Any                  # the annotation, extras kept
    default: Any               # dataclasses.MISSING when required
    unit: str
    doc: str
    bounds: dict[str, Any]     # of ge, gt, le, lt

    @property
    def choices(self) -> tuple | None:
        return _choices(self.hint)


def _strip(hint: Any) -> tuple[Any, list]:
    """(bare type, metadata) of an annotation."""
    meta: list = []
    while typing.get_origin(hint) is Annotated:
        args = typing.get_args(hint)
        hint, meta = args[0], meta + list(args[1:])
    return hint, meta


def _bounds(meta: list) -> dict[str, Any]:
    out = {}
    for m in meta:
        for src in ([m] + list(getattr(m, "metadata", []))):
            for k in ("ge", "gt", "le", "lt", "min_length"):
                if getattr(src, k, None) is not None:
                    out[k] = getattr(src, k)
    return out


def _choices(hint: Any) -> tuple | None:
    bare, _ = _strip(hint)
    if typing.get_origin(bare) is Literal:
        return typing.get_args(bare)
    if isinstance(bare, type) and issubclass(bare, enum.Enum):
        return tuple(m.value for m in bare)
    return None


@functools.cache
def declarations(cls: type) -> dict[str, Decl]:
    """The declared parameters of a section dataclass, in declaration order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        _, meta = _strip(hint)
        unit, text = "", ""
        for m in meta:                      # the outermost declaration's unit and doc win (aliases refined)
            if isinstance(m, FieldInfo):
                unit = str((m.json_schema_extra or {}).get("unit", "")) or unit
                text = m.description or text
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
        out[f.name] = Decl(f.name, hint, default, unit, text, _bounds(meta))
    return out


@functools.cache
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


# --------------------------------------------------------------------------------------------
# One-line errors, written from the declaration


def fmt(v: Any) -> str:
    """repr of an offending value, kept short so that the error stays one readable line."""
    r = " ".join(repr(v).split())
    return r if len(r) <= 60 else r[:57] + "..."


def range_text(ge=None, gt=None, le=None, lt=None, **_) -> str:
    """``> 0``, ``>= 0``, ``in [0, 1)``, ... of the bounds."""
    if (ge is not None or gt is not None) and (le is not None or lt is not None):
        lo = f"[{ge:g}" if ge is not None else f"({gt:g}"
        hi = f"{le:g}]" if le is not None else f"{lt:g})"
        return f"in {lo}, {hi}"
    for k, op in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
        if locals()[k] is not None:
            return f"{op} {locals()[k]:g}"
    return ""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _leaf(hint: Any, rest: tuple) -> tuple[Any, dict]:
    """The annotation (and its bounds) of the element at index path ``rest`` inside ``hint``."""
    bare, meta = _strip(hint)
    bounds = _bounds(meta)
    for i in rest:
        args = [a for a in typing.get_args(bare) if a is not type(None)]
        if typing.get_origin(bare) in (typing.Union, types.UnionType) and args:
            bare, meta = _strip(args[0])
            args = typing.get_args(bare)
        if typing.get_origin(bare) is not tuple or not isinstance(i, int):
            break
        sub = args[0] if len(args) == 2 and args[1] is Ellipsis else (args[i] if i < len(args) else None)
        if sub is None:
            break
        bare, meta = _strip(sub)
        bounds = _bounds(meta)
    return bare, bounds


def _describe(bare: Any, bounds: dict) -> str:
    args = [a for a in typing.get_args(bare) if a is not type(None)]
    if typing.get_origin(bare) in (typing.Union, types.UnionType) and len(args) == 1:
        bare = _strip(args[0])[0]
    rng = range_text(**bounds)
    if bare is float:
        return "a number" + (f" {rng}" if rng else "")
    if bare is int:
        return "an integer" + (f" {rng}" if rng else "")
    if bare is bool:
        return "true or false"
    if bare is str:
        return "a non-empty string" if bounds.get("min_length") else "a string"
    if typing.get_origin(bare) is tuple:
        args = typing.get_args(bare)
        if len(args) == 2 and args[1] is Ellipsis:
            return "a list"
        return f"a list of {len(args)} entries"
    if dataclasses.is_dataclass(bare):
        return "a table"
    return f"a {getattr(bare, '__name__', bare)}"


def message(path: str, cls: type, err: dict) -> str:
    """One line naming the field for pydantic's first error ``err`` in section ``path`` of ``cls``."""
    loc = err["loc"]
    decls = declarations(cls)
    name = loc[0] if loc else None
    where = path + "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in loc)
    v = err.get("input")
    if err["type"] == "missing" and len(loc) == 1:
        return f"{where}: required"
    if name not in decls:
        return f"{where}: unknown key (allowed: {', '.join(decls)})"
    if len(loc) > 1 and isinstance(loc[1], str):           # inside a nested table: its own declarations
        sub = _strip(decls[name].hint)[0]
        if dataclasses.is_dataclass(sub):
            return message(f"{path}.{name}", sub, dict(err, loc=loc[1:]))
    choices = _choices(decls[name].hint) if len(loc) == 1 else None
    if choices is not None:
        return f"{where}: {fmt(v)} is not one of {', '.join(map(repr, choices))}"
    if err["type"] == "value_error":
        return f"{where}: {err['ctx']['error']}"
    bare, bounds = _leaf(decls[name].hint, loc[1:])
    ctx = err.get("ctx") or {}
    if err["type"] == "too_short":
        return f"{where}: must have at least {ctx.get('min_length')} entries, got {ctx.get('actual_length')}"
    if err["type"] == "too_long":
        return f"{where}: must have at most {ctx.get('max_length')} entries, got {ctx.get('actual_length')}"
    if err["type"] == "missing":
        return f"{where}: required (the list is too short)"
    shown = float(v) if _is_number(v) and bare is float and math.isfinite(v) else v
    return f"{where}: must be {_describe(bare, bounds)}, got {fmt(shown)}"


def check(cls: type, path: str, data: Any, error: type[Exception] = ValueError, retired: tuple[str, ...] = ()):
    """``data`` (a mapping, as from TOML or JSON) as a ``cls``, validated against its declarations.
    Unknown keys are errors (typo protection), except ``retired`` ones (dropped). Raises ``error`` with
    one line naming the first bad field."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise error(f"{path}: must be a table, got {fmt(data)}")
    decls = declarations(cls)
    for k in data:
        if k not in decls and k not in retired:
            raise error(f"{path}.{key_text(k)}: unknown key (allowed: {', '.join(decls)})")
    try:
        return _adapter(cls).validate_python({k: v for k, v in data.items() if k in decls})
    except ValidationError as exc:
        raise error(message(path, cls, exc.errors()[0])) from None


def key_text(k: Any) -> str:
    """A key as it may appear in a one-line error: plain if it is a plain name, else its repr (cut)."""
    k = str(k)
    return k if k.isidentifier() else repr(k[:40])


# --------------------------------------------------------------------------------------------
# The reference table


def _type_text(hint: Any) -> str:
    bare, _ = _strip(hint)
    ch = _choices(hint)
    if ch is not None:
        return " \\| ".join(f"`{c!r}`" if isinstance(c, str) else f"`{c}`" for c in ch)
    origin = typing.get_origin(bare)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) if a is not type(None) else "absent" for a in typing.get_args(bare))
    if origin is tuple:
        args = typing.get_args(bare)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_text(args[0])}"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    return getattr(bare, "__name__", str(bare))


def _default_text(v: Any) -> str:
    if v is dataclasses.MISSING:
        return "required"
    if v is None:
        return "absent"
    if isinstance(v, enum.Enum):
        v = v.value
    if isinstance(v, tuple):
        v = list(v)
    if isinstance(v, bool):
        return "`true`" if v else "`false`"
    return f"`{v!r}`" if isinstance(v, str) else f"`{v}`"


def reference_table(section: str, cls: type) -> list[str]:
    """Markdown rows (with header) of one section's declared parameters."""
    rows = ["| key | type | default | range | unit | meaning |", "|---|---|---|---|---|---|"]
    for d in declarations(cls).values():
        bounds = {k: v for k, v in d.bounds.items() if k != "min_length"}
        rows.append(f"| `{section}.{d.name}` | {_type_text(d.hint)} | {_default_text(d.default)} | "
                    f"{range_text(**bounds) or '–'} | {d.unit or '–'} | {d.doc} |")
    return rows
