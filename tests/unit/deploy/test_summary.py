"""Run summary, ground-truth oracle and figures (deploy/analysis/: summary.py, oracle.py, plots.py)."""
import json
import time
from pathlib import Path

import numpy as np
import pytest

from agent.shape import shape_from_positions, size
from deploy.analysis.oracle import (gains_from_scenario, lyapunov_series, obstacle_from_scenario, segment_indices,
                           truth_state)
from deploy.analysis.plots import write_figures
from deploy.analysis.summary import (SEGMENT_KEYS, TOP_KEYS, format_table, lyapunov_rise, read_truth_csv, settle_time,
                            summarize, summarize_arrays, write_summary, write_truth_csv)
from protocol.scenario import load_scenario, parse_scenario
from tests.closed_loop import Ellipse, run

PI = np.pi
REPO = Path(__file__).resolve().parents[3]
TABLE_I_R = [[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]]
TABLE_I_V = [[1.0, 0.0]] * 3
# the paper's first two segments, compressed so that the switch comes at 2 s of a 4 s run
SHORT_PLAN = [(0.0, [1.0, 1.0, PI / 3], 1.3), (2.0, [0.6, 1.2, PI / 3], 1.28)]


def _scenario(plan, duration_s, positions=TABLE_I_R, velocities=TABLE_I_V, direction="ccw"):
    return parse_scenario({
        "run": {"duration_s": duration_s, "direction": direction, "seed": 11},
        "obstacle": {"kind": "ellipse", "center_m": [0.0, 0.0], "semi_axes_m": [10.0, 5.0]},
        "robots": {"positions_m": positions, "velocities_m_s": velocities},
        "plan": [{"t_start_s": t0, "s": list(s), "dc_m": dc} for t0, s, dc in plan],
    })


@pytest.fixture(scope="module")
def loop():
    """4 s of the exact in-process closed loop (tests/closed_loop.py), recorded at 50 Hz."""
    sc = _scenario(SHORT_PLAN, 4.0)
    res = run(Ellipse(10.0, 5.0), np.array(TABLE_I_R), np.array(TABLE_I_V), SHORT_PLAN, 4.0, dt=0.004,
              record_every=5)
    return sc, res


@pytest.fixture
def loop_run_dir(loop, tmp_path):
    sc, res = loop
    write_truth_csv(tmp_path / "truth.csv", res.t, res.r, res.v)
    return sc, res, tmp_path


