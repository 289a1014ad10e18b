"""Scenario parsing: the paper file, defaults, round trip, and one test per error path that checks
the one-line message names the field."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.scenario import (
    ScenarioError,
    Segment,
    load_scenario,
    parse_scenario,
    scenario_to_dict,
    shape_variable_kinds,
)

PAPER = Path(__file__).resolve().parents[3] / "deploy" / "scenarios" / "paper.toml"
PI3 = math.pi / 3


def minimal():
    return {
        "robots": {"positions_m": [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]],
                   "velocities_m_s": [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]},
        "plan": [{"t_start_s": 0.0, "s": [1.0, 1.0, PI3], "dc_m": 1.3}],
    }


def test_paper_scenario_matches_tables_i_and_ii():
    sc = load_scenario(PAPER)
    assert sc.n_robots == 3
    assert sc.robots.positions_m == ((-14.0, 1.0), (-14.0, -1.0), (-13.0, 0.0))
    assert sc.robots.velocities_m_s == ((1.0, 0.0),) * 3
    assert (sc.obstacle.kind, sc.obstacle.center_m, sc.obstacle.semi_axes_m, sc.obstacle.rotation_rad) == \
        ("ellipse", (0.0, 0.0), (10.0, 5.0), 0.0)
    assert [seg.t_start_s for seg in sc.plan] == [0.0, 8.0, 14.0, 20.0, 26.0]
    assert [seg.dc_m for seg in sc.plan] == [1.3, 1.28, 2.3, 1.8, 0.9]
    assert sc.plan[3].s == (1.0, 2.0, math.pi / 5) and sc.plan[1].s == (0.6, 1.2, PI3)
    assert (sc.run.seed, sc.run.clock, sc.run.direction, sc.duration_s) == (7, "lockstep", "ccw", 30.0)
    assert sc.link.delay_s == sc.link.jitter_s == sc.link.loss == 0.0
    assert sc.robots.sensor_heading_rad is None


def test_defaults_are_those_of_design_md():
    sc = parse_scenario(minimal())
    assert (sc.run.seed, sc.run.clock, sc.run.direction, sc.run.duration_s) == (7, "lockstep", "ccw", None)
    assert sc.obstacle.segments == 2000 and sc.robots.radius_m == 0.1 and sc.robots.sensor_spin_rad_s == (0.0,) * 3
    assert (sc.sensor.rays, sc.sensor.scan_hz, sc.sensor.max_range_m, sc.sensor.min_range_m) == (360, 50.0, 30.0, 0.1)
    assert (sc.physics.step_s, sc.physics.tick_hz, sc.physics.command_timeout_s) == (0.002, 50.0, 0.2)
    assert (sc.agent.control_hz, sc.agent.telemetry_hz, sc.agent.scan_timeout_s) == (50.0, 10.0, 0.2)
    assert (sc.gains.k1, sc.gains.k2, sc.gains.k3, sc.gains.k_w, sc.gains.k_s, sc.gains.k_pair) == (2, 8, 6, 10, 3, 1)


def test_derived_rates_and_steps():
    sc = load_scenario(PAPER)
    assert sc.steps_per_tick == 10 and sc.ticks_per_scan == 1 and sc.ticks_per(sc.agent.telemetry_hz) == 5
    assert sc.n_ticks == 1500
    assert sc.link_model().seed == 7 and sc.link_model().is_ideal


def test_duration_defaults_to_last_segment_start_plus_4_s():
    d = minimal()
    d["plan"].append({"t_start_s": 5.0, "s": [1.0, 1.0, PI3], "dc_m": 2.0})
    assert parse_scenario(d).duration_s == 9.0
    d["run"] = {"duration_s": 12.5}
    assert parse_scenario(d).duration_s == 12.5


def test_segment_at_holds_each_segment_until_the_next():
    sc = load_scenario(PAPER)
    assert sc.segment_at(0.0).dc_m == 1.3 and sc.segment_at(7.999).dc_m == 1.3
    assert sc.segment_at(8.0).dc_m == 1.28 and sc.segment_at(29.9).dc_m == 0.9 and sc.segment_at(100).dc_m == 0.9
    assert sc.segment_at(-1.0) == sc.plan[0] and isinstance(sc.segment_at(3), Segment)
    assert sc.segment_index_at(20.0) == 3


def test_sensor_headings_are_seeded_uniform_or_as_given():
    sc = load_scenario(PAPER)
    h = sc.sensor_headings()
    assert h.shape == (3,) and np.all((0 <= h) & (h < 2 * math.pi))
    assert np.array_equal(h, np.random.default_rng(7).uniform(0, 2 * math.pi, 3))
    assert np.array_equal(h, sc.sensor_headings())
    assert not np.array_equal(h, sc.sensor_headings(np.random.default_rng(8)))
    d = minimal()
    d["robots"]["sensor_heading_rad"] = [0.3, 1.2, -2.0]
    assert parse_scenario(d).sensor_headings().tolist() == [0.3, 1.2, -2.0]


def test_scenario_to_dict_round_trips_through_parse():
    for sc in (load_scenario(PAPER), parse_scenario(minimal())):
        assert parse_scenario(scenario_to_dict(sc)) == sc
    d = minimal()
    d["obstacle"] = {"kind": "polygon", "points_m": [[0, 0], [4, 0], [4, 3], [0, 3]]}
    d["robots"]["sensor_spin_rad_s"] = [0.1, 0.0, -0.1]
    d["robots"]["sensor_heading_rad"] = [0.0, 1.0, 2.0]
    sc = parse_scenario(d)
    out = scenario_to_dict(sc)
    assert "semi_axes_m" not in out["obstacle"] and parse_scenario(out) == sc
    assert sc.obstacle.points_m == ((0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (0.0, 3.0))


def test_scalar_sensor_spin_is_expanded_per_robot():
    d = minimal()
    d["robots"]["sensor_spin_rad_s"] = 0.5
    assert parse_scenario(d).robots.sensor_spin_rad_s == (0.5, 0.5, 0.5)


def test_integers_are_accepted_where_floats_are_expected():
    d = minimal()
    d["sensor"] = {"scan_hz": 25, "max_range_m": 20}
    sc = parse_scenario(d)
    assert sc.sensor.scan_hz == 25.0 and type(sc.sensor.scan_hz) is float and sc.ticks_per_scan == 2


def test_curve_obstacle_and_five_robots_with_fan_shape_variables():
    assert shape_variable_kinds(5) == ("distance", "distance", "angle", "distance", "angle", "distance", "angle")
    d = minimal()
    d["obstacle"] = {"kind": "curve", "points_m": [[0, 0], [5, -1], [6, 4], [1, 5]], "segments": 500}
    d["robots"]["positions_m"] = [[-9, 0], [-9, 1], [-9, 2], [-8, 0], [-8, 1]]
    d["robots"]["velocities_m_s"] = [[0, 0]] * 5
    d["plan"][0]["s"] = [1.0, 1.0, 0.5, 1.0, 0.5, 1.0, 0.5]
    sc = parse_scenario(d)
    assert sc.n_robots == 5 and sc.obstacle.kind == "curve" and len(sc.shape_kinds) == 7


def setp(d, path, value):
    """Set d[a][b]... ; value DELETE removes the key."""
    *head, last = path
    for k in head:
        d = d.setdefault(k, {}) if isinstance(k, str) else d[k]
    if value is DELETE:
        del d[last]
    else:
        d[last] = value


DELETE = object()

ERRORS = [
    # (path, value, substrings the one-line message must contain)
    (("run", "seed"), 1.5, ["run.seed", "integer"]),
    (("run", "seed"), 2**70, ["run.seed", "64-bit"]),
    (("run", "clock"), "fast", ["run.clock", "'fast' is not one of 'lockstep', 'realtime'"]),
    (("run", "direction"), "left", ["run.direction", "'ccw', 'cw'"]),
    (("run", "duration_s"), -1.0, ["run.duration_s", "> 0"]),
    (("run", "plan_tolerance_pct"), 0.0, ["run.plan_tolerance_pct", "in (0, 100]"]),
    (("run", "plan_tolerance_pct"), "2%", ["run.plan_tolerance_pct", "a number"]),
    (("run", "sede"), 1, ["run.sede: unknown key", "seed"]),
    (("obstacle", "kind"), "circle", ["obstacle.kind: 'circle' is not one of 'ellipse', 'curve', 'polygon'"]),
    (("obstacle", "segments"), 4, ["obstacle.segments", "integer >= 16", "got 4"]),
    (("obstacle", "points_m"), [[0, 0], [1, 0], [0, 1]], ["obstacle.points_m", "only for kind"]),
    (("obstacle", "center_m"), [1.0], ["obstacle.center_m", "[x, y]"]),
    (("obstacle", "semi_axes_m"), [10.0, 0.0], ["obstacle.semi_axes_m[1]", "> 0"]),
    (("obstacle", "semi_axes_m"), [10.0], ["obstacle.semi_axes_m", "2 entries"]),
    (("obstacle", "rotation_rad"), "0", ["obstacle.rotation_rad", "number"]),
    (("obstacle", "rotation_rad"), math.nan, ["obstacle.rotation_rad", "number"]),
    (("obstacle", "radius"), 3.0, ["obstacle.radius: unknown key"]),
    (("robots", "radius_m"), 0.0, ["robots.radius_m", "> 0"]),
    (("robots", "positions_m"), DELETE, ["robots.positions_m: required"]),
    (("robots", "velocities_m_s"), DELETE, ["robots.velocities_m_s: required"]),
    (("robots", "positions_m"), [[0, 0], [1, 1]], ["robots.positions_m", "N >= 3"]),
    (("robots", "positions_m"), [[0, 0], [1, 1], [2]], ["robots.positions_m[2]", "[x, y]"]),
    (("robots", "positions_m"), [[0, 0], [1, 1], [0.05, 0]], ["robots.positions_m", "robots 0 and 2 overlap"]),
    (("robots", "positions_m"), "here", ["robots.positions_m", "list"]),
    (("robots", "velocities_m_s"), [[1, 0], [1, 0]], ["robots.velocities_m_s", "3 entries"]),
    (("robots", "velocities_m_s"), [[1, 0], [1, 0], [1, True]], ["robots.velocities_m_s[2][1]", "number"]),
    (("robots", "sensor_heading_rad"), [0.0, 1.0], ["robots.sensor_heading_rad", "3 entries"]),
    (("robots", "sensor_heading_rad"), 0.3, ["robots.sensor_heading_rad", "list"]),
    (("robots", "sensor_spin_rad_s"), [0.0, 1.0], ["robots.sensor_spin_rad_s", "3 entries"]),
    (("robots", "sensor_spin_rad_s"), "spin", ["robots.sensor_spin_rad_s", "number"]),
    (("robots", "position_m"), [], ["robots.position_m: unknown key"]),
    (("sensor", "rays"), 3.5, ["sensor.rays: must be an integer >= 8, got 3.5"]),
    (("sensor", "rays"), 4, ["sensor.rays: must be an integer >= 8, got 4"]),
    (("sensor", "scan_hz"), 40.0, ["sensor.scan_hz", "physics.tick_hz", "got 40"]),
    (("sensor", "scan_hz"), 100.0, ["sensor.scan_hz", "physics.tick_hz", "got 100"]),
    (("sensor", "scan_hz"), -5.0, ["sensor.scan_hz", "> 0"]),
    (("sensor", "scan_hz"), True, ["sensor.scan_hz", "number"]),
    (("sensor", "max_range_m"), 0.0, ["sensor.max_range_m", "> 0"]),
    (("sensor", "max_range_m"), math.inf, ["sensor.max_range_m", "number"]),
    (("sensor", "min_range_m"), -0.1, ["sensor.min_range_m", ">= 0"]),
    (("sensor", "min_range_m"), 40.0, ["sensor.min_range_m", "< sensor.max_range_m"]),
    (("sensor", "range_noise_m"), -1.0, ["sensor.range_noise_m", ">= 0"]),
    (("sensor", "speed_noise_m_s"), -1.0, ["sensor.speed_noise_m_s", ">= 0"]),
    (("physics", "step_s"), 0.0, ["physics.step_s", "> 0"]),
    (("physics", "step_s"), 0.003, ["physics.step_s", "integer multiple", "got 0.003"]),
    (("physics", "step_s"), 0.05, ["physics.step_s", "integer multiple"]),
    (("physics", "tick_hz"), 0.0, ["physics.tick_hz", "> 0"]),
    (("physics", "command_timeout_s"), 0.0, ["physics.command_timeout_s", "> 0"]),
    (("agent", "control_hz"), 30.0, ["agent.control_hz", "physics.tick_hz"]),
    (("agent", "estimator_hz"), 0.0, ["agent.estimator_hz", "> 0"]),
    (("agent", "peer_hz"), 75.0, ["agent.peer_hz", "physics.tick_hz"]),
    (("agent", "telemetry_hz"), 3.0, ["agent.telemetry_hz", "physics.tick_hz"]),
    (("agent", "peer_timeout_s"), 0.0, ["agent.peer_timeout_s", "> 0"]),
    (("agent", "scan_timeout_s"), -1.0, ["agent.scan_timeout_s", "> 0"]),
    (("gains", "k1"), 0.0, ["gains.k1", "> 0"]),
    (("gains", "k3"), -1.0, ["gains.k3", "> 0"]),
    (("gains", "k_pair"), -1.0, ["gains.k_pair", ">= 0"]),
    (("gains", "k4"), 1.0, ["gains.k4: unknown key"]),
    (("link", "loss"), 1.0, ["link.loss", "in [0, 1)", "got 1.0"]),
    (("link", "loss"), -0.1, ["link.loss", "in [0, 1)"]),
    (("link", "delay_s"), -0.1, ["link.delay_s", ">= 0"]),
    (("link", "jitter_s"), -0.1, ["link.jitter_s", ">= 0"]),
    (("plan",), DELETE, ["plan: required"]),
    (("plan",), [], ["plan: must be a non-empty array"]),
    (("plan", 0), 3, ["plan[0]: must be a table"]),
    (("plan", 0, "t_start_s"), 1.0, ["plan[0].t_start_s", "start at 0"]),
    (("plan", 0, "t_start_s"), DELETE, ["plan[0].t_start_s: required"]),
    (("plan", 0, "s"), [1.0, 1.0], ["plan[0].s", "2N-3 = 3 entries for N = 3", "got 2"]),
    (("plan", 0, "s"), [0.0, 1.0, PI3], ["plan[0].s[0]: must be a shape distance > 0 m, got 0.0"]),
    (("plan", 0, "s"), [1.0, 1.0, 7.0], ["plan[0].s[2]: must be a shape angle in (0, 2π) rad, got 7.0"]),
    (("plan", 0, "s"), [1.0, 1.0, 0.0], ["plan[0].s[2]", "shape angle"]),
    (("plan", 0, "dc_m"), 0.0, ["plan[0].dc_m", "> 0"]),
    (("plan", 0, "dc_m"), DELETE, ["plan[0].dc_m: required"]),
    (("plan", 0, "dc"), 1.0, ["plan[0].dc: unknown key"]),
    (("robot",), {}, ["robot: unknown section", "robots"]),
    (("sensor",), [1, 2], ["sensor: must be a table"]),
]


def _id(case):
    path, value, _ = case
    return ".".join(map(str, path)) + "=" + ("DELETE" if value is DELETE else repr(value)[:24])


@pytest.mark.parametrize("path, value, words", ERRORS, ids=[_id(c) for c in ERRORS])
def test_invalid_field_raises_one_line_error_naming_it(path, value, words):
    d = minimal()
    d["run"] = {}
    setp(d, path, copy.deepcopy(value) if value is not DELETE else DELETE)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    msg = str(exc.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_a_duration_shorter_than_the_plan_is_allowed_and_reaches_only_the_segments_it_runs_into():
    d = minimal()
    d["plan"].append({"t_start_s": 8.0, "s": [1.0, 1.0, PI3], "dc_m": 1.5})
    d["run"] = {"duration_s": 8.0}
    sc = parse_scenario(d)
    assert sc.duration_s == 8.0 and len(sc.plan) == 2 and sc.reached_segments == 1
    assert sc.run.plan_tolerance_pct == 2.0
    d["run"] = {"duration_s": 8.5, "plan_tolerance_pct": 5}
    sc = parse_scenario(d)
    assert sc.reached_segments == 2 and sc.run.plan_tolerance_pct == 5.0


def test_unsorted_plan_raises_naming_the_segment():
    d = minimal()
    d["plan"] += [{"t_start_s": 8.0, "s": [1.0, 1.0, PI3], "dc_m": 1.5},
                  {"t_start_s": 8.0, "s": [1.0, 1.0, PI3], "dc_m": 1.5}]
    with pytest.raises(ScenarioError, match=r"plan\[2\].t_start_s: segments must be sorted"):
        parse_scenario(d)


def test_curve_without_points_and_ellipse_keys_on_polygon_raise():
    d = minimal()
    d["obstacle"] = {"kind": "curve"}
    with pytest.raises(ScenarioError, match=r"obstacle.points_m: required"):
        parse_scenario(d)
    d["obstacle"] = {"kind": "polygon", "points_m": [[0, 0], [1, 0]]}
    with pytest.raises(ScenarioError, match=r"obstacle.points_m: must have at least 3"):
        parse_scenario(d)
    d["obstacle"] = {"kind": "polygon", "points_m": [[0, 0], [1, 0], [0, 1]], "semi_axes_m": [1, 1]}
    with pytest.raises(ScenarioError, match=r"obstacle.semi_axes_m: only for kind 'ellipse'"):
        parse_scenario(d)


def test_too_many_robots_for_int8_labels_raises():
    d = minimal()
    d["robots"]["positions_m"] = [[float(i), 0.0] for i in range(129)]
    d["robots"]["velocities_m_s"] = [[0.0, 0.0]] * 129
    with pytest.raises(ScenarioError, match=r"robots.positions_m: at most 128"):
        parse_scenario(d)


def test_non_mapping_scenario_raises():
    with pytest.raises(ScenarioError, match="scenario"):
        parse_scenario([1, 2])


def test_toml_syntax_error_and_missing_file_raise_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nseed = = 7\n")
    with pytest.raises(ScenarioError, match="invalid TOML") as exc:
        load_scenario(bad)
    assert "\n" not in str(exc.value) and "bad.toml" in str(exc.value)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")


def test_typo_in_toml_file_names_the_key(tmp_path):
    f = tmp_path / "typo.toml"
    f.write_text(PAPER.read_text().replace("scan_hz = 50.0", "scan_hertz = 50.0"))
    with pytest.raises(ScenarioError, match=r"sensor.scan_hertz: unknown key"):
        load_scenario(f)


def test_scenario_is_frozen():
    sc = load_scenario(PAPER)
    with pytest.raises(AttributeError):
        sc.run.seed = 3


def test_a_plan_with_z_not_below_dc_is_rejected_by_the_schema_itself():
    """Theorem 4.1 needs Z(s⁰) < d⁰: checked in parse_scenario, so every entry point gets it."""
    d = minimal()
    d["plan"][0]["s"] = [2.0, 2.0, PI3]       # Z = 2
    d["plan"][0]["dc_m"] = 1.9
    with pytest.raises(ScenarioError, match=r"plan\[0\].dc_m: must exceed the formation size Z\(s\) = 2.000 m"):
        parse_scenario(d)


def test_the_schema_formation_size_is_the_shape_theory_size():
    from agent.shape import size
    from protocol.scenario import formation_size
    rng = np.random.default_rng(0)
    for n in (3, 4, 6, 10):
        for _ in range(20):
            s = rng.uniform(0.3, 3.0, 2 * n - 3)
            s[2::2] = rng.uniform(0.1, 6.2, n - 2)
            assert formation_size(s) == pytest.approx(size(s), rel=1e-12)


def test_retired_differentiator_keys_of_older_files_are_accepted_and_ignored():
    d = minimal()
    d["agent"] = {"diff_window": 25, "diff_order": 1, "control_hz": 50.0}
    assert parse_scenario(d).agent.control_hz == 50.0
    d["agent"]["diff_windw"] = 5
    with pytest.raises(ScenarioError, match="agent.diff_windw: unknown key"):
        parse_scenario(d)
