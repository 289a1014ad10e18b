"""The lockstep protocol's floor: one run's message pattern, with no physics, no sensing and no firmware.

A "world" (this process) and N "agents" (one process each) exchange exactly what a lockstep tick of the
product exchanges, over the same ``protocol.bus`` (envelope, sequence numbers, HMAC tags) and the same
message types: per tick the world puts N scans (360 rays) and N speeds; each agent waits for its speed
and scan, puts its Algorithm-1 message, waits for every peer's, and puts its force command; the world
waits for all N commands. Nothing is computed in between, so ``ticks_per_s`` is what the protocol alone
allows on this machine: the product can never run a lockstep tick faster than this (``shoreline bench
--floor``, docs/performance/index.md, "Cost per stage").
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from protocol.auth import KeyRing, Senders, generate_keys
from protocol.bus import Bus
from protocol.keys import Keys
from protocol.messages import ForceCommand, PeerObservation, RunControl, Scan
from protocol.zenoh_config import free_tcp_port, make_config

RAYS = 360


def _peer_msg(k: int, n: int, tick: int) -> PeerObservation:
    return PeerObservation(k, tick, tick * 20_000, True, False, tuple(0.5 * j for j in range(2 * n)), (1e-4,) * n,
                           1e-6, 1e-6, -0.1, 1e-4, 1.0, tick - 1, (0.1, 0.2), True)


class _Inbox:
    """Newest tick heard per (kind, robot), with a condition to wait on."""

    def __init__(self):
        self.cond = threading.Condition()
        self.tick: dict[tuple[str, int], int] = {}
        self.stopped = False

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify_all()

    def put(self, kind: str, robot: int, tick: int) -> None:
        with self.cond:
            if tick > self.tick.get((kind, robot), -10):
                self.tick[(kind, robot)] = tick
            self.cond.notify_all()

    def wait(self, need: list[tuple[str, int]], tick: int, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while any(self.tick.get(x, -10) < tick for x in need):
                if self.stopped:
                    return False
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
            return True


def run_agent(run_id: str, k: int, n: int, connect: str, key_dir: str | None) -> int:
    keys = Keys(run_id)
    ring = KeyRing.load(Path(key_dir), f"agent/{k}") if key_dir else None
    bus = Bus(make_config(connect=[connect]), f"agent/{k}", ring)
    try:
        inbox = _Inbox()
        bus.subscribe(keys.scan(k), Scan, lambda d: inbox.put("scan", k, d.msg.tick), Senders.only("world"))
        bus.subscribe(keys.peer_all, PeerObservation, lambda d: inbox.put("peer", d.msg.robot_id, d.msg.tick),
                      remote_only=True)
        bus.subscribe(keys.control, RunControl, lambda d: inbox.stop() if d.msg.command == "stop" else None,
                      Senders.only("world"))
        peer = bus.publisher(keys.peer(k))
        cmd = bus.publisher(keys.cmd(k))
        others = [("peer", j) for j in range(n) if j != k]
        # readiness: hello (tick −1) until every peer is heard, then the token
        while not inbox.wait(others, -1, 0.1):
            peer.put(_peer_msg(k, n, -1))
        for _ in range(3):
            peer.put(_peer_msg(k, n, -1))
        bus.token(keys.alive_agent(k))
        tick = 0
        while True:
            if not inbox.wait([("scan", k)], tick, 30.0):
                return 0    # the world is done (its stop, or silence)
            peer.put(_peer_msg(k, n, tick))
            inbox.wait(others, tick, 30.0)
            cmd.put(ForceCommand(k, tick, tick * 20_000, (0.1, -0.1), "follow"))
            tick += 1
    finally:
        bus.close()


def measure(n: int, ticks: int = 1000, warmup: int = 100, auth: bool = True) -> dict:
    """One floor run: the world here, N agent processes; returns ticks/s and CPU per tick."""
    run_id = f"floor-{os.getpid()}-{n}"
    keys = Keys(run_id)
    port = free_tcp_port()
    listen = f"tcp/127.0.0.1:{port}"
    tmp = tempfile.TemporaryDirectory(prefix="shoreline-floor-")
    key_dir = None
    ring = None
    if auth:
        key_dir = tmp.name
        generate_keys(Path(key_dir), n)
        ring = KeyRing.load(Path(key_dir), "world")
    bus = Bus(make_config(listen=[listen]), "world", ring)
    procs: list[subprocess.Popen] = []
    try:
        inbox = _Inbox()
        bus.subscribe(keys.cmd_all, ForceCommand, lambda d: inbox.put("cmd", d.msg.robot_id, d.msg.tick))
        live = bus.liveliness(keys.alive_agents)
        scans = [bus.publisher(keys.scan(k)) for k in range(n)]
        _start_agents(procs, n, run_id, listen, key_dir)
        if not live.wait_for([keys.alive_agent(k) for k in range(n)], 60.0):
            raise RuntimeError("floor: agents not ready within 60 s")
        wall, cpu_world, cpu_agents = _world_ticks(scans, inbox, procs, n, ticks, warmup)
        _stop_agents(bus.publisher(keys.control), procs)
        return {"n": n, "ticks": ticks, "ticks_per_s": round(ticks / wall, 1),
                "sim_s_per_wall_s_at_50hz": round(ticks / wall / 50.0, 2),
                "wall_us_per_tick": round(1e6 * wall / ticks, 1),
                "cpu_us_per_tick": {"world": round(1e6 * cpu_world / ticks, 1),
                                    "agents": round(1e6 * cpu_agents / ticks, 1)},
                "messages_per_tick": 3 * n}
    finally:
        bus.close()
        _reap(procs)
        tmp.cleanup()


def _start_agents(procs: list[subprocess.Popen], n: int, run_id: str, listen: str, key_dir: str | None) -> None:
    """The N agent processes (this module's ``--agent K``), each appended to ``procs`` as it starts (so
    that the caller ends those started even if a later one fails)."""
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for k in range(n):
        cmd = [sys.executable, "-m", "deploy.bench.floor", "--agent", str(k), "--n", str(n), "--run-id", run_id,
               "--connect", listen] + (["--key-dir", key_dir] if key_dir else [])
        procs.append(subprocess.Popen(cmd, env=env, cwd=root))


def _world_ticks(scans, inbox: _Inbox, procs: list[subprocess.Popen], n: int, ticks: int,
                 warmup: int) -> tuple[float, float, float]:
    """The world's side of ``warmup + ticks`` ticks: N scans out, then wait for the N commands. (wall s,
    this process's CPU s, the agents' CPU s) of the ticks after the warm-up."""
    ranges = np.full(RAYS, 7.5)
    labels = np.full(RAYS, -2, dtype=np.int8)
    need = [("cmd", k) for k in range(n)]
    children_cpu0 = None
    t0 = c0 = 0.0
    for tick in range(warmup + ticks):
        if tick == warmup:
            t0, c0 = time.perf_counter(), time.process_time()
            children_cpu0 = [_cpu_of(p.pid) for p in procs]
        t_us = tick * 20_000
        for k in range(n):
            scans[k].put(Scan(k, tick, t_us, 0.0, 2 * np.pi / RAYS, 30.0, ranges, labels, 1.0, tick - 1))
        if not inbox.wait(need, tick, 30.0):
            raise RuntimeError(f"floor: tick {tick}: commands missing")
    wall = time.perf_counter() - t0
    cpu_world = time.process_time() - c0
    cpu_agents = sum(_cpu_of(p.pid) - c for p, c in zip(procs, children_cpu0))
    return wall, cpu_world, cpu_agents


def _stop_agents(stop, procs: list[subprocess.Popen]) -> None:
    """The stop on ``stop`` (the control publisher), again and again for at most 10 s, until every agent
    has heard it and gone (``measure``'s finally kills the rest)."""
    deadline = time.monotonic() + 10.0
    for p in procs:
        while p.poll() is None and time.monotonic() < deadline:
            stop.put(RunControl("stop", 0))
            try:
                p.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass


def _reap(procs: list[subprocess.Popen]) -> None:
    """Wait for every agent process (40 s each), killing one that does not end."""
    for p in procs:
        try:
            p.wait(timeout=40)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _cpu_of(pid: int) -> float:
    """utime + stime of a live process (s), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.bench.floor", description=__doc__.splitlines()[0])
    ap.add_argument("--agent", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--run-id", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--connect", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--key-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--no-auth", action="store_true")
    args = ap.parse_args(argv)
    if args.agent is not None:
        return run_agent(args.run_id, args.agent, args.n, args.connect, args.key_dir)
    print(json.dumps(measure(args.n, args.ticks, auth=not args.no_auth), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
