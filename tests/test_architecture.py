"""The architecture's rules, checked on the source: who imports whom, and that no agent can see ground truth."""
from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
import zenoh

from protocol.keys import Keys

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> dict[str, set[str]]:
    out = {}
    for path in sorted((ROOT / package).glob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
        out[path.name] = names
    return out


@pytest.mark.parametrize("package,forbidden", [("protocol", {"agent", "world", "deploy"}),
                                               ("world", {"agent", "deploy"}),
                                               ("agent", {"world", "deploy"})])
def test_package_never_imports_the_forbidden_ones(package, forbidden):
    bad = {f: sorted(names & forbidden) for f, names in _imports(package).items() if names & forbidden}
    assert not bad, f"{package} imports {bad}"


def test_agent_source_never_names_ground_truth():
    for path in (ROOT / "agent").glob("*.py"):
        src = path.read_text()
        assert "GroundTruth" not in src and ".truth" not in src and "_lab" not in src.replace("_label", ""), path


def test_agent_parameters_hold_nothing_lab_frame():
    from agent.node import AgentParams
    names = {f.name for f in dataclasses.fields(AgentParams)}
    for word in ("position", "velocit", "heading", "obstacle", "semi_axes", "center", "lab", "points"):
        assert not any(word in n for n in names), (word, names)


class _RecordingBus:
    """Stands in for protocol.bus.Bus: records what the firmware declares, opens no session."""

    def __init__(self):
        self.subscribed: list[str] = []
        self.liveliness_keys: list[str] = []
        self.src = "agent/test"

    def subscribe(self, key, expect, handler, allow=None, remote_only=False):
        self.subscribed.append(key)

    def receiver(self, key, expect, handler, allow=None):
        return lambda key_expr, raw: None

    def liveliness(self, key):
        from protocol.bus import Liveliness
        self.liveliness_keys.append(key)
        return Liveliness()

    def publisher(self, key):
        class _P:
            def put(self, msg):
                return 0
        return _P()

    def token(self, key):
        return None

    def rejected_total(self):
        return 0


def test_firmware_subscribes_only_to_its_sensors_peers_and_run_control():
    """If an agent could hear ground truth (or another robot's sensors), this fails."""
    from agent.control import Gains
    from agent.node import AgentParams, Firmware
    keys = Keys("arch")
    from protocol.scenario import AgentConfig, LinkConfig
    p = AgentParams(run_id="arch", robot_id=1, n_robots=3, radius_m=0.1, direction=1, clock="lockstep", tick_hz=50,
                    sensor_hz=50, agent=AgentConfig(), gains=Gains(), link=LinkConfig(),
                    plan=((0.0, (1.0, 1.0, 1.0), 1.3),))
    bus = _RecordingBus()
    Firmware(p, bus)
    allowed = set(keys.agent_subscriptions(1))
    assert bus.subscribed and set(bus.subscribed) <= allowed
    truth = zenoh.KeyExpr(keys.truth)
    for key in bus.subscribed + bus.liveliness_keys:
        assert not zenoh.KeyExpr(key).intersects(truth), key
        for other in (0, 2):
            assert not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(keys.scan(other))), key


def test_the_law_takes_the_scenario_schema_gains_declared_once():
    from agent.control import Gains
    from protocol.scenario import GainsConfig
    assert Gains is GainsConfig and dataclasses.asdict(Gains())["k2"] == 8.0


def test_agent_parameter_file_round_trips_and_names_a_bad_field():
    from deploy.cli import PAPER_SCENARIO, agent_params, load_scenario_file
    from agent.node import AgentParams
    p = agent_params(load_scenario_file(PAPER_SCENARIO), 2, "arch", "lockstep")
    text = p.to_json()
    assert AgentParams.from_json(text) == p
    for word in ("position", "velocit", "heading", "semi_axes", "center_m", '"seed"'):
        assert word not in text, word
    with pytest.raises(ValueError, match="unknown field 'positions_m'"):
        AgentParams.from_json(text[:-2] + ', "positions_m": [[0, 0]]}')
    with pytest.raises(ValueError, match="missing field 'gains'"):
        import json
        d = json.loads(text)
        del d["gains"]
        AgentParams.from_json(json.dumps(d))


def test_the_firmware_never_gets_the_run_seed_that_draws_the_lab_frame_headings():
    """Sensor headings left out of a scenario are drawn from run.seed: an agent holding it could
    recompute its own lab heading. It gets the link model's derived seed instead."""
    import json
    from deploy.cli import PAPER_SCENARIO, agent_params, load_scenario_file
    from protocol.link import LinkModel
    for seed in (7, 8, 123456789):
        sc = load_scenario_file(PAPER_SCENARIO, [f"run.seed={seed}"])
        d = json.loads(agent_params(sc, 0, "arch", "lockstep").to_json())
        values = [v for v in d.values() if isinstance(v, int) and not isinstance(v, bool)]
        assert seed not in values or seed in (d["robot_id"], d["n_robots"]), d
        assert d["link_seed"] == LinkModel.derive_seed(seed) != seed


def test_the_firmware_uses_only_what_the_hal_declares():
    """A real robot's drivers implement agent.hal.RobotHAL: every hal call in the firmware is declared."""
    import ast
    import inspect
    from agent import node
    from agent.hal import EmulatorHAL, RobotHAL
    declared = {n for n in vars(RobotHAL) if not n.startswith("_")}
    used = {n.attr for n in ast.walk(ast.parse(inspect.getsource(node)))
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute) and n.value.attr == "hal"}
    assert used and used <= declared, used - declared
    assert declared <= {n for n in dir(EmulatorHAL) if not n.startswith("_")}


@pytest.mark.parametrize("package", ["agent", "world", "protocol"])
def test_clock_modes_are_compared_as_the_enum_never_as_bare_strings(package):
    """``protocol.schema.ClockMode`` is the one declaration of the clock modes: a comparison with the
    literal "lockstep" or "realtime" would be a second one."""
    bad = []
    for path in sorted((ROOT / package).glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Compare):
                for side in [node.left, *node.comparators]:
                    if isinstance(side, ast.Constant) and side.value in ("lockstep", "realtime"):
                        bad.append(f"{path.name}:{node.lineno}")
    assert not bad, bad
