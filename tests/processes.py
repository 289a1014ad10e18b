"""The process table, for tests that check no process of a run is left (by its run id or directory)."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def processes_mentioning(text: str) -> list[int]:
    """Pids (other than this one) whose command line contains ``text``."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if text in (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def wait_gone(text: str, within_s: float) -> list[int]:
    """Poll the process table until no process mentions ``text`` (deadline); returns those left."""
    deadline = time.monotonic() + within_s
    while (left := processes_mentioning(text)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def kill_mentioning(text: str) -> list[int]:
    """SIGKILL every process that mentions ``text`` (a test's clean-up); returns their pids."""
    pids = processes_mentioning(text)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return pids
