"""The Foxglove layout of a run, generated for its number of robots (``foxglove-layout.json`` in the run
directory; the launcher writes it beside ``run.mcap``).

The template is ``deploy/foxglove/shoreline-layout.json`` (the panels, their arrangement and style, made
for N = 3): a 3-D panel (every robot's scan, the frames, the obstacle, the discs, the desired
formation), plots of d_c (every robot's estimate and the truth), Z and s (robot 0's estimate and the
truth), the supervisor modes of every robot, the event log. ``layout_for(n)`` rewrites the per-robot
entries for robots 0..n-1. The ``/raw/<key>`` channels (the exact received bytes, encoding
``shoreline-msgpack``, for ``shoreline replay``) have no schema a viewer can decode: no panel names
them, so they stay out of the default view.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

TEMPLATE = Path(__file__).resolve().parents[1] / "foxglove" / "shoreline-layout.json"
LAYOUT_NAME = "foxglove-layout.json"
MAX_SHAPE_PLOTS = 6        # shape variables plotted (N = 3 has 3; N = 10 has 17)


def layout_for(n_robots: int, n_shape: int | None = None) -> dict:
    """The template layout with a scan layer and a mode row for each of ``n_robots`` robots, every robot's
    d_c estimate on the d_c plot, and the first ``min(n_shape, MAX_SHAPE_PLOTS)`` shape variables
    (``n_shape`` default 2N − 3) estimated by robot 0 and true."""
    if n_robots < 1:
        raise ValueError(f"n_robots: must be >= 1, got {n_robots}")
    n_shape = 2 * n_robots - 3 if n_shape is None else n_shape
    layout = json.loads(TEMPLATE.read_text(encoding="utf-8"))
    panels = layout["configById"]
    three_d = next(cfg for name, cfg in panels.items() if name.startswith("3D!"))
    scan_style = next(v for k, v in three_d["topics"].items() if k.endswith("/scan"))
    three_d["topics"] = {**{f"/robot_{k}/scan": copy.deepcopy(scan_style) for k in range(n_robots)},
                         **{k: v for k, v in three_d["topics"].items() if not k.startswith("/robot_")}}

    def path(value: str, label: str | None = None) -> dict:
        p = {"value": value, "enabled": True, "timestampMethod": "receiveTime"}
        return p if label is None else {**p, "label": label}

    panels["Plot!dc"]["title"] = "d_c: every robot's estimate and the truth"
    panels["Plot!dc"]["paths"] = ([path(f"/robot_{k}/telemetry.estimates.d_c", f"d_c est. robot {k} [m]")
                                   for k in range(n_robots)] + [path("/truth.d_c_m", "d_c truth [m]")])
    shown = range(max(0, min(n_shape, MAX_SHAPE_PLOTS)))
    panels["Plot!s"]["paths"] = ([path(f"/robot_0/telemetry.estimates.s[{i}]", f"s{i} est. robot 0") for i in shown]
                                 + [path(f"/truth.s[{i}]", f"s{i} truth") for i in shown])
    panels["StateTransitions!modes"]["paths"] = [
        {"value": f"/robot_{k}/telemetry.mode", "timestampMethod": "receiveTime"} for k in range(n_robots)]
    return layout


def write_layout(run_dir: Path, n_robots: int) -> Path:
    path = Path(run_dir) / LAYOUT_NAME
    path.write_text(json.dumps(layout_for(n_robots), indent=1) + "\n", encoding="utf-8")
    return path
