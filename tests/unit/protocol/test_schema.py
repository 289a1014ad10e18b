"""One declaration per parameter (protocol/schema.py): the scenario parser and the firmware's parameter
file take and refuse the same values, the reference table is generated from the declarations and current,
and the clock mode is one enum whose encodings are its plain string."""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
from pathlib import Path

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.node import AgentParams
from deploy.params import PAPER_SCENARIO, agent_params, apply_override, load_scenario_file
from protocol.scenario import (SECTIONS, AgentConfig, Fault, GainsConfig, LinkConfig, ScenarioError, Segment,
                               parse_scenario, scenario_reference)
from protocol.schema import ClockMode, declarations

ROOT = Path(__file__).resolve().parents[3]
PAPER = tomllib.loads(PAPER_SCENARIO.read_text())
PAPER["physics"]["rt_priority"] = 0      # no world-above-agents rule: it involves a field the firmware has not
PARAMS = json.loads(agent_params(parse_scenario(PAPER), 1, "schema", "lockstep").to_json())

# (scenario section, key) -> where the firmware's parameter file has the same field
SHARED = {(sec, k): (sec, k) for sec, cls in (("agent", AgentConfig), ("gains", GainsConfig), ("link", LinkConfig))
          for k in declarations(cls)}
SHARED |= {("sensor", "range_noise_m"): (None, "range_noise_m"), ("sensor", "speed_noise_m_s"): (None, "speed_noise_m_s")}
EDGES = [0, 0.0, -0.0, 1, 1.0, -1, 0.3, 5, 10, 25, 30.0, 49, 99, 100, 2**63, 5e-324, True, False, None, "", "1.0",
         "all", "ring:1", "ring:2", "ring:0", "ring:x", "kinetic", "euclidean", "auto", "paper", [1.0], {}]
values = st.one_of(st.sampled_from(EDGES), st.floats(), st.integers(-10, 200), st.text(max_size=8))


def _scenario_takes(sec: str, key: str, v):
    d = copy.deepcopy(PAPER)
    d.setdefault(sec, {})[key] = v
    try:
        sc = parse_scenario(d)
    except ScenarioError as exc:
        return None, str(exc)
    return getattr(getattr(sc, sec), key), None


def _firmware_takes(table: str | None, key: str, v):
    d = copy.deepcopy(PARAMS)
    (d[table] if table else d)[key] = v
    try:
        p = AgentParams.from_json(json.dumps(d))
    except ValueError as exc:
        return None, str(exc)
    return getattr(getattr(p, table) if table else p, key), None


@given(field=st.sampled_from(sorted(SHARED)), v=values)
def test_firmware_and_scenario_parser_take_and_refuse_the_same_values(field, v):
    took, why = _scenario_takes(*field, v)
    fw_took, fw_why = _firmware_takes(*SHARED[field], v)
    assert (why is None) == (fw_why is None), (field, v, why, fw_why)
    if why is None:
        assert took == fw_took and type(took) is type(fw_took), (field, v, took, fw_took)
    else:
        name = f"{field[0]}.{field[1]}" if SHARED[field][0] else field[1]
        assert name in why and name in fw_why, (why, fw_why)      # both name the field


@pytest.mark.parametrize("table, key, value, words", [
    ("gains", "k1", 0, "gains.k1: must be a number > 0, got 0.0"),
    ("link", "burst_p_exit", 5, "link.burst_p_exit: must be a number in (0, 1], got 5.0"),
    ("agent", "control_hz", 30.0, "agent.control_hz: must divide physics.tick_hz"),
])
def test_the_issue_s_disagreements_are_refused_by_both(table, key, value, words):
    assert words in _scenario_takes(table, key, value)[1]
    assert _firmware_takes(table, key, value)[1] == "agent parameters: " + _scenario_takes(table, key, value)[1] \
        or words in _firmware_takes(table, key, value)[1]


def test_committed_scenario_reference_is_the_generated_one():
    committed = (ROOT / "docs" / "scenario-reference.md").read_text(encoding="utf-8")
    assert committed == scenario_reference(), "run: python -m protocol.scenario docs/scenario-reference.md"


@pytest.mark.parametrize("cls", list(SECTIONS.values()) + [Segment, Fault, AgentParams], ids=lambda c: c.__name__)
def test_every_parameter_is_declared_with_a_line_of_doc(cls):
    decls = declarations(cls)
    assert list(decls) == [f.name for f in dataclasses.fields(cls)]
    undocumented = [d.name for d in decls.values() if not d.doc and not dataclasses.is_dataclass(d.hint)]
    assert not undocumented, undocumented


def test_reference_lists_every_scenario_field_once():
    text = scenario_reference()
    for sec, cls in SECTIONS.items():
        for k in declarations(cls):
            assert text.count(f"| `{sec}.{k}` |") == 1, (sec, k)


def test_set_override_names_an_undeclared_key_and_its_section():
    with pytest.raises(ScenarioError, match=r"gains.k9: unknown key \(allowed: k1, k2"):
        apply_override({}, "gains.k9=1")
    with pytest.raises(ScenarioError, match="plan: not a table --set can change"):
        apply_override({}, "plan.dc_m=1")
    d: dict = {}
    apply_override(d, "link.topology=ring:2")
    apply_override(d, "gains.k1=3")
    assert d == {"link": {"topology": "ring:2"}, "gains": {"k1": 3}}


def test_set_value_is_checked_by_the_same_declaration():
    with pytest.raises(ScenarioError, match=r"^gains.k1: must be a number > 0, got 0.0$"):
        load_scenario_file(PAPER_SCENARIO, ["gains.k1=0"])


def test_clock_is_one_enum_whose_encodings_are_its_string():
    sc = load_scenario_file(PAPER_SCENARIO, ["run.clock=realtime"])
    assert sc.run.clock is ClockMode.REALTIME and sc.run.clock == "realtime" and f"{sc.run.clock}" == "realtime"
    assert json.dumps(dataclasses.asdict(sc.run)) == json.dumps(dataclasses.asdict(sc.run) | {"clock": "realtime"})
    assert msgpack.packb(sc.run.clock) == msgpack.packb("realtime")
    p = agent_params(sc, 0, "r", sc.run.clock)
    assert AgentParams.from_json(p.to_json()).clock is ClockMode.REALTIME
    for bad in (b"lockstep", 1, None):
        with pytest.raises(ScenarioError, match="run.clock: .* is not one of 'lockstep', 'realtime'"):
            load_scenario_file(PAPER_SCENARIO, [f"run.clock={json.dumps(bad) if bad is not None else '[]'}"]) \
                if not isinstance(bad, bytes) else parse_scenario(PAPER | {"run": {"clock": bad}})


def test_non_finite_numbers_are_refused_by_both():
    for v in (math.inf, -math.inf, math.nan):
        assert _scenario_takes("gains", "k2", v)[1] and _firmware_takes("gains", "k2", v)[1]


@pytest.mark.parametrize("assignment", ["agent.control_hz=5e-324", "sensor.scan_hz=5e-324", "physics.step_s=5e-324",
                                        "physics.tick_hz=5e-324"])
def test_a_subnormal_rate_or_step_is_refused_in_one_line_not_an_overflow(assignment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario_file(PAPER_SCENARIO, [assignment])
    assert "\n" not in str(exc.value) and "integer" in str(exc.value)
