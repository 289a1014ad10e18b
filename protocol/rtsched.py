"""Real-time scheduling of the processes that keep time (``--clock realtime``): the world and the agents.

What a process that keeps time gets (``enter_realtime`` before its Zenoh session opens,
``tune_session_threads`` after, ``GcPacer`` around the loop), as PX4 and ArduPilot give their
estimator and control loops:

================  ==========================================  ======================================
process           thread                                      policy (default priority)
================  ==========================================  ======================================
world             main: the tick loop (physics, sensors)      SCHED_FIFO ``physics.rt_priority`` (60)
world             every Zenoh thread: ``rx-*``, ``tx-*``,     SCHED_FIFO, the same priority
                  ``net-*``, ``app-*``, ``acc-*`` and the
                  callback threads ``z-<key>``
agent             main: the firmware's loop                   SCHED_FIFO ``agent.rt_priority`` (50)
agent             every Zenoh thread (as the world's)         SCHED_FIFO, the same priority
launcher,         the thread that runs the launch, its Zenoh  SCHED_OTHER at nice ``RECORDER_NICE``
recorder          session's threads and the MCAP writer       (−10): above the load, outside the
                  (``launcher_realtime``)                     real-time budget (children reset it)
================  ==========================================  ======================================

The world is above the agents: it is the clock and the physics, and a world that waits behind an
agent delays every robot's sensors. The Zenoh threads are named by Zenoh itself (``/proc/PID/task/*/comm``):
they are created after ``enter_realtime`` and inherit its policy; once every link is up (the run's
start) ``tune_session_threads`` records every thread's policy by name (the world's ``world.json`` and each agent's ``agent-K.stats.json``, key
``realtime.threads``; ``threads_at_end`` again at the end: Zenoh's thread pools are fixed once started). Python callbacks run on the
callback threads zenoh-python starts, one per callback subscription (measured: a subscriber's handler
never runs on ``rx-*``); ``protocol.bus`` names each ``z-<key>`` on its first message. They take the
GIL: one left at normal priority would hold it, preempted by the load, while the tick waits for it
(a priority inversion that cost 20 % of the actuation instants on a loaded host). Nor are ``net-*`` /
``app-*`` / ``acc-*`` mere upkeep: with them put back to normal priority, the paper in real time beside
two busy processes missed 7.5 % of its actuation instants, with them at SCHED_FIFO 0.8 % (12 s runs,
load average 7, same session): they are on the data path, and every Zenoh thread keeps the policy.
The rule behind both: in a process that keeps time, every thread that takes the GIL runs at the
process's priority (the world's ``truth.csv`` writer thread too).
An idle thread at SCHED_FIFO costs nothing; the kernel's real-time throttling
(``kernel.sched_rt_runtime_us``, 95 % by default) bounds what a runaway one could take.

**Pinning** (``cpu_plan``): a tick thread is pinned to a CPU of its own only when the host has a CPU for
every process that keeps time (N + 1) and one to spare for everything else. On fewer CPUs (this 2-core
machine runs 4 such processes for the paper) pinning makes a runnable process wait for "its" CPU while
the other is free; unpinned, the kernel's real-time scheduler runs the highest-priority runnable
thread on any CPU, which is what a loaded host needs.

**Memory** is locked with ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: every page that is
touched stays resident (no page-out, no major fault in a tick); ``MCL_ONFAULT`` keeps the threads'
reserved but untouched stacks out of the resident set.

**The garbage collector** (``GcPacer``): after start-up ``gc.freeze()`` moves every object made so far
into a permanent generation the collector never scans, automatic collection is turned off, and the
loop calls ``GcPacer.between_ticks()`` once its tick's output has gone: it runs the collection that
CPython would have run by its own thresholds, there and only there.

**Refusal.** Where the host refuses (``EPERM``: no ``CAP_SYS_NICE`` and ``RLIMIT_RTPRIO`` 0, or a cgroup
without real-time runtime), the process runs at normal priority and logs one warning line naming why;
``shoreline run`` says the same once on stderr (``probe``). A priority of 0 in the scenario turns the
whole treatment off (policy, locking, pinning and the collector's pacing).
"""
from __future__ import annotations

import ctypes
import gc
import os
import resource
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4          # <sys/mman.h>
CAP_SYS_NICE = 23                                        # <linux/capability.h>
WORLD_PRIORITY = 60
AGENT_PRIORITY = 50
RECORDER_NICE = -10      # the launcher's recording: at nice 0 its backlog grew 6 %/min under load
UPKEEP_THREAD_PREFIXES = ()   # threads put back to normal priority: none (module docstring: measured)


