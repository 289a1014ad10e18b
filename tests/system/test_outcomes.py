"""Formation outcomes, judged on ground truth, run on the in-process engine (``deploy/run/engine.py``).

The engine runs the product's own firmware and world — the same ``Firmware`` and ``World`` step
functions, envelopes, link model and delivery order — in one process; ``tests/system/test_engine.py`` shows its
truth.csv byte-identical to the multi-process lockstep run. What these tests judge is what the firmware
achieves (shapes, distances, contacts, under noise, delay, loss and sensor/link faults), so they run
where it is cheapest. What needs processes and Zenoh (the launcher, process faults, security, joining,
recording, real time, hosts, the paper demo itself) stays in the multi-process tests.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.run.engine import run_inprocess
from deploy.analysis.oracle import judge_association, obstacle_from_scenario
from deploy.analysis.summary import read_truth_csv
from deploy.params import load_scenario_file
from judge import assert_meets_table_ii, assert_no_contact, assert_pairs_within, assert_segment_met

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "deploy" / "scenarios"
PAPER20 = ROOT / "tests" / "scenarios" / "paper20.toml"   # the paper's first three segments (0-20 s)
NOISE_1CM = ("sensor.range_noise_m=0.01", "sensor.speed_noise_m_s=0.01")


def run(tmp: Path, scenario: Path, *overrides: str, faults: tuple[str, ...] = (), expect: int = 0) -> dict:
    """One in-process run (``shoreline run --engine inprocess``); its summary.json."""
    sc = load_scenario_file(scenario, list(overrides), list(faults))
    res = run_inprocess(sc, tmp / "run", progress=False, record=False, figures=False)
    assert res.exit_code == expect, (res.exit_code, (res.summary or {}).get("verdict"))
    return json.loads((tmp / "run" / "summary.json").read_text())


def telemetry(tmp: Path) -> list[dict]:
    return [json.loads(x) for x in (tmp / "run" / "telemetry.jsonl").read_text().splitlines()]


def test_paper_demo_with_centimetre_noise_and_a_lossy_delayed_link_is_met_and_reproducible(tmp_path):
    """The paper's first 20 s twice with σ = 1 cm range and 1 cm/s speed noise, 50 ms delay and 20 % loss on
    every agent link: the plan met to 2 % on ground truth, and byte-identical truth (the rerun stops at
    15 s: its truth is the first run's prefix)."""
    link = ("link.delay_s=0.05", "link.loss=0.2")
    s = run(tmp_path / "a", PAPER20, *link, *NOISE_1CM)
    run(tmp_path / "b", PAPER20, *link, *NOISE_1CM, "run.duration_s=15", expect=4)   # (15 s cuts a segment short)
    first = (tmp_path / "a" / "run" / "truth.csv").read_bytes()
    rerun = (tmp_path / "b" / "run" / "truth.csv").read_bytes()
    assert len(rerun) > 0.7 * len(first) and first[:len(rerun)] == rerun
    tel = telemetry(tmp_path / "a")
    assert max(r["counters"].get("link_lost", 0) for r in tel) > 0
    assert max(r["counters"].get("filter_replayed_ticks", 0) for r in tel) > 0   # late frames fused at their tick
    assert_meets_table_ii(s, rel=0.02, angle_tol=0.04)
    assert_pairs_within(s, 0.02)


def test_four_robots_with_centimetre_noise_100ms_delay_and_30_percent_loss(tmp_path):
    """square4 (robot 3's own view occluded) with σ = 1 cm, 100 ms delay and 30 % loss on every link."""
    s = run(tmp_path, SCEN / "square4.toml", *NOISE_1CM, "link.delay_s=0.1", "link.loss=0.3")
    assert s["collisions"] == 0 and s["min_dc_minus_Z"] > 0.0
    for seg in s["segments"]:
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.02 * seg["dc_desired"], seg
    assert_pairs_within(s, 0.02)


def test_paper_demo_with_every_sensor_frame_spinning(tmp_path):
    s = run(tmp_path, PAPER20, "robots.sensor_spin_rad_s=0.5")
    assert_meets_table_ii(s, rel=0.01, angle_tol=0.02)


def test_four_robot_formation_with_an_occluded_robot_follows_its_plan(tmp_path):
    """N = 4 (5 shape variables, one added pair barrier). Robot 3 starts behind the others, its own
    closest-point fix occluded: it has no frame measurement of its own and steers on the shared
    filter's estimate, fed by its peers' measurements (same-tick exchange)."""
    s = run(tmp_path, SCEN / "square4.toml")
    assert s["collisions"] == 0 and s["min_dc_minus_Z"] > 0.0
    for seg in s["segments"]:
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], seg
        assert np.allclose(seg["s_final"], seg["s_desired"], rtol=0.01, atol=0.02), seg
    r3 = [r for r in telemetry(tmp_path) if r["robot"] == 3]
    blind_and_active = [r for r in r3 if r["mode"] == "active" and r["counters"]["own_frames_missing"] > 0]
    assert blind_and_active, "robot 3 never steered without a frame measurement of its own"
    assert r3[-1]["counters"]["filter_frames"] > r3[-1]["counters"]["own_frames"], "no peer measurement fused"


