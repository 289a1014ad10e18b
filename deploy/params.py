"""Scenario files in, firmware parameters out: shared by the command line, the launcher and the studies
(kept apart from ``deploy.cli`` so that the launcher does not import the command line)."""
from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

from protocol.link import LinkModel
from protocol.scenario import (LINK_FAULTS, RETIRED_AGENT_KEYS, SECTIONS, Scenario, ScenarioError, parse_fault_flag,
                               parse_scenario)
from protocol.schema import declarations

BUNDLED_DIR = Path(__file__).resolve().parent / "scenarios"
PAPER_SCENARIO = BUNDLED_DIR / "paper.toml"


def bundled_scenarios() -> dict[str, Path]:
    """The scenarios shipped in ``deploy/scenarios``, by name (``paper``, ``hexagon6``, ...)."""
    return {p.stem: p for p in sorted(BUNDLED_DIR.glob("*.toml"))}


def resolve_scenario(value: str | Path) -> Path:
    """A scenario argument as a file: an existing path, else a bundled scenario's name (``paper``), else
    the value as given (reading it then fails with the bundled names listed)."""
    p = Path(value)
    if p.exists() or p.suffix in (".toml", ".json") or len(p.parts) > 1:
        return p
    return bundled_scenarios().get(str(value), p)


def describe_scenario(path: Path) -> str:
    """A scenario file's one-line description: its first comment line (each bundled file starts with one)."""
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("#").strip()
        if line.strip():
            break
    return ""


ERROR_PREFIX = "shoreline: error: "


def error_line(message: str) -> str:
    """One line of error in the house form, ``shoreline: error: [COMMAND: ]what``, whatever prefix the
    message came with (``shoreline run: ...`` from a subcommand's parser, ``shoreline: ...``, none)."""
    msg = (str(message).splitlines() or [""])[0]
    if msg.startswith(ERROR_PREFIX):
        return msg
    m = re.match(r"shoreline(?: ([a-z]+))?: (?:error: )?(.*)", msg)
    if m:
        return f"{ERROR_PREFIX}{m.group(1) + ': ' if m.group(1) else ''}{m.group(2)}"
    return ERROR_PREFIX + msg


def apply_override(data: dict, assignment: str) -> None:
    """``section.key=value`` (a TOML value, or a bare word as a string) into the raw scenario table. The key
    must be declared (``protocol.scenario.SECTIONS``); the value is checked with the scenario."""
    if "=" not in assignment:
        raise ScenarioError(f"--set {assignment!r}: expected section.key=value")
    path, raw = assignment.split("=", 1)
    parts = path.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ScenarioError(f"--set {assignment!r}: the key must be section.key, e.g. link.delay_s")
    if parts[0] not in SECTIONS:
        raise ScenarioError(f"--set {assignment!r}: {parts[0]}: not a table --set can change "
                            f"(one of {', '.join(SECTIONS)})")
    decls = declarations(SECTIONS[parts[0]])
    if parts[1] not in decls and not (parts[0] == "agent" and parts[1] in RETIRED_AGENT_KEYS):
        raise ScenarioError(f"--set {assignment!r}: {parts[0]}.{parts[1]}: unknown key (allowed: {', '.join(decls)})")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word: a string such as realtime
    data.setdefault(parts[0], {})
    if not isinstance(data[parts[0]], dict):
        raise ScenarioError(f"--set {assignment!r}: {parts[0]} is not a table")
    data[parts[0]][parts[1]] = value


def load_scenario_file(path: Path, overrides: list[str] = (), faults: list[str] = ()) -> Scenario:
    """Read a TOML (or the launcher's JSON) scenario, apply ``--set`` overrides, add ``--fault`` entries
    (``KIND:ROBOT:T_S[:DURATION_S[:VALUE]]``), validate. ``path`` may be a bundled scenario's name."""
    path = resolve_scenario(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        names = "" if len(path.parts) > 1 or path.suffix else f"; bundled: {', '.join(bundled_scenarios())}"
        raise ScenarioError(f"{path}: cannot read scenario ({exc.strerror}{names})") from None
    try:
        data = json.loads(text) if Path(path).suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ScenarioError(f"{path}: not valid {'JSON' if Path(path).suffix == '.json' else 'TOML'}: {exc}") from None
    for o in overrides:
        apply_override(data, o)
    if faults:
        extra = [parse_fault_flag(f) for f in faults]
        if data.get("fault") is not None and not isinstance(data["fault"], list):
            raise ScenarioError("fault: must be an array of tables ([[fault]])")
        data["fault"] = list(data.get("fault") or []) + extra
    return parse_scenario(data)


def agent_params(sc: Scenario, robot_id: int, run_id: str, clock: str):
    """The firmware's parameters: formation-level only — no lab-frame position, heading or obstacle."""
    # the firmware's module loads in the processes that write or read its parameters, not in the world's
    from agent.node import AgentParams
    if not 0 <= robot_id < sc.n_robots:
        raise ScenarioError(f"--id: must be in 0..{sc.n_robots - 1}, got {robot_id}")
    g, a = sc.gains, sc.agent
    return AgentParams(
        run_id=run_id, robot_id=robot_id, n_robots=sc.n_robots, radius_m=sc.robots.radius_m,
        direction=1 if sc.run.direction == "ccw" else -1, clock=clock, tick_hz=sc.physics.tick_hz,
        sensor_hz=sc.sensor.scan_hz, agent=a, gains=g, link=sc.link,
        plan=tuple((seg.t_start_s, tuple(seg.s), seg.dc_m) for seg in sc.plan),
        link_seed=LinkModel.derive_seed(sc.run.seed),
        link_faults=tuple((f.kind, f.t_s, f.duration_s, f.robot, f.groups, f.p_enter, f.p_exit)
                          for f in sc.faults if f.kind in LINK_FAULTS)
        + ((("burst_loss", 0.0, sc.duration_s + 1.0, -1, (), sc.link.burst_p_enter, sc.link.burst_p_exit),)
           if sc.link.burst_p_enter > 0 else ()),
        range_noise_m=sc.sensor.range_noise_m, speed_noise_m_s=sc.sensor.speed_noise_m_s)
