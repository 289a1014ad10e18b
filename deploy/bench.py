"""Per-tick cost of every stage, measured side by side in one process (``python -m deploy.bench``).

Prints median and p90 wall time per call for: the world's ray cast and physics tick, the codec on a
360-ray scan, the agent's perception (observe), estimation, control law and the whole agent tick, for
N = 3 and a larger formation. The budget to compare against is the 20 ms tick at 50 Hz, shared by N + 1
processes on this machine's cores. Figures, not assertions: these machines are noisy.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np


def _time(fn, n: int) -> tuple[float, float]:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1000.0)
    samples.sort()
    return statistics.median(samples), samples[int(0.9 * (len(samples) - 1))]


def bench(scenario: Path, n: int) -> list[tuple[str, float, float]]:
    from agent.control import control_law
    from agent.estimator import EstimatorConfig, FormationEstimator
    from deploy.cli import agent_params, load_scenario_file
    from protocol.codec import Decoder, encode
    from protocol.messages import Scan
    from world.node import sim_from_scenario

    sc = load_scenario_file(scenario)
    sim = sim_from_scenario(sc)
    N = sc.n_robots
    p = agent_params(sc, 0, "bench", "lockstep")
    est = FormationEstimator(EstimatorConfig(0, N, sc.robots.radius_m, p.direction, p.diff_window))
    tick = 1.0 / sc.physics.tick_hz
    history = []
    for _ in range(max(n, p.diff_window + 2)):
        history.append((sim.t_us, *sim.scan(0), sim.speed(0)))
        sim.step(tick)
    rows = []
    rows.append((f"world: scan 1 robot ({sc.sensor.rays} rays)", *_time(lambda: sim.scan(0), n)))
    rows.append((f"world: physics tick ({sc.steps_per_tick} substeps, N={N})", *_time(lambda: sim.step(tick), n)))
    t_us, r, lab, a0, inc, sp = history[0]
    msg = Scan(0, 0, t_us, a0, inc, sc.sensor.max_range_m, r, lab)
    dec = Decoder(expect=Scan)
    rows.append(("codec: encode + decode a scan", *_time(lambda: dec.decode(encode(msg, "w", 0)), n)))
    obs = [est.observe(h[0], h[1].astype(float), h[2].astype(int), h[3], h[4]) for h in history]
    rows.append(("agent: perception (observe)",
                 *_time(lambda: est.observe(t_us, r.astype(float), lab.astype(int), a0, inc), n)))
    it = iter(range(10 ** 9))

    def estimate():
        k = next(it) % len(obs)
        return est.estimate(obs[k], history[k][5], {})

    rows.append(("agent: estimation (Alg. 1 step 8-10, Alg. 2, eq. 7)", *_time(estimate, n)))
    fresh = FormationEstimator(est.cfg)
    for o, h in zip(obs, history):
        e = fresh.estimate(o, h[5], {})
    if e.state is not None:
        _, target = p.target_at(0.0)
        rows.append(("agent: control law (19), all N forces", *_time(lambda: control_law(e.state, target, p.gains), n)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.bench", description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parent / "scenarios"
    ap.add_argument("scenarios", nargs="*", type=Path, default=[root / "paper.toml", root / "square4.toml"])
    ap.add_argument("-n", type=int, default=200, help="calls per stage")
    args = ap.parse_args(argv)
    for path in args.scenarios:
        print(f"\n{path.name}  (median / p90 µs per call; tick budget 20000 µs)")
        for name, med, p90 in bench(path, args.n):
            print(f"  {name:55s} {med:9.1f} {p90:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
