"""Message authentication: HMAC-SHA256 with a key per process, sender rules per key expression, replay
rejection.

Threat model (docs/design/security.md): a process on the run's network that does not hold the run's keys
cannot steer, sense for or impersonate anyone: its forgeries, tampered copies and replays are rejected
and counted. Processes of the run trust each other (a process that reads another's key file can speak
for it); liveliness tokens and the traffic's confidentiality are not protected here (Zenoh's access
control and TLS do that: ``deploy/zenoh/acl-example.json5``).

Wire format of an authenticated message: ``MAGIC`` + 32-byte HMAC-SHA256 tag + the envelope bytes
(``protocol.codec``). The tag is computed with the *sender's* key over the envelope bytes; the
receiver reads the envelope's ``src``, looks up that sender's key and checks the tag in constant time
(``hmac.compare_digest``). The standard library's ``hmac``/``hashlib`` are the well-kept
implementation used.

Keys: one file per process in a key directory, ``<name>.key`` with 64 hex digits, mode 0600, where
name is ``world``, ``launcher`` or ``agent-K``; ``generate_keys`` writes them for a run.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

MAGIC = b"SLA1"
TAG_BYTES = 32
HEADER_BYTES = len(MAGIC) + TAG_BYTES

REJECT_REASONS = ("unauthenticated", "unknown_sender", "bad_mac", "not_allowed", "replay")


def key_name(src: str) -> str:
    """Process name as in envelopes (``agent/2``) → key file stem (``agent-2``)."""
    return src.replace("/", "-")


def process_names(n_robots: int) -> list[str]:
    return ["world", "launcher"] + [f"agent/{k}" for k in range(n_robots)]


def generate_keys(key_dir: Path, n_robots: int) -> Path:
    """Fresh random keys for every process of a run (0600 files in a 0700 directory)."""
    key_dir = Path(key_dir)
    key_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(key_dir, 0o700)
    for name in process_names(n_robots):
        path = key_dir / f"{key_name(name)}.key"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
        os.chmod(path, 0o600)
    return key_dir


def _read_key(path: Path) -> bytes:
    text = path.read_text(encoding="ascii").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{path}: not a hex key") from None
    if len(key) < 16:
        raise ValueError(f"{path}: key too short ({len(key)} bytes, need >= 16)")
    return key


@dataclass
class KeyRing:
    """This process's signing key and the keys of the senders it accepts."""

    me: str
    own: bytes
    peers: dict[str, bytes]

    @classmethod
    def load(cls, key_dir: Path, me: str) -> "KeyRing":
        key_dir = Path(key_dir)
        if not key_dir.is_dir():
            raise ValueError(f"--key-dir {key_dir}: not a directory")
        own_path = key_dir / f"{key_name(me)}.key"
        if not own_path.exists():
            raise ValueError(f"--key-dir {key_dir}: no key for {me!r} ({own_path.name})")
        peers = {}
        for p in sorted(key_dir.glob("*.key")):
            peers[p.stem.replace("agent-", "agent/")] = _read_key(p)
        return cls(me, _read_key(own_path), peers)

    @classmethod
    def verifier(cls, key_dir: Path) -> "KeyRing":
        """Every sender's key of a run, for a process that only listens (a recorder, a viewer that must
        trust what it shows): it checks tags and cannot sign. With symmetric keys the holder could still
        forge any sender, so whoever gets the key directory is a member of the run (docs/design/security.md)."""
        key_dir = Path(key_dir)
        if not key_dir.is_dir():
            raise ValueError(f"--key-dir {key_dir}: not a directory")
        peers = {p.stem.replace("agent-", "agent/"): _read_key(p) for p in sorted(key_dir.glob("*.key"))}
        if "world" not in peers:
            raise ValueError(f"--key-dir {key_dir}: no world.key")
        return cls("listener", b"", peers)

    def sign(self, envelope: bytes) -> bytes:
        if not self.own:
            raise RuntimeError(f"{self.me}: a verifying key ring cannot sign")
        return MAGIC + hmac.new(self.own, envelope, hashlib.sha256).digest() + envelope

    def verify(self, data: bytes, src: str) -> str | None:
        """None if ``data`` (as received) carries a valid tag of ``src``; else the reason."""
        key = self.peers.get(src)
        if key is None:
            return "unknown_sender"
        tag = data[len(MAGIC):HEADER_BYTES]
        if not hmac.compare_digest(tag, hmac.new(key, data[HEADER_BYTES:], hashlib.sha256).digest()):
            return "bad_mac"
        return None


def split(data: bytes) -> bytes | None:
    """The envelope bytes of an authenticated message, or None if it carries no tag."""
    if len(data) < HEADER_BYTES or data[:len(MAGIC)] != MAGIC:
        return None
    return data[HEADER_BYTES:]


class Senders:
    """Who may publish on a key expression: a predicate on the envelope's ``src`` (and the message)."""

    @staticmethod
    def only(*names: str) -> Callable[[str, object], bool]:
        allowed = frozenset(names)
        return lambda src, msg: src in allowed

    @staticmethod
    def robot_agent(field: str = "robot_id") -> Callable[[str, object], bool]:
        """The agent named in the message: ``agent/K`` may only speak for robot K."""
        return lambda src, msg: src == f"agent/{getattr(msg, field, None)}"

    @staticmethod
    def any_of(names: Iterable[str]) -> Callable[[str, object], bool]:
        allowed = frozenset(names)
        return lambda src, msg: src in allowed


class ReplayGuard:
    """Per (key expression, sender) the newest sequence number; an older or equal one is a replay.

    Publishers start their sequence at the wall clock in µs (``protocol.bus``), so a restarted process
    continues above its predecessor."""

    def __init__(self) -> None:
        self._last: dict[tuple[str, str], int] = {}

    def fresh(self, key: str, src: str, seq: int) -> bool:
        k = (key, src)
        last = self._last.get(k)
        if last is not None and seq <= last:
            return False
        self._last[k] = seq
        return True
