"""``shoreline replay run.mcap --agent K``: feed one agent's firmware the inputs recorded for robot K and
check that it commands what it commanded in the run.

The real firmware runs: ``agent.node.Firmware`` with its HAL, link receiver, task table, scheduler and
supervisor, on :class:`ReplayBus`, an in-process stand-in for ``protocol.bus.Bus`` that implements what
the firmware uses of it (publishers, subscriptions with their sender rules, liveliness, tokens) and
passes every recorded sample through ``Bus.receiver``: the same tag check, decoding, sender rule and
replay guard as over Zenoh. The recorded bytes are the raw channels of the MCAP (``deploy.record.record``).

Lockstep recordings are fed tick by tick, as the world paces them: for tick k, the clock, every peer
message of tick k (the link model, deterministic in lockstep from the sender's tick and the parameter
file's ``link_seed``, re-applies delay and loss), then robot K's speed and scan (the speed, alone or
inside the scan, starts the tick); the
feeder then waits for the firmware's ForceCommand of tick k before going on. The commands must be
identical to the recorded ones: tick, time, mode and both force floats bit for bit.

Real-time recordings are fed in the order the recorder heard them, waiting for the firmware's command
after each of robot K's speeds (alone or inside a scan). The firmware's waits and its link model run on this process's clock,
so the commands are *not expected to be identical*: the result reports how well they agree.

Not replayed: liveliness (every process of the run is taken as alive throughout) and commands the
agent sent after the run's stop (mode ``stopped``: when the stop arrives is a race in the run).
"""
from __future__ import annotations

import argparse
import logging
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from agent.node import AgentParams, Firmware
from deploy.params import error_line
from deploy.record.mcap_read import RecordingError, open_recording, raw_messages
from protocol.auth import KeyRing, split
from protocol.bus import Bus, Liveliness
from protocol.codec import Decoder
from protocol.keys import Keys
from protocol.messages import ForceCommand

COMMAND_DEADLINE_S = 10.0


class _CapturePublisher:
    def __init__(self, bus: "ReplayBus", key: str):
        self._bus = bus
        self.key = key
        self.seq = 0

    def put(self, msg) -> int:
        self.seq += 1
        self._bus._published(self.key, msg)
        return self.seq

    def undeclare(self) -> None:
        pass


class ReplayBus(Bus):
    """What ``Firmware`` uses of :class:`protocol.bus.Bus`, without a Zenoh session: ``deliver(key, bytes)``
    hands a recorded sample to every matching subscription through ``Bus.receiver``; publications are
    captured (``sent``); liveliness reports ``alive`` (the run's processes) plus the tokens declared.

    Without a keyring, tagged samples have their tag stripped unchecked (the run's ``keys/`` were not
    given); with one, they are checked exactly as the firmware checked them."""

    def __init__(self, src: str, keyring: KeyRing | None, alive: set[str]):
        self._init_state(src, keyring)     # (no session: deliberately not Bus.__init__)
        self._subs: list[tuple[zenoh.KeyExpr, object]] = []
        self._alive = set(alive)
        self.sent: dict[str, list] = {}
        self.sent_cond = threading.Condition()

    def publisher(self, key: str) -> _CapturePublisher:
        return _CapturePublisher(self, key)

    def _published(self, key: str, msg) -> None:
        with self.sent_cond:
            self.sent.setdefault(key, []).append(msg)
            self.sent_cond.notify_all()

    def subscribe(self, key, expect, handler, allow=None, remote_only=False):
        receive = self.receiver(key, expect, handler, allow)
        self._subs.append((zenoh.KeyExpr(key), receive))
        return receive

    def subscribe_raw(self, key, handler):
        raise NotImplementedError("the firmware takes no raw subscription")

    def deliver(self, key: str, data: bytes) -> None:
        if self.keyring is None:
            env = split(data)
            data = data if env is None else env
        ke = zenoh.KeyExpr(key)
        for sub_ke, receive in self._subs:
            if sub_ke.intersects(ke):
                receive(key, data)

    def liveliness(self, key: str) -> Liveliness:
        live = Liveliness()
        ke = zenoh.KeyExpr(key)
        live.alive = {k for k in self._alive if ke.intersects(zenoh.KeyExpr(k))}
        return live

    def token(self, key: str):
        self._alive.add(key)
        return key

    def close(self) -> None:
        pass


