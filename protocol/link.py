"""Simulated agent-to-agent link: per-message delay (fixed + uniform jitter) and loss.

Zenoh has no delay or random-loss model (and ``tc netem`` is not available here), so the
receiving agent applies one: each peer message that arrives is passed through
:class:`LinkReceiver`, which drops it or holds it until its delivery time.

The fate of a message is a pure function of ``(seed, src, dst, seq)`` (BLAKE2b, not Python's
salted ``hash()``), so a lockstep run is reproducible message by message whatever the
arrival order or process scheduling; two recipients of one broadcast see independent fates
(the link src->dst is what is modelled, not the sender).
"""

from __future__ import annotations

import hashlib
import heapq
import math
import struct
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from .schema import ClockMode

__all__ = ["LinkModel", "LinkReceiver", "LinkFault", "CLOCKS", "TOPOLOGIES", "ring_k", "neighbours", "relayed_origins"]

CLOCKS = tuple(ClockMode)   # the values of protocol.schema.ClockMode
_PACK = struct.Struct("<qqqq")
_U = struct.Struct("<QQ")
_TWO64 = float(2**64)


TOPOLOGIES = ("all", "ring:K")
"""``[link] topology``: who hears whom directly. ``"all"``: every agent hears every other. ``"ring:K"``: with
the robots on a ring in index order, each hears only its K nearest neighbours each way; what it does not
hear directly reaches it relayed (:func:`relayed_origins`)."""


def ring_k(topology: str) -> int | None:
    """K of ``"ring:K"`` (an int ≥ 1), None for ``"all"``; ValueError naming the value otherwise."""
    if topology == "all":
        return None
    head, _, tail = str(topology).partition(":")
    if head == "ring" and tail.isdigit() and int(tail) >= 1:
        return int(tail)
    raise ValueError(f"must be 'all' or 'ring:K' with K >= 1 (each robot hears its K nearest each way), got {str(topology)[:40]!r}")


def _ring_distance(i: int, j: int, n: int) -> int:
    d = abs(i - j) % n
    return min(d, n - d)


def neighbours(me: int, n: int, topology: str) -> tuple[int, ...]:
    """The robots ``me`` hears directly (robot order); every other robot under ``"all"``, and under a ring
    as wide as the formation (2K + 1 ≥ N)."""
    k = ring_k(topology)
    return tuple(j for j in range(n) if j != me and (k is None or _ring_distance(me, j, n) <= k))


def relayed_origins(me: int, n: int, topology: str) -> tuple[int, ...]:
    """The robots whose messages ``me`` relays, on a ring of K: those at ring distance mK (m ≥ 1) below
    ⌊N/2⌋. Robot j's message then reaches the robots at distance d ≤ K directly and those farther through
    the relays at K, 2K, … on their side, one relay per K of distance (a hop each): every robot hears every
    other within ⌈d/K⌉ − 1 relays, and a message carries at most 2⌈⌊N/2⌋/K⌉ relayed ones. Empty under
    ``"all"``."""
    k = ring_k(topology)
    if k is None:
        return ()
    far = n // 2
    return tuple(j for j in range(n) if j != me and _ring_distance(me, j, n) % k == 0 and _ring_distance(me, j, n) < far)