@dataclass
class RtState:
    """What a process got: the policy (``granted`` and, if not, ``why``), memory locking, the CPU it is
    pinned to (None: not pinned), and every thread's policy by name once the session is open."""

    requested: int = 0
    granted: bool = False
    why: str | None = None
    memory_locked: bool = False
    memory_why: str | None = None
    cpu: int | None = None
    threads: dict[str, str] = field(default_factory=dict)
    threads_at_end: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"requested_priority": self.requested, "granted": self.granted, "why": self.why,
                "memory_locked": self.memory_locked, "memory_why": self.memory_why, "cpu": self.cpu,
                "threads": dict(self.threads), "threads_at_end": dict(self.threads_at_end)}


def _has_cap(bit: int) -> bool:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except OSError:
        pass
    return False


def refusal_reason(exc: OSError, priority: int) -> str:
    """Why ``sched_setscheduler(SCHED_FIFO, priority)`` was refused, in words (for the one warning line)."""
    if not hasattr(os, "SCHED_FIFO"):
        return f"this platform ({sys.platform}) has no SCHED_FIFO"
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO) if hasattr(resource, "RLIMIT_RTPRIO") else (0, 0)
    if exc.errno == 1:   # EPERM
        if not _has_cap(CAP_SYS_NICE) and soft < priority:
            return f"no CAP_SYS_NICE and RLIMIT_RTPRIO is {soft} (< {priority}): not root, or a container without it"
        return "the kernel refused it with the capability present: the cgroup grants no real-time runtime " \
               "(cpu.rt_runtime_us = 0)"
    if exc.errno == 22:  # EINVAL
        return f"priority {priority} is outside SCHED_FIFO's range {os.sched_get_priority_min(os.SCHED_FIFO)}–" \
               f"{os.sched_get_priority_max(os.SCHED_FIFO)}"
    return f"{os.strerror(exc.errno or 0)} (errno {exc.errno})"


def set_fifo(tid: int, priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for thread ``tid`` (0: the calling thread); None, or why it was refused."""
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return f"this platform ({sys.platform}) has no SCHED_FIFO"
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return None
    except OSError as exc:
        return refusal_reason(exc, priority)


def set_normal(tid: int) -> None:
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def probe(priority: int) -> str | None:
    """Would this host grant SCHED_FIFO at ``priority``? Tried on a throw-away thread (this process's
    own threads stay as they are); None if granted, else why not."""
    out: list = []

    def attempt() -> None:
        why = set_fifo(0, priority)
        if why is None:
            set_normal(0)
        out.append(why)

    t = threading.Thread(target=attempt, name="rt-probe")
    t.start()
    t.join()
    return out[0]


def launcher_realtime(nice: int = RECORDER_NICE) -> str | None:
    """The launcher in a real-time run: the calling thread (and every thread it starts afterwards: its Zenoh
    session's and the recorder's writer) at nice ``nice``, still SCHED_OTHER. In real time the producers
    do not wait for the recorder: at nice 0 on a loaded host its queue grew without bound. At SCHED_FIFO
    20 it kept up but spent the real-time budget (``kernel.sched_rt_runtime_us``: 95 % of each CPU): the
    kernel throttled every real-time thread ("RT throttling activated") and the world's schedule slipped
    113–126 times in 5 minutes instead of 14–18. The processes it starts inherit the nice value and
    reset it (``enter_realtime``). None, or why it was refused."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)   # (Linux: this thread)
        return None
    except (OSError, AttributeError) as exc:
        return f"nice {nice} refused ({exc})"


def restore_launcher() -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 0)
    except (OSError, AttributeError):
        pass


def lock_memory() -> str | None:
    """``mlockall`` (see the module docstring); None, or why not."""
    if not sys.platform.startswith("linux"):
        return f"no mlockall on {sys.platform}"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError as exc:
        return f"libc not loadable ({exc})"
    for flags in (MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, MCL_CURRENT | MCL_FUTURE):
        if libc.mlockall(flags) == 0:
            return None
        err = ctypes.get_errno()
        if err != 22:    # EINVAL: a kernel without MCL_ONFAULT; try without it
            break
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return f"{os.strerror(err)} (no CAP_IPC_LOCK, RLIMIT_MEMLOCK {soft} B)"


def cpu_plan(n_cpus: int, n_timekeepers: int, index: int) -> int | None:
    """The CPU the ``index``-th process that keeps time (0 = the world, 1.. = the agents) is pinned to,
    or None (not pinned) when the host has no CPU for each of them plus one for everything else."""
    if n_cpus < n_timekeepers + 1 or not 0 <= index < n_timekeepers:
        return None
    return n_cpus - 1 - index     # from the last CPU down: CPU 0 keeps the interrupts and the rest


