"""``shoreline soak``: a long run that must not drift or grow (issue 19).

One ``shoreline run`` of a plan cycled ``--repeat-plan M`` times (``run.repeat``), sampled every
``--sample-s`` seconds of wall time: each process's resident memory (``VmRSS``) and open file
descriptors (the world, every agent, and this process, which is the launcher and the recorder), the
size of ``run.mcap`` and ``truth.csv``, and the simulated time reached (``truth.csv``'s last row). At the
end it judges:

- every reached segment of every cycle: its finals (d_c and every pair distance) within
  ``run.plan_tolerance_pct`` (2 %) of the plan;
- memory: no process's RSS more than ``--rss-growth-pct`` (5 %) above its value at the first sample
  after the first minute;
- file descriptors: each process's count constant after the first minute;
- the recording: ``run.mcap``'s size linear in simulated time (a least-squares line through the
  samples after the first minute; the largest deviation from it under ``--mcap-linear-pct`` of the final
  size, allowing for its 1 MB chunks);
- in real time: missed actuation instants at most ``--max-missed-pct`` (0.5 %).

It writes ``soak.json`` (the samples and the verdict) and ``soak.png`` (RSS and fds against wall time)
into the run directory and exits 0 when every judgement holds, 4 when one does not, 1 when the run
failed. The issue's soaks:

    shoreline soak paper --repeat-plan 40 --set sensor.range_noise_m=0.01 --set link.delay_s=0.05 \\
        --set link.loss=0.2                      # 20 min simulated, lockstep
    shoreline soak paper --repeat-plan 10 --clock realtime --set sensor.range_noise_m=0.01 \\
        --set sensor.speed_noise_m_s=0.01        # 5 min real time
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from deploy.params import load_scenario_file
from deploy.run.launcher import launch
from deploy.run.lifecycle import StopRequest, handle_stop_signals
from protocol.scenario import ScenarioError

FIRST_MINUTE_S = 60.0


def _children(pid: int) -> list[int]:
    """The direct children of ``pid`` (from /proc)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", encoding="ascii", errors="replace") as f:
                stat = f.read()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(d))
    return out


def _role(pid: int) -> str | None:
    """``world`` / ``agent-K`` for a run's process (from its command line), else None."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().decode(errors="replace").split("\0")
    except OSError:
        return None
    if "deploy.cli" not in argv:
        return None
    if "world" in argv:
        return "world"
    if "agent" in argv and "--params" in argv:
        name = Path(argv[argv.index("--params") + 1]).name      # agent-K.params.json
        return name.split(".")[0]
    return None


def process_sample(pid: int) -> dict | None:
    """RSS (kB) and open fds of ``pid``; None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration):
        return None
    return {"rss_kb": rss, "fds": fds}


