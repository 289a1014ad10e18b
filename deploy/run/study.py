"""``shoreline study``: run a scenario over a grid of overrides and tabulate the outcomes.

    shoreline study deploy/scenarios/square4.toml --vary link.delay_s=0,0.05,0.1 --vary link.loss=0,0.2

Every grid point is a full run (its own run directory under the study directory, its own run id): on
the in-process engine by default (``deploy.run.engine``, lockstep only, truth byte-identical to the
processes'), or with ``--engine processes`` a multi-process run with its own ports. ``study.csv`` gets
one row per run with the overrides and the ground-truth outcome: the worst final d_c and shape errors
over the plan's segments, the slowest d_c settling, min(d_c − Z), collisions, V_A monotonicity, and the
agents' link counters. Runs are sequential by default (one formation at a time keeps the machine's
timing honest) and, in lockstep, reproducible from the seed.

``--seeds N`` runs every grid point with ``run.seed`` = 1 … N; ``study_summary.csv`` then has one row
per grid point over its seeds: success rate (no collision, exit 0, every final d_c and pairwise
distance within 2 %), mean and worst final errors and settling time, min(d_c − Z), collisions.

``--jobs J`` runs J grid points at a time on this host (each its own run id and ports; in process, J
worker processes, spawned); ``--dask ADDRESS`` runs each grid point as a task on a Dask cluster
instead (``deploy.run.cluster``: the task carries the scenario, the client writes the run directory it
returns, so the study directory is the same wherever the points ran); an interrupted study run
again with the same ``--out`` skips the grid points already finished (resume); the figures
(``study_<field>.png``: final d_c error, worst pairwise error, settle time and success rate against each
varied field, mean and 95 % interval over seeds) come from ``deploy.analysis.study_plots``.
"""
from __future__ import annotations

import csv
import itertools
import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

from deploy.analysis.summary import PLAN_MET_PCT, succeeded  # noqa: F401  (PLAN_MET_PCT re-exported)
from deploy.params import resolve_scenario
from deploy.run.cluster import CONNECT_TIMEOUT_S, connect, run_on_cluster, write_run_dir
from deploy.run.engine import ENGINES
from deploy.run.lifecycle import PARENT_ENV, StopRequest, die_with_parent
from deploy.run.point import DONE_JSON, outcome, run_point  # noqa: F401  (outcome re-exported)
from protocol.scenario import Scenario

COLUMNS = ("run", "overrides", "exit_code", "plan_met", "verdict", "max_dc_err_pct", "max_s_err_pct", "max_pair_err_pct", "max_dc_settle_s",
           "min_dc_minus_Z_m", "collisions", "lyapunov_monotone", "link_lost", "link_delivered", "wall_s")


def parse_vary(items: list[str]) -> list[tuple[str, list[str]]]:
    """``section.key=v1,v2,...`` → (key, [v1, v2, ...]); raises ValueError naming a bad item."""
    out = []
    for item in items:
        if "=" not in item or not item.split("=", 1)[1]:
            raise ValueError(f"--vary {item!r}: expected section.key=v1,v2,...")
        key, vals = item.split("=", 1)
        out.append((key.strip(), [v.strip() for v in vals.split(",") if v.strip()]))
    return out


SCENARIO_KEY = "scenario"
"""A pseudo-field of ``--vary``: scenario files (or bundled names such as ``square4``), e.g. to sweep N."""


def scenario_path_of(value: str) -> Path:
    """A ``--vary scenario=`` value as a file: a path, or the name of a bundled scenario."""
    return resolve_scenario(value)


def split_point(scenario_path: Path, assignments: list[str]) -> tuple[Path, list[str]]:
    """(scenario file, ``--set`` overrides) of a grid point: a ``scenario=`` assignment picks the file."""
    rest = []
    for a in assignments:
        if a.startswith(SCENARIO_KEY + "="):
            scenario_path = scenario_path_of(a.split("=", 1)[1])
        else:
            rest.append(a)
    return scenario_path, rest


