"""Stop signals for every process of a run (launcher, world, agents, recorder, router), without a lock in
the handler.

A Python signal handler runs in the main thread between two bytecodes, wherever that thread is: inside
``threading.Event.set`` of an earlier signal's handler, or just after ``Event.wait`` re-acquired the
event's lock. A handler that sets an ``Event`` there waits for a lock its own thread holds, forever.
Measured: 4 of 22 launchers SIGKILLed mid-run left the world or an agent in a futex wait with two to four
nested ``Event.set`` frames of the handler on its stack (the parent-death SIGTERM had arrived).

So the handler here only writes the signal's number to a pipe (``os.write`` takes no Python lock); a
watcher thread reads it and calls the callbacks, where taking locks is safe. A process has one pipe and
one watcher; ``on_stop_signals`` adds a callback (a firmware's and a world's stop each get theirs). Who
must see the stop at the main thread's very next bytecode (the launcher: no process starts once it has
come) also passes a ``mark``, whose ``signum`` attribute the handler sets itself: a plain attribute
store, no lock.
"""
from __future__ import annotations

import os
import signal
import threading
from typing import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

_callbacks: list[Callable[[int], None]] = []
_marks: list[object] = []
_pipe_w: int | None = None
_install_lock = threading.Lock()


def _handler(signum: int, _frame) -> None:
    for mark in _marks:
        if mark.signum is None:
            mark.signum = signum
    try:
        os.write(_pipe_w, bytes((signum,)))
    except OSError:       # the pipe is full (a flood of signals): the first ones are on their way already
        pass


def _watch(fd: int) -> None:
    while True:
        try:
            data = os.read(fd, 64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            for callback in list(_callbacks):
                callback(signum)


def on_stop_signals(callback: Callable[[int], None], signals: tuple[int, ...] = STOP_SIGNALS,
                    mark: object | None = None) -> None:
    """From now on each of ``signals`` calls ``callback(signum)`` from the watcher thread (call from the
    main thread: only it may install signal handlers), and sets ``mark.signum`` at once if it is None.
    Callbacks must not block."""
    global _pipe_w
    with _install_lock:
        if _pipe_w is None:
            r, w = os.pipe()
            os.set_blocking(w, False)
            _pipe_w = w
            threading.Thread(target=_watch, args=(r,), name="stop-signals", daemon=True).start()
        _callbacks.append(callback)
        if mark is not None:
            _marks.append(mark)
    for sig in signals:
        signal.signal(sig, _handler)