@dataclass(frozen=True, slots=True)
class LinkModel:
    """Link parameters, identical on every link of a run (the scenario's ``[link]`` section).

    * ``delay_s``: fixed one-way delay, s (>= 0);
    * ``jitter_s``: extra delay drawn uniformly in [0, jitter_s), s (>= 0);
    * ``loss``: probability in [0, 1) that a message on a link is lost;
    * ``seed``: the run seed (64-bit signed int).
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v < math.inf):
                raise ValueError(f"LinkModel.{name}: must be a finite float >= 0, got {v!r}")
        if isinstance(self.loss, bool) or not isinstance(self.loss, (int, float)) or not (0.0 <= self.loss < 1.0):
            raise ValueError(f"LinkModel.loss: must be in [0, 1), got {self.loss!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not (-(2**63) <= self.seed < 2**63):
            raise ValueError(f"LinkModel.seed: must be a 64-bit int, got {self.seed!r}")

    def uniforms(self, src: int, dst: int, seq: int) -> tuple[float, float]:
        """Two independent uniforms in [0, 1) determined by (seed, src, dst, seq)."""
        h = hashlib.blake2b(_PACK.pack(self.seed, src, dst, seq), digest_size=16, person=b"shoreline-link").digest()
        a, b = _U.unpack(h)
        return a / _TWO64, b / _TWO64

    @staticmethod
    def derive_seed(run_seed: int) -> int:
        """The link model's own seed, derived from the run seed (BLAKE2b, 63 bits): the agents get this,
        never the run seed, from which the world draws lab-frame quantities (sensor headings)."""
        h = hashlib.blake2b(struct.pack("<q", run_seed), digest_size=8, person=b"shoreline-lseed").digest()
        return int.from_bytes(h, "little") >> 1

    def fate(self, src: int, dst: int, seq: int) -> tuple[bool, float]:
        """(lost, delay_s) of message ``seq`` from agent ``src`` to agent ``dst``.

        ``lost`` iff u1 < loss; ``delay_s = delay_s + jitter_s * u2``. Pure and deterministic.
        ``seq`` is the sender's envelope sequence number (reduced mod 2**63 to fit the hash key).
        """
        u1, u2 = self.uniforms(src, dst, seq % (2**63))
        return (u1 < self.loss), self.delay_s + self.jitter_s * u2

    @property
    def is_ideal(self) -> bool:
        """True when the link neither delays nor loses (messages usable at the next tick)."""
        return self.delay_s == 0.0 and self.jitter_s == 0.0 and self.loss == 0.0


@dataclass(frozen=True, slots=True)
class LinkFault:
    """A scheduled fault of the links, in force for the messages *sent* at ticks ``k0 <= tick < k1``:

    * ``"link_partition"``: ``groups`` of robots that cannot hear each other (a robot in no group hears
      everyone); a message from one group to another is lost;
    * ``"burst_loss"``: Gilbert–Elliott bursts on every link to and from ``robot`` (-1: every link): per message the link
      goes bad with probability ``p_enter`` and good again with ``p_exit``; a bad link loses the message.
      The chain starts good at k0 and is a pure function of (seed, src, dst, tick).
    """

    kind: str
    k0: int
    k1: int
    robot: int = -1
    groups: tuple[tuple[int, ...], ...] = ()
    p_enter: float = 0.1
    p_exit: float = 0.3

    def __post_init__(self) -> None:
        if self.kind not in ("link_partition", "burst_loss"):
            raise ValueError(f"LinkFault.kind: {self.kind!r} is not 'link_partition' or 'burst_loss'")
        if not self.k1 > self.k0:
            raise ValueError(f"LinkFault: k1 must be > k0, got {self.k0}, {self.k1}")

    def group_of(self, r: int) -> int:
        for i, g in enumerate(self.groups):
            if r in g:
                return i
        return -1


class LinkReceiver:
    """Receiving end of all links into agent ``dst``: drops lost messages, holds the others until
    they are due, and hands them out in a deterministic order.

    Time base (``clock``):

    * ``"lockstep"``: ``sent`` and ``now`` are world ticks. ``sent`` is the *sender's* tick (from
      the message), and a message is due at tick
      ``sent + ceil(delay_s * tick_hz - 1e-9)`` (delays rounded up to whole ticks). A zero-delay
      message is usable in the tick it was sent in: the agents exchange Algorithm 1's messages within
      a tick and wait (in lockstep) until every live peer's message due by then has arrived, so every
      agent sees the same peer data whatever the process scheduling.
    * ``"realtime"``: ``sent`` and ``now`` are the receiver's monotonic time in integer µs;
      ``sent`` is when the message arrived here, and it is due at
      ``sent + round(delay_s * 1e6)`` (the model delay comes on top of the real one).

    The queue holds at most ``capacity`` messages; when full the oldest *offered* one is dropped
    and counted as ``overflow``. Counters: ``offered``, ``lost``, ``delivered``, ``overflow``.
    """

    __slots__ = ("model", "dst", "clock", "tick_hz", "capacity", "counters", "_heap", "_live", "_n", "faults", "_ge")

    def __init__(self, model: LinkModel, dst: int, clock: str = "lockstep", tick_hz: float = 50.0, capacity: int = 1024,
                 faults: tuple[LinkFault, ...] = ()):
        """``faults``: scheduled :class:`LinkFault` s, keyed by the sender's tick (``offer``'s ``tick``)."""
        if clock not in CLOCKS:
            raise ValueError(f"LinkReceiver.clock: {clock!r} is not one of 'lockstep', 'realtime'")
        if not (isinstance(tick_hz, (int, float)) and tick_hz > 0):
            raise ValueError(f"LinkReceiver.tick_hz: must be > 0, got {tick_hz!r}")
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"LinkReceiver.capacity: must be an int >= 1, got {capacity!r}")
        self.model = model
        self.dst = dst
        self.clock = clock
        self.tick_hz = float(tick_hz)
        self.capacity = capacity
        self.counters: dict[str, int] = {"offered": 0, "lost": 0, "delivered": 0, "overflow": 0}
        self._heap: list[tuple[int, int, int, int]] = []  # (due, src, seq, entry id)
        self._live: OrderedDict[int, Any] = OrderedDict()  # entry id -> payload, in offer order
        self._n = 0
        self.faults = tuple(faults)
        self._ge: dict[tuple[int, int, int], tuple[int, bool]] = {}   # (fault, src, dst) -> (tick, bad)
        if self.faults:
            self.counters["fault_lost"] = 0

    def fault_lost(self, src: int, tick: int) -> bool:
        """Whether a scheduled link fault loses the message ``src`` sent at ``tick`` to this receiver."""
        dst = self.dst
        for i, f in enumerate(self.faults):
            if not f.k0 <= tick < f.k1:
                continue
            if f.kind == "link_partition":
                a, b = f.group_of(src), f.group_of(dst)
                if a >= 0 and b >= 0 and a != b:
                    return True
            elif f.robot < 0 or f.robot in (src, dst):     # (robot -1: every link)
                key = (i, src, dst)
                t, bad = self._ge.get(key, (f.k0 - 1, False))
                if tick < t:          # (an older message, out of order: replay the chain from the start)
                    t, bad = f.k0 - 1, False
                while t < tick:
                    t += 1
                    u = self.model.uniforms(src, dst, (t << 8) + 0x5E)[0]
                    bad = (u >= f.p_exit) if bad else (u < f.p_enter)
                self._ge[key] = (t, bad)
                if bad:
                    return True
        return False

    def due_time(self, sent: int, delay_s: float) -> int:
        """Delivery time (tick or µs, see the class doc) of a message sent at ``sent``."""
        if self.clock == ClockMode.LOCKSTEP:
            return sent + math.ceil(delay_s * self.tick_hz - 1e-9)
        return sent + round(delay_s * 1e6)

    def offer(self, src: int, seq: int, sent: int, payload: Any) -> bool:
        """Hand in a message from agent ``src`` with sequence ``seq`` (the firmware passes the sender's
        tick: link faults are scheduled by it); ``sent`` as in the class doc. Returns False if the link
        lost it (it is then counted and forgotten)."""
        self.counters["offered"] += 1
        lost, delay_s = self.model.fate(src, self.dst, seq)
        if self.faults and not lost and self.fault_lost(src, seq):
            self.counters["fault_lost"] += 1
            lost = True
        if lost:
            self.counters["lost"] += 1
            return False
        if len(self._live) >= self.capacity:
            self._live.popitem(last=False)  # its heap entry is skipped lazily in pop_due
            self.counters["overflow"] += 1
        eid = self._n
        self._n += 1
        self._live[eid] = payload
        heapq.heappush(self._heap, (self.due_time(int(sent), delay_s), src, seq, eid))
        if len(self._heap) > 4 * self.capacity:  # many overflow leftovers: drop them
            self._heap = [e for e in self._heap if e[3] in self._live]
            heapq.heapify(self._heap)
        return True

    def pop_due(self, now: int) -> list[tuple[int, int, Any]]:
        """Messages due at or before ``now`` as ``(src, seq, payload)``, ordered by due time, then
        src, then seq (then offer order for exact duplicates)."""
        out: list[tuple[int, int, Any]] = []
        heap = self._heap
        live = self._live
        while heap and heap[0][0] <= now:
            _, src, seq, eid = heapq.heappop(heap)
            payload = live.pop(eid, _GONE)
            if payload is not _GONE:
                out.append((src, seq, payload))
        self.counters["delivered"] += len(out)
        return out

    def __len__(self) -> int:
        """Messages held (not lost, not yet delivered, not dropped by overflow)."""
        return len(self._live)

    def min_delay_ticks(self) -> int:
        """Lockstep: the smallest delivery delay any message can have (fixed part; jitter only adds)."""
        return math.ceil(self.model.delay_s * self.tick_hz - 1e-9)

    def next_due(self) -> int | None:
        """Earliest delivery time among held messages, or None when empty."""
        while self._heap and self._heap[0][3] not in self._live:
            heapq.heappop(self._heap)
        return self._heap[0][0] if self._heap else None


_GONE = object()
