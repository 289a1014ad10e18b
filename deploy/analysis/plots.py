"""The paper's Figs. 3–5 from a run's ground truth (lab frame), as PNG files in the run directory.

Off-screen: figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never through
pyplot, so importing this module neither needs a display nor changes the global backend.

* fig3.png — COM trajectory round the obstacle, the formation (polygon joining robots 0…N−1, i.e. the
  triangle for N = 3) drawn every ~``FORMATION_EVERY_S``, coloured by plan segment; equal axes.
* fig4.png — shape variables vs time with the plan's s⁰ as a dashed step, one panel per variable
  (at most ``MAX_SHAPE_PANELS``; the title says when some are left out).
* fig5.png — d_c vs time with the plan's d⁰ step and Z(s); below, d_c − Z with w⁰ = d⁰ − Z(s⁰) and 0.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from agent.shape import is_angle, n_shape, size
from deploy.analysis.oracle import TruthSeries, obstacle_from_scenario, truth_series
from deploy.analysis.study_plots import write_study_figures
from deploy.analysis.summary import read_truth_csv
from deploy.params import error_line, load_scenario_file
from deploy.record.mcap_read import RecordingError, open_recording, scenario_of, truth_arrays

FORMATION_EVERY_S = 2.0
MAX_SHAPE_PANELS = 6
DPI = 110


def _new_figure(w_in: float, h_in: float) -> Figure:
    fig = Figure(figsize=(w_in, h_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, run_dir, name: str) -> Path:
    path = Path(run_dir) / name
    fig.savefig(path, dpi=DPI)
    return path


def _colors(n: int):
    cmap = colormaps["tab10"]
    return [cmap(k % 10) for k in range(n)]


def _segment_label(seg) -> str:
    s = ", ".join(f"{v:.3g}" for v in seg.s[:4]) + (", …" if len(seg.s) > 4 else "")
    return f"t ≥ {seg.t_start_s:g} s: s⁰ = ({s}), d⁰ = {seg.dc_m:g} m"


def _desired_shape(sc, seg_idx: np.ndarray) -> np.ndarray:
    s0 = np.array([seg.s for seg in sc.plan], dtype=float)
    return s0[seg_idx]


def _formation_samples(t: np.ndarray, every_s: float) -> np.ndarray:
    """Indices of the first sample at or after each multiple of ``every_s``, and the last sample."""
    if len(t) == 0:
        return np.zeros(0, dtype=int)
    marks = np.arange(t[0], t[-1] + 1e-9, every_s)
    idx = np.unique(np.clip(np.searchsorted(t, marks - 1e-9), 0, len(t) - 1))
    return np.unique(np.append(idx, len(t) - 1))


def fig3(run_dir, t, P, sc, obstacle=None, series: TruthSeries | None = None) -> Path:
    """Trajectory of the COM with the formation drawn every ~2 s (paper Fig. 3); writes fig3.png."""
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    obstacle = obstacle_from_scenario(sc) if obstacle is None else obstacle
    ts = truth_series(t, P, sc, obstacle) if series is None else series
    colors = _colors(len(sc.plan))
    fig = _new_figure(7.5, 5.0)
    ax = fig.add_subplot(1, 1, 1)
    vb = np.vstack([obstacle.vertices_m, obstacle.vertices_m[:1]])
    ax.fill(vb[:, 0], vb[:, 1], color="0.85", zorder=0)
    ax.plot(vb[:, 0], vb[:, 1], color="0.3", lw=1.0, label="boundary")
    ax.plot(ts.com_m[:, 0], ts.com_m[:, 1], color="k", lw=0.8, ls="--", label="COM")
    seen = set()
    for i in _formation_samples(t, FORMATION_EVERY_S):
        k = int(ts.segment[i])
        c = colors[k]
        poly = np.vstack([P[i], P[i, :1]])
        label = None if k in seen else _segment_label(sc.plan[k])
        seen.add(k)
        ax.plot(poly[:, 0], poly[:, 1], color=c, lw=1.2, label=label)
        ax.plot(P[i, 1:, 0], P[i, 1:, 1], "o", color=c, ms=2.5)
        ax.plot(P[i, 0, 0], P[i, 0, 1], "s", color=c, ms=3.5)  # robot 0 (the paper's robot 1)
    if len(t):
        ax.plot(*ts.com_m[0], "k>", ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (lab)")
    ax.set_ylabel("y [m] (lab)")
    ax.set_title(f"Fig. 3 — COM trajectory, formation every {FORMATION_EVERY_S:g} s (■ = robot 0)")
    ax.legend(loc="center", fontsize=6, frameon=False)
    fig.tight_layout()
    return _save(fig, run_dir, "fig3.png")


def fig4(run_dir, t, P, sc, series: TruthSeries | None = None, obstacle=None) -> Path:
    """Shape variables vs time with the plan's s⁰ dashed (paper Fig. 4, all variables); writes fig4.png."""
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    if series is None:
        series = truth_series(t, P, sc, obstacle_from_scenario(sc) if obstacle is None else obstacle)
    n = sc.n_robots
    ns = n_shape(n)
    shown = min(ns, MAX_SHAPE_PANELS)
    ang = is_angle(n)
    desired = _desired_shape(sc, series.segment)
    fig = _new_figure(7.0, 1.6 + 1.5 * shown)
    axes = fig.subplots(shown, 1, sharex=True, squeeze=False)[:, 0]
    for k, ax in enumerate(axes):
        ax.plot(t, series.s[:, k], color="C0", lw=1.2, label="truth")
        ax.plot(t, desired[:, k], color="C3", lw=1.0, ls="--", drawstyle="steps-post", label="plan")
        ax.set_ylabel(f"s{k} [{'rad' if ang[k] else 'm'}]")
        ax.grid(True, lw=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)
    axes[0].legend(loc="best", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    more = f" (first {shown} of 2N−3 = {ns} shown)" if shown < ns else ""
    axes[0].set_title(f"Fig. 4 — shape variables{more}")
    fig.tight_layout()
    return _save(fig, run_dir, "fig4.png")


def fig5(run_dir, t, P, sc, obstacle=None, series: TruthSeries | None = None) -> Path:
    """d_c vs time with the plan's d⁰ step, Z(s) and d_c − Z (paper Fig. 5); writes fig5.png."""
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    if series is None:
        series = truth_series(t, P, sc, obstacle_from_scenario(sc) if obstacle is None else obstacle)
    dc0 = np.array([seg.dc_m for seg in sc.plan], dtype=float)[series.segment]
    w0 = np.array([seg.dc_m - size(np.asarray(seg.s, float)) for seg in sc.plan])[series.segment]
    fig = _new_figure(7.0, 5.0)
    top, bot = fig.subplots(2, 1, sharex=True)
    top.plot(t, series.d_c_m, color="C0", lw=1.2, label="d_c")
    top.plot(t, dc0, color="C3", lw=1.0, ls="--", drawstyle="steps-post", label="d⁰ (plan)")
    top.plot(t, series.z_m, color="C2", lw=1.0, label="Z(s)")
    top.set_ylabel("[m]")
    top.legend(loc="best", fontsize=7)
    top.grid(True, lw=0.3)
    top.ticklabel_format(axis="y", useOffset=False)
    top.set_title("Fig. 5 — COM–boundary distance d_c, size Z(s)")
    bot.plot(t, series.d_c_m - series.z_m, color="C1", lw=1.2, label="d_c − Z")
    bot.plot(t, w0, color="C3", lw=1.0, ls="--", drawstyle="steps-post", label="d⁰ − Z(s⁰)")
    bot.axhline(0.0, color="k", lw=0.6)
    bot.set_ylabel("d_c − Z [m]")
    bot.set_xlabel("t [s]")
    bot.legend(loc="best", fontsize=7)
    bot.grid(True, lw=0.3)
    bot.ticklabel_format(axis="y", useOffset=False)
    fig.tight_layout()
    return _save(fig, run_dir, "fig5.png")


def write_figures(run_dir, t, P, V, sc, obstacle=None) -> list[Path]:
    """fig3.png, fig4.png, fig5.png in ``run_dir`` from truth (t, P, V); returns their paths.

    V is not used (the figures need positions only); it is taken so that callers pass the
    truth triple of :func:`deploy.analysis.summary.read_truth_csv` unchanged.
    """
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    obstacle = obstacle_from_scenario(sc) if obstacle is None else obstacle
    series = truth_series(t, P, sc, obstacle)
    return [fig3(run_dir, t, P, sc, obstacle, series=series),
            fig4(run_dir, t, P, sc, series=series),
            fig5(run_dir, t, P, sc, obstacle, series=series)]


# --------------------------------------------------------------------------------------------
# ``shoreline plot RUN``: the shell that finds the truth and redraws.

def _run_inputs(source: Path):
    """(scenario, t, P, V) of a run directory (truth.csv + scenario.json) or of a run.mcap (its /truth
    channel and scenario attachment). Raises ValueError with a one-line reason."""
    source = Path(source)
    if source.is_dir() and (source / "truth.csv").is_file() and (source / "scenario.json").is_file():
        t, P, V = read_truth_csv(source / "truth.csv")
        return load_scenario_file(source / "scenario.json"), t, P, V
    if source.is_dir() and (source / "run.mcap").is_file():
        source = source / "run.mcap"
    if source.is_file():
        try:
            rec = open_recording(source)
            return scenario_of(rec), *truth_arrays(rec)
        except RecordingError as exc:
            raise ValueError(str(exc)) from None
    raise ValueError(f"{source}: not a run directory (truth.csv and scenario.json, or run.mcap), a run.mcap "
                     "or a study directory (study.csv)")


def redraw(source, out_dir=None) -> list[Path]:
    """Figs. 3–5 of a run (directory or run.mcap) into ``out_dir`` (default: the run's directory); for a
    study directory (study.csv), the study figures (``deploy.analysis.study_plots``) and the figures of every run
    in it, each in its own directory."""
    source = Path(source)
    if source.is_dir() and (source / "study.csv").is_file():
        runs = sorted(p for p in source.iterdir() if p.is_dir() and ((p / "truth.csv").is_file() or (p / "run.mcap").is_file()))
        if not runs:
            raise ValueError(f"{source}: a study directory with no run in it")
        rows = list(csv.DictReader(open(source / "study.csv", newline="")))
        for r in rows:   # (csv gives strings: the measures back to numbers)
            for k, v in list(r.items()):
                if k not in ("run", "overrides"):
                    try:
                        r[k] = None if v in ("", None) else json.loads(v.lower() if v in ("True", "False") else v)
                    except ValueError:
                        pass
        keys = []
        spec = source / "study.json"
        if spec.is_file():
            keys = [k for k, _ in json.loads(spec.read_text())["vary"] if k != "run.seed"]
        out = Path(out_dir) if out_dir is not None else source
        out.mkdir(parents=True, exist_ok=True)
        figs = write_study_figures(out, rows, keys)
        return figs + [f for r in runs for f in redraw(r, None if out_dir is None else Path(out_dir) / r.name)]
    sc, t, P, V = _run_inputs(source)
    if len(t) == 0:
        raise ValueError(f"{source}: no ground truth recorded")
    out = Path(out_dir) if out_dir is not None else (source if source.is_dir() else source.parent)
    return write_figures(out, t, P, V, sc)


def main(argv: list[str] | None = None) -> int:

    class _Parser(argparse.ArgumentParser):
        def error(self, message: str):  # one line, exit status 2
            raise ValueError(f"{self.prog}: {message}")

    ap = _Parser(prog="shoreline plot", description="redraw Figs. 3-5 of a run directory, a run.mcap or every "
                 "run of a study directory")
    ap.add_argument("run", type=Path, help="run directory, run.mcap, or study directory")
    ap.add_argument("--out", type=Path, default=None, help="where the figures go (default: beside the input)")
    try:
        args = ap.parse_args(argv)
        paths = redraw(args.run, args.out)
    except ValueError as exc:
        msg = str(exc).splitlines()[0]
        print(error_line(msg if msg.startswith("shoreline") else f"shoreline plot: {msg}"), file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0