def enter_realtime(priority: int, index: int, n_timekeepers: int, log) -> RtState:
    """Before the process's Zenoh session opens: SCHED_FIFO for the calling (main) thread and every thread
    started after it, memory locked, pinned per ``cpu_plan``. ``priority`` 0: nothing (turned off).
    Logs one warning line when the policy is refused, naming why."""
    st = RtState(requested=priority)
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 0)   # (a launcher's nice is not ours)
    except (OSError, AttributeError):
        pass
    if priority <= 0:
        set_normal(0)
        st.why = "turned off (rt_priority = 0)"
        return st
    st.why = set_fifo(0, priority)
    st.granted = st.why is None
    if not st.granted:
        log.warning("real-time policy refused (SCHED_FIFO %d): %s; running at normal priority", priority, st.why)
        return st
    st.memory_why = lock_memory()
    st.memory_locked = st.memory_why is None
    if not st.memory_locked:
        log.warning("memory not locked: %s", st.memory_why)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpu = cpu_plan(len(cpus), n_timekeepers, index)
    if cpu is not None:
        os.sched_setaffinity(0, {cpus[cpu]})
        st.cpu = cpus[cpu]
    return st


def thread_policies() -> dict[str, str]:
    """Every thread of this process: ``name[tid]`` → ``FIFO 50`` / ``OTHER``."""
    out = {}
    try:
        tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm", encoding="utf-8") as f:
                name = f.read().strip()
            pol = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
        except OSError:
            continue
        out[f"{name}[{tid}]"] = f"FIFO {prio}" if pol == os.SCHED_FIFO else "OTHER"
    return out


def tune_session_threads(st: RtState) -> None:
    """After the session opened (its threads inherited the main thread's policy): the threads named in
    ``UPKEEP_THREAD_PREFIXES`` go back to normal (none: see the module docstring); records every thread's
    policy in ``st.threads``. Threads Zenoh starts later inherit from their creator."""
    if st.granted:
        main = threading.main_thread().native_id
        for tid_name in thread_policies():
            name, tid = tid_name.rsplit("[", 1)
            tid = int(tid[:-1])
            if tid != main and UPKEEP_THREAD_PREFIXES and name.startswith(UPKEEP_THREAD_PREFIXES):
                set_normal(tid)
    st.threads = thread_policies()


class GcPacer:
    """The garbage collector kept out of the tick (module docstring): ``start()`` after start-up freezes
    what exists and turns automatic collection off; ``between_ticks()`` runs the collection CPython's
    own thresholds call for, at the one point of the loop where it may; ``stop()`` restores the
    collector. Counts the collections by generation and the longest one."""

    def __init__(self) -> None:
        self.active = False
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.max_us = 0
        self.frozen = 0

    def start(self) -> None:
        gc.collect()
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        gc.disable()
        self.active = True

    def between_ticks(self) -> None:
        if not self.active:
            return
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self.thresholds
        if c0 < t0:
            return
        gen = 2 if c1 >= t1 and c2 >= t2 else 1 if c1 >= t1 else 0
        t = time.perf_counter_ns()
        gc.collect(gen)
        self.max_us = max(self.max_us, (time.perf_counter_ns() - t) // 1000)
        self.collections[gen] += 1

    def stop(self) -> None:
        if self.active:
            gc.enable()
            self.active = False

    def stats(self) -> dict:
        return {"paced": self.active or any(self.collections), "frozen_objects": self.frozen,
                "collections_by_generation": list(self.collections), "max_collection_us": self.max_us}


class Histogram:
    """Durations in µs kept in fixed bins (``resolution_us`` wide up to ``range_us``, one overflow bin)
    and the exact maximum: percentiles of a run of any length in constant memory (a long run must not
    grow a list per tick). A percentile is its bin's upper edge (overflow: the maximum)."""

    def __init__(self, resolution_us: int = 10, range_us: int = 200_000):
        self.res = int(resolution_us)
        self.nbins = int(range_us) // self.res
        self.counts = np.zeros(self.nbins + 1, dtype=np.int64)
        self.n = 0
        self.max_us = 0

    def add(self, us: int) -> None:
        us = max(int(us), 0)
        self.counts[min(us // self.res, self.nbins)] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us

    def percentile_us(self, q: float) -> float | None:
        """The ``q``-th percentile (0–100), µs; None when empty."""
        if not self.n:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), max(1, int(np.ceil(q / 100.0 * self.n)))))
        return float(self.max_us) if k >= self.nbins else float(min((k + 1) * self.res, self.max_us))
