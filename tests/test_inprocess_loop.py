"""Closed loop in one process: the real perception, shared filter and law on the pymunk world's noisy
scans (deploy/inprocess.py), judged on ground truth. No processes: the multi-process runs of the
same cases are in test_integration.py."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent.shape import body_positions
from deploy.cli import load_scenario_file
from deploy.inprocess import run_inprocess
from deploy.summary import summarize_arrays

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "deploy" / "scenarios" / "paper.toml"


def _pair_errors(P_final: np.ndarray, s0) -> float:
    """Worst relative error of the pairwise distances against the desired configuration's."""
    rho, _ = body_positions(np.asarray(s0, float))
    n = P_final.shape[0]
    worst = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            d = np.hypot(*(P_final[i] - P_final[j]))
            d0 = np.hypot(*(rho[i] - rho[j]))
            worst = max(worst, abs(d - d0) / d0)
    return worst


@pytest.mark.parametrize("noise_m", [0.0, 0.01], ids=["noise-free", "1cm"])
def test_paper_plan_met_in_process_with_and_without_range_noise(noise_m):
    sc = load_scenario_file(PAPER, [f"sensor.range_noise_m={noise_m}", f"sensor.speed_noise_m_s={noise_m}"])
    r = run_inprocess(sc)
    summ = summarize_arrays(r.t, r.P, r.V, sc, collisions=r.collisions)
    assert summ["collisions"] == 0 and summ["min_dc_minus_Z"] > 0.05
    for k, seg in enumerate(summ["segments"]):
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], (k, seg)
        assert seg["dc_settle_s"] is not None and seg["dc_settle_s"] <= 5.0, (k, seg)
        idx = np.searchsorted(r.t, seg["t_end"] - 1e-9) - 1
        assert _pair_errors(r.P[idx], seg["s_desired"]) <= 0.01, k
    assert r.status_counts.get("diverged", 0) == 0
    if noise_m == 0.0:
        # noise-free, every frame measurement is consistent with the filter's model
        assert all(c["frames_rejected"] == 0 for c in r.filter_counters)
