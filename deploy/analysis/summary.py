"""Run summary: read ``truth.csv``, score the run against its plan, write ``summary.json``.

Everything here is computed from GROUND TRUTH (lab-frame positions and inertial velocities recorded by
the world at the control rate), through :mod:`deploy.analysis.oracle` — never from what the agents estimated.

``summary.json`` has exactly these top-level keys (plus any ``extra`` the caller adds)::

    segments            list, one entry per plan segment (below)
    min_dc_minus_Z      min over samples of d_c − Z(s) (m); > 0 is the paper's safety condition (12)
                        (degraded runs: of the formation there was at each sample, ≥ 3 robots)
    min_robot_robot     min centre distance over all pairs and samples (m); contact at 2·radius
    min_robot_boundary  min SIGNED centre-to-exact-boundary distance (m, < 0 inside); contact at radius
    collisions          contact count reported by the world (null if the caller did not say)
    lyapunov_monotone   every segment's lyapunov_monotone (segments without samples are skipped)
    sim_s               last sample time (s)
    wall_s              wall-clock length of the run (s), as passed by the caller
    mode                how the run was executed (defaults to ``run.clock``)
    seed                ``run.seed``
    plan_met            every reached segment ended with d_c and every pair distance within
                        plan_tolerance_pct (``run.plan_tolerance_pct``, %) of the plan (:func:`plan_verdict`)
    verdict             one line: "PLAN MET" or "PLAN MISSED: <segment, figure, by how much>"
                        ("INTERRUPTED ..." for a run stopped by a signal: not scored)
    verdict_notes       what the verdict left out (segments not reached, cut short, too few robots) and
                        what makes the run less than it claims (a lockstep world that went on without
                        an agent's command: not reproducible)
    interrupted         the run was stopped by a signal before its end
    degraded            null, or for a run that lost robots (the world's agent_lost / agent_back
                        events): ``lost`` (robot, t, event), ``intervals`` (who was in the formation
                        when), ``members_final``, ``survivors_min_boundary_m`` / ``_max_`` (signed
                        boundary distance of the final members from the first loss on)

and per segment (a segment that ends with robots missing is scored for the formation of its end:
``members`` lists them, ``s_desired`` is the plan's shape with the others removed, V_A is not scored)::

    t_start, t_end      s; t_end = next segment's start (the run's end for the last one, or if sooner)
    reached             the run's duration reaches the segment's start (False: no figures, not scored)
    dc_desired, s_desired   the plan's d⁰ (m) and s⁰ (m / rad)
    dc_final, s_final       truth at the last sample of the segment
    pair_error_final        worst relative error of all pairwise robot distances there against the
                            desired configuration ρ(s⁰); pair_deviation_final_m the same in metres
    dc_settle_s, s_settle_s time after t_start from which the value stays within SETTLE_REL (2 %) of
                            the desired one until the segment's end (s: every component, angles too);
                            null if it is not within the band at the segment's last sample
    lyapunov_monotone   V_A of (13) never rises inside the segment by more than the tolerance
    lyapunov_max_increase   max over samples of V_A(t) − min_{t' ≤ t} V_A(t') inside the segment

V_A depends on the target, so it jumps at plan switches; monotonicity is only asked for inside a
segment. The rise is measured against the running minimum, so a slow creep made of steps each below
the tolerance is still caught. Tolerance at a sample: ``LYAPUNOV_RTOL·|running min| + LYAPUNOV_ATOL``.
Non-finite values (inf, nan) become ``null`` in the JSON; a segment whose V_A is ever infinite
(state outside the admissible set) is not monotone and has ``lyapunov_max_increase = null``.
"""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from agent.membership import reduced_plan
from agent.shape import body_positions, shape_from_positions, size
from deploy.analysis.oracle import lyapunov_series, obstacle_from_scenario, truth_series
from world.node import truth_header     # the world writes truth.csv: one definition of its header