def grid(vary: list[tuple[str, list[str]]]) -> list[list[str]]:
    """The cartesian product as lists of ``--set`` assignments."""
    keys = [k for k, _ in vary]
    return [[f"{k}={v}" for k, v in zip(keys, combo)] for combo in itertools.product(*(vs for _, vs in vary))]


def _die_with_study(pid: int) -> None:
    """A ``--jobs`` pool worker ends with the study process ``pid``, even a SIGKILLed one, as a launcher's
    children do (``deploy.run.lifecycle.die_with_parent``): no grid point runs on with nobody to collect it."""
    os.environ[PARENT_ENV] = str(pid)
    die_with_parent()


STUDY_JSON = "study.json"     # what the study is (scenario, fixed overrides, grid): a resume must match it


class StudyMismatch(ValueError):
    """The output directory holds a different study (resume refused)."""


class StudyIncomplete(Exception):
    """Grid points failed on the cluster (``--dask``): the tables hold the others; a resume runs them."""


def run_study(scenario_path: Path, base_overrides: list[str], vary: list[tuple[str, list[str]]], out: Path,
              load, clock: str | None = None, jobs: int = 1, figures: bool = True,
              faults: list[str] = (), engine: str = "inprocess", stop=None, dask: str | None = None,
              dask_timeout_s: float | None = None) -> list[dict]:
    """``load(path, overrides) -> Scenario`` validates every grid point before anything starts.

    ``jobs`` runs at a time, each with its own run id and ports (the launcher picks them). Resume: a
    run directory with ``outcome.json`` is a finished grid point and is not run again, provided the
    directory's ``study.json`` describes the same study (else :class:`StudyMismatch`). ``study.csv``
    and ``study_summary.csv`` are rewritten in grid order at the end; ``figures`` draws the study
    figures (``deploy.analysis.study_plots``). ``engine``: ``"inprocess"`` (``deploy.run.engine``, lockstep only; J
    runs at a time are J processes) or ``"processes"`` (``deploy.run.launcher``). ``stop``
    (``deploy.run.lifecycle.StopRequest``): once set, no further grid point starts, the running ones are
    stopped, and an interrupted point gets no ``outcome.json`` (a resume runs it again); the table holds
    the points finished so far.

    ``dask``: a Dask scheduler's address (``deploy.run.cluster``): every grid point to be run is a task
    there instead (``jobs`` is then unused), its run directory written here as it arrives; an
    unreachable scheduler is a ``deploy.run.cluster.ClusterError`` before the study directory is touched,
    and points that failed there a ``StudyIncomplete`` after the tables are written."""
    if engine not in ENGINES:
        raise ValueError(f"engine: {engine!r} is not one of {', '.join(ENGINES)}")
    with ExitStack() as stack:
        client = None
        if dask is not None:
            client = connect(dask, CONNECT_TIMEOUT_S if dask_timeout_s is None else dask_timeout_s)
            stack.callback(client.close)
        return _run_study(scenario_path, base_overrides, vary, out, load, clock, jobs, figures, faults, engine,
                          stop, client)


def _run_study(scenario_path, base_overrides, vary, out, load, clock, jobs, figures, faults, engine, stop,
               client) -> list[dict]:
    points = grid(vary)
    scenarios: list[tuple[list[str], Scenario]] = [(p, load(*split_point(scenario_path, base_overrides + p)))
                                                   for p in points]
    out.mkdir(parents=True, exist_ok=True)
    _claim_study_dir(out, {"scenario": str(resolve_scenario(scenario_path).resolve()),
                           "overrides": list(base_overrides), "vary": [[k, list(v)] for k, v in vary],
                           "clock": clock, "faults": list(faults)})
    rows, todo = _finished_rows(out, len(scenarios))
    stop = stop if stop is not None else StopRequest()
    failures = _run_points(scenarios, todo, rows, out, clock, jobs, engine, stop, client)
    rows_done = [r for r in rows if r is not None]
    _write_tables(out, rows_done, vary, figures, stop)
    if failures:
        raise StudyIncomplete(f"{len(failures)} of {len(scenarios)} grid points failed on the cluster (first, "
                              f"{failures[0]}); the tables hold the rest: run the study again with --out {out} "
                              "to resume")
    return rows_done


