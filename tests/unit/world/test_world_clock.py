"""Edge cases of world/clock.py: integer time, no drift, monotonic, never backwards."""

import pytest

from world.clock import Clock, LockstepClock, ManualClock, WallClock, period_us


def test_all_clocks_satisfy_the_protocol_and_return_ints():
    for c in (LockstepClock(20_000), WallClock(), ManualClock(5)):
        assert isinstance(c, Clock)
        assert isinstance(c.now_us(), int)


def test_lockstep_clock_advances_in_whole_ticks_without_drift():
    c = LockstepClock.from_hz(50.0, start_us=7)
    assert c.tick_us == 20_000 and c.now_us() == 7
    for _ in range(150_000):  # 50 minutes of 50 Hz ticks
        c.advance()
    assert c.ticks == 150_000 and c.now_us() == 7 + 3_000_000_000
    assert c.advance(3) == 7 + 3_000_060_000
    with pytest.raises(ValueError):
        c.advance(-1)


def test_period_of_a_rate_that_is_not_whole_microseconds_is_rejected():
    assert period_us(500.0) == 2000 and period_us(3.0e5 / 3) == 10
    with pytest.raises(ValueError):
        period_us(3.0)  # 333333.33 us
    with pytest.raises(ValueError):
        LockstepClock(0)


def test_wall_clock_is_monotonic_and_sleep_until_returns_at_or_after_the_deadline():
    c = WallClock()
    t0 = c.now_us()
    deadline = t0 + 20_000
    t1 = c.sleep_until_us(deadline)
    assert t1 >= deadline and c.now_us() >= t1
    assert c.sleep_until_us(t0) >= t1  # deadline in the past: returns at once


def test_manual_clock_moves_only_when_told_and_never_backwards():
    c = ManualClock(100)
    assert c.now_us() == 100 and c.now_us() == 100
    assert c.advance_us(50) == 150
    c.set_us(1000)
    assert c.sleep_until_us(900) == 1000 and c.sleep_until_us(2000) == 2000
    with pytest.raises(ValueError):
        c.set_us(10)
    with pytest.raises(ValueError):
        c.advance_us(-1)