SETTLE_REL = 0.02
"""Settling band: |x − x⁰| ≤ SETTLE_REL·|x⁰| (Table II targets are all non-zero)."""
LYAPUNOV_RTOL = 1e-3
"""Relative tolerance on a rise of V_A inside a segment. The product is a sampled-data controller (50 Hz,
zero-order hold): right after a plan switch, where ṡ = 0 and so V̇_A = 0 in continuous time, holding the
switch's large shape force for one tick raises V_A by a second-order amount — measured 9.2e-3 on
V_A = 11.4 (0.08 %) at the paper plan's 14 s switch. 0.1 % of V_A admits that and nothing larger; the
exact in-process loop (tests/closed_loop.py) is held to strict monotonicity instead."""
LYAPUNOV_ATOL = 1e-6
"""Absolute tolerance on a rise of V_A (dimensionless V_A units): CSV rounding and integration noise."""

TRUTH_CSV = "truth.csv"
SUMMARY_JSON = "summary.json"
TOP_KEYS = ("segments", "min_dc_minus_Z", "min_robot_robot", "min_robot_boundary", "collisions",
            "lyapunov_monotone", "sim_s", "wall_s", "mode", "seed", "degraded", "plan_met", "verdict",
            "verdict_notes", "plan_tolerance_pct", "interrupted")
SEGMENT_KEYS = ("t_start", "t_end", "reached", "dc_desired", "s_desired", "dc_final", "s_final", "pair_error_final",
                "pair_deviation_final_m", "dc_settle_s",
                "s_settle_s", "lyapunov_monotone", "lyapunov_max_increase")


# ------------------------------------------------------------------------------------------- truth.csv