def _claim_study_dir(out: Path, spec: dict) -> None:
    """Write ``study.json``, unless ``out`` holds another study's (``StudyMismatch``)."""
    spec_path = out / STUDY_JSON
    if spec_path.exists():
        old = json.loads(spec_path.read_text())
        if old != spec:
            raise StudyMismatch(f"{out}: holds a different study ({spec_path}); use another --out")
    spec_path.write_text(json.dumps(spec, indent=2))


def _finished_rows(out: Path, n_points: int) -> tuple[list[dict | None], list[int]]:
    """(each grid point's row if an earlier run of the study finished it, else None; the others' indices)."""
    rows: list[dict | None] = [None] * n_points
    todo = []
    for i in range(n_points):
        done = out / f"run{i:02d}" / DONE_JSON
        if done.exists():
            rows[i] = json.loads(done.read_text())
            print(f"{rows[i]['run']}  (done before: not run again)", flush=True)
        else:
            todo.append(i)
    return rows, todo


def _run_points(scenarios, todo: list[int], rows: list[dict | None], out: Path, clock, jobs, engine, stop,
                client) -> list[str]:
    """Run the grid points ``todo`` (on the cluster, in a pool of processes or of threads), each row into
    ``rows`` as it comes; the cluster's failed points (none elsewhere)."""

    def one(i: int) -> dict | None:
        if stop.is_set():
            return None
        over, sc = scenarios[i]
        row = run_point(sc, out / f"run{i:02d}", over, clock, engine, stop)
        if row is not None:
            print(format_row(row), flush=True)
        return row

    failures: list[str] = []
    if client is not None:

        def arrived(i: int, res: dict) -> None:
            write_run_dir(out / f"run{i:02d}", res["files"], last=DONE_JSON)
            rows[i] = res["row"]
            print(format_row(rows[i]), flush=True)

        failures = run_on_cluster(client, {i: (f"run{i:02d}", scenarios[i][0], scenarios[i][1]) for i in todo},
                                  clock, engine, stop, arrived)
    elif engine == "inprocess" and jobs > 1 and len(todo) > 1:
        # one process per grid point at a time (the GIL would serialise threads): spawn, never fork
        with ProcessPoolExecutor(max_workers=int(jobs), mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_die_with_study, initargs=(os.getpid(),)) as pool:
            futs = {i: pool.submit(run_point, scenarios[i][1], out / f"run{i:02d}", scenarios[i][0], clock, engine)
                    for i in todo}
            for i in todo:
                rows[i] = futs[i].result()
                print(format_row(rows[i]), flush=True)
    else:
        with ThreadPoolExecutor(max_workers=max(1, int(jobs))) as pool:
            for i, row in zip(todo, pool.map(one, todo)):
                rows[i] = row
    return failures