def last_sim_s(truth: Path) -> float | None:
    """The simulated time of ``truth.csv``'s last complete row (None before the first)."""
    try:
        with open(truth, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            lines = f.read().split(b"\n")
    except OSError:
        return None
    for line in reversed(lines[:-1]):          # the last is partial (or empty after a newline)
        try:
            return float(line.split(b",", 1)[0])
        except ValueError:
            continue
    return None


def sample(run_dir: Path, wall_s: float) -> dict:
    """One sample: every process of the run and this one, the files' sizes, the simulated time."""
    procs = {"launcher": process_sample(os.getpid())}
    for c in _children(os.getpid()):
        role = _role(c)
        if role is not None:
            s = process_sample(c)
            if s is not None:
                procs[role] = s
    size = {}
    for name in ("run.mcap", "truth.csv", "telemetry.jsonl", "events.jsonl"):
        try:
            size[name] = (run_dir / name).stat().st_size
        except OSError:
            size[name] = None
    return {"wall_s": round(wall_s, 1), "sim_s": last_sim_s(run_dir / "truth.csv"), "processes": procs,
            "bytes": size, "loadavg_1min": round(os.getloadavg()[0], 2)}


def judge(samples: list[dict], summary: dict | None, clock: str, rss_growth_pct: float, mcap_linear_pct: float,
          max_missed_pct: float, tick_hz: float, n_robots: int, settle_s: float = FIRST_MINUTE_S) -> dict:
    """The soak's verdict (module docstring): one entry per judgement, each with ``ok`` and its figures."""
    out: dict = {}
    segs = [s for s in (summary or {}).get("segments", []) if s.get("reached")]
    tol = (summary or {}).get("plan_tolerance_pct", 2.0) / 100.0
    worst = [max(s["pair_error_final"], abs(s["dc_final"] / s["dc_desired"] - 1)) for s in segs]
    out["segments"] = {"ok": bool(segs) and max(worst) <= tol, "reached": len(segs),
                       "met": sum(w <= tol for w in worst), "worst_final_pct": round(100 * max(worst), 3) if worst else None,
                       "missed": [{"t_start": s["t_start"], "final_pct": round(100 * w, 3)}
                                  for s, w in zip(segs, worst) if w > tol]}
    full = max((len(s["processes"]) for s in samples), default=0)   # launcher, world and every agent
    later = [s for s in samples if s["wall_s"] >= settle_s and len(s["processes"]) == full]   # (not the end's)
    if len(later) < 2:
        out["samples"] = {"ok": False, "why": f"{len(later)} samples after the first minute: too short to judge growth"}
        return out
    base = later[0]
    rss, fds = {}, {}
    for role in base["processes"]:
        r = [s["processes"][role]["rss_kb"] for s in later if role in s["processes"]]
        f = [s["processes"][role]["fds"] for s in later if role in s["processes"]]
        rss[role] = {"first_minute_kb": r[0], "max_kb": max(r), "last_kb": r[-1],
                     "growth_pct": round(100.0 * (max(r) / r[0] - 1), 2)}
        fds[role] = {"values": sorted(set(f)), "constant": len(set(f)) == 1}
    out["rss"] = {"ok": all(v["growth_pct"] <= rss_growth_pct for v in rss.values()), "bar_pct": rss_growth_pct,
                  "by_process": rss}
    out["fds"] = {"ok": all(v["constant"] for v in fds.values()), "by_process": fds}
    pts = [(s["sim_s"], s["bytes"]["run.mcap"]) for s in later if s["sim_s"] is not None and s["bytes"]["run.mcap"]]
    if len(pts) >= 3:
        t, b = np.array(pts, dtype=float).T
        slope, icpt = np.polyfit(t, b, 1)
        dev = float(np.max(np.abs(b - (slope * t + icpt))))
        final = (summary or {}).get("recording", {}) or {}
        out["mcap"] = {"ok": bool(dev <= mcap_linear_pct / 100.0 * b[-1]), "bytes_per_sim_s": round(float(slope)),
                       "max_deviation_bytes": round(dev), "bar_pct": mcap_linear_pct,
                       "final_bytes": final.get("bytes", int(b[-1]))}
    else:
        out["mcap"] = {"ok": False, "why": f"{len(pts)} samples of run.mcap with a simulated time: too few"}
    if clock == "realtime":
        w = (summary or {}).get("world", {})
        instants = n_robots * round((summary or {}).get("sim_s", 0.0) * tick_hz)
        missed = w.get("stale_commands", 0) + w.get("missed_no_command", 0)
        pct = 100.0 * missed / max(instants, 1)
        out["missed_instants"] = {"ok": pct <= max_missed_pct, "pct": round(pct, 3), "bar_pct": max_missed_pct,
                                  "stale": w.get("stale_commands"), "no_command": w.get("missed_no_command"),
                                  "instants": instants}
    return out


def plot(samples: list[dict], path: Path, title: str) -> Path:
    """RSS and open fds of every process against wall time (the docs' soak figure)."""
    # matplotlib only for the soak's figure
    import matplotlib
    matplotlib.use("Agg")
    roles = sorted({r for s in samples for r in s["processes"]})
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.0), dpi=110, sharex=True)
    for role in roles:
        pts = [(s["wall_s"] / 60, s["processes"][role]) for s in samples if role in s["processes"]]
        ax1.plot([m for m, _ in pts], [p["rss_kb"] / 1024 for _, p in pts], ".-", label=role)
        ax2.plot([m for m, _ in pts], [p["fds"] for _, p in pts], ".-", label=role)
    ax1.axvline(FIRST_MINUTE_S / 60, color="grey", lw=0.8, ls=":")
    ax2.axvline(FIRST_MINUTE_S / 60, color="grey", lw=0.8, ls=":")
    ax1.set_ylabel("RSS (MiB)")
    ax2.set_ylabel("open file descriptors")
    ax2.set_xlabel("wall time (min)")
    ax1.legend(fontsize=7, ncol=3)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    ax1.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _parser() -> argparse.ArgumentParser:
    """``shoreline soak``'s flags (``main``)."""
    ap = argparse.ArgumentParser(prog="shoreline soak", description=__doc__.splitlines()[0],
                                 epilog="See the module docstring (deploy/bench/soak.py) for the judgements.")
    ap.add_argument("scenario", nargs="?", default="paper", help="scenario TOML file or bundled name (default paper)")
    ap.add_argument("--repeat-plan", type=int, required=True, metavar="M", help="cycle the plan M times (run.repeat)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default=None, help="override run.clock")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one scenario field (repeatable)")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a new folder under runs/)")
    ap.add_argument("--sample-s", type=float, default=60.0, metavar="S", help="wall seconds between samples (60)")
    ap.add_argument("--rss-growth-pct", type=float, default=5.0, help="RSS growth bar after the first minute (5)")
    ap.add_argument("--mcap-linear-pct", type=float, default=2.0,
                    help="run.mcap: largest deviation from a straight line in simulated time, %% of its size (2)")
    ap.add_argument("--max-missed-pct", type=float, default=0.5, help="real time: missed instants bar (0.5)")
    ap.add_argument("--settle-s", type=float, default=FIRST_MINUTE_S, metavar="S",
                    help="growth is judged from the first sample at or after S wall seconds (60: the first minute)")
    return ap


