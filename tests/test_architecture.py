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


# -- the house's layout: no import circle, no hidden import, the reference out of the firmware -------------

PACKAGES = ("agent", "world", "protocol", "deploy")


def _modules() -> dict[str, Path]:
    """Every module of the packages by dotted name (a package by its ``__init__``)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _import_edges(name: str, path: Path, modules) -> dict[str, int]:
    """The project modules that ``name`` imports, anywhere in its source (functions too), each with the
    line of its first import."""
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[:len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        for t in targets:
            while t and t not in modules:   # ``import deploy.run.engine`` names the module, not its packages
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):   # a package's own __init__ is no circle
                out.setdefault(t, node.lineno)
    return out


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_among_the_modules():
    """Imports inside functions count: a circle that a function-level import hides is still one."""
    modules = _modules()
    graph = {name: _import_edges(name, path, modules) for name, path in modules.items()}
    cycles = _cycles(graph)
    detail = [[f"{a} -> {b} (line {graph[a][b]})" for a in c for b in c if b in graph[a]] for c in cycles]
    assert not cycles, detail


def test_the_cycle_finder_finds_a_hidden_circle():
    assert _cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 9}, "d": {"a": 1}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b": 1}, "b": {}}) == []


# deploy's concerns and what each may import: the folders are the architecture
DEPLOY_LAYERS = {
    "deploy.record": {"deploy", "deploy.params", "deploy.record"},
    "deploy.analysis": {"deploy", "deploy.params", "deploy.record", "deploy.analysis"},
    "deploy.run": {"deploy", "deploy.params", "deploy.record", "deploy.analysis", "deploy.run"},
    "deploy.bench": {"deploy", "deploy.params", "deploy.record", "deploy.analysis", "deploy.run", "deploy.bench"},
}


def test_deploy_concerns_import_only_the_ones_below_them():
    modules = _modules()
    bad = []
    for name, path in modules.items():
        layer = next((lay for lay in DEPLOY_LAYERS if name == lay or name.startswith(lay + ".")), None)
        if layer is None:
            continue
        for target, line in _import_edges(name, path, modules).items():
            if target.startswith("deploy"):
                concern = ".".join(target.split(".")[:2])
                if concern not in DEPLOY_LAYERS[layer] and target not in DEPLOY_LAYERS[layer]:
                    bad.append(f"{path.relative_to(ROOT)}:{line}: {name} imports {target}")
    assert not bad, bad


def _function_level_imports(path: Path):
    """(line, text, reason given) of every import inside a function. The reason is a comment on the
    import's line or on the line above the block of imports it stands in."""
    lines = path.read_text().splitlines()
    out = []
    for fn in ast.walk(ast.parse("\n".join(lines), str(path))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in fn.body if False else ast.walk(fn):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or getattr(node, "_seen", False):
                continue
            node._seen = True
            k = node.lineno - 1
            reason = "#" in lines[k]
            j = k - 1
            while not reason and j >= 0:
                s = lines[j].strip()
                if s.startswith("#"):
                    reason = True
                elif s.startswith(("import ", "from ")):
                    reason = "#" in s
                    j -= 1
                    continue
                break
            out.append((node.lineno, lines[k].strip(), reason))
    return out


def test_every_function_level_import_says_why():
    """An import inside a function hides a dependency (and once hid deploy's import circle): each one
    says why it is not at the top (an optional or heavy dependency, a process's start-up, ...)."""
    bad = [f"{path.relative_to(ROOT)}:{line}: {text}" for path in _modules().values()
           for line, text, reason in _function_level_imports(path) if not reason]
    assert not bad, f"{len(bad)} function-level imports without a reason: {bad}"


def test_the_reference_stays_out_of_the_shipped_packages():
    """tests/reference/ (the paper's Algorithms 1-2, the numpy twins of the kernels) is for tests only."""
    bad = []
    for path in _modules().values():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno}" for n in names
                    if n.split(".")[0] in ("reference", "tests")]
    assert not bad, bad


def test_the_firmware_process_loads_nothing_from_the_reference():
    """A fresh interpreter that imports the firmware process's module and runs its core's perception on a
    scan has no module of tests/reference/ loaded (while tests/ is on its path: nothing keeps it out
    but the imports)."""
    import subprocess
    import sys
    code = (
        "import sys, numpy as np\n"
        "import agent.node\n"
        "from agent.core import AgentCore, CoreConfig\n"
        "from agent.control import Gains\n"
        "cfg = CoreConfig(robot_id=0, n_robots=3, radius_m=0.1, direction=1, tick_s=0.02, actuation_phase=0.5,\n"
        "                 gains=Gains(), plan=((0.0, (1.0, 1.0, 1.0), 1.3),))\n"
        "core = AgentCore(cfg)\n"
        "r = np.full(360, 3.0); lab = np.full(360, -2)\n"
        "core.perceive(0, 0, r, lab, 0.0, 2 * np.pi / 360, 1.0)\n"
        "core.estimate(0)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('reference', 'tests'))\n"
        "assert 'reference' not in sys.modules and not bad, bad\n"
        "import reference.estimator\n"   # the check itself can see it: the path is right
        "print('ok')\n")
    env = {**__import__("os").environ, "PYTHONPATH": f"{ROOT / 'tests'}:{ROOT}"}
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


MAX_FUNCTION_LINES = 60
LONG_REASON = "stays one function"


def _long_functions(tree: ast.AST, limit: int = MAX_FUNCTION_LINES) -> list[tuple[int, str, int]]:
    """(line, name, length) of each function or method longer than ``limit`` lines (``def`` to its last
    line, decorators left out) whose docstring does not say why it ``stays one function``."""
    return [(node.lineno, node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > limit
            and LONG_REASON not in " ".join((ast.get_docstring(node) or "").split())]


def test_no_function_is_long_without_saying_why():
    """Small shells: a function over 60 lines is split into parts with one job each, or its docstring says
    why it ``stays one function`` (a compiled kernel, whose parts would cost calls in the hot loop)."""
    bad = [f"{path.relative_to(ROOT)}:{line} {name} ({length} lines)" for path in _modules().values()
           for line, name, length in _long_functions(ast.parse(path.read_text(), str(path)))]
    assert not bad, f"{len(bad)} functions over {MAX_FUNCTION_LINES} lines without a reason: {bad}"


def test_the_length_check_finds_a_long_function_and_takes_a_reason():
    body = "\n".join(f"    x{i} = {i}" for i in range(61))
    assert [n for _, n, _ in _long_functions(ast.parse(f"def f():\n{body}\n"))] == ["f"]
    assert _long_functions(ast.parse(f'def f():\n    """It stays one\n    function: a kernel."""\n{body}\n')) == []
    assert _long_functions(ast.parse(f"def f():\n{body}\n"), limit=62) == []
