"""Closed loop in one process: the real firmware (perception, shared filter, law, supervisor, link layer)
and the real world on the pymunk world's noisy scans, on the in-process engine (deploy/run/engine.py, truth
byte-identical to the processes': tests/system/test_engine.py), judged on ground truth. No processes: the
multi-process runs of the same kind are in test_integration.py."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.run.engine import run_inprocess
from deploy.params import load_scenario_file
from deploy.analysis.summary import read_truth_csv, summarize_arrays

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "deploy" / "scenarios" / "paper.toml"


class _Run:
    """One in-process run's truth (t, P, V), collisions and the agents' last counters (their telemetry)."""

    def __init__(self, sc, out: Path):
        res = run_inprocess(sc, out, progress=False, record=False, figures=False)
        self.t, self.P, self.V = read_truth_csv(out / "truth.csv")
        self.collisions = res.summary["collisions"]
        self.counters = [a["counters"] for _, a in sorted(res.summary["agents"].items())]
        assert len(self.counters) == sc.n_robots


@pytest.mark.parametrize("noise_m", [0.0, 0.01], ids=["noise-free", "1cm"])
def test_paper_plan_met_in_process_with_and_without_range_noise(noise_m, tmp_path):
    sc = load_scenario_file(PAPER, [f"sensor.range_noise_m={noise_m}", f"sensor.speed_noise_m_s={noise_m}"])
    r = _Run(sc, tmp_path)
    summ = summarize_arrays(r.t, r.P, r.V, sc, collisions=r.collisions)
    assert summ["collisions"] == 0 and summ["min_dc_minus_Z"] > 0.05
    for k, seg in enumerate(summ["segments"]):
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], (k, seg)
        assert seg["dc_settle_s"] is not None and seg["dc_settle_s"] <= 5.0, (k, seg)
        assert seg["pair_error_final"] <= 0.01, (k, seg)
    assert all(c.get("est_diverged", 0) == 0 for c in r.counters)
    assert all("filter_frames_rejected" in c for c in r.counters)
    if noise_m == 0.0:
        # noise-free, every frame measurement is consistent with the filter's model
        assert all(c["filter_frames_rejected"] == 0 for c in r.counters)


RANDOM_START = ROOT / "tests" / "scenarios" / "random_start.toml"


def _random_admissible_start(rng, obstacle, max_speed_m_s: float):
    """A random triangle 2–5 m off the ellipse (COM), pairs ≥ 0.4 m apart, d_c − Z ≥ 0.2 m, and each
    robot's velocity random in direction and in [0.2, max_speed] m/s: Table I is one start among many."""
    while True:
        th = rng.uniform(0.0, 2.0 * np.pi)
        foot = np.array([10.0 * np.cos(th), 5.0 * np.sin(th)])
        normal = np.array([5.0 * np.cos(th), 10.0 * np.sin(th)])
        com = foot + normal / np.hypot(*normal) * rng.uniform(2.0, 5.0)
        P = rng.uniform(-1.2, 1.2, size=(3, 2))
        P += com - P.mean(axis=0)
        pairs = [np.hypot(*(P[i] - P[j])) for i in range(3) for j in range(i + 1, 3)]
        z = float(np.sqrt(((P - com) ** 2).sum()))
        if min(pairs) < 0.4 or float(obstacle.distances(com[None])[0]) < z + 0.2:
            continue
        ang = rng.uniform(0.0, 2.0 * np.pi, 3)
        V = rng.uniform(0.2, max_speed_m_s, 3)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
        return P, V


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_random_admissible_starts_with_centimetre_noise_reach_the_plan(seed, tmp_path):
    """Any triangle with d_c > Z and any velocity directions (speeds up to 1 m/s, as in Table I): no
    contact, d_c − Z > 0 throughout, and the formation on plan at the end (σ = 1 cm, 1 cm/s)."""
    import json
    from world.geometry import Obstacle
    P, V = _random_admissible_start(np.random.default_rng(seed), Obstacle.ellipse([0.0, 0.0], [10.0, 5.0]), 1.0)
    sc = load_scenario_file(RANDOM_START, [f"robots.positions_m={json.dumps(P.tolist())}",
                                           f"robots.velocities_m_s={json.dumps(V.tolist())}",
                                           "sensor.range_noise_m=0.01", "sensor.speed_noise_m_s=0.01",
                                           f"run.seed={seed}"])
    r = _Run(sc, tmp_path)
    summ = summarize_arrays(r.t, r.P, r.V, sc, collisions=r.collisions)
    seg = summ["segments"][0]
    assert summ["collisions"] == 0 and summ["min_dc_minus_Z"] > 0.0, summ
    assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.02 * seg["dc_desired"], seg
    assert seg["pair_error_final"] <= 0.02, seg


def test_a_non_convex_boundary_through_its_bays_with_centimetre_noise(tmp_path):
    """r(θ) = 8 + 1.5 cos 3θ: the closest point's curvature changes sign on the way (checked on the
    truth), and the plan is met to 1 % with σ = 1 cm."""
    from deploy.analysis.oracle import obstacle_from_scenario, truth_state
    sc = load_scenario_file(ROOT / "tests" / "scenarios" / "bays.toml",
                            ["sensor.range_noise_m=0.01", "sensor.speed_noise_m_s=0.01"])
    r = _Run(sc, tmp_path)
    ob = obstacle_from_scenario(sc)
    kappas = [truth_state(ob, r.P[i], r.V[i], 1).kappa_1_m for i in range(0, len(r.t), 25)]
    assert min(kappas) < -0.05 and max(kappas) > 0.05, (min(kappas), max(kappas))   # bays and lobes
    summ = summarize_arrays(r.t, r.P, r.V, sc, collisions=r.collisions)
    assert summ["collisions"] == 0 and summ["min_dc_minus_Z"] > 0.0
    for seg in summ["segments"]:
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], seg
        assert seg["pair_error_final"] <= 0.01, seg


def test_paper_plan_from_rest_launches_then_meets_every_later_segment(tmp_path):
    """Table I positions with zero velocities (a robot powers up still; (19) needs γ_c > 0): the
    firmware launches the formation along the boundary, hands over to (19), and the segments after the
    first (here to 20 s, through the 14 s expansion; the full plan runs in the closing note's
    multi-process figures) are met to 1 % with no contact and d_c − Z > 0 throughout (noise-free)."""
    sc = load_scenario_file(PAPER, ["robots.velocities_m_s=[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]",
                                    "run.duration_s=20"])
    r = _Run(sc, tmp_path)
    summ = summarize_arrays(r.t, r.P, r.V, sc, collisions=r.collisions)
    assert summ["collisions"] == 0 and summ["min_dc_minus_Z"] > 0.0, summ
    reached = [seg for seg in summ["segments"][1:] if seg["reached"]]
    assert len(reached) == 2, summ["segments"]
    for k, seg in enumerate(reached, start=1):
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], (k, seg)
        assert seg["pair_error_final"] <= 0.01, (k, seg)
    assert all(c["launches"] == 1 for c in r.counters), r.counters