def _run_sampled(sc, out: Path, clock: str, stop: StopRequest, sample_s: float) -> tuple[dict, list[dict]]:
    """The run on a thread, sampled every ``sample_s`` wall seconds once ``truth.csv`` exists (each sample
    printed): (``{"res": the launcher's result}`` or ``{"error": what it raised}``, the samples)."""
    result: dict = {}

    def go() -> None:
        try:
            result["res"] = launch(sc, out, progress=False, clock=clock, figures=False, stop=stop)
        except BaseException as exc:   # (main reports it; the sampler must not wait forever)
            result["error"] = exc

    t = threading.Thread(target=go, name="soak-run")
    wall0 = time.monotonic()
    t.start()
    samples = []
    next_s = 0.0
    while t.is_alive():
        now = time.monotonic() - wall0
        if now >= next_s and (out / "truth.csv").exists():
            samples.append(sample(out, now))
            s = samples[-1]
            print(f"soak: {now / 60:5.1f} min wall, sim {s['sim_s'] or 0:7.1f} s, RSS MiB "
                  + " ".join(f"{r}={p['rss_kb'] / 1024:.1f}" for r, p in sorted(s["processes"].items()))
                  + f", fds {sum(p['fds'] for p in s['processes'].values())}, run.mcap "
                  f"{(s['bytes']['run.mcap'] or 0) / 1e6:.1f} MB, loadavg {s['loadavg_1min']}", flush=True)
            next_s += sample_s
        t.join(timeout=min(1.0, max(0.05, next_s - now)))
    return result, samples


def _report(args, sc, out: Path, clock: str, res, samples: list[dict]) -> bool:
    """The verdict (``judge``) written to ``soak.json`` with the samples, ``soak.png`` drawn and every
    judgement printed; whether every judgement holds."""
    summary = res.summary
    verdict = judge(samples, summary, clock, args.rss_growth_pct, args.mcap_linear_pct, args.max_missed_pct,
                    sc.physics.tick_hz, sc.n_robots, args.settle_s)
    ok = all(v.get("ok") for v in verdict.values())
    report = {"scenario": str(args.scenario), "clock": clock, "repeat": args.repeat_plan, "overrides": args.overrides,
              "sim_s": (summary or {}).get("sim_s"), "wall_s": round(res.wall_s, 1), "ok": ok, "verdict": verdict,
              "samples": samples}
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    if samples:
        plot(samples, out / "soak.png", f"soak: {Path(str(args.scenario)).stem} x{args.repeat_plan}, {clock}, "
             f"{(summary or {}).get('sim_s', 0) / 60:.0f} min simulated")
    for name, v in verdict.items():
        print(f"soak: {name:16s} {'ok ' if v.get('ok') else 'NOT'} "
              + json.dumps({k: x for k, x in v.items() if k not in ("ok", "by_process")}))
    print(f"soak: {'every judgement holds' if ok else 'a judgement fails'}; {out / 'soak.json'}")
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.repeat_plan < 1 or args.sample_s <= 0 or args.settle_s < 0:
        ap.error("--repeat-plan must be >= 1, --sample-s > 0 and --settle-s >= 0")
    try:
        sc = load_scenario_file(args.scenario, [*args.overrides, f"run.repeat={args.repeat_plan}"])
    except (ScenarioError, OSError) as exc:
        sys.stderr.write(f"shoreline soak: error: {str(exc).splitlines()[0]}\n")
        return 2
    clock = args.clock or sc.run.clock
    out = args.out or Path("runs") / time.strftime("soak-%Y%m%d-%H%M%S")
    stop = StopRequest()
    handle_stop_signals(stop)
    result, samples = _run_sampled(sc, out, clock, stop, args.sample_s)
    if "error" in result:
        sys.stderr.write(f"shoreline soak: error: the run failed: {result['error']!r}\n")
        return 1
    res = result["res"]
    ok = _report(args, sc, out, clock, res, samples)
    if stop.is_set():
        return stop.exit_code
    return 1 if res.exit_code not in (0, 4) else (0 if ok else 4)


if __name__ == "__main__":
    raise SystemExit(main())