def test_six_robot_hexagon_grows_on_plan(tmp_path):
    """N = 6 (9 shape variables, every pair barriered)."""
    s = run(tmp_path, SCEN / "hexagon6.toml", "run.duration_s=15")
    assert s["collisions"] == 0 and s["min_dc_minus_Z"] > 0.0
    for seg in s["segments"]:
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], seg
        assert np.allclose(seg["s_final"], seg["s_desired"], rtol=0.01, atol=0.02), seg
        assert seg["dc_settle_s"] is not None and seg["dc_settle_s"] <= 5.0, seg


def test_ten_robot_ring_holds_shape_and_distance(tmp_path):
    """N = 10 (17 shape variables, 45 pair barriers)."""
    s = run(tmp_path, SCEN / "ring10.toml", "run.duration_s=6")
    assert s["collisions"] == 0 and s["min_dc_minus_Z"] > 0.0
    seg = s["segments"][0]          # (the 6 s growth is not reached in this short run)
    assert seg["reached"] and not any(x["reached"] for x in s["segments"][1:]), s["segments"]
    assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], seg
    assert np.allclose(seg["s_final"], seg["s_desired"], rtol=0.01, atol=0.02), seg
    assert seg["dc_settle_s"] is not None and seg["dc_settle_s"] <= 5.0, seg


def test_ten_robot_ring_names_every_disc_right_from_start_up_without_labels(tmp_path):
    """ring10 on ranges only with σ = 1 cm and 1 cm/s: robot 5's own boundary fix is occluded at the start
    (its estimate of the tangent axes turned by ~20°, enough for its peers' pattern to match one place
    round the ring). No agent gives any disc a wrong id at any judged scan, from the first, nor takes robot
    returns for boundary; robot 5 named its peers by the pattern and never had to be corrected."""
    s = run(tmp_path, SCEN / "ring10.toml", "sensor.labels=false", "run.duration_s=2", *NOISE_1CM)
    assert all(v == 0 for v in s["association_errors"].values()), s["association_errors"]
    assert all(v == 0 for v in s["segmentation_errors"].values()), s["segmentation_errors"]
    assert all(v >= 15 for v in s["association_judged"].values()), s["association_judged"]
    r5 = [r for r in telemetry(tmp_path) if r["robot"] == 5 and "assoc_patterns" in r["counters"]]
    assert r5[-1]["counters"]["assoc_patterns"] >= 1 and r5[-1]["counters"]["assoc_inconsistent"] == 0


def test_twenty_robot_ring_without_labels_names_itself_by_motion_and_meets_its_first_segment(tmp_path):
    """ring20 on ranges only (σ = 1 cm, 1 cm/s), head-on at 1 m/s: half the ring sees the boundary only
    through the other half, so no view orients the symmetric ring and the ranges cannot name it (without
    the moves, no robot ever sent a frame and the ring coasted into its barrier). The robots stop, name each
    other by their moves (agent.blink), and then meet the first segment, with no contact. Before the moves
    the top and bottom robots' turned reports name two discs two places round in some robots' scans; from
    the end of the first cycle on, no disc has a wrong id."""
    s = run(tmp_path, SCEN / "ring20.toml", "run.duration_s=6", *NOISE_1CM)
    assert_no_contact(s)
    assert s["min_dc_minus_Z"] > 0.0
    assert_segment_met(s["segments"][0])
    tel = telemetry(tmp_path)
    assert max(r["counters"].get("assoc_blinked", 0) for r in tel) > 0      # (named by motion, not by ranges)
    sc = load_scenario_file(SCEN / "ring20.toml", ["run.duration_s=6", *NOISE_1CM])
    t, P, _ = read_truth_csv(tmp_path / "run" / "truth.csv")
    late = judge_association(sc, obstacle_from_scenario(sc), t, P, [r for r in tel if r["t"] >= 2.5])
    assert all(v == 0 for v in late["association_errors"].values()), late["association_errors"]
    assert all(v >= 15 for v in late["association_judged"].values()), late["association_judged"]   # (5 Hz)
    assert all(v == 0 for v in s["segmentation_errors"].values()), s["segmentation_errors"]