def _rigid_formation_around_ellipse(n_robots, duration_s, rate_hz=50.0, radius_m=7.0):
    """Hand-made truth: a rigid regular polygon of n robots (circumradius 0.5 m) whose centre goes round
    a circle of radius radius_m at 1 m/s (outside the 10 × 5 ellipse for radius_m > 10 + 0.5)."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    w = 1.0 / radius_m
    c = radius_m * np.stack([np.cos(w * t), np.sin(w * t)], axis=1)
    vc = np.stack([-np.sin(w * t), np.cos(w * t)], axis=1)
    ang = 2 * PI * np.arange(n_robots) / n_robots
    body = 0.5 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    P = c[:, None, :] + body[None, :, :]
    V = np.repeat(vc[:, None, :], n_robots, axis=1)
    return t, P, V


# ------------------------------------------------------------------------------------ truth.csv
def test_truth_csv_round_trip(tmp_path, loop):
    _, res = loop
    path = tmp_path / "truth.csv"
    write_truth_csv(path, res.t, res.r, res.v)
    assert path.read_text().splitlines()[0] == "t,x0,y0,vx0,vy0,x1,y1,vx1,vy1,x2,y2,vx2,vy2"
    t, P, V = read_truth_csv(path)
    assert t.shape == res.t.shape and P.shape == res.r.shape and V.shape == res.v.shape
    assert np.allclose(t, res.t, atol=1e-12)
    assert np.allclose(P, res.r, rtol=1e-9, atol=1e-9)
    assert np.allclose(V, res.v, rtol=1e-9, atol=1e-9)


def test_truth_csv_with_header_only_has_no_samples(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text("t,x0,y0,vx0,vy0,x1,y1,vx1,vy1,x2,y2,vx2,vy2\n")
    t, P, V = read_truth_csv(path)
    assert t.shape == (0,) and P.shape == (0, 3, 2) and V.shape == (0, 3, 2)


def test_truth_csv_with_misnamed_column_is_rejected(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text("t,x0,y0,vy0,vx0\n0,1,2,3,4\n")
    with pytest.raises(ValueError, match="column 4 must be 'vx0'"):
        read_truth_csv(path)


# ------------------------------------------------------------------------------------ settle time
def test_settle_time_when_value_enters_band_at_3s_and_stays():
    t = np.arange(0.0, 6.0 + 1e-9, 0.02)
    x = np.where(t < 3.0 - 1e-9, 1.5 - 0.1 * t, 1.0 + 0.019 * np.sin(7 * t))  # outside, then inside the 2 % band
    assert settle_time(t, x, 1.0, 0.0) == pytest.approx(3.0)


def test_settle_time_is_relative_to_segment_start():
    t = np.arange(8.0, 14.0, 0.02)
    x = np.where(t < 11.0 - 1e-9, 2.0, 1.0)
    assert settle_time(t, x, 1.0, 8.0) == pytest.approx(3.0)


def test_settle_time_is_none_when_value_never_enters_band():
    t = np.arange(0.0, 5.0, 0.02)
    assert settle_time(t, 1.0 + 0.5 * np.exp(-0.2 * t), 1.0, 0.0) is None  # 1.18 at the end


def test_settle_time_is_none_when_band_is_left_before_segment_end():
    t = np.arange(0.0, 5.0, 0.02)
    x = np.where(t < 4.9, 1.0, 1.1)
    assert settle_time(t, x, 1.0, 0.0) is None


def test_settle_time_is_zero_when_inside_band_from_the_start():
    t = np.arange(2.0, 4.0, 0.02)
    assert settle_time(t, np.full_like(t, 1.01), 1.0, 2.0) == pytest.approx(0.0)


def test_settle_time_of_shape_waits_for_angle_within_two_percent_of_angle():
    t = np.arange(0.0, 4.0 + 1e-9, 0.02)
    s0 = np.array([1.0, 2.0, PI / 5])
    s = np.tile(s0, (len(t), 1))
    s[t < 2.5 - 1e-9, 2] = PI / 5 * 1.03   # the angle is 3 % off until 2.5 s; distances exact throughout
    s[t < 1.0 - 1e-9, 0] = 1.5
    assert settle_time(t, s, s0, 0.0) == pytest.approx(2.5)


def test_settle_time_with_no_samples_is_none():
    assert settle_time(np.zeros(0), np.zeros(0), 1.0, 0.0) is None


# ------------------------------------------------------------------------------------ V_A monotonicity
def test_lyapunov_rise_flags_an_increase():
    v = np.array([5.0, 4.0, 3.0, 3.5, 2.0])
    ok, rise = lyapunov_rise(v)
    assert not ok and rise == pytest.approx(0.5)


def test_lyapunov_rise_catches_slow_creep_made_of_steps_below_tolerance():
    v = 1.0 + np.arange(2000) * 5e-6  # every step 5e-6 (< the 1e-3 tolerance), 1e-2 in all
    ok, rise = lyapunov_rise(v)
    assert not ok and rise == pytest.approx(1999 * 5e-6)


def test_lyapunov_rise_accepts_rounding_noise_within_tolerance():
    v = 2.0 + 1e-7 * (-1.0) ** np.arange(500)  # flat V_A seen through CSV rounding
    ok, rise = lyapunov_rise(v)
    assert ok and 0.0 < rise < 1e-6


def test_lyapunov_rise_with_infinite_value_is_not_monotone():
    ok, rise = lyapunov_rise(np.array([2.0, 1.0, np.inf, 0.5]))
    assert not ok and rise == np.inf


def test_lyapunov_series_matches_in_process_oracle(loop):
    sc, res = loop
    va = lyapunov_series(res.t, res.r, res.v, sc, obstacle_from_scenario(sc))
    assert np.allclose(va, res.V, rtol=1e-9, atol=1e-9)


def test_summary_monotone_per_segment_although_v_jumps_at_switch(loop_run_dir):
    sc, res, run_dir = loop_run_dir
    va = lyapunov_series(res.t, res.r, res.v, sc, obstacle_from_scenario(sc))
    k = int(np.flatnonzero(segment_indices(res.t, sc) == 1)[0])
    assert va[k] > va[k - 1]  # V_A depends on the target: it rises at the switch
    summary = summarize(run_dir / "truth.csv", sc)
    assert summary["lyapunov_monotone"] is True
    assert all(s["lyapunov_monotone"] for s in summary["segments"])


def test_summary_flags_v_increase_inside_a_segment(loop_run_dir):
    sc, res, run_dir = loop_run_dir
    V = res.v.copy()
    V[res.t >= 3.0, 2] += np.array([0.0, 0.5])  # a kick on robot 3 half-way through segment 1
    summary = summarize_arrays(res.t, res.r, V, sc)
    seg0, seg1 = summary["segments"]
    assert seg0["lyapunov_monotone"] is True
    assert seg1["lyapunov_monotone"] is False and seg1["lyapunov_max_increase"] > 1e-3
    assert summary["lyapunov_monotone"] is False


# ------------------------------------------------------------------------------------ summary.json
def test_summary_json_has_exactly_the_contract_keys(loop_run_dir):
    sc, _, run_dir = loop_run_dir
    returned = write_summary(run_dir, sc, collisions=[], wall_s=1.5, mode="inprocess")
    on_disk = json.loads((run_dir / "summary.json").read_text())
    assert on_disk == returned
    assert set(on_disk) == set(TOP_KEYS)
    assert len(on_disk["segments"]) == 2
    for seg in on_disk["segments"]:
        assert set(seg) == set(SEGMENT_KEYS)
    assert on_disk["collisions"] == 0 and on_disk["wall_s"] == 1.5 and on_disk["mode"] == "inprocess"
    assert on_disk["seed"] == 11 and on_disk["sim_s"] == pytest.approx(4.0)


def test_segment_final_is_last_sample_before_next_segment_starts(loop):
    sc, res = loop
    summary = summarize_arrays(res.t, res.r, res.v, sc)
    seg0, seg1 = summary["segments"]
    assert (seg0["t_start"], seg0["t_end"], seg1["t_start"], seg1["t_end"]) == (0.0, 2.0, 2.0, 4.0)
    i0 = int(np.flatnonzero(res.t < 2.0 - 1e-9)[-1])   # the sample at t = 1.98 s
    assert seg0["dc_final"] == pytest.approx(res.dc[i0]) and seg0["s_final"] == pytest.approx(res.s[i0])
    assert seg1["dc_final"] == pytest.approx(res.dc[-1]) and seg1["s_final"] == pytest.approx(res.s[-1])
    assert seg1["s_desired"] == pytest.approx([0.6, 1.2, PI / 3]) and seg1["dc_desired"] == 1.28
    assert summary["min_dc_minus_Z"] == pytest.approx(np.min(res.dc - res.Z))
    assert summary["min_robot_robot"] == pytest.approx(res.min_pair, abs=0.01)


def test_min_distances_of_hand_made_formation_beside_ellipse():
    # robots frozen below the ellipse's south vertex (0, -5): robot 0 is 1 m from the boundary
    r = np.array([[0.0, -6.0], [0.0, -7.0], [0.8, -6.5]])
    t = np.arange(0.0, 1.0 + 1e-9, 0.02)
    P = np.repeat(r[None], len(t), axis=0)
    sc = _scenario([(0.0, [1.0, 1.0, PI / 3], 1.3)], 1.0, positions=r.tolist(), velocities=[[0.0, 0.0]] * 3)
    summary = summarize_arrays(t, P, np.zeros_like(P), sc)
    assert summary["min_robot_boundary"] == pytest.approx(1.0, abs=1e-9)
    assert summary["min_robot_robot"] == pytest.approx(np.hypot(0.8, 0.5))
    _, dc, _, _ = Ellipse(10.0, 5.0).closest(r.mean(axis=0))  # independent closest-point solver
    assert summary["min_dc_minus_Z"] == pytest.approx(dc - size(shape_from_positions(r)), abs=1e-9)
    assert summary["segments"][0]["dc_final"] == pytest.approx(dc, abs=1e-9)


def test_robot_inside_obstacle_gives_negative_boundary_distance():
    r = np.array([[0.0, -4.5], [0.0, -7.0], [0.8, -6.5]])  # robot 0 half a metre inside
    P = np.repeat(r[None], 3, axis=0)
    sc = _scenario([(0.0, [1.0, 1.0, PI / 3], 1.3)], 1.0, positions=r.tolist(), velocities=[[0.0, 0.0]] * 3)
    summary = summarize_arrays(np.array([0.0, 0.5, 1.0]), P, np.zeros_like(P), sc, collisions=2)
    assert summary["min_robot_boundary"] == pytest.approx(-0.5, abs=1e-9)
    assert summary["collisions"] == 2


def test_extra_key_that_clashes_with_a_summary_key_is_rejected(loop):
    sc, res = loop
    with pytest.raises(ValueError, match="seed"):
        summarize_arrays(res.t, res.r, res.v, sc, extra={"seed": 3})
    out = summarize_arrays(res.t, res.r, res.v, sc, extra={"overruns": 0})
    assert out["overruns"] == 0


def test_summary_of_empty_truth_is_an_error(tmp_path):
    sc = _scenario(SHORT_PLAN, 4.0)
    (tmp_path / "truth.csv").write_text("t,x0,y0,vx0,vy0,x1,y1,vx1,vy1,x2,y2,vx2,vy2\n")
    with pytest.raises(ValueError, match="no samples"):
        write_summary(tmp_path, sc)


def test_format_table_lists_every_segment_and_the_run_figures(loop):
    sc, res = loop
    text = format_table(summarize_arrays(res.t, res.r, res.v, sc, collisions=0, wall_s=2.0))
    lines = text.splitlines()
    assert lines[0].startswith("seg") and lines[2].startswith("0 ") and lines[3].startswith("1 ")
    assert "0-2" in lines[2] and "2-4" in lines[3]
    assert "collisions         0" in text and "V_A monotone       yes" in text


# ------------------------------------------------------------------------------------ oracle
def test_truth_state_of_formation_beside_ellipse_south_vertex():
    r = np.array([[0.0, -6.0], [0.0, -7.0], [0.8, -6.5]])
    v = np.array([[1.0, 0.0]] * 3)
    obstacle = obstacle_from_scenario(_scenario(SHORT_PLAN, 4.0))
    st = truth_state(obstacle, r, v, "ccw")
    _, dc, _, kappa_out = Ellipse(10.0, 5.0).closest(r.mean(axis=0))
    assert st.d_c_m == pytest.approx(dc, abs=1e-9)
    assert st.gamma_c_m_s == pytest.approx(1.0) and abs(st.phi_c_rad) < 0.02  # +x is ccw near the south vertex
    assert st.kappa_1_m == pytest.approx(-kappa_out, rel=1e-9) and st.kappa_1_m == pytest.approx(5.0 / 100.0, rel=0.01)
    st_cw = truth_state(obstacle, r, v, "cw")
    assert abs(st_cw.phi_c_rad) == pytest.approx(PI - abs(st.phi_c_rad), abs=1e-12)  # against a cw traversal


def test_paper_scenario_feeds_the_oracle():
    sc = load_scenario(REPO / "deploy" / "scenarios" / "paper.toml")
    obstacle = obstacle_from_scenario(sc)
    assert obstacle.kind == "ellipse"
    assert obstacle.distances(np.array([[-41.0 / 3.0, 0.0]]))[0] == pytest.approx(41.0 / 3.0 - 10.0)
    g = gains_from_scenario(sc)
    assert (g.k1, g.k2, g.k3, g.k_w, g.k_s, g.k_pair) == (sc.gains.k1, sc.gains.k2, sc.gains.k3, sc.gains.k_w,
                                                           sc.gains.k_s, sc.gains.k_pair)


# ------------------------------------------------------------------------------------ figures
def _assert_pngs(paths, run_dir):
    assert [p.name for p in paths] == ["fig3.png", "fig4.png", "fig5.png"]
    for p in paths:
        assert p.parent == Path(run_dir)
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_figures_written_and_non_empty(loop_run_dir):
    sc, _, run_dir = loop_run_dir
    t, P, V = read_truth_csv(run_dir / "truth.csv")
    _assert_pngs(write_figures(run_dir, t, P, V, sc), run_dir)


def test_figures_for_thirty_seconds_at_50_hz(tmp_path):
    t, P, V = _rigid_formation_around_ellipse(3, 30.0)
    sc = _scenario([(0.0, [1.0, 1.0, PI / 3], 1.3), (8.0, [0.6, 1.2, PI / 3], 1.28)], 30.0,
                   positions=P[0].tolist(), velocities=V[0].tolist())
    _assert_pngs(write_figures(tmp_path, t, P, V, sc), tmp_path)


def test_figures_for_many_robots_limit_shape_panels(tmp_path):
    n = 8  # 13 shape variables, 6 plotted
    t, P, V = _rigid_formation_around_ellipse(n, 4.0, radius_m=12.0)
    s0 = shape_from_positions(P[0])
    sc = _scenario([(0.0, s0.tolist(), 1.5)], 4.0, positions=P[0].tolist(), velocities=V[0].tolist())
    _assert_pngs(write_figures(tmp_path, t, P, V, sc), tmp_path)


def test_the_verdict_is_the_exit_status_of_a_run():
    from deploy.analysis.summary import verdict
    seg = {"dc_final": 1.31, "dc_desired": 1.3, "pair_deviation_final_m": 0.01}
    assert verdict({"collisions": 0, "segments": [seg]}) == (0, "")
    code, why = verdict({"collisions": 2, "segments": [seg]})
    assert code == 3 and "2 collision" in why and "\n" not in why
    code, why = verdict({"collisions": 0, "segments": [{**seg, "dc_final": 487.0}]})
    assert code == 3 and "formation lost" in why and "487" in why
    code, why = verdict({"collisions": 0, "segments": [{**seg, "pair_deviation_final_m": 83.0}]})
    assert code == 3 and "pair distance" in why


def test_plan_verdict_names_the_segment_the_figure_and_by_how_much():
    from deploy.analysis.summary import plan_verdict
    seg = {"t_start": 0.0, "t_end": 8.0, "reached": True, "dc_final": 1.31, "dc_desired": 1.3, "pair_error_final": 0.01}
    later = {"t_start": 8.0, "t_end": 8.0, "reached": False, "dc_final": None, "dc_desired": 2.0, "pair_error_final": None}
    assert plan_verdict([seg], 2.0, 8.0) == (True, "PLAN MET", [])
    met, line, notes = plan_verdict([{**seg, "dc_final": 1.339}], 2.0, 8.0)
    assert not met and line == ("PLAN MISSED: segment 0 (0-8 s) final d_c 1.339 m against 1.300 m planned, 3.0 % off; "
                                "tolerance 2 %")
    assert plan_verdict([{**seg, "dc_final": 1.339}], 3.5, 8.0)[0]          # the bar is the scenario's
    met, line, _ = plan_verdict([{**seg, "pair_error_final": 0.031, "dc_final": 1.4}], 2.0, 8.0)
    assert not met and "worst pair distance 3.1 % off" not in line and line.endswith("(+1 more)")
    met, line, notes = plan_verdict([{**seg, "t_end": 4.0}, later], 2.0, 4.0)
    assert met and notes == ["segment 1 (from 8 s) not reached in 4 s: left out of the verdict",
                             "segment 0 cut short at 4 s (planned to 8 s): scored at the cut"]
    met, line, notes = plan_verdict([{**seg, "members": [0, 1], "dc_final": 9.0}], 2.0, 8.0)
    assert not met and line == "PLAN MISSED: no segment could be scored" and "too few for a formation" in notes[0]
    met, line, _ = plan_verdict([seg], 2.0, 8.0, interrupted=True, sim_s=3.25)
    assert not met and line.startswith("INTERRUPTED at 3.25 s")


def test_a_missed_plan_exits_4_after_collisions_and_lost_formations():
    from deploy.analysis.summary import verdict
    seg = {"dc_final": 1.31, "dc_desired": 1.3, "pair_deviation_final_m": 0.01}
    assert verdict({"collisions": 0, "segments": [seg], "plan_met": False, "verdict": "PLAN MISSED: x"}) == \
        (4, "PLAN MISSED: x")
    assert verdict({"collisions": 1, "segments": [seg], "plan_met": False})[0] == 3
    assert verdict({"collisions": 0, "segments": [seg], "plan_met": True}) == (0, "")


def test_a_segment_after_the_last_ground_truth_is_not_reached():
    """A run whose truth stops early (a world_kill at 2 s of a 4 s run): the segment planned from 3 s
    is not reached and is left out of the verdict, with a note saying where the truth ended."""
    t, P, V = _rigid_formation_around_ellipse(3, 4.0)
    s0 = shape_from_positions(P[0])
    sc = _scenario([(0.0, s0.tolist(), 1.5), (3.0, s0.tolist(), 1.5)], 4.0, positions=P[0].tolist(),
                   velocities=V[0].tolist())
    keep = t <= 2.0
    summary = summarize_arrays(t[keep], P[keep], V[keep], sc)
    assert [g["reached"] for g in summary["segments"]] == [True, False]
    assert summary["segments"][0]["t_end"] == pytest.approx(t[keep][-1])
    assert any("not reached in 2 s" in n for n in summary["verdict_notes"]), summary["verdict_notes"]


def test_a_lockstep_world_that_went_on_without_a_command_is_said_not_reproducible():
    """The world's ``command_timeout`` events (a starved host: the lockstep world waited its deadline for
    a live agent's command and went on) put one note in the verdict's notes naming the robots, how
    often and from which tick; the plan's verdict itself is the truth's, unchanged."""
    t, P, V = _rigid_formation_around_ellipse(3, 2.0)
    s0 = shape_from_positions(P[0])
    sc = _scenario([(0.0, s0.tolist(), 1.5)], 2.0, positions=P[0].tolist(), velocities=V[0].tolist())
    clean = summarize_arrays(t, P, V, sc, events=[{"event": "agent_ready", "robot": 0}])
    events = [{"event": "command_timeout", "tick": 40, "robots": [2]},
              {"event": "command_timeout", "tick": 41, "robots": [0, 2]}]
    starved = summarize_arrays(t, P, V, sc, events=events)
    assert not any("reproducible" in n for n in clean["verdict_notes"])
    new = [n for n in starved["verdict_notes"] if n not in clean["verdict_notes"]]
    assert new == ["lockstep: the world went on without a command from robots 0, 2 2 times (first at tick 40): "
                   "a host that starved the agents; this run is not reproducible from its scenario and seed"]
    assert starved["verdict"] == clean["verdict"] and starved["plan_met"] == clean["plan_met"]
