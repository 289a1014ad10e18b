"""After a run: summary.json, the figures and the printed table, from the run directory's record."""
from __future__ import annotations

import json
from pathlib import Path

from deploy.analysis.oracle import judge_association, obstacle_from_scenario
from deploy.analysis.summary import format_table, read_truth_csv, truth_rows, write_empty_summary, write_summary
from protocol.scenario import Scenario


def write_report(run_dir: Path, sc: Scenario, *, wall_s: float, mode: str, telemetry: dict | None = None,
                 exit_codes: dict | None = None, figures: bool = True, recording: dict | None = None,
                 interrupted: bool = False) -> dict | None:
    """summary.json (ground truth only) + fig3–5; the world's own counters and the agents' last telemetry
    counters go under ``extra`` for diagnosis. ``interrupted``: the run was stopped by a signal (recorded
    in the summary). With no ground truth (no ``truth.csv`` or no row in it) an interrupted run still
    gets a summary.json saying so (``sim_s`` 0, no segment reached); another run gets none (None)."""
    run_dir = Path(run_dir)
    if truth_rows(run_dir / "truth.csv") == 0:
        if not interrupted:
            return None
        return write_empty_summary(run_dir, sc, wall_s=wall_s, mode=mode, exit_codes=exit_codes)
    world = {}
    if (run_dir / "world.json").exists():
        world = json.loads((run_dir / "world.json").read_text())
    collisions, events = [], []
    ev = run_dir / "events.jsonl"
    if ev.exists():
        for line in ev.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            events.append(rec)
            if rec.get("event") == "collision":
                collisions.append(rec)
    extra = {"world": world, "exit_codes": exit_codes or {}, "recording": recording,
             "agents": {str(k): {"mode": v.get("mode"), "counters": v.get("counters"), "loops": v.get("loops")}
                        for k, v in (telemetry or {}).items()}}
    obstacle = obstacle_from_scenario(sc)
    extra.update(_association_oracle(run_dir, sc, obstacle))
    summary = write_summary(run_dir, sc, collisions=collisions, wall_s=wall_s, mode=mode, extra=extra,
                            obstacle=obstacle, events=events, interrupted=interrupted)
    if figures and truth_rows(run_dir / "truth.csv") >= 2:
        # matplotlib only for the figures (not with --no-figures, nor for the printed table)
        from deploy.analysis.plots import write_figures
        t, P, V = read_truth_csv(run_dir / "truth.csv")
        write_figures(run_dir, t, P, V, sc, obstacle)
    return summary


def _association_oracle(run_dir: Path, sc: Scenario, obstacle) -> dict:
    """``association_errors``, ``segmentation_errors`` and ``association_judged`` per robot
    (``deploy.analysis.oracle.judge_association``) from the agents' telemetry in ``telemetry.jsonl``; empty when
    there is none."""
    tel = run_dir / "telemetry.jsonl"
    if not tel.exists():
        return {}
    recs = []
    for line in tel.read_text().splitlines():
        try:
            recs.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    t, P, _ = read_truth_csv(run_dir / "truth.csv")
    return judge_association(sc, obstacle, t, P, recs)


def format_report(summary: dict) -> str:
    return format_table(summary)
