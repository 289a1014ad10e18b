"""Time through a clock (STYLE.md habit 4): integer microseconds, never drifting floats.

Three implementations of one :class:`Clock` protocol:
- :class:`LockstepClock`: simulated time advanced explicitly in whole ticks (lockstep runs);
- :class:`WallClock`: real monotonic time since construction (realtime runs);
- :class:`ManualClock`: set/advanced by a test.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now_us(self) -> int:
        """Current time [µs] as an int."""
        ...


def period_us(rate_hz: float) -> int:
    """Whole-microsecond period of ``rate_hz``; ValueError if 1e6/rate_hz is not an integer."""
    if rate_hz <= 0.0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    p = 1e6 / rate_hz
    if abs(p - round(p)) > 1e-6:
        raise ValueError(f"1/{rate_hz} Hz is not a whole number of microseconds")
    return int(round(p))


class LockstepClock:
    """Simulated time = ``ticks * tick_us + start_us``; moves only through :meth:`advance`."""

    def __init__(self, tick_us: int, start_us: int = 0):
        if int(tick_us) != tick_us or tick_us <= 0:
            raise ValueError("tick_us must be a positive integer")
        self.tick_us = int(tick_us)
        self.start_us = int(start_us)
        self.ticks = 0

    @classmethod
    def from_hz(cls, tick_hz: float, start_us: int = 0) -> "LockstepClock":
        return cls(period_us(tick_hz), start_us)

    def now_us(self) -> int:
        return self.start_us + self.ticks * self.tick_us

    def advance(self, ticks: int = 1) -> int:
        """Move forward ``ticks`` (>= 0) whole ticks; returns the new time [µs]."""
        if int(ticks) != ticks or ticks < 0:
            raise ValueError("ticks must be a non-negative integer")
        self.ticks += int(ticks)
        return self.now_us()


class WallClock:
    """Real time [µs] since construction, from ``time.monotonic_ns`` (never jumps back)."""

    def __init__(self):
        self._origin_ns = time.monotonic_ns()

    def now_us(self) -> int:
        return (time.monotonic_ns() - self._origin_ns) // 1000

    def sleep_until_us(self, t_us: int) -> int:
        """Sleep until ``now_us() >= t_us`` (returns at once if already past); returns now_us()."""
        while True:
            now = self.now_us()
            remaining = t_us - now
            if remaining <= 0:
                return now
            time.sleep(remaining / 1e6)


class ManualClock:
    """Test clock: time moves only when the test says so."""

    def __init__(self, start_us: int = 0):
        self._t_us = int(start_us)

    def now_us(self) -> int:
        return self._t_us

    def set_us(self, t_us: int) -> None:
        if int(t_us) < self._t_us:
            raise ValueError("ManualClock does not go backwards")
        self._t_us = int(t_us)

    def advance_us(self, dt_us: int) -> int:
        if int(dt_us) < 0:
            raise ValueError("dt_us must be >= 0")
        self._t_us += int(dt_us)
        return self._t_us

    def sleep_until_us(self, t_us: int) -> int:
        """Jumps to ``t_us`` if it is in the future (a sleeping caller under test never blocks)."""
        self._t_us = max(self._t_us, int(t_us))
        return self._t_us
