"""The in-process engine (deploy/run/engine.py) against the multi-process product.

The byte-identity test runs each case twice through the command line, once as the world and one agent
process per robot over Zenoh (each run on its own free loopback ports, every process ended by the
launcher), once in one process, and compares truth.csv byte for byte. The cases are the issue's: the
paper's start (noise-free), square4 with a delayed lossy link and range noise, hexagon6 losing robot 5
at 6 s, and the paper's start with a 0.5 s scan dropout; a few seconds of simulated time each.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "deploy" / "scenarios"
SHORT = ROOT / "tests" / "scenarios" / "short.toml"     # the paper's start and plan, shortened
RUN_TIMEOUT_S = 240


def shoreline(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S)


def _first_segment(scenario: Path, tmp: Path) -> Path:
    """The scenario with its plan cut to the first segment (so that a run can stop after a few seconds),
    as a JSON scenario file."""
    data = tomllib.loads(scenario.read_text())
    data["plan"] = data["plan"][:1]
    out = tmp / f"{scenario.stem}-first-segment.json"
    out.write_text(json.dumps(data))
    return out


def _run(out: Path, engine: str, scenario: Path, args: tuple[str, ...]) -> Path:
    res = shoreline("run", str(scenario), *args, "--engine", engine, "--out", str(out), "--no-progress", "--no-mcap",
                    "--no-figures")
    # (exit 3 is a verdict on a shortened plan, not a failure of the run: the record is what is compared)
    assert res.returncode in (0, 3, 4), f"{engine} run failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
    return out


def _events(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]


NOISE_1CM = ("--set", "sensor.range_noise_m=0.01", "--set", "sensor.speed_noise_m_s=0.01")
CASES = {
    "paper": (SHORT, ("--set", "run.duration_s=4")),
    "square4-delay50ms-loss20pct-1cm": (SCEN / "square4.toml", ("--set", "run.duration_s=4", "--set", "link.delay_s=0.05",
                                                                "--set", "link.loss=0.2", *NOISE_1CM)),
    "hexagon6-kill5-at-6s": (SCEN / "hexagon6.toml", ("--set", "run.duration_s=7.5", "--fault", "kill:5:6")),
    "paper-scan-dropout-0.5s": (SHORT, ("--set", "run.duration_s=4", "--fault", "scan_dropout:1:1.5:0.5")),
    "ring10-ring2-relays": (SCEN / "ring10.toml", ("--set", "run.duration_s=3.2", "--set", "link.topology=ring:2")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_inprocess_truth_is_byte_identical_to_the_multiprocess_lockstep_run(case, tmp_path):
    scenario, args = CASES[case]
    scenario = _first_segment(scenario, tmp_path)
    procs = _run(tmp_path / "processes", "processes", scenario, args)
    inproc = _run(tmp_path / "inprocess", "inprocess", scenario, args)
    a, b = (procs / "truth.csv").read_bytes(), (inproc / "truth.csv").read_bytes()
    assert len(a.splitlines()) > 150, "the multi-process run recorded too little to compare"
    if a != b:
        la, lb = a.decode().splitlines(), b.decode().splitlines()
        first = next((i for i, (x, y) in enumerate(zip(la, lb)) if x != y), min(len(la), len(lb)))
        pytest.fail(f"truth.csv differs from line {first} ({len(la)} vs {len(lb)} lines):\n{la[first:first + 1]}\n"
                    f"{lb[first:first + 1]}")
    s = json.loads((inproc / "summary.json").read_text())
    assert s.get("engine") == "inprocess" and s["world"]["authenticated"] is True
    assert s["world"]["rejected_messages"] == 0
    # each case did what it is there for, in both engines
    for run in (procs, inproc):
        ev = _events(run)
        if "kill" in case:
            assert any(e.get("event") == "agent_lost" and e.get("robot") == 5 for e in ev), run
        if "dropout" in case:
            assert any(e.get("event") == "fault" and e.get("kind") == "scan_dropout" for e in ev), run
        if "loss" in case:
            tel = [json.loads(x) for x in (run / "telemetry.jsonl").read_text().splitlines()]
            assert max(r["counters"].get("link_lost", 0) for r in tel) > 0, run
        if "relays" in case:
            tel = [json.loads(x) for x in (run / "telemetry.jsonl").read_text().splitlines()]
            assert min(r["counters"].get("relayed_in", 0) for r in tel if r["tick"] > 50) > 0, run


def test_inprocess_refuses_real_time_in_one_line(tmp_path):
    res = shoreline("run", str(SHORT), "--engine", "inprocess", "--clock", "realtime", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "lockstep only" in res.stderr
    assert not (tmp_path / "r").exists()


def _pair(auth: bool = True):
    """Two processes' buses on one in-memory network (keys for world, launcher and agents 0..2)."""
    import secrets
    from deploy.run.engine import MemoryBus, MemoryNet
    from protocol.auth import KeyRing, process_names
    keys = {name: secrets.token_bytes(32) for name in process_names(3)}
    ring = (lambda me: KeyRing(me, keys[me], dict(keys))) if auth else (lambda me: None)
    net = MemoryNet()
    return net, MemoryBus(net, "world", ring("world")), MemoryBus(net, "agent/0", ring("agent/0"))


