"""`shoreline study`: seeds, parallel jobs, resume, and the figures' statistics."""
from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.analysis.study_plots import mean_ci, series, wilson

ROOT = Path(__file__).resolve().parents[3]
SHORT = str(ROOT / "tests" / "scenarios" / "short.toml")


def study(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", "study", SHORT, "--set", "run.duration_s=4",
                           "--out", str(out), *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.system
def test_seeds_jobs_resume_and_figures_on_a_tiny_grid(tmp_path):
    out = tmp_path / "study"
    grid = ("--vary", "link.delay_s=0,0.05", "--seeds", "2", "--jobs", "2")
    first = study(out, *grid)
    assert first.returncode in (0, 1), first.stderr     # (1: a run missed the 2 % bars: short.toml is 4 s)
    rows = list(csv.DictReader(open(out / "study.csv")))
    assert [r["run"] for r in rows] == ["run00", "run01", "run02", "run03"]
    assert {r["overrides"] for r in rows} == {f"link.delay_s={d} run.seed={s}" for d in ("0", "0.05") for s in (1, 2)}
    agg = list(csv.DictReader(open(out / "study_summary.csv")))
    assert [(a["point"], a["runs"]) for a in agg] == [("link.delay_s=0", "2"), ("link.delay_s=0.05", "2")]
    assert (out / "study_link_delay_s.png").stat().st_size > 10_000
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("run*/truth.csv")}
    again = study(out, *grid)                           # resume: every grid point is done
    assert again.returncode == first.returncode
    assert again.stdout.count("done before") == 4, again.stdout
    assert {p: p.stat().st_mtime_ns for p in out.glob("run*/truth.csv")} == stamps
    assert list(csv.DictReader(open(out / "study.csv"))) == rows
    other = study(out, "--vary", "link.delay_s=0,0.1")  # another study in the same directory: refused
    assert other.returncode == 2 and "holds a different study" in other.stderr


@pytest.mark.system
def test_jobs_must_be_positive(tmp_path):
    res = study(tmp_path, "--vary", "link.delay_s=0", "--jobs", "0")
    assert res.returncode == 2 and "--jobs" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_mean_interval_and_wilson_by_hand():
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.303 * 1.0 / math.sqrt(3))
    assert mean_ci([5.0]) == (5.0, 0.0)
    assert all(math.isnan(x) for x in mean_ci([None, math.inf]))
    p, lo, hi = wilson(8, 10)
    assert p == 0.8 and lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)


def test_series_groups_by_the_other_field():
    rows = [{"overrides": f"a={a} b={b} run.seed={s}", "exit_code": 0, "collisions": 0, "max_dc_err_pct": a + b,
             "max_pair_err_pct": 1.0, "max_dc_settle_s": 2.0} for a in (1, 2) for b in (0, 10) for s in (1, 2)]
    d = series(rows, "a", ["b"])
    assert sorted(d) == ["b=0", "b=10"]
    assert d["b=0"]["x"] == [1.0, 2.0] and [v[0] for v in d["b=10"]["max_dc_err_pct"]] == [11.0, 12.0]
    assert [v[0] for v in d["b=0"]["success"]] == [1.0, 1.0] and [v[0] for v in d["b=10"]["success"]] == [0.0, 0.0]
