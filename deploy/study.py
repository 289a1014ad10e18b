"""``shoreline study``: run a scenario over a grid of overrides and tabulate the outcomes.

    shoreline study deploy/scenarios/square4.toml --vary link.delay_s=0,0.05,0.1 --vary link.loss=0,0.2

Every grid point is a full multi-process run (its own run directory under the study directory, its own
ports and run id); ``study.csv`` gets one row per run with the overrides and the ground-truth outcome:
the worst final d_c and shape errors over the plan's segments, the slowest d_c settling, min(d_c − Z),
collisions, V_A monotonicity, and the agents' link counters. Runs are sequential (one formation at a
time keeps the machine's timing honest) and, in lockstep, reproducible from the seed.
"""
from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

from protocol.scenario import Scenario

COLUMNS = ("run", "overrides", "exit_code", "max_dc_err_pct", "max_s_err_pct", "max_pair_err_pct", "max_dc_settle_s",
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


def grid(vary: list[tuple[str, list[str]]]) -> list[list[str]]:
    """The cartesian product as lists of ``--set`` assignments."""
    keys = [k for k, _ in vary]
    return [[f"{k}={v}" for k, v in zip(keys, combo)] for combo in itertools.product(*(vs for _, vs in vary))]


def outcome(run_dir: Path, exit_code: int, overrides: list[str], name: str) -> dict:
    row = {"run": name, "overrides": " ".join(overrides), "exit_code": exit_code}
    path = run_dir / "summary.json"
    if not path.exists():
        return row
    s = json.loads(path.read_text())
    segs = s["segments"]

    def worst(f):
        vals = [f(g) for g in segs if g.get("dc_final") is not None]
        return max(vals) if vals else None

    row["max_dc_err_pct"] = worst(lambda g: 100 * abs(g["dc_final"] - g["dc_desired"]) / g["dc_desired"])
    row["max_s_err_pct"] = worst(lambda g: max(100 * abs(a - b) / abs(b) for a, b in zip(g["s_final"], g["s_desired"])))
    row["max_pair_err_pct"] = worst(lambda g: 100 * g["pair_error_final"])
    settles = [g["dc_settle_s"] for g in segs]
    row["max_dc_settle_s"] = None if any(x is None for x in settles) else max(settles)
    row["min_dc_minus_Z_m"] = s.get("min_dc_minus_Z")
    row["collisions"] = s.get("collisions")
    row["lyapunov_monotone"] = s.get("lyapunov_monotone")
    row["wall_s"] = s.get("wall_s")
    lost = delivered = 0
    for agent in (s.get("agents") or {}).values():
        c = agent.get("counters") or {}
        lost += c.get("link_lost", 0)
        delivered += c.get("link_delivered", 0)
    row["link_lost"], row["link_delivered"] = lost, delivered
    return row


def run_study(scenario_path: Path, base_overrides: list[str], vary: list[tuple[str, list[str]]], out: Path,
              load, clock: str | None = None) -> list[dict]:
    """``load(path, overrides) -> Scenario`` validates every grid point before anything starts."""
    from deploy.launcher import launch
    points = grid(vary)
    scenarios: list[tuple[list[str], Scenario]] = [(p, load(scenario_path, base_overrides + p)) for p in points]
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(out / "study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for i, (over, sc) in enumerate(scenarios):
            name = f"run{i:02d}"
            res = launch(sc, out / name, progress=False, clock=clock)
            row = outcome(out / name, res.exit_code, over, name)
            rows.append(row)
            w.writerow(row)
            f.flush()
            print(format_row(row), flush=True)
    return rows


def format_row(row: dict) -> str:
    def f(x, spec=".2f"):
        return "-" if x is None else (format(x, spec) if isinstance(x, float) else str(x))
    return (f"{row['run']}  {row['overrides'] or '(base)':40s}  dc err {f(row.get('max_dc_err_pct'))} %  "
            f"s err {f(row.get('max_s_err_pct'))} %  pair err {f(row.get('max_pair_err_pct'))} %  settle {f(row.get('max_dc_settle_s'))} s  "
            f"min dc-Z {f(row.get('min_dc_minus_Z_m'), '.3f')} m  coll {f(row.get('collisions'))}  "
            f"lost {f(row.get('link_lost'))}/{f((row.get('link_lost') or 0) + (row.get('link_delivered') or 0))}")