def read_truth_csv(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (T,) s, P (T, N, 2) m, V (T, N, 2) m/s), lab frame, from a truth.csv.

    The header must be exactly :func:`truth_header` (whitespace around names ignored); a file with a
    header and no rows gives T = 0.
    """
    path = Path(path)
    with path.open("r", encoding="utf-8") as fh:
        header = fh.readline()
    names = [c.strip() for c in header.strip().split(",")]
    if len(names) < 5 or (len(names) - 1) % 4 != 0:
        raise ValueError(f"{path}: header must be t followed by 4 columns per robot, got {len(names)} columns")
    n = (len(names) - 1) // 4
    expected = truth_header(n)
    for k, (got, want) in enumerate(zip(names, expected)):
        if got != want:
            raise ValueError(f"{path}: column {k + 1} must be {want!r}, got {got!r}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "input contained no data" for a header-only file
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=float)
    if data.size == 0:
        data = np.zeros((0, len(names)))
    if data.shape[1] != len(names):
        raise ValueError(f"{path}: rows have {data.shape[1]} columns, header has {len(names)}")
    t = data[:, 0].copy()
    block = data[:, 1:].reshape(-1, n, 4)
    return t, block[:, :, 0:2].copy(), block[:, :, 2:4].copy()


def write_truth_csv(path, t, P, V, fmt: str = "%.10g") -> None:
    """Write (t, P, V) in the truth.csv format (what :func:`read_truth_csv` reads)."""
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    V = np.asarray(V, dtype=float)
    n = P.shape[1]
    data = np.concatenate([t[:, None], np.concatenate([P, V], axis=2).reshape(len(t), 4 * n)],
                          axis=1)
    np.savetxt(path, data, delimiter=",", header=",".join(truth_header(n)), comments="", fmt=fmt)


# ------------------------------------------------------------------------------------------ cores
def settle_time(t, x, x_desired, t_start: float, rel: float = SETTLE_REL):
    """Time after ``t_start`` (s) from which ``x`` stays within ``rel·|x_desired|`` of ``x_desired``
    up to the last sample, or None if it is outside the band at the last sample (or there are no
    samples). ``x`` (T,) or (T, n): for a vector every component must be inside its own band.

    Sample-based: the answer is the time of the first sample of the final run of in-band samples.
    """
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        return None
    x = np.asarray(x, dtype=float).reshape(len(t), -1)
    x0 = np.asarray(x_desired, dtype=float).reshape(1, -1)
    inside = np.all(np.abs(x - x0) <= rel * np.abs(x0), axis=1)
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t[first] - t_start)


def lyapunov_rise(v, rtol: float = LYAPUNOV_RTOL, atol: float = LYAPUNOV_ATOL) -> tuple[bool, float]:
    """(monotone, max_rise) of a V_A series that should be non-increasing.

    max_rise = max_j (v_j − min_{i≤j} v_i) ≥ 0; monotone is True when at every sample the rise is
    within ``rtol·|running min| + atol``. Any non-finite value gives (False, inf) — or (False, nan)
    when the series is infinite throughout — so that the caller can tell it apart.
    """
    v = np.asarray(v, dtype=float)
    if v.size == 0:
        return True, 0.0
    if not np.all(np.isfinite(v)):
        return False, (math.inf if np.any(np.isfinite(v)) else math.nan)
    running_min = np.minimum.accumulate(v)
    rise = v - running_min
    ok = bool(np.all(rise <= rtol * np.abs(running_min) + atol))
    return ok, float(rise.max())


LOST_M = 10.0   # a run whose final d_c or a pair distance is this far off its plan lost the formation
SAFE_HOLD_MIN_M = 0.3   # survivors too few for a formation hold at least this far off the boundary


def verdict(summary: dict) -> tuple[int, str]:
    """How the run went, as the exit status of ``shoreline run``: (0, "") when no body touched another
    or the boundary, the formation is still there at the end and the plan was met (``plan_met``);
    (3, one-line reason) for a collision, or for a final d_c or pairwise distance more than ``LOST_M``
    from the plan (formation lost); (4, the verdict line) when the plan was missed."""
    n = summary.get("collisions") or 0
    if n:
        return 3, f"{n} collision(s) (see events.jsonl)"
    deg = summary.get("degraded")
    if deg and len(deg["members_final"]) < 3:      # too few for a formation: they must hold safely off
        lo, hi = deg.get("survivors_min_boundary_m"), deg.get("survivors_max_boundary_m")
        if lo is not None and not (SAFE_HOLD_MIN_M <= lo and hi <= LOST_M):
            return 3, (f"degraded unsafely: the survivors came {lo:.2f} .. {hi:.2f} m from the boundary "
                       f"(safe: {SAFE_HOLD_MIN_M} .. {LOST_M} m)")
        return 0, ""
    last = [g for g in summary["segments"] if g.get("dc_final") is not None]
    if last:
        g = last[-1]
        if abs(g["dc_final"] - g["dc_desired"]) > LOST_M:
            return 3, f"formation lost: final d_c {g['dc_final']:.1f} m against {g['dc_desired']:.2f} m planned"
        if g.get("pair_deviation_final_m") is not None and g["pair_deviation_final_m"] > LOST_M:
            return 3, f"formation lost: a pair distance is {g['pair_deviation_final_m']:.1f} m off the plan at the end"
    if summary.get("plan_met") is False:
        return 4, summary.get("verdict") or "PLAN MISSED"
    return 0, ""


PLAN_MET_PCT = 2.0   # a run "succeeds" with no collision, exit 0 and every final d_c and pair distance within this


def succeeded(r: dict) -> bool:
    """A run "succeeds": exit 0 (no collision, formation kept, the plan met: ``shoreline run``'s verdict,
    against the scenario's ``run.plan_tolerance_pct``). A row written before the verdict existed (no
    ``plan_met``): exit 0, no collision, every final d_c and pair distance within PLAN_MET_PCT."""
    if r.get("plan_met") is not None:
        return bool(r.get("exit_code") == 0 and r["plan_met"] and r.get("collisions") == 0)
    return bool(r.get("exit_code") == 0 and r.get("collisions") == 0 and r.get("max_dc_err_pct") is not None
                and r["max_dc_err_pct"] <= PLAN_MET_PCT and r.get("max_pair_err_pct") is not None
                and r["max_pair_err_pct"] <= PLAN_MET_PCT)


def plan_verdict(segments: list[dict], tolerance_pct: float, t_run_end: float,
                 interrupted: bool = False, sim_s: float | None = None) -> tuple[bool, str, list[str]]:
    """(plan met, the verdict line, notes). Every reached segment with figures must end with its d_c
    and its worst pair distance (``pair_error_final``) within ``tolerance_pct`` % of the plan's; the
    line names the first segment that does not, which figure, and by how much. Segments not reached
    (a ``run.duration_s`` shorter than the plan), and segments that end with fewer than 3 robots, are
    left out with a note; a segment cut short by the run's end is scored at the cut, with a note."""
    notes: list[str] = []
    unreached = [k for k, g in enumerate(segments) if g.get("reached") is False]
    if unreached:
        notes.append(f"segment{'s' if len(unreached) > 1 else ''} {', '.join(map(str, unreached))} "
                     f"(from {segments[unreached[0]]['t_start']:g} s) not reached in {t_run_end:g} s: "
                     "left out of the verdict")
    if interrupted:
        at = "" if sim_s is None else f" at {sim_s:.2f} s"
        return False, f"INTERRUPTED{at}: the run was stopped before its end (not scored)", notes
    misses: list[str] = []
    scored = 0
    for k, g in enumerate(segments):
        if g.get("reached") is False:
            continue
        members = g.get("members")
        if members is not None and len(members) < 3:
            notes.append(f"segment {k} ended with robots {members}: too few for a formation, not scored")
            continue
        if g.get("dc_final") is None:
            notes.append(f"segment {k}: no ground truth sample, not scored")
            continue
        scored += 1
        if k + 1 == len(segments) or segments[k + 1].get("reached") is False:
            planned_end = segments[k + 1]["t_start"] if k + 1 < len(segments) else None
            if planned_end is not None and g["t_end"] < planned_end:
                notes.append(f"segment {k} cut short at {g['t_end']:g} s (planned to {planned_end:g} s): "
                             "scored at the cut")
        where = f"segment {k} ({g['t_start']:g}-{g['t_end']:g} s)"
        dc_err = 100.0 * abs(g["dc_final"] - g["dc_desired"]) / g["dc_desired"]
        if dc_err > tolerance_pct:
            misses.append(f"{where} final d_c {g['dc_final']:.3f} m against {g['dc_desired']:.3f} m planned, "
                          f"{dc_err:.1f} % off")
        pair = g.get("pair_error_final")
        if pair is not None and 100.0 * pair > tolerance_pct:
            misses.append(f"{where} worst pair distance {100.0 * pair:.1f} % off the planned shape")
    if misses:
        more = f" (+{len(misses) - 1} more)" if len(misses) > 1 else ""
        return False, f"PLAN MISSED: {misses[0]}; tolerance {tolerance_pct:g} %{more}", notes
    if not scored:
        return False, "PLAN MISSED: no segment could be scored", notes
    return True, "PLAN MET", notes


