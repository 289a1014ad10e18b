"""A thin layer over one Zenoh session, shared by the world, the agents and the launcher.

* ``Bus.publisher(key)`` encodes messages in the versioned envelope with a per-key sequence number.
  Publishers use congestion control DROP (a slow subscriber never stalls a control loop: see
  ZENOH-NOTES, "never BLOCK on a control path").
* ``Bus.subscribe(key, expect, handler, allow)`` decodes in the Zenoh callback thread and hands the
  message to ``handler``; handlers must only store/queue (no Zenoh calls, no blocking). Bytes that do
  not decode are counted per subscription (``Bus.rejected``) with the last reason kept, never raised.
* With a :class:`protocol.auth.KeyRing` every message sent is tagged (HMAC-SHA256, this process's key)
  and every message received must carry a valid tag of its sender, come from a sender ``allow`` admits
  on that key expression, and have a sequence number above that sender's last one (replays). Each
  rejection is counted by reason (``Bus.reasons``). Sequence numbers start at the wall clock in µs, so
  a restarted process is not taken for a replay.
* ``Bus.liveliness(key)`` tracks which tokens under a key expression are alive, with a condition
  variable so that callers can wait for a set of peers with a deadline.
* ``Bus.close()`` undeclares everything and closes the session: call it in the main flow (try/finally),
  a process that exits with callbacks declared and the session open hangs at interpreter exit.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable, Iterable

import zenoh

from .auth import KeyRing, ReplayGuard, split
from .codec import Decoded, Decoder, encode
from .messages import Message

Allow = Callable[[str, object], bool]


class Publisher:
    def __init__(self, bus: "Bus", key: str):
        self._pub = bus.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        self._src = bus.src
        self._seq = time.time_ns() // 1000
        self._keyring = bus.keyring
        self.key = key

    def put(self, msg: Message) -> int:
        """Publish ``msg``; returns the sequence number used."""
        seq = self._seq
        self._seq += 1
        data = encode(msg, self._src, seq)
        self._pub.put(data if self._keyring is None else self._keyring.sign(data))
        return seq

    def seal(self, msg: Message) -> bytes:
        """``msg``'s envelope as ``put`` would send it (this publisher's next sequence number, its tag),
        not sent: for a message that travels inside another (a relay forwards it byte for byte)."""
        seq = self._seq
        self._seq += 1
        data = encode(msg, self._src, seq)
        return data if self._keyring is None else self._keyring.sign(data)

    def undeclare(self) -> None:
        self._pub.undeclare()


class Liveliness:
    """The set of alive tokens under one key expression (thread-safe)."""

    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.cond = threading.Condition()
        self.events: list[tuple[float, str, str]] = []  # (monotonic s, "up"/"down", key)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                self.events.append((time.monotonic(), "up", key))
            else:
                self.alive.discard(key)
                self.events.append((time.monotonic(), "down", key))
            self.cond.notify_all()

    def snapshot(self) -> set[str]:
        with self.cond:
            return set(self.alive)

    def wait_for(self, keys: Iterable[str], timeout_s: float) -> bool:
        """Wait until every key in ``keys`` is alive; False on timeout."""
        want = set(keys)
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not want <= self.alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
            return True


def callback_thread_name(key: str) -> str:
    """The name a subscription's callback thread gets (``z-`` + the key's words after the run id, at most
    15 characters: Linux's limit): zenoh-python runs each callback subscription's handler on a thread of
    its own, which would otherwise show as ``python`` (``protocol.rtsched`` schedules by these names)."""
    words = [w for w in key.split("/")[1:] if w not in ("*", "**") and not w.isdigit()]
    return ("z-" + "-".join(words))[:15]


def name_thread(name: str) -> None:
    """Name the calling thread (``/proc/self/task/TID/comm``) where the platform allows; else nothing."""
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w", encoding="ascii") as f:
            f.write(name[:15])
    except (OSError, UnicodeError):
        pass


class Bus:
    """One Zenoh session plus the declarations made on it."""

    def __init__(self, config: zenoh.Config, src: str, keyring: KeyRing | None = None):
        self._init_state(src, keyring)
        self.session = zenoh.open(config)

    def _init_state(self, src: str, keyring: KeyRing | None) -> None:
        """What ``receiver`` and the counters need, without a session (in-process buses share it)."""
        self.src = src
        self.keyring = keyring
        self._decl: list = []
        self.rejected: dict[str, int] = {}
        self.reasons: dict[str, int] = {}
        self.last_reject: dict[str, str] = {}
        self._lock = threading.Lock()
        self._replay = ReplayGuard()

    def publisher(self, key: str) -> Publisher:
        pub = Publisher(self, key)
        self._decl.append(pub)
        return pub

    def subscribe(self, key: str, expect: type[Message] | None, handler: Callable[[Decoded], None],
                  allow: Allow | None = None, remote_only: bool = False):
        """``allow(src, msg)``: may this sender publish this message here (checked with or without keys;
        only authenticated senders are known to be who they say). ``remote_only``: this session's own
        publications are not delivered here (Zenoh delivers them by default, synchronously inside the
        ``put``: a cost on the publisher's critical path for a message it already has)."""
        receive = self.receiver(key, expect, handler, allow)
        label = callback_thread_name(key)
        named = threading.local()

        def on_sample(sample: zenoh.Sample) -> None:
            if not getattr(named, "done", False):   # this subscription's callback thread, by its key
                name_thread(label)
                named.done = True
            receive(str(sample.key_expr), sample.payload.to_bytes())

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        sub = self.session.declare_subscriber(key, on_sample, allowed_origin=origin)
        self._decl.append(sub)
        return sub

    def subscribe_raw(self, key: str, handler: Callable[[str, bytes], None]):
        """Every sample under ``key`` as ``handler(concrete key, payload bytes)``, unchecked (the recorder
        keeps exactly what it heard). The handler runs in a Zenoh thread: store or queue only."""
        def on_sample(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key, on_sample)
        self._decl.append(sub)
        return sub

    def receiver(self, key: str, expect: type[Message] | None, handler: Callable[[Decoded], None],
                 allow: Allow | None = None) -> Callable[[str, bytes], None]:
        """The check pipeline of one subscription, as ``receive(concrete key, bytes)``: tag, decode, sender
        rule, replay guard, then ``handler``; each rejection counted under ``key``. ``subscribe`` feeds it
        Zenoh's samples; an in-process bus (``deploy.record.replay``) feeds it recorded bytes."""
        decoder = Decoder(expect=expect)
        keyring = self.keyring

        def reject(reason: str, detail: str) -> None:
            with self._lock:
                self.rejected[key] = self.rejected.get(key, 0) + 1
                self.reasons[reason] = self.reasons.get(reason, 0) + 1
                self.last_reject[key] = f"{reason}: {detail}"

        def receive(key_expr: str, raw: bytes) -> None:
            d = self._checked(raw, decoder, reject)
            if d is None:
                return
            if allow is not None and not allow(d.src, d.msg):
                reject("not_allowed", f"{d.type} from {d.src!r}")
                return
            if keyring is not None:
                with self._lock:
                    fresh = self._replay.fresh(key_expr, d.src, d.seq)
                if not fresh:
                    reject("replay", f"{d.type} from {d.src!r} seq {d.seq}")
                    return
            try:
                handler(d)
            except Exception as exc:  # a handler bug must not kill the zenoh callback thread
                reject("handler_error", repr(exc))

        return receive

    def _checked(self, raw: bytes, decoder: Decoder, reject: Callable[[str, str], None]) -> Decoded | None:
        """The first checks of ``receiver``: the tag is there, the envelope decodes (as ``decoder`` expects),
        the tag is its sender's; the decoded message, or None after ``reject(reason, detail)``."""
        keyring = self.keyring
        env = raw if keyring is None else split(raw)
        if env is None:
            reject("unauthenticated", f"{len(raw)} bytes without a tag")
            return None
        d = decoder.decode(env)
        if d is None:
            reject("malformed", decoder.last_error or "undecodable")
            return None
        if keyring is not None:
            why = keyring.verify(raw, d.src)
            if why is not None:
                reject(why, f"{d.type} from {d.src!r}")
                return None
        return d

    def liveliness(self, key: str) -> Liveliness:
        live = Liveliness()
        named = threading.local()

        def on_sample(sample) -> None:
            if not getattr(named, "done", False):
                name_thread("z-liveliness")
                named.done = True
            live._on_sample(sample)

        sub = self.session.liveliness().declare_subscriber(key, on_sample, history=True)
        self._decl.append(sub)
        return live

    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._decl.append(tok)
        return tok

    def rejected_total(self) -> int:
        with self._lock:
            return sum(self.rejected.values())

    def close(self) -> None:
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decl.clear()
        try:
            self.session.close()
        except Exception as exc:  # e.g. "close operation timed out" when a peer is frozen (SIGSTOP)
            print(f"{self.src}: zenoh session close: {exc}", file=sys.stderr)

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
