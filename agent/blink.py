"""Identity by motion: robots that cannot be told apart from the ranges say who they are by moving.

Pure core (no I/O, no clock: time comes in as the tick). A formation whose views are symmetric (a ring)
can be named from ranges only where a robot sees the boundary well enough to orient its view
(``agent.association``: the distance pattern is anchored at the robot and turned by its boundary fix's
axes). Where half the ring sees the boundary only through the other half (ring20's start), nobody's
view fixes which disc is which: every rotation of the ring about its centre explains the ranges as well.
No geometry breaks that; motion does.

At start-up, a robot that has not named every peer after ``STARTUP_BRAKE_S`` (or has, but still has no
formation estimate ``STARTUP_WAIT_S`` later) asks its motor driver to stop it (``agent.node``: a command
in mode "stop"; the driver knows which way the robot moves, the robot does not). Once at rest it takes part in the next **identification cycle**: ``B``
slots (``B`` = bits of N), and in slot ``b`` robot ``k`` makes one short out-and-back move if bit ``b``
of ``k + 1`` is set — force +F for τ, −F for 2τ, +F for τ (unit mass: it ends at rest where it started,
F τ² = ``PEAK_M`` away at mid-move), in its body frame away from its nearest disc. Every robot at rest
through the cycle watches the discs it has not named: each slot, a disc that moved ``PEAK_M``/2 or more
between the slot's start and mid-move (its own move taken out: it knows its own force) sets that bit of
the disc's code; after the last slot code − 1 is the disc's robot id. A disc that never moves (a killed
robot's body, anything else round) has code 0 and is no one; two discs with one code are both left.

The schedule is global (cycles start at ``epoch`` + multiples of the cycle, in ticks of the world's
clock, which every robot shares), so no message is needed. A robot takes part in a whole cycle or in
none (it decides at the cycle's start, and law (19) waits for the cycle's end); a cycle in which any
robot came under control (law (19) moves it) is not decoded, so no half code names anyone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

STARTUP_BRAKE_S = 0.1      # start-up, not every peer named after this long (+ twice the link's delay): stop
STARTUP_WAIT_S = 0.5       # ... or every peer named but still no formation estimate this much later
AT_REST_M_S = 0.05         # the speedometer below this: at rest (noise: 1 cm/s)
EPOCH_S = 1.0              # the first cycle starts here (a robot at 1 m/s stops in 0.05 s at physics.stop_decel_m_s2)
TAU_S = 0.05               # the move's quarter (rounded up to whole scans)
PEAK_M = 0.10              # the move's reach (F τ²): a third of the gap between a 0.5 m-spaced ring's discs
SETTLE_SCANS = 1           # still scans after each move (the next slot's reference)
QUIET_S = 0.5              # after a cycle's moves, nobody moves: the frame measurements start the shared filter
MATCH_M = 0.05             # a watched disc is found again at rest within this (+ 3σ) of where it was


def n_bits(n_robots: int) -> int:
    """Bits of a code for ids 0 … N−1 (code = id + 1, never 0)."""
    return max(1, int(n_robots).bit_length())


@dataclass
class _Watch:
    """The cycle's watched discs: rest positions (body frame) and the bits seen so far."""
    cycle: int
    rest_m: np.ndarray                 # (K, 2) at the last slot start
    codes: np.ndarray                  # (K,) int
    lost: np.ndarray                   # (K,) bool: not found again in some scan
    peak_seen: np.ndarray = field(default=None)   # (K,) bool: the current slot's mid-move scan was had


