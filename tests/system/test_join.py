"""Joining a run from outside (issue 9, part 4): `shoreline run --run-id ID --listen ENDPOINT` lets a
recorder, a viewer or another host's process join; `--connect ENDPOINT` and `--zenoh-config FILE` make
the run's processes reach out to a listener instead.

An outside listener verifies the tags (it holds the run's keys: `KeyRing.verifier`), so what it hears is
known to come from the world. Each test uses its own run id and ports, waits on conditions with
deadlines and ends the run it started (Ctrl-C: exit 130, the launcher stops the world and the agents).
"""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

from protocol.auth import KeyRing, Senders
from protocol.bus import Bus
from protocol.keys import Keys
from protocol.messages import Clock
from protocol.zenoh_config import free_tcp_port, make_config

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "scenarios" / "short.toml"
FIRST_CLOCK_DEADLINE_S = 60.0


def _start_run(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", str(SHORT), "--out", str(out), "--no-progress",
                             *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_until(cond, deadline_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + deadline_s
    while not cond():
        assert proc.poll() is None, f"shoreline run exited early ({proc.returncode}):\n{proc.stdout.read()}"
        assert time.monotonic() < end, f"condition not met within {deadline_s:.0f} s"
        time.sleep(0.05)


def _stop_run(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def _hear_first_clock(bus: Bus, run_id: str) -> Clock:
    """The first Clock heard (any rate: only its arrival is awaited, with a deadline); then, so that the
    test's Ctrl-C finds the launcher past its start-up, the first Clock of a started run (tick ≥ 1)."""
    heard: queue.Queue = queue.Queue()
    bus.subscribe(Keys(run_id).clock, Clock, heard.put, Senders.only("world"))
    end = time.monotonic() + FIRST_CLOCK_DEADLINE_S
    first = heard.get(timeout=FIRST_CLOCK_DEADLINE_S)
    assert first.src == "world" and isinstance(first.msg, Clock)
    d = first
    while d.msg.tick < 1:
        d = heard.get(timeout=max(0.1, end - time.monotonic()))
    return first.msg


def test_an_outside_session_connected_to_the_worlds_endpoint_hears_the_clock_with_valid_tags(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_id = f"join{os.getpid()}"
    out = tmp_path / "run"
    proc = _start_run(out, "--run-id", run_id, "--listen", endpoint)
    bus = None
    try:
        _wait_until(lambda: (out / "world.log").exists(), 60, proc)    # written after the run's keys
        bus = Bus(make_config(connect=[endpoint]), "listener", KeyRing.verifier(out / "keys"))
        clock = _hear_first_clock(bus, run_id)
        assert clock.mode == "lockstep"
        assert bus.reasons == {}, bus.last_reject                        # every tag checked and valid
    finally:
        if bus is not None:
            bus.close()
        log = _stop_run(proc)
    assert proc.returncode == 130, log


def test_a_run_given_connect_and_a_zenoh_config_reaches_an_outside_listener(tmp_path):
    """The listener only listens; the run's processes dial it (`--connect`), with the bundled loopback
    peer file as their base config (`--zenoh-config`)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_id = f"dial{os.getpid()}"
    out = tmp_path / "run"
    listener = zenoh_listener = None
    proc = None
    try:
        zenoh_listener = make_config(listen=[endpoint])
        proc = _start_run(out, "--run-id", run_id, "--connect", endpoint,
                          "--zenoh-config", str(ROOT / "deploy" / "zenoh" / "loopback-peer.json5"))
        _wait_until(lambda: (out / "world.log").exists(), 60, proc)
        listener = Bus(zenoh_listener, "listener", KeyRing.verifier(out / "keys"))
        _hear_first_clock(listener, run_id)
        assert listener.reasons == {}, listener.last_reject
    finally:
        if listener is not None:
            listener.close()
        log = _stop_run(proc) if proc is not None else ""
    assert proc.returncode == 130, log


def _shoreline(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)


def test_bad_join_options_get_one_line_naming_the_problem_and_exit_2(tmp_path):
    out = tmp_path / "never"
    cases = [
        (["--bogus"], "--bogus"),
        (["--connect", "127.0.0.1:7447"], "--connect"),
        (["--connect", "tcp/127.0.0.1:70000"], "tcp/127.0.0.1:70000"),
        (["--listen", "tcp/127.0.0.1"], "--listen"),
        (["--zenoh-config", str(tmp_path / "missing.json5")], "missing.json5"),
        (["--zenoh-config", str(ROOT / "deploy" / "zenoh" / "host-router.json5")], "mode 'router'"),
    ]
    for extra, named in cases:
        res = _shoreline("run", str(SHORT), "--out", str(out), *extra)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and named in lines[0], (extra, res.stderr)
    assert not out.exists()


def test_a_listen_endpoint_already_taken_ends_the_run_with_the_worlds_error_not_a_timeout(tmp_path):
    """The world cannot bind its endpoint (another socket holds the port): the launcher sees the world
    process end and says so in one line with the world's own error, instead of waiting out its 30 s for
    a token that cannot come."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen(1)
        port = held.getsockname()[1]
        res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(SHORT), "--set", "run.duration_s=0.5",
                              "--listen", f"tcp/127.0.0.1:{port}", "--no-mcap", "--no-figures", "--no-progress",
                              "--out", str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    err = [x for x in res.stderr.splitlines() if x.strip()]
    assert res.returncode != 0 and len(err) == 1, res.stdout + res.stderr
    assert "the world exited" in err[0] and "already in use" in err[0] and "did not come up" not in err[0], err[0]
