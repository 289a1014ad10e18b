"""The agent's task table and a fixed-rate scheduler that never bursts to catch up.

One table holds every loop's rate and time budget (ArduPilot's SCHED_TASK idea): sensor (perception of
the newest scan into this robot's frame measurement), peer (publish it), estimator (the formation's
shared filter, ``agent.fusion``, over every member's messages), control (law (19) at the fused state),
telemetry. The paper's per-robot Algorithms 1–2 are not the loop: the firmware perceives, shares and
fuses one estimate for the whole formation (``agent.core``). The scheduler is
driven by a time in integer microseconds — the world's tick time under lockstep, the wall clock in
real time — and runs, in table order, every task whose next due time has come. A task that comes due
more than one period late runs once; the periods it missed are counted as *skipped* and its next due
time moves to the next period boundary after now. A run longer than its budget counts as an *overrun*
(measured with a monotonic performance counter, which is the scheduler's only clock read).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable


@dataclass(frozen=True)
class TaskSpec:
    """name, rate (Hz), CPU budget per run (µs)."""

    name: str
    rate_hz: float
    budget_us: int

    @property
    def period_us(self) -> int:
        return int(round(1e6 / self.rate_hz))


def task_table(sensor_hz: float, estimator_hz: float, peer_hz: float, control_hz: float,
               telemetry_hz: float) -> tuple[TaskSpec, ...]:
    """THE table of the agent's loops, in the order they run within one instant."""
    return (
        TaskSpec("sensor", sensor_hz, 4_000),        # newest scan + speed; perception → own frame measurement
        TaskSpec("peer", peer_hz, 1_000),            # publish this robot's PeerObservation (measurement, speed, force)
        TaskSpec("estimator", estimator_hz, 3_000),  # fuse every member's messages: the shared filter (agent.fusion)
        TaskSpec("control", control_hz, 3_000),      # supervisor, then law (19) at the fused state → own force
        TaskSpec("telemetry", telemetry_hz, 1_000),
    )


@dataclass
class TaskStats:
    runs: int = 0
    overruns: int = 0
    skipped: int = 0
    max_us: int = 0
    total_us: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"runs": self.runs, "overruns": self.overruns, "skipped": self.skipped, "max_us": self.max_us,
                "mean_us": self.total_us // max(self.runs, 1)}


@dataclass
class _Entry:
    spec: TaskSpec
    fn: Callable[[int], None]
    next_due_us: int = 0
    stats: TaskStats = field(default_factory=TaskStats)


class Scheduler:
    """Runs the table's tasks at their rates on a supplied time base (µs)."""

    def __init__(self, specs: tuple[TaskSpec, ...], fns: dict[str, Callable[[int], None]], start_us: int = 0):
        missing = [s.name for s in specs if s.name not in fns]
        if missing:
            raise ValueError(f"no function for task(s) {missing}")
        self.entries = [_Entry(s, fns[s.name], start_us) for s in specs]

    def run_due(self, now_us: int, only: tuple[str, ...] | None = None) -> list[str]:
        """Run every due task once, in table order (only those named in ``only``, if given: a tick can
        be split in phases around a wait); returns the names run."""
        ran = []
        for e in self.entries:
            if now_us < e.next_due_us or (only is not None and e.spec.name not in only):
                continue
            period = e.spec.period_us
            late = (now_us - e.next_due_us) // period
            e.stats.skipped += int(late)
            t0 = time.perf_counter_ns()
            e.fn(now_us)
            dt_us = (time.perf_counter_ns() - t0) // 1000
            e.stats.runs += 1
            e.stats.total_us += dt_us
            e.stats.max_us = max(e.stats.max_us, dt_us)
            if dt_us > e.spec.budget_us:
                e.stats.overruns += 1
            e.next_due_us += (late + 1) * period
            ran.append(e.spec.name)
        return ran

    def next_due_us(self) -> int:
        return min(e.next_due_us for e in self.entries)

    def stats(self) -> dict[str, dict[str, int]]:
        return {e.spec.name: e.stats.as_dict() for e in self.entries}
