"""Process life of a run: stop signals, parent death, and test points in the start-up.

**Stop signals** (``StopRequest``, ``handle_stop_signals``). SIGINT, SIGTERM and SIGHUP all mean "stop
the run": the handler only passes the signal to a watcher thread (``protocol.signals``: no lock in a
handler), which records the first signal and sets an event; nothing raises. The launcher
(``deploy.run.launcher``), ``shoreline hosts`` and ``shoreline study`` poll the request between steps and
in every wait, so a signal can land anywhere (inside ``subprocess.Popen``, between starting a process
and recording it, during the shutdown) without leaving a process unrecorded or half a shutdown done:
there is no asynchronous exception to interrupt them. The exit status is 128 + the signal (130 SIGINT,
143 SIGTERM, 129 SIGHUP).

**Parent death** (``child_env``, ``die_with_parent``). Every child of a launcher is started with
``SHORELINE_PARENT_PID`` in its environment and its own session (a terminal's Ctrl-C reaches the
launcher only; the launcher stops the children in order). The child (``deploy.cli``, the delay proxy)
asks Linux for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``), then checks the parent is
still the one named: a launcher killed by SIGKILL never leaves a world or a robot running.

**Test points** (``signal_point``): with ``SHORELINE_TEST_SIGNAL_AT=NAME`` in its environment a launcher
sends itself SIGTERM right after it has started the process ``NAME`` (``world``, ``agent-1``,
``routers``), so that tests interrupt the start-up at a chosen point through the real signal path.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading

from protocol.signals import STOP_SIGNALS, on_stop_signals

PARENT_ENV = "SHORELINE_PARENT_PID"
TEST_SIGNAL_ENV = "SHORELINE_TEST_SIGNAL_AT"
PR_SET_PDEATHSIG = 1          # <linux/prctl.h>


class StopRequest:
    """The first stop signal of the process (or a programmatic ``set``): an event any thread can wait on."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None

    def set(self, signum: int = signal.SIGINT) -> None:
        if self.signum is None:
            self.signum = int(signum)
        self.event.set()

    def is_set(self) -> bool:
        """True from the signal handler on (it sets ``signum`` itself), before the watcher sets the event."""
        return self.signum is not None or self.event.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s``; True at once when a stop is requested."""
        return self.is_set() or self.event.wait(max(0.0, timeout_s))

    @property
    def exit_code(self) -> int:
        """128 + the signal: 130 SIGINT, 143 SIGTERM, 129 SIGHUP."""
        return 128 + (self.signum or signal.SIGINT)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum or signal.SIGINT).name


def handle_stop_signals(stop: StopRequest) -> None:
    """SIGINT, SIGTERM and SIGHUP set ``stop`` (main thread only; the handler never raises and takes no
    lock: ``protocol.signals``)."""
    on_stop_signals(stop.set, mark=stop)


def child_env(env: dict | None = None) -> dict:
    """The environment of a child of this process: the parent's pid for ``die_with_parent``, unbuffered."""
    return dict(os.environ if env is None else env, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """In a child started with ``child_env``: ask Linux to send ``sig`` when the parent dies, and exit at
    once (status 128 + sig) if it has died already (before the request was made). Nothing elsewhere."""
    want = os.environ.get(PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != want:        # the parent died before prctl: we were re-parented already
        os._exit(128 + int(sig))


def signal_point(name: str) -> None:
    """Test hook: SIGTERM to this process if ``SHORELINE_TEST_SIGNAL_AT`` names this point."""
    if os.environ.get(TEST_SIGNAL_ENV) == name:
        os.kill(os.getpid(), signal.SIGTERM)
