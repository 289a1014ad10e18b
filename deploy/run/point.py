"""One grid point of a study: its run (no run.mcap) and its row of the study's table.

Apart from ``deploy.run.study`` so that a cluster's task (``deploy.run.cluster``, on a worker) runs the same
call without importing the study that submits it.
"""
from __future__ import annotations

import json
from pathlib import Path

from deploy.run.engine import run_inprocess
from deploy.run.launcher import launch
from protocol.scenario import Scenario

DONE_JSON = "outcome.json"    # in a run directory: the run finished and this is its row


def outcome(run_dir: Path, exit_code: int, overrides: list[str], name: str) -> dict:
    row = {"run": name, "overrides": " ".join(overrides), "exit_code": exit_code}
    path = run_dir / "summary.json"
    if not path.exists():
        return row
    s = json.loads(path.read_text())
    segs = s["segments"]
    row["plan_met"], row["verdict"] = s.get("plan_met"), s.get("verdict")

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


def run_point(sc: Scenario, run_dir: Path, overrides: list[str], clock: str | None, engine: str,
              stop=None) -> dict | None:
    """One grid point's run (no run.mcap) and its row, also left in ``run_dir/outcome.json``
    (the mark of a finished point for a resume). ``stop`` (``deploy.run.lifecycle.StopRequest``):
    once set, the run is stopped and the point gets no row (a resume runs it again)."""
    run = run_inprocess if engine == "inprocess" else launch
    res = run(sc, run_dir, progress=False, clock=clock, record=False, stop=stop)
    if stop is not None and stop.is_set():
        print(f"{run_dir.name}  interrupted: not counted, run again on resume", flush=True)
        return None
    row = outcome(run_dir, res.exit_code, overrides, run_dir.name)
    (run_dir / DONE_JSON).write_text(json.dumps(row))
    return row