class Blinker:
    """Robot ``me``'s schedule (its moves) and its decoding of the others', on a scan every
    ``ticks_per_scan`` ticks of ``tick_hz``."""

    def __init__(self, me: int, n_robots: int, tick_hz: float, ticks_per_scan: int, range_noise_m: float = 0.0):
        self.me, self.n = int(me), int(n_robots)
        self.tps = max(1, int(ticks_per_scan))
        self.tau = self.tps * max(1, math.ceil(TAU_S * tick_hz / self.tps - 1e-9))      # ticks
        tau_s = self.tau / tick_hz
        self.force_n = PEAK_M / (tau_s * tau_s)
        self.slot = 4 * self.tau + SETTLE_SCANS * self.tps                                # ticks
        self.bits = n_bits(self.n)
        self.quiet = self.tps * max(1, math.ceil(QUIET_S * tick_hz / self.tps - 1e-9))
        self.cycle_ticks = self.bits * self.slot + self.quiet
        self.epoch = self.tps * math.ceil(EPOCH_S * tick_hz / self.tps - 1e-9)
        self.sigma = float(range_noise_m)
        self.code = self.me + 1
        self._taking_part: int | None = None      # the cycle this robot moves in
        self._dir = np.array([1.0, 0.0])          # this slot's move direction (body frame)
        self._watch: _Watch | None = None
        self.decoded: list[tuple[np.ndarray, int]] = []     # (body position at rest, robot id) of the last cycle
        self.counters = {"cycles": 0, "decoded": 0, "code_clashes": 0, "code_outsiders": 0}

    # -- the schedule -------------------------------------------------------------------------------
    def where(self, tick: int) -> tuple[int, int, int] | None:
        """(cycle, slot, tick within the slot) of ``tick``; None before the epoch and in a cycle's quiet
        end (no one moves: the frames measured then start the shared filter)."""
        if tick < self.epoch:
            return None
        c, r = divmod(tick - self.epoch, self.cycle_ticks)
        if r >= self.bits * self.slot:
            return None
        b, p = divmod(r, self.slot)
        return int(c), int(b), int(p)

    def _profile(self, p: int) -> float:
        """The move's force sign at tick ``p`` of a slot: + for τ, − for 2τ, + for τ, then 0."""
        t = self.tau
        return 1.0 if p < t else -1.0 if p < 3 * t else 1.0 if p < 4 * t else 0.0

    def taking_part(self, tick: int) -> bool:
        """This robot takes part in the cycle of ``tick`` (it moves in its slots, and watches)."""
        w = self.where(tick)
        return w is not None and self._taking_part == w[0]

    def own_force(self, tick: int, discs_body) -> tuple[float, float] | None:
        """This robot's force for ``tick`` (body frame, N) while it takes part in a cycle; None when it
        does not move this tick (the caller brakes it to rest, or leaves it)."""
        w = self.where(tick)
        if w is None:
            return None
        c, b, p = w
        if self._taking_part != c or not (self.code >> b) & 1:
            return None
        if p == 0:         # away from the nearest disc (the move is a few centimetres: any way is safe)
            d = np.asarray(discs_body, dtype=float).reshape(-1, 2)
            if d.size:
                near = d[int(np.argmin(np.hypot(d[:, 0], d[:, 1])))]
                nn = float(np.hypot(*near))
                self._dir = -near / nn if nn > 0 else np.array([1.0, 0.0])
        s = self._profile(p)
        if s == 0.0:
            return None
        return float(s * self.force_n * self._dir[0]), float(s * self.force_n * self._dir[1])

    def own_offset(self, tick: int) -> np.ndarray:
        """Where this robot's move has taken it at the scan of ``tick`` (body frame, m), from its own forces."""
        w = self.where(tick)
        if w is None or self._taking_part != w[0] or not (self.code >> w[1]) & 1:
            return np.zeros(2)
        p, t = w[2], self.tau
        if p >= 4 * t:
            return np.zeros(2)
        # x(p) of the out-and-back move, in units of F (tick time)²: the double integral of the profile
        x = 0.0
        v = 0.0
        for q in range(p):
            a = self._profile(q)
            x += v + 0.5 * a
            v += a
        return self._dir * (x / (t * t)) * PEAK_M

    # -- watching the others -------------------------------------------------------------------------
    def watch(self, tick: int, discs_body: np.ndarray, eligible: bool, decode: bool = True) -> None:
        """One scan's discs (body frame). ``eligible`` (start-up, no formation estimate, at rest) is asked
        at a cycle's first scan: it decides whether this robot takes part in that cycle, and then it makes
        all its moves (the firmware holds law (19) back until the cycle ends: half a code would name it as
        another robot). ``decode`` False (a robot came under control: a motion that is not a code) drops
        this cycle's watch: nothing is decoded from it."""
        w = self.where(tick)
        if w is None:
            return
        c, b, p = w
        D = np.asarray(discs_body, dtype=float).reshape(-1, 2)
        if b == 0 and p == 0:
            self._taking_part = c if eligible else None
        if self._taking_part != c or not decode:
            self._watch = None
            return
        if b == 0 and p == 0:
            self._watch = _Watch(c, D.copy(), np.zeros(D.shape[0], dtype=np.int64), np.zeros(D.shape[0], bool),
                                 np.zeros(D.shape[0], bool))
            self.counters["cycles"] += 1
            return
        wt = self._watch
        if wt is None or wt.cycle != c:
            return
        me = self.own_offset(tick)
        gate = MATCH_M + 3.0 * self.sigma
        if p == 0:                  # a slot's start: everyone at rest again, where they were
            self._match(wt, D + me, gate, rest=True)
            wt.peak_seen[:] = False
        elif p == 2 * self.tau:     # mid-move: who is PEAK_M off
            self._match(wt, D + me, PEAK_M + gate, rest=False, bit=b)
        if b == self.bits - 1 and p == self.slot - self.tps:     # the cycle's last scan: decode
            self._decode(wt, D + me, gate)
            self._watch = None

    def _match(self, wt: _Watch, D: np.ndarray, gate: float, rest: bool, bit: int = 0) -> None:
        if D.shape[0] == 0:
            wt.lost[:] = True
            return
        gap = np.hypot(wt.rest_m[:, None, 0] - D[None, :, 0], wt.rest_m[:, None, 1] - D[None, :, 1])
        k = gap.argmin(axis=1)
        g = gap[np.arange(k.size), k]
        wt.lost |= g > gate
        if rest:
            ok = g <= gate
            wt.rest_m[ok] = D[k[ok]]
        else:
            moved = (g > 0.5 * PEAK_M) & (g <= gate)
            wt.codes |= np.where(moved, 1 << bit, 0)
            wt.peak_seen[:] = True

    def _decode(self, wt: _Watch, D: np.ndarray, gate: float) -> None:
        self._match(wt, D, gate, rest=True)
        ids = wt.codes - 1
        out = []
        for i in range(ids.size):
            if wt.lost[i]:
                continue
            j = int(ids[i])
            if j < 0 or j >= self.n or j == self.me:
                self.counters["code_outsiders"] += 1
                continue
            if np.count_nonzero(ids[~wt.lost] == j) > 1:
                self.counters["code_clashes"] += 1
                continue
            out.append((wt.rest_m[i].copy(), j))
        self.decoded = out
        self.counters["decoded"] += len(out)
