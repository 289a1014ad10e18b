"""What the tests judge a run by, on ground truth (its summary.json): shared by the multi-process and
the in-process tests."""
from __future__ import annotations


def assert_meets_table_ii(summary: dict, rel: float, angle_tol: float) -> None:
    """The paper's acceptance criteria (Table II), on ground truth."""
    assert summary["collisions"] == 0
    assert summary["min_dc_minus_Z"] > 0.0
    for seg in summary["segments"]:
        d0 = seg["dc_desired"]
        assert abs(seg["dc_final"] - d0) <= rel * d0, seg
        for k in (0, 1):
            assert abs(seg["s_final"][k] - seg["s_desired"][k]) <= rel * seg["s_desired"][k], seg
        assert abs(seg["s_final"][2] - seg["s_desired"][2]) <= angle_tol, seg
        assert seg["dc_settle_s"] is not None and seg["dc_settle_s"] <= 5.0, seg


def assert_no_contact(summary: dict, radius_m: float = 0.1) -> None:
    assert summary["collisions"] == 0
    assert summary["min_robot_robot"] > 2 * radius_m
    assert summary["min_robot_boundary"] > radius_m


def assert_segment_met(seg: dict, rel: float = 0.02) -> None:
    assert abs(seg["dc_final"] - seg["dc_desired"]) <= rel * seg["dc_desired"], seg
    assert seg["pair_error_final"] <= rel, seg


def assert_pairs_within(summary: dict, rel: float) -> None:
    for seg in summary["segments"]:
        assert seg["pair_error_final"] <= rel, seg