@dataclass
class ReplayResult:
    agent: int
    clock: str
    compared: int = 0
    identical: int = 0
    mismatches: int = 0
    first_mismatch: str | None = None
    not_replayed: int = 0            # recorded commands the replay produced no command for
    max_abs_diff_n: float = 0.0
    median_abs_diff_n: float = 0.0
    rejected: dict = field(default_factory=dict)
    verified: bool = False

    @property
    def ok(self) -> bool:
        return self.compared > 0 and self.mismatches == 0 and self.not_replayed == 0

    def line(self) -> str:
        head = f"replay agent {self.agent}"
        if self.clock == "lockstep":
            verdict = "identical, bit for bit" if self.ok else "MISMATCH"
            s = (f"{head} (lockstep): {self.compared} ticks compared, {self.mismatches} mismatches, "
                 f"{self.not_replayed} not replayed: {verdict}")
        else:
            s = (f"{head} (real-time recording: agreement only, not expected bit-identical): {self.compared} ticks "
                 f"compared, {self.identical} identical, {self.mismatches} differ, |Δf| median {self.median_abs_diff_n:.3g} N "
                 f"max {self.max_abs_diff_n:.3g} N, "
                 f"{self.not_replayed} not replayed")
        if self.first_mismatch:
            s += f"; first mismatch: {self.first_mismatch}"
        if not self.verified:
            s += " (tags not checked: no key directory)"
        return s


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _same(a: ForceCommand, b: ForceCommand) -> bool:
    return (a.tick == b.tick and a.t_us == b.t_us and a.mode == b.mode
            and _bits(a.force_body_n[0]) == _bits(b.force_body_n[0]) and _bits(a.force_body_n[1]) == _bits(b.force_body_n[1]))


def _describe(rec: ForceCommand, rep: ForceCommand | None) -> str:
    got = "none" if rep is None else f"({rep.force_body_n[0]!r}, {rep.force_body_n[1]!r}) {rep.mode}"
    return f"tick {rec.tick}: recorded ({rec.force_body_n[0]!r}, {rec.force_body_n[1]!r}) {rec.mode}, replayed {got}"


class _Feed:
    """The recorded samples robot K's firmware subscribes to, decoded once for their ticks."""

    def __init__(self, raws, keys: Keys, k: int, n: int):
        dec = Decoder()
        self.scan: dict[int, list] = {}
        self.speed: dict[int, list] = {}
        self.ticks: set[int] = set()    # ticks that a speed starts (a Speed, or a scan carrying one)
        self.peers: dict[int, list] = {}
        self.clock: dict[int, list] = {}
        self.before: list = []          # readiness hellos, run start
        self.stop: list = []
        self.ordered: list = []         # every input in arrival order (real time)
        self.recorded: dict[int, ForceCommand] = {}
        peer_keys = {keys.peer(j) for j in range(n)}
        for r in raws:
            env = split(r.data)
            d = dec.decode(r.data if env is None else env)
            if d is None:
                continue
            item = (r.key, r.data)
            if r.key == keys.cmd(k) and d.type == "force_command":
                self.recorded.setdefault(d.msg.tick, d.msg)
                continue
            if r.key == keys.control:
                (self.stop if d.msg.command == "stop" else self.before).append(item)
                if d.msg.command != "stop":
                    self.ordered.append(item)
                continue
            tick = getattr(d.msg, "tick", None)
            if tick is None:
                continue
            if r.key == keys.scan(k):
                self.scan.setdefault(tick, []).append(item)
                if d.type == "scan" and d.msg.speed_m_s is not None:
                    self.ticks.add(tick)
            elif r.key == keys.speed(k):
                self.speed.setdefault(tick, []).append(item)
                self.ticks.add(tick)
            elif r.key in peer_keys:
                if tick < 0:
                    self.before.append(item)
                else:
                    self.peers.setdefault(tick, []).append(item)
            elif r.key == keys.clock:
                self.clock.setdefault(tick, []).append(item)
            else:
                continue
            self.ordered.append(item)