def test_equilateral_triangle_heading_straight_at_the_boundary_without_labels(tmp_path):
    """A symmetric start on ranges only: an equilateral triangle (side 1 m) 4 m off the ellipse, every robot
    at 1 m/s straight at it (σ = 1 cm, 1 cm/s). The three look alike from everywhere but are told apart
    anchored at each robot: no wrong id at any judged scan, no contact, on plan to 2 %."""
    a = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
    P = np.array([-14.0, 0.0]) + np.column_stack([np.cos(a), np.sin(a)]) / np.sqrt(3.0)
    s = run(tmp_path, ROOT / "tests" / "scenarios" / "random_start.toml", "sensor.labels=false", *NOISE_1CM,
            f"robots.positions_m={json.dumps(P.tolist())}", "robots.velocities_m_s=[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]",
            "run.duration_s=8")
    assert all(v == 0 for v in s["association_errors"].values()), s["association_errors"]
    assert all(v >= 70 for v in s["association_judged"].values()), s["association_judged"]
    assert_no_contact(s)
    assert s["min_dc_minus_Z"] > 0.0
    seg = s["segments"][0]
    assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.02 * seg["dc_desired"], seg
    assert seg["pair_error_final"] <= 0.02, seg


def test_paper_scan_dropout_of_robot_0_is_ridden_out(tmp_path):
    s = run(tmp_path, PAPER20, faults=("scan_dropout:0:9:0.5",))
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events if e["event"] == "fault"] == ["scan_dropout"]
    assert s["degraded"] is None
    assert_no_contact(s)
    assert_segment_met(s["segments"][-1])


def test_square_link_partition_is_ridden_out(tmp_path):
    s = run(tmp_path, SCEN / "square4.toml", "run.duration_s=14", faults=("link_partition:0,1/2,3:4:1",))
    assert s["degraded"] is None
    assert_no_contact(s)
    assert_segment_met(s["segments"][-1])
    last = {r["robot"]: r["counters"] for r in telemetry(tmp_path) if r["tick"] >= 0}
    # 50 ticks × 2 peers across the cut
    assert all(c.get("link_fault_lost", 0) == 100 for c in last.values()), {k: c.get("link_fault_lost") for k, c in last.items()}


def test_ten_robot_ring_hearing_only_two_neighbours_each_way_holds_with_centimetre_noise(tmp_path):
    """link.topology = "ring:2": each robot hears 4 of 9 peers directly, the rest relayed (their senders'
    envelopes, one tick a relay); σ = 1 cm and 1 cm/s; peer deliveries N·2K = 40 a tick, not N(N − 1) = 90."""
    s = run(tmp_path, SCEN / "ring10.toml", "run.duration_s=6", "link.topology=ring:2", *NOISE_1CM)
    assert_no_contact(s)
    assert s["min_dc_minus_Z"] > 0.0
    assert_segment_met(s["segments"][0])
    assert s["deliveries_per_tick"]["peer"] == pytest.approx(40.0, abs=0.5)
    last = {r["robot"]: r["counters"] for r in telemetry(tmp_path) if r["tick"] >= 0}
    assert all(c.get("relayed_in", 0) > 0 and c.get("relayed_malformed", 0) == 0 for c in last.values()), last


def test_ten_robot_ring_hearing_two_neighbours_each_way_loses_a_robot_and_re_forms(tmp_path):
    """ring:2 and a kill: robot 4 is gone at 2 s. Its neighbours lose one direct peer and the relays that
    passed through it; membership follows liveliness, so the survivors take their places in the ring
    without it, each still hearing (or relayed) the other eight, and meet the plan by 6 s at σ = 1 cm."""
    s = run(tmp_path, SCEN / "ring10.toml", "run.duration_s=6", "link.topology=ring:2", *NOISE_1CM,
            faults=("kill:4:2",))
    assert s["degraded"]["members_final"] == [0, 1, 2, 3, 5, 6, 7, 8, 9], s["degraded"]
    assert_no_contact(s)
    g = s["segments"][0]
    assert g["members"] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert_segment_met(g)
    last = {r["robot"]: r["counters"] for r in telemetry(tmp_path) if r["tick"] >= 0 and r["robot"] != 4}
    assert all(c.get("relayed_in", 0) > 0 and c.get("relayed_malformed", 0) == 0 for c in last.values()), last