def pair_distance_error(positions: np.ndarray, s_desired, absolute: bool = False) -> float:
    """Worst relative error of the robots' pairwise distances against the desired configuration's
    (the formation ρ(s⁰)): every pair, not only those the shape variables name."""
    rho, _ = body_positions(np.asarray(s_desired, dtype=float))
    i, j = np.triu_indices(rho.shape[0], 1)
    d = np.hypot(*(positions[i] - positions[j]).T)
    d0 = np.hypot(*(rho[i] - rho[j]).T)
    return float(np.max(np.abs(d - d0))) if absolute else float(np.max(np.abs(d - d0) / d0))


def _min_pair_distance(P: np.ndarray) -> float:
    """Min centre distance over all pairs and samples; one pair block at a time (N up to 128)."""
    best = math.inf
    n = P.shape[1]
    for i in range(n - 1):
        d = P[:, i + 1:, :] - P[:, i:i + 1, :]
        best = min(best, float(np.sqrt(np.min(np.einsum("tkj,tkj->tk", d, d)))))
    return best


def _signed_boundary_distances(obstacle, pts: np.ndarray) -> np.ndarray:
    f = getattr(obstacle, "signed_distances", None)
    return f(pts) if f is not None else obstacle.distances(pts)


def _count(collisions):
    if collisions is None:
        return None
    if isinstance(collisions, (int, np.integer)):
        return int(collisions)
    return len(collisions)