def _wait_command(bus: ReplayBus, key: str, tick: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    with bus.sent_cond:
        while not any(c.tick >= tick for c in bus.sent.get(key, [])[-3:]):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            bus.sent_cond.wait(left)
        return True


def replay(path, agent: int, key_dir: Path | None = None) -> ReplayResult:
    """Run robot ``agent``'s firmware on the recording at ``path``; raises RecordingError on bad input."""
    rec = open_recording(path)
    names = sorted(n for n in rec.attachments if n.startswith("agent-") and n.endswith(".params.json"))
    name = f"agent-{agent}.params.json"
    if name not in rec.attachments:
        raise RecordingError(f"{rec.path}: --agent {agent} out of range (the recording has {len(names)} agents: "
                             f"0..{len(names) - 1})")
    try:
        p = AgentParams.from_json(rec.attachments[name].decode("utf-8"))
    except ValueError as exc:
        raise RecordingError(f"{rec.path}: {name}: {exc}") from None
    keys = Keys(p.run_id)
    if key_dir is None and (rec.path.parent / "keys").is_dir():
        key_dir = rec.path.parent / "keys"
    keyring = None
    if key_dir is not None:
        try:
            keyring = KeyRing.load(key_dir, f"agent/{agent}")
        except ValueError as exc:
            raise RecordingError(f"--key-dir: {exc}") from None
    feed = _Feed(raw_messages(rec), keys, agent, p.n_robots)
    if not feed.ticks:
        raise RecordingError(f"{rec.path}: no speed of robot {agent} recorded: nothing to replay")
    alive = {keys.alive_world, *(keys.alive_agent(j) for j in range(p.n_robots))}
    bus = ReplayBus(f"agent/{agent}", keyring, alive)
    fw = Firmware(p, bus)
    for key, data in feed.before:
        bus.deliver(key, data)
    worker = threading.Thread(target=fw.run_loop, name=f"firmware-{agent}", daemon=True)
    worker.start()
    cmd_key = keys.cmd(agent)
    try:
        if p.clock == "lockstep":
            for tick in sorted(feed.ticks):
                for group in (feed.clock, feed.peers, feed.speed, feed.scan):
                    for key, data in group.get(tick, ()):
                        bus.deliver(key, data)
                if not _wait_command(bus, cmd_key, tick, COMMAND_DEADLINE_S):
                    break
        else:
            starts = (keys.speed(agent), keys.scan(agent))
            dec = Decoder()
            for key, data in feed.ordered:
                bus.deliver(key, data)
                if key in starts:
                    env = split(data)
                    d = dec.decode(data if env is None else env)
                    if d is None or (d.type == "scan" and d.msg.speed_m_s is None):
                        continue          # (a scan without the tick's speed does not start a tick)
                    if not _wait_command(bus, cmd_key, d.msg.tick, COMMAND_DEADLINE_S):
                        break
    finally:
        for key, data in feed.stop:
            bus.deliver(key, data)
        fw.stop_event.set()
        worker.join(COMMAND_DEADLINE_S)
    return compare(agent, p.clock, feed.recorded, bus.sent.get(cmd_key, []), dict(bus.reasons), keyring is not None)


def compare(agent: int, clock: str, recorded: dict[int, ForceCommand], replayed: list[ForceCommand],
            rejected: dict, verified: bool) -> ReplayResult:
    """Recorded against replayed commands, tick by tick (commands sent after the stop left out)."""
    res = ReplayResult(agent, clock, rejected=rejected, verified=verified)
    got: dict[int, ForceCommand] = {}
    diffs: list[float] = []
    for c in replayed:
        got.setdefault(c.tick, c)
    for tick in sorted(recorded):
        r = recorded[tick]
        if r.mode == "stopped":
            continue
        g = got.get(tick)
        if g is None:
            res.not_replayed += 1
            if res.first_mismatch is None:
                res.first_mismatch = _describe(r, None)
            continue
        res.compared += 1
        diff = max(abs(r.force_body_n[0] - g.force_body_n[0]), abs(r.force_body_n[1] - g.force_body_n[1]))
        res.max_abs_diff_n = max(res.max_abs_diff_n, diff)
        diffs.append(diff)
        if _same(r, g):
            res.identical += 1
        else:
            res.mismatches += 1
            if res.first_mismatch is None:
                res.first_mismatch = _describe(r, g)
    if diffs:
        res.median_abs_diff_n = float(sorted(diffs)[len(diffs) // 2])
    return res


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse API: one line, exit status 2
        raise RecordingError(f"{self.prog}: {message}")


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="shoreline replay", description="feed one agent's firmware its recorded "
                                 "inputs and compare its commands with the recorded ones")
    ap.add_argument("mcap", type=Path, help="a run.mcap written by `shoreline run` or `shoreline record`")
    ap.add_argument("--agent", type=int, required=True, metavar="K", help="robot index 0..N-1")
    ap.add_argument("--key-dir", type=Path, default=None,
                    help="the run's keys, to check tags as the firmware did (default: keys/ beside the file)")
    try:
        args = ap.parse_args(argv)
        logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(name)s %(levelname)s %(message)s")
        res = replay(args.mcap, args.agent, args.key_dir)
    except RecordingError as exc:
        msg = str(exc).splitlines()[0]
        print(error_line(msg if msg.startswith("shoreline") else f"shoreline replay: {msg}"), file=sys.stderr)
        return 2
    print(res.line())
    if res.clock != "lockstep":
        return 0 if res.compared > 0 else 1
    return 0 if res.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