def test_memory_bus_runs_every_delivery_through_the_receivers_checks():
    """Forged, tampered, replayed and wrongly-sent envelopes are rejected and counted by reason, as over
    Zenoh; a valid one reaches the handler; a remote-only subscription does not hear its own bus."""
    from protocol.auth import Senders
    from protocol.messages import Clock
    net, world, agent = _pair()
    got, own = [], []
    agent.subscribe("r/clock", Clock, got.append, Senders.only("world"))
    world.subscribe("r/clock", Clock, own.append, remote_only=True)
    pub = world.publisher("r/clock")
    pub.put(Clock(1, 20_000, "lockstep"))
    assert [d.msg.tick for d in got] == [1] and own == []
    raw = []
    agent.subscribe_raw("r/**", lambda key, data: raw.append(data))
    pub.put(Clock(2, 40_000, "lockstep"))
    signed = raw[-1]
    net.put(None, "r/clock", signed)                                    # the same bytes again: a replay
    net.put(None, "r/clock", signed[:4] + bytes([signed[4] ^ 1]) + signed[5:])   # one bit of the tag: bad tag
    net.put(None, "r/clock", b"junk")                                   # no tag at all
    agent.publisher("r/clock").put(Clock(3, 60_000, "lockstep"))        # a valid agent, not the world
    assert [d.msg.tick for d in got] == [1, 2]
    assert agent.reasons == {"replay": 1, "bad_mac": 1, "unauthenticated": 1, "not_allowed": 1}


def test_memory_bus_liveliness_follows_tokens_and_a_closed_bus_drops_them():
    net, world, agent = _pair(auth=False)
    live = world.liveliness("r/alive/**")
    agent.token("r/alive/agent/0")
    assert live.snapshot() == {"r/alive/agent/0"}
    late = world.liveliness("r/alive/agent/*")          # a watcher declared later sees it too (history)
    assert late.snapshot() == {"r/alive/agent/0"}
    agent.close()                                        # as a killed process: its token goes
    assert live.snapshot() == set() and late.snapshot() == set()
    assert [e[1] for e in live.events] == ["up", "down"]


def test_one_put_is_checked_once_for_its_receivers_but_each_keeps_its_own_rules(monkeypatch):
    """The receivers of one put share its tag check and decoding (the same bytes, the same sender key):
    one decoding for three receivers. The sender rule and the replay guard stay each receiver's own, a
    receiver that holds another key for the sender still finds the tag bad, and a receiver that expects
    another type still refuses it."""
    import secrets
    from deploy.run.engine import MemoryBus
    from protocol.auth import KeyRing, Senders
    from protocol.codec import Decoder
    from protocol.messages import Clock, RunControl
    net, world, agent = _pair()
    keys = dict(world.keyring.peers)
    other = MemoryBus(net, "agent/1", KeyRing("agent/1", keys["agent/1"], dict(keys)))
    forged = MemoryBus(net, "agent/2", KeyRing("agent/2", keys["agent/2"],
                                               dict(keys) | {"world": secrets.token_bytes(32)}))
    decodes = []
    real_decode = Decoder.decode
    monkeypatch.setattr(Decoder, "decode", lambda self, data: decodes.append(1) or real_decode(self, data))
    got = {name: [] for name in ("agent", "other", "picky", "forged", "wrong_type")}
    agent.subscribe("r/clock", Clock, got["agent"].append, Senders.only("world"))
    other.subscribe("r/clock", Clock, got["other"].append, Senders.only("world"))
    other.subscribe("r/clock", Clock, got["picky"].append, Senders.only("launcher"))
    forged.subscribe("r/clock", Clock, got["forged"].append, Senders.only("world"))
    forged.subscribe("r/clock", RunControl, got["wrong_type"].append)
    pub = world.publisher("r/clock")
    pub.put(Clock(1, 20_000, "lockstep"))
    assert [len(got[k]) for k in got] == [1, 1, 0, 0, 0]
    assert got["agent"][0] is got["other"][0]                    # one decoding, shared
    # decoded once for the Clock receivers (the forged key ring's second, failing, try included) and
    # once for the RunControl one
    assert len(decodes) == 3
    assert other.reasons == {"not_allowed": 1}
    assert forged.reasons == {"bad_mac": 1, "malformed": 1}
    assert f"expected {RunControl.TYPE!r}" in forged.last_reject["r/clock"]
    raw = []
    agent.subscribe_raw("r/**", lambda key, data: raw.append(data))
    pub.put(Clock(2, 40_000, "lockstep"))
    net.put(None, "r/clock", raw[-1])                            # a replay: every receiver refuses it itself
    assert agent.reasons == {"replay": 1} and other.reasons == {"not_allowed": 3, "replay": 1}
