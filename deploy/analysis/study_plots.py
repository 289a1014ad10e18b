"""Study figures: each measure against each varied field, mean and 95 % interval over seeds (PNG).

``study_<field>.png`` (``.`` → ``_``), four panels: final d_c error (%), worst final pairwise-distance
error (%), slowest d_c settling time (s) and success rate (no collision, exit 0, every final d_c and
pairwise distance within 2 %: ``deploy.analysis.summary.PLAN_MET_PCT``), against the field's values. With a second
varied field, one line per value of the others. Intervals: Student t for the means (a run that never
settles is left out of the settle mean and counted in the panel's note), Wilson for the success rate.
Off-screen (Agg canvas, no pyplot), like ``deploy.analysis.plots``.
"""
from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from deploy.analysis.summary import PLAN_MET_PCT, succeeded
from deploy.params import load_scenario_file

# two-sided 95 % Student t quantiles by degrees of freedom (1..30); 1.96 beyond
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)
MEASURES = (("max_dc_err_pct", "final d_c error [%]"), ("max_pair_err_pct", "worst pair-distance error [%]"),
            ("max_dc_settle_s", "d_c settle time [s]"), ("success", "success rate"))


def mean_ci(values) -> tuple[float, float]:
    """(mean, half-width of the 95 % interval) of finite values; nan, nan for none."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), 0.0
    t = _T975[v.size - 2] if v.size - 1 <= len(_T975) else 1.96
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(v.size))


def wilson(k: int, n: int) -> tuple[float, float, float]:
    """(rate, low, high) of k successes in n, Wilson 95 % interval."""
    if n == 0:
        return math.nan, math.nan, math.nan
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return p, max(0.0, mid - half), min(1.0, mid + half)


def _overrides(r: dict) -> dict[str, str]:
    return dict(o.split("=", 1) for o in (r.get("overrides") or "").split() if "=" in o)


def _value(v: str):
    try:
        return float(v)
    except ValueError:
        return v


@functools.lru_cache(maxsize=None)     # (asked per axis tick and per sort key: read each file once)
def _robots(scenario: str) -> int | None:
    """How many robots a swept scenario (a bundled name or a file) has; None if it cannot be read."""
    try:
        return len(load_scenario_file(scenario).robots.positions_m)
    except Exception:  # noqa: BLE001 - a figure's axis label, not a check: any unreadable file is "unknown"
        return None


def _order(key: str, xs: list[str]) -> list[str]:
    """The x values in axis order: numbers by value; scenarios by their robot count (a scaling axis)."""
    if key == "scenario":
        n = {x: _robots(x) for x in xs}
        return sorted(xs, key=lambda x: (n[x] is None, n[x] or 0, x))
    return sorted(xs, key=lambda v: (isinstance(_value(v), str), _value(v)))


def _tick(key: str, x) -> str:
    n = _robots(str(x)) if key == "scenario" else None
    return f"{x}\nN = {n}" if n is not None else str(x)


def series(rows: list[dict], key: str, others: list[str]) -> dict[str, dict]:
    """Per line (the other fields' values): x values and per-measure (mean, ci) or (rate, lo, hi)."""
    groups: dict[tuple, dict] = {}
    for r in rows:
        ov = _overrides(r)
        if key not in ov:
            continue
        line = tuple(f"{k}={ov[k]}" for k in others if k in ov)
        groups.setdefault(line, {}).setdefault(ov[key], []).append(r)
    out = {}
    for line, by_x in groups.items():
        xs = _order(key, list(by_x))
        d = {"x": [_value(x) for x in xs], "n": [len(by_x[x]) for x in xs]}
        for m, _ in MEASURES:
            if m == "success":
                d[m] = [wilson(sum(succeeded(r) for r in by_x[x]), len(by_x[x])) for x in xs]
            else:
                d[m] = [mean_ci([r.get(m) for r in by_x[x]]) for x in xs]
        d["never_settled"] = sum(1 for x in xs for r in by_x[x] if r.get("max_dc_settle_s") is None)
        out[" ".join(line) or "all"] = d
    return out


def write_study_figures(out: Path, rows: list[dict], keys: list[str]) -> list[Path]:
    """One figure per varied field (``keys``, the seed excluded) into ``out``; returns the paths."""
    paths = []
    for key in keys:
        data = series(rows, key, [k for k in keys if k != key])
        if not data:
            continue
        fig = Figure(figsize=(10, 7), dpi=100)
        FigureCanvasAgg(fig)
        axes = fig.subplots(2, 2).ravel()
        numeric = all(not isinstance(x, str) for d in data.values() for x in d["x"])
        for ax, (m, label) in zip(axes, MEASURES):
            for name, d in data.items():
                xs = d["x"] if numeric else list(range(len(d["x"])))
                if m == "success":
                    rate = np.array([v[0] for v in d[m]])
                    lo = rate - np.array([v[1] for v in d[m]])
                    hi = np.array([v[2] for v in d[m]]) - rate
                    ax.errorbar(xs, rate, yerr=[lo, hi], marker="o", capsize=3, label=name)
                    ax.set_ylim(-0.05, 1.05)
                else:
                    mean = np.array([v[0] for v in d[m]])
                    ci = np.array([v[1] for v in d[m]])
                    ax.errorbar(xs, mean, yerr=ci, marker="o", capsize=3, label=name)
                if not numeric:
                    ax.set_xticks(xs, [_tick(key, x) for x in d["x"]])
            if m == "max_dc_settle_s":
                never = sum(d["never_settled"] for d in data.values())
                if never:
                    ax.set_title(f"{never} run(s) never settled (left out)", fontsize=8)
            if m in ("max_dc_err_pct", "max_pair_err_pct"):
                ax.axhline(PLAN_MET_PCT, color="0.6", ls="--", lw=0.8)
            ax.set_xlabel(key)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        runs = sum(sum(d["n"]) for d in data.values())
        fig.suptitle(f"{key}: mean and 95 % interval over seeds ({runs} runs)")
        if len(data) > 1:
            axes[0].legend(fontsize=7)
        fig.tight_layout()
        path = Path(out) / f"study_{key.replace('.', '_')}.png"
        fig.savefig(path)
        paths.append(path)
    return paths
