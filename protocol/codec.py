"""Wire codec: message dataclass <-> msgpack bytes inside a versioned envelope.

Envelope (a msgpack map)::

    {"type": str, "v": int, "src": str, "seq": int, "body": map}

``type``/``v`` are the message class's ``TYPE``/``VERSION``; ``src`` names the sending process
(e.g. ``"world"``, ``"agent/2"``); ``seq`` is the sender's per-key-expression sequence number
(starting anywhere, +1 per message), which receivers use to count gaps and, on agent links, as the
per-message key of :class:`protocol.link.LinkModel`.

Decoding never raises: every input that is not a well-formed, known, not-newer message returns
``None``, increments one named counter and sets ``Decoder.last_error`` to a one-line reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import msgpack

from .messages import MESSAGE_TYPES, Message

__all__ = ["encode", "Decoder", "Decoded", "COUNTER_NAMES"]

M = TypeVar("M", bound=Message)

COUNTER_NAMES = ("decoded", "malformed", "unknown_type", "newer_version", "unexpected_type")
"""Decoder counters: ``decoded`` = messages returned; ``malformed`` = not msgpack, not a map,
an envelope field missing/ill-typed, or a body field missing/ill-typed/invalid;
``unknown_type`` = ``type`` not in the registry; ``newer_version`` = ``v`` above the local
``VERSION`` (never guessed at); ``unexpected_type`` = a known type other than ``expect``."""

def encode(msg: Message, src: str, seq: int) -> bytes:
    """Pack ``msg`` into envelope bytes. ``src``: sender name; ``seq``: sender sequence number.

    Raises ``TypeError`` for a non-message and ``ValueError`` for a bad ``src``/``seq``: encoding
    errors are programming errors on the sending side, unlike decoding errors.
    """
    if not isinstance(msg, Message):
        raise TypeError(f"encode: msg must be a protocol message, got {type(msg).__name__}")
    if not isinstance(src, str):
        raise ValueError(f"encode: src must be a str, got {type(src).__name__}")
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise ValueError(f"encode: seq must be an int, got {type(seq).__name__}")
    # packb, not a shared Packer: a Packer's buffer is not safe to share between threads.
    return msgpack.packb({"type": msg.TYPE, "v": msg.VERSION, "src": src, "seq": seq, "body": msg.to_body()}, use_bin_type=True)


@dataclass(frozen=True, slots=True)
class Decoded(Generic[M]):
    """A decoded envelope: ``type``/``version`` as sent (version may be older than the class's),
    ``src``/``seq`` from the envelope, ``msg`` the message object."""

    type: str
    version: int
    src: str
    seq: int
    msg: M


class Decoder:
    """Stateful decoder: one per subscriber (or per process), so that its counters say what that
    input received. ``expect``: a message class; other (known) types are then rejected and
    counted as ``unexpected_type``.

    Not thread-safe: use it from the thread that handles the samples (the task loop, not a
    Zenoh callback).
    """

    __slots__ = ("expect", "counters", "last_error", "_types")

    def __init__(self, expect: type[Message] | None = None, types: dict[str, type[Message]] | None = None):
        self.expect = expect
        self._types = MESSAGE_TYPES if types is None else types
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.last_error: str = ""

    def _fail(self, counter: str, reason: str) -> None:
        self.counters[counter] += 1
        self.last_error = reason

    def decode(self, data: bytes | bytearray | memoryview | Any) -> Decoded | None:
        """Decode envelope bytes (also accepts a ``zenoh.ZBytes`` payload). Never raises."""
        env = self.envelope(data)
        if env is None:
            return None
        t, v, src, seq, body, cls = env
        try:
            msg = cls.from_body(body, v)
        except Exception as exc:  # noqa: BLE001 - ValueError expected; anything else is malformed too
            self._fail("malformed", f"body: {exc}" if isinstance(exc, ValueError) else f"body of {t!r}: {type(exc).__name__}: {exc}")
            return None
        self.counters["decoded"] += 1
        return Decoded(t, v, src, seq, msg)

    def envelope(self, data: bytes | bytearray | memoryview | Any):
        """The envelope checked but its body not parsed: ``(type, version, src, seq, body map, class)`` or
        None (counted as for ``decode``). For readers that need the plain body (the recorder's JSON)."""
        try:
            if not isinstance(data, (bytes, bytearray, memoryview)):
                data = bytes(data)  # zenoh.ZBytes and other buffer-likes
            env = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True)
        except Exception as exc:  # noqa: BLE001 - any unpack failure is "malformed"
            self._fail("malformed", f"undecodable msgpack: {type(exc).__name__}: {str(exc)[:80]}")
            return None
        if not isinstance(env, dict):
            self._fail("malformed", f"envelope: not a map but {type(env).__name__}")
            return None
        t = env.get("type")
        v = env.get("v")
        src = env.get("src")
        seq = env.get("seq")
        body = env.get("body")
        if not isinstance(t, str):
            self._fail("malformed", "envelope.type: missing or not a str")
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            self._fail("malformed", f"envelope.v: missing or not an int (type {t!r})")
            return None
        if not isinstance(src, str):
            self._fail("malformed", f"envelope.src: missing or not a str (type {t!r})")
            return None
        if isinstance(seq, bool) or not isinstance(seq, int):
            self._fail("malformed", f"envelope.seq: missing or not an int (type {t!r}, src {src!r})")
            return None
        if not isinstance(body, dict):
            self._fail("malformed", f"envelope.body: missing or not a map (type {t!r}, src {src!r})")
            return None
        cls = self._types.get(t)
        if cls is None:
            self._fail("unknown_type", f"envelope.type: unknown type {t[:40]!r} from {src!r}")
            return None
        if self.expect is not None and cls is not self.expect:
            self._fail("unexpected_type", f"envelope.type: got {t!r}, expected {self.expect.TYPE!r} (src {src!r})")
            return None
        if v > cls.VERSION:
            self._fail("newer_version", f"envelope.v: {t!r} version {v} is newer than supported {cls.VERSION} (src {src!r})")
            return None
        return t, v, src, seq, body, cls