def _write_tables(out: Path, rows_done: list[dict], vary, figures: bool, stop: StopRequest) -> None:
    """study.csv, study_summary.csv (printed when a point has several runs) and, with ``figures`` and no
    stop requested by then, the study's figures."""
    with open(out / "study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows_done)
    agg = write_aggregate(out, rows_done)
    if any(a["runs"] > 1 for a in agg):
        print(format_aggregate(agg), flush=True)
    if figures and not stop.is_set():
        # matplotlib only for the study's figures
        from deploy.analysis.study_plots import write_study_figures
        for path in write_study_figures(out, rows_done, [k for k, _ in vary if k != "run.seed"]):
            print(f"figure: {path}", flush=True)


SUMMARY_COLUMNS = ("point", "runs", "success", "dc_err_pct_mean", "dc_err_pct_worst", "pair_err_pct_mean",
                   "pair_err_pct_worst", "settle_s_mean", "settle_s_worst", "min_dc_minus_Z_m", "collisions")
def study_exit_code(rows: list[dict]) -> int:
    """The study's exit status from its runs' (``shoreline run``'s): 3 if any run collided or lost its
    formation, else 4 if any missed its plan, else 1 if any failed otherwise, else 0."""
    codes = {r.get("exit_code") for r in rows}
    for code in (3, 4):
        if code in codes:
            return code
    return 0 if codes <= {0} else 1


def verdict_counts(rows: list[dict]) -> str:
    """"3 plan met, 1 missed, 0 collision or formation lost, 0 failed" (by exit status)."""
    n = {c: sum(1 for r in rows if r.get("exit_code") == c) for c in (0, 4, 3)}
    failed = len(rows) - sum(n.values())
    return f"{n[0]} plan met, {n[4]} missed, {n[3]} collision or formation lost, {failed} failed"


def _point(overrides: str) -> str:
    """A row's grid point: its overrides without the seed."""
    return " ".join(o for o in overrides.split() if not o.startswith("run.seed=")) or "(base)"


def aggregate(rows: list[dict]) -> list[dict]:
    """One entry per grid point over its seeds: success rate, mean and worst of the final errors and the
    settling time (a run that never settles counts as infinitely slow), min(d_c − Z), collisions."""
    points: dict[str, list[dict]] = {}
    for r in rows:
        points.setdefault(_point(r["overrides"]), []).append(r)
    out = []
    for name, rs in points.items():
        def vals(key):
            return [float("inf") if r.get(key) is None else float(r[key]) for r in rs]

        dc, pair, settle = vals("max_dc_err_pct"), vals("max_pair_err_pct"), vals("max_dc_settle_s")
        mins = [r["min_dc_minus_Z_m"] for r in rs if r.get("min_dc_minus_Z_m") is not None]
        out.append({"point": name, "runs": len(rs), "success": sum(succeeded(r) for r in rs) / len(rs),
                    "dc_err_pct_mean": sum(dc) / len(dc), "dc_err_pct_worst": max(dc),
                    "pair_err_pct_mean": sum(pair) / len(pair), "pair_err_pct_worst": max(pair),
                    "settle_s_mean": sum(settle) / len(settle), "settle_s_worst": max(settle),
                    "min_dc_minus_Z_m": min(mins) if mins else None,
                    "collisions": sum(r.get("collisions") or 0 for r in rs)})
    return out


def write_aggregate(out: Path, rows: list[dict]) -> list[dict]:
    agg = aggregate(rows)
    with open(out / "study_summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        w.writeheader()
        w.writerows(agg)
    return agg


def format_aggregate(agg: list[dict]) -> str:
    def f(x, spec=".2f"):
        return "-" if x is None else format(x, spec)
    lines = [f"{'point':40s}  runs  success  dc err % mean/worst  pair err % mean/worst  settle s mean/worst  "
             f"min dc-Z m  coll"]
    for a in agg:
        lines.append(f"{a['point']:40s}  {a['runs']:4d}  {100 * a['success']:6.0f}%  "
                     f"{f(a['dc_err_pct_mean']):>8s} / {f(a['dc_err_pct_worst']):<8s}  "
                     f"{f(a['pair_err_pct_mean']):>8s} / {f(a['pair_err_pct_worst']):<10s}  "
                     f"{f(a['settle_s_mean']):>7s} / {f(a['settle_s_worst']):<9s}  "
                     f"{f(a['min_dc_minus_Z_m'], '.3f'):>9s}  {a['collisions']}")
    return "\n".join(lines)


def format_row(row: dict) -> str:
    def f(x, spec=".2f"):
        return "-" if x is None else (format(x, spec) if isinstance(x, float) else str(x))
    return (f"{row['run']}  {row['overrides'] or '(base)':40s}  dc err {f(row.get('max_dc_err_pct'))} %  "
            f"s err {f(row.get('max_s_err_pct'))} %  pair err {f(row.get('max_pair_err_pct'))} %  settle {f(row.get('max_dc_settle_s'))} s  "
            f"min dc-Z {f(row.get('min_dc_minus_Z_m'), '.3f')} m  coll {f(row.get('collisions'))}  "
            f"lost {f(row.get('link_lost'))}/{f((row.get('link_lost') or 0) + (row.get('link_delivered') or 0))}")