def _json_value(x):
    """numpy → plain Python; non-finite floats → None (strict JSON has no inf / nan)."""
    if isinstance(x, dict):
        return {k: _json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_value(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_json_value(v) for v in x.tolist()]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def membership_intervals(events, n_robots: int, t_end: float) -> list[tuple[float, float, tuple[int, ...]]]:
    """(t_from, t_to, members) over the run, from the world's ``agent_lost`` / ``agent_back`` events
    (records of events.jsonl): who was in the formation when."""
    changes = sorted((float(e["t"]), e["event"], int(e["robot"])) for e in events
                     if e.get("source") == "world" and e.get("event") in ("agent_lost", "agent_back"))
    members = set(range(n_robots))
    out, t0 = [], 0.0
    for t, what, r in changes:
        new = members - {r} if what == "agent_lost" else members | {r}
        if new != members:
            out.append((t0, t, tuple(sorted(members))))
            members, t0 = new, t
    out.append((t0, t_end, tuple(sorted(members))))
    return [iv for iv in out if iv[1] > iv[0] or iv is out[-1]]


def _survivor_entry(entry: dict, t, P, seg, members: tuple[int, ...], since: float, obstacle) -> dict:
    """A segment's figures for the robots ``members`` (the formation at the segment's end, since time
    ``since``): their COM's d_c, their shape in the reduced plan, their pair distances."""
    (_, s_red, dc), = reduced_plan(((seg.t_start_s, seg.s, seg.dc_m),), members)
    idx = np.flatnonzero((t >= max(since, seg.t_start_s) - 1e-9) & (t <= entry["t_end"] + 1e-9))
    entry = dict(entry, members=list(members), lyapunov_monotone=None, lyapunov_max_increase=None,
                 s_desired=list(s_red), dc_settle_s=None, s_settle_s=None)
    if not idx.size:
        return entry
    Pm = P[idx][:, list(members)]
    dcs = np.asarray(obstacle.distances(Pm.mean(axis=1)), dtype=float)
    entry.update(dc_final=float(dcs[-1]), dc_settle_s=settle_time(t[idx], dcs, dc, float(t[idx[0]])))
    if len(members) >= 2:
        i, j = np.triu_indices(len(members), 1)
        rho, _ = body_positions(np.asarray(seg.s, dtype=float))
        rho = rho[list(members)]
        d = np.hypot(*(Pm[-1][i] - Pm[-1][j]).T)
        d0 = np.hypot(*(rho[i] - rho[j]).T)
        entry.update(pair_error_final=float(np.max(np.abs(d - d0) / d0)),
                     pair_deviation_final_m=float(np.max(np.abs(d - d0))))
    if len(members) >= 3:
        s_series = np.array([shape_from_positions(p) for p in Pm])
        entry.update(s_final=s_series[-1].tolist(),
                     s_settle_s=settle_time(t[idx], s_series, np.asarray(s_red), float(t[idx[0]])))
    else:
        entry.update(s_final=None)
    return entry


def _command_timeout_notes(events) -> list[str]:
    """A note when the lockstep world went on without a live agent's command (its ``command_timeout``
    events, after ``world.node.LOCKSTEP_COMMAND_DEADLINE_S`` of waiting): the host starved that agent, the
    robot held its last force for the tick, and the run is not the deterministic one of its scenario and
    seed (a rerun on a quieter host may differ)."""
    late = [e for e in events or () if e.get("event") == "command_timeout"]
    if not late:
        return []
    robots = sorted({r for e in late for r in e.get("robots") or ()})
    first = late[0].get("tick")
    return [f"lockstep: the world went on without a command from robot{'s' if len(robots) > 1 else ''} "
            f"{', '.join(map(str, robots))} {len(late)} time{'s' if len(late) > 1 else ''} (first at tick {first}): "
            "a host that starved the agents; this run is not reproducible from its scenario and seed"]


def summarize_arrays(t, P, V, sc, obstacle=None, *, collisions=None, wall_s=None, mode=None, extra=None,
                     lyapunov_rtol: float = LYAPUNOV_RTOL, lyapunov_atol: float = LYAPUNOV_ATOL,
                     events=None, interrupted: bool = False) -> dict:
    """The summary (JSON-ready dict, keys as in the module doc) of truth arrays t (T,), P, V (T, N, 2).

    ``collisions``: a count or the world's list of collision events. ``extra``: more top-level
    entries; a key that clashes with a fixed key is an error.
    """
    t = np.asarray(t, dtype=float)
    P = np.asarray(P, dtype=float)
    V = np.asarray(V, dtype=float)
    if len(t) == 0:
        raise ValueError("truth has no samples: nothing to summarise")
    if P.shape[1] != sc.n_robots:
        raise ValueError(f"truth has {P.shape[1]} robots, the scenario {sc.n_robots}")
    if obstacle is None:
        obstacle = obstacle_from_scenario(sc)
    ts = truth_series(t, P, sc, obstacle)
    va = lyapunov_series(t, P, V, sc, obstacle)
    t_run_end = _run_end(t, sc)
    segments = _segment_entries(t, P, ts, va, sc.plan, t_run_end, lyapunov_rtol, lyapunov_atol)
    # a degraded run (robots lost): each segment that ends with robots missing is scored for the
    # formation of its end — the survivors against the plan with the lost robots removed
    intervals = membership_intervals(events or [], sc.n_robots, t_run_end)
    degraded = None
    if len(intervals) > 1:
        _rescore_survivors(segments, intervals, t, P, sc, obstacle)
        degraded, min_margin = _degraded_figures(t, P, ts, intervals, events, obstacle)

    monotone = [s["lyapunov_monotone"] for s in segments if s["lyapunov_monotone"] is not None]
    met, line, notes = plan_verdict(segments, sc.run.plan_tolerance_pct, t_run_end, interrupted, float(t[-1]))
    notes += _command_timeout_notes(events)
    out = {
        "segments": segments,
        "min_dc_minus_Z": float(np.min(ts.d_c_m - ts.z_m)) if degraded is None else min_margin,
        "min_robot_robot": _min_pair_distance(P),
        "min_robot_boundary": float(np.min(_signed_boundary_distances(obstacle, P.reshape(-1, 2)))),
        "collisions": _count(collisions),
        "lyapunov_monotone": bool(all(monotone)),
        "sim_s": float(t[-1]),
        "wall_s": None if wall_s is None else float(wall_s),
        "mode": sc.run.clock if mode is None else str(mode),
        "seed": int(sc.run.seed),
        "degraded": degraded,
        "plan_met": met,
        "verdict": line,
        "verdict_notes": notes,
        "plan_tolerance_pct": float(sc.run.plan_tolerance_pct),
        "interrupted": bool(interrupted),
    }
    if extra:
        clash = sorted(set(extra) & set(out))
        if clash:
            raise ValueError(f"extra: keys {clash} are fixed summary keys")
        out.update(extra)
    return _json_value(out)


def _run_end(t: np.ndarray, sc) -> float:
    """The run's end (s): its duration, or the last ground truth if sooner (a world_kill, a stop): a
    segment that starts there or later was not reached."""
    t_run_end = float(sc.duration_s)
    if 0.0 < float(t[-1]) < t_run_end - 1.0 / sc.physics.tick_hz:
        t_run_end = float(t[-1])
    return t_run_end


def _segment_entries(t, P, ts, va, plan, t_run_end: float, lyapunov_rtol: float,
                     lyapunov_atol: float) -> list[dict]:
    """One entry per plan segment (keys as in the module doc), scored for every robot: the figures at
    its last sample, its settling times and V_A's monotonicity; None figures for a segment not reached
    or without a sample."""
    segments = []
    for k, seg in enumerate(plan):
        t0 = float(seg.t_start_s)
        t1 = min(float(plan[k + 1].t_start_s), t_run_end) if k + 1 < len(plan) else t_run_end
        s0 = np.asarray(seg.s, dtype=float)
        idx = np.flatnonzero(ts.segment == k)
        entry = {"t_start": t0, "t_end": max(t0, t1), "reached": t0 < t_run_end,
                 "dc_desired": float(seg.dc_m), "s_desired": s0.tolist(),
                 "dc_final": None, "s_final": None, "pair_error_final": None, "pair_deviation_final_m": None,
                 "dc_settle_s": None,
                 "s_settle_s": None, "lyapunov_monotone": None, "lyapunov_max_increase": None}
        if idx.size and entry["reached"]:
            last = idx[-1]
            mono, rise = lyapunov_rise(va[idx], lyapunov_rtol, lyapunov_atol)
            entry.update(dc_final=float(ts.d_c_m[last]), s_final=ts.s[last].tolist(),
                         pair_error_final=pair_distance_error(P[last], s0),
                         pair_deviation_final_m=pair_distance_error(P[last], s0, absolute=True),
                         dc_settle_s=settle_time(t[idx], ts.d_c_m[idx], seg.dc_m, t0),
                         s_settle_s=settle_time(t[idx], ts.s[idx], s0, t0),
                         lyapunov_monotone=mono, lyapunov_max_increase=rise)
        segments.append(entry)
    return segments


def _rescore_survivors(segments: list[dict], intervals, t, P, sc, obstacle) -> None:
    """Each segment that ends with robots missing (``intervals``: ``membership_intervals``), in place:
    scored for the formation of its end (``_survivor_entry``)."""
    for k, entry in enumerate(segments):
        t1 = entry["t_end"]
        t_from, _, members = next((iv for iv in intervals if iv[0] <= t1 - 1e-9 <= iv[1]), intervals[-1])
        if len(members) < sc.n_robots:
            segments[k] = _survivor_entry(entry, t, P, sc.plan[k], members, t_from, obstacle)


def _degraded_figures(t, P, ts, intervals, events, obstacle) -> tuple[dict, float]:
    """A degraded run's ``degraded`` entry (module doc) and its min(d_c − Z) of the formation there was:
    every robot before the first loss, then the members of each interval (those of 3 robots or more)."""
    lost_events = [e for e in (events or []) if e.get("event") in ("agent_lost", "agent_back")]
    final = intervals[-1][2]
    t_first_loss = intervals[1][0]
    after = np.flatnonzero(t >= t_first_loss)
    surv_bd = (_signed_boundary_distances(obstacle, P[after][:, list(final)].reshape(-1, 2))
               if after.size else np.zeros(0))
    margins = [ts.d_c_m[t < t_first_loss] - ts.z_m[t < t_first_loss]]
    for a, b, m in intervals[1:]:
        sel = np.flatnonzero((t >= a) & (t <= b))
        if len(m) >= 3 and sel.size:
            Pm = P[sel][:, list(m)]
            z = np.array([size(shape_from_positions(p)) for p in Pm])
            margins.append(np.asarray(obstacle.distances(Pm.mean(axis=1)), dtype=float) - z)
    min_margin = float(min(np.min(x) for x in margins if x.size))
    degraded = {"lost": [{"robot": int(e["robot"]), "t": float(e["t"]), "event": e["event"]} for e in lost_events],
                "members_final": list(final),
                "intervals": [{"t_from": a, "t_to": b, "members": list(m)} for a, b, m in intervals],
                "survivors_min_boundary_m": float(surv_bd.min()) if surv_bd.size else None,
                "survivors_max_boundary_m": float(surv_bd.max()) if surv_bd.size else None}
    return degraded, min_margin


def truth_rows(path) -> int:
    """Data rows in a truth.csv (0 when the file is missing or has only its header)."""
    try:
        with Path(path).open("r", encoding="utf-8") as fh:
            return max(0, sum(1 for line in fh if line.strip()) - 1)
    except OSError:
        return 0


def write_empty_summary(run_dir, sc, *, wall_s=None, mode=None, exit_codes=None) -> dict:
    """summary.json of a run interrupted before the world wrote any ground truth: every segment
    unreached (None figures), ``sim_s`` 0, ``interrupted`` true."""
    end = float(sc.duration_s)
    segments = [{"t_start": float(seg.t_start_s),
                 "t_end": max(float(seg.t_start_s), min(float(sc.plan[k + 1].t_start_s) if k + 1 < len(sc.plan) else end, end)),
                 "reached": float(seg.t_start_s) < end,
                 "dc_desired": float(seg.dc_m), "s_desired": [float(x) for x in seg.s],
                 **{key: None for key in SEGMENT_KEYS
                    if key not in ("t_start", "t_end", "reached", "dc_desired", "s_desired")}}
                for k, seg in enumerate(sc.plan)]
    _, line, notes = plan_verdict(segments, sc.run.plan_tolerance_pct, end, interrupted=True, sim_s=0.0)
    out = {"segments": segments, "min_dc_minus_Z": None, "min_robot_robot": None, "min_robot_boundary": None,
           "collisions": None, "lyapunov_monotone": None, "sim_s": 0.0,
           "wall_s": None if wall_s is None else float(wall_s), "mode": sc.run.clock if mode is None else str(mode),
           "seed": int(sc.run.seed), "degraded": None, "plan_met": False, "verdict": line, "verdict_notes": notes,
           "plan_tolerance_pct": float(sc.run.plan_tolerance_pct), "interrupted": True,
           "exit_codes": exit_codes or {}}
    Path(run_dir, SUMMARY_JSON).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return out


def summarize(truth_csv, sc, *, collisions=None, wall_s=None, mode=None, extra=None, obstacle=None,
              events=None, interrupted: bool = False) -> dict:
    """:func:`summarize_arrays` of a truth.csv file."""
    t, P, V = read_truth_csv(truth_csv)
    return summarize_arrays(t, P, V, sc, obstacle, collisions=collisions, wall_s=wall_s, mode=mode, extra=extra,
                            events=events, interrupted=interrupted)


def write_summary(run_dir, sc, *, collisions=None, wall_s=None, mode=None, extra=None, obstacle=None,
                  events=None, interrupted: bool = False) -> dict:
    """Summarise ``run_dir/truth.csv`` into ``run_dir/summary.json``; returns the summary."""
    run_dir = Path(run_dir)
    summary = summarize(run_dir / TRUTH_CSV, sc, collisions=collisions, wall_s=wall_s, mode=mode, extra=extra,
                        obstacle=obstacle, events=events, interrupted=interrupted)
    (run_dir / SUMMARY_JSON).write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return summary


# ------------------------------------------------------------------------------------------ table
def _f(x, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def _vec(x, limit: int = 6) -> str:
    if x is None:
        return "-"
    body = ",".join(format(v, ".3f") for v in x[:limit])
    return body + (",…" if len(x) > limit else "")


def format_table(summary: dict) -> str:
    """Plain-text per-segment table (what the CLI prints) followed by the run-wide figures.

    Settle times are seconds after the segment's start ('-' = never settled); V_A mono shows the
    per-segment verdict and the largest rise.
    """
    segs = summary["segments"]
    header = ["seg", "t [s]", "dc des [m]", "dc fin [m]", "dc settle [s]", "s des [m|rad]", "s fin [m|rad]",
              "s settle [s]", "V_A mono (max rise)"]
    rows = []
    for k, s in enumerate(segs):
        mono = s["lyapunov_monotone"]
        mono_txt = "-" if mono is None else ("yes" if mono else "NO")
        if s["lyapunov_max_increase"] is not None:
            mono_txt += f" ({s['lyapunov_max_increase']:.1e})"
        elif mono is False:
            mono_txt += " (inf)"
        if s.get("reached") is False:
            mono_txt = "not reached"
        rows.append([str(k), f"{s['t_start']:g}-{s['t_end']:g}", _f(s["dc_desired"]), _f(s["dc_final"]),
                     _f(s["dc_settle_s"], ".2f"), _vec(s["s_desired"]), _vec(s["s_final"]),
                     _f(s["s_settle_s"], ".2f"), mono_txt])
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header] + rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    coll = summary["collisions"]
    lines += [
        "",
        f"min d_c - Z        {_f(summary['min_dc_minus_Z'], '.4f')} m",
        f"min robot-robot    {_f(summary['min_robot_robot'], '.4f')} m (centres)",
        f"min robot-boundary {_f(summary['min_robot_boundary'], '.4f')} m (centre, signed)",
        f"collisions         {'-' if coll is None else coll}",
        f"V_A monotone       {'-' if summary['lyapunov_monotone'] is None else 'yes' if summary['lyapunov_monotone'] else 'NO'}",
        f"sim {_f(summary['sim_s'], '.2f')} s, wall {_f(summary['wall_s'], '.2f')} s, "
        f"mode {summary['mode']}, seed {summary['seed']}",
    ]
    if summary.get("association_judged"):
        judged = sum(summary["association_judged"].values())
        lines.append(f"association errors {sum(summary['association_errors'].values())}, segmentation errors "
                     f"{sum(summary['segmentation_errors'].values())} returns ({judged} scans judged against the "
                     "world's ray labels)")
    deg = summary.get("degraded")
    if deg:
        what = ", ".join(f"robot {e['robot']} {'lost' if e['event'] == 'agent_lost' else 'back'} at {e['t']:.2f} s"
                         for e in deg["lost"])
        lines.append(f"DEGRADED           {what}; formation at the end {deg['members_final']} "
                     f"(segments ending degraded are scored for it)")
    lines += [f"note: {n}" for n in summary.get("verdict_notes") or ()]
    if summary.get("verdict"):
        lines.append(summary["verdict"])
    return "\n".join(lines)
