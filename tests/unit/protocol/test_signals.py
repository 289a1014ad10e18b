"""protocol.signals: a stop signal reaches its callbacks, and a flood of them never deadlocks the process
(a handler that set a ``threading.Event`` itself did: the launcher's SIGKILL left agents and worlds in a
futex wait forever, 4 of 22 times)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]

FLOOD = textwrap.dedent("""
    import os, signal, subprocess, sys, threading
    from protocol.signals import on_stop_signals
    got = []
    ev = threading.Event()
    cond = threading.Condition()
    on_stop_signals(lambda s: (got.append(s), ev.set()))
    for _ in range(3):       # each round: another process sends 20 000 SIGTERMs while we wait on events
        killer = subprocess.Popen([sys.executable, "-c",
            "import os, signal\\nfor _ in range(20000):\\n    os.kill(%d, signal.SIGTERM)" % os.getpid()])
        while killer.poll() is None:
            ev.wait(1e-5)
            ev.clear()
            with cond:
                cond.wait(1e-5)
    ev.wait(5.0)
    print("survived", set(got) == {int(signal.SIGTERM)})
""")


def test_a_flood_of_stop_signals_never_deadlocks_the_main_thread():
    """On the old handler (``lambda *_: event.set()``) this deadlocked in 3 of 4 rounds here."""
    res = subprocess.run([sys.executable, "-c", FLOOD], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "survived True", res.stdout + res.stderr


def test_each_stop_signal_reaches_every_callback_with_its_number():
    code = textwrap.dedent("""
        import os, signal, threading
        from protocol.signals import on_stop_signals
        seen = {"a": [], "b": []}
        done = threading.Event()
        on_stop_signals(lambda s: seen["a"].append(s))
        on_stop_signals(lambda s: (seen["b"].append(s), len(seen["b"]) == 3 and done.set()))
        for sig in (signal.SIGHUP, signal.SIGINT, signal.SIGTERM):
            os.kill(os.getpid(), sig)
        assert done.wait(10.0)
        print(seen["a"], seen["b"])
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[1, 2, 15] [1, 2, 15]"
