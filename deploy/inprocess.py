"""The whole formation in one process: the pymunk world and N firmware cores, no Zenoh.

The same ``world.sim.WorldSim`` and the same ``agent.core.AgentCore`` as the multi-process product,
wired directly, lockstep: every tick the world's scans and speeds go to the cores, their messages go
through the same link model (``protocol.link``, delay and loss) to every peer, and their forces back to
the world. The supervisor is reduced to "act when the estimate is ok". It is a test oracle and a fast
study loop (no process, no network), not the product: the product's tests run the processes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.core import AgentCore, CoreConfig
from deploy.params import agent_params
from protocol.link import LinkModel, LinkReceiver
from world.node import sim_from_scenario


@dataclass
class InprocessResult:
    t: np.ndarray          # (T,) s
    P: np.ndarray          # (T, N, 2) lab positions (truth)
    V: np.ndarray          # (T, N, 2) lab velocities (truth)
    collisions: int
    status_counts: dict
    filter_counters: list[dict]
    core_counters: list[dict]


def core_config(sc, k: int, clock: str = "lockstep") -> CoreConfig:
    """Robot k's core configuration, through the same firmware parameters the product hands its agents."""
    return agent_params(sc, k, "inprocess", clock).core_config()


def run_inprocess(sc, duration_s: float | None = None) -> InprocessResult:
    sim = sim_from_scenario(sc)
    n = sc.n_robots
    tick_s = 1.0 / sc.physics.tick_hz
    duration = sc.duration_s if duration_s is None else duration_s
    ticks = int(round(duration / tick_s))
    cores = [AgentCore(core_config(sc, k)) for k in range(n)]
    model = LinkModel(sc.link.delay_s, sc.link.jitter_s, sc.link.loss, LinkModel.derive_seed(sc.run.seed))
    links = [LinkReceiver(model, k, "lockstep", sc.physics.tick_hz) for k in range(n)]
    T, Ps, Vs = [], [], []
    status: dict[str, int] = {}
    for tick in range(ticks + 1):
        t_us = sim.t_us
        T.append(sim.t_s)
        Ps.append(sim.positions().copy())
        Vs.append(sim.velocities().copy())
        if tick == ticks:
            break
        out = []
        for k, core in enumerate(cores):
            ranges, labels, amin, inc = sim.scan(k)
            core.acknowledge(tick, tick - 1)     # lockstep: last tick's command acted from its tick
            out.append(core.perceive(tick, t_us, ranges, labels, amin, inc, sim.speed(k)))
        for k in range(n):
            for j in range(n):
                if j != k:
                    links[k].offer(j, tick, tick, out[j])
        for k, core in enumerate(cores):
            for src, seq, m in links[k].pop_due(tick):
                core.receive(src, seq, m)
            fe = core.estimate(tick)
            status[fe.status] = status.get(fe.status, 0) + 1
            res = core.control(tick, t_us, t_us, active=fe.ok)
            sim.set_force_body(k, *res.force_body_n)
        sim.step(tick_s)
    return InprocessResult(np.array(T), np.array(Ps), np.array(Vs), len(sim.collisions), status,
                           [dict(c.filter.counters) for c in cores], [dict(c.counters) for c in cores])
