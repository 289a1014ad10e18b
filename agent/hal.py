"""Hardware abstraction for one robot: what the firmware needs from its drivers, nothing more.

A real robot implements :class:`RobotHAL` with its LIDAR driver (scans in the sensor frame), its
odometer (speed only) and its motor controller (a force in the body frame). The emulator backend
:class:`EmulatorHAL` implements it over Zenoh against the world process; it subscribes to exactly
``Keys.agent_subscriptions(k)`` minus peers (which go through the link layer), so ground truth can
never reach it.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol

from protocol.auth import Senders
from protocol.bus import Bus
from protocol.codec import Decoded
from protocol.keys import Keys
from protocol.messages import ForceCommand, Scan, Speed


class RobotHAL(Protocol):
    """Everything the firmware asks of a robot's drivers (``agent.node.Firmware`` uses nothing else).

    Time: the speedometer's reading of world tick k carries the clock (tick, t_us): PTP-synchronised
    on a real robot, the world's timestamps in the emulator."""

    def latest_scan(self) -> Scan | None:
        """The newest 360° scan (sensor frame), or None before the first."""
        ...

    def latest_speed(self) -> Speed | None:
        """The newest speedometer reading (|v| only), or None before the first."""
        ...

    def wait_speed_after(self, tick: int, timeout_s: float) -> Speed | None:
        """Block until a reading newer than ``tick`` arrives (the tick's start); None on timeout."""
        ...

    def wait_scan(self, tick: int, timeout_s: float) -> bool:
        """Block until the scan of ``tick`` (announced by its Speed) has arrived; False on timeout."""
        ...

    def actuate(self, tick: int, t_us: int, force_body_n: tuple[float, float], mode: str) -> ForceCommand:
        """Command the motors: a force in the body frame (N), held until the next command; returns the
        command sent."""
        ...


class EmulatorHAL:
    """Scan and speed in (latest value), force out, over the world emulator's Zenoh keys.

    Keeps the newest scan and speed (latest-value channels) plus, for lockstep, a condition variable
    so the firmware can wait for the speed of a given world tick and the scan it announces.
    """

    def __init__(self, bus: Bus, keys: Keys, robot_id: int):
        self.robot_id = robot_id
        self._cond = threading.Condition()
        self._scan: Scan | None = None
        self._speed: Speed | None = None
        self.received = {"scan": 0, "speed": 0}
        world_only = Senders.only("world")
        bus.subscribe(keys.scan(robot_id), Scan, self._on_scan, world_only)
        bus.subscribe(keys.speed(robot_id), Speed, self._on_speed, world_only)
        self._cmd = bus.publisher(keys.cmd(robot_id))

    def _store(self, kind: str, d: Decoded, also: tuple[str, object] | None = None) -> None:
        """Latest-value channel: keep the newest message (by tick) of this robot's scan or speed (and, with
        ``also``, a second one, under the same lock: the waiter wakes once with both)."""
        if d.msg.robot_id != self.robot_id:
            return
        with self._cond:
            for kind_i, msg in ((kind, d.msg),) + ((also,) if also is not None else ()):
                attr = "_" + kind_i
                old = getattr(self, attr)
                if old is None or msg.tick >= old.tick:
                    setattr(self, attr, msg)
                self.received[kind_i] += 1
            self._cond.notify_all()

    def _on_scan(self, d: Decoded) -> None:
        sp = d.msg.speed()          # a scan that carries its tick's speed reading is that tick's Speed too
        self._store("scan", d, None if sp is None else ("speed", sp))

    def _on_speed(self, d: Decoded) -> None:
        self._store("speed", d)

    def latest_scan(self) -> Scan | None:
        with self._cond:
            return self._scan

    def latest_speed(self) -> Speed | None:
        with self._cond:
            return self._speed

    def wait_speed_after(self, tick: int, timeout_s: float) -> Speed | None:
        """Block until a speed newer than ``tick`` arrives (lockstep tick source); None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._speed is None or self._speed.tick <= tick:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._speed

    def wait_scan(self, tick: int, timeout_s: float) -> bool:
        """Block until the scan of world tick ``tick`` (or newer) is here."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._scan is None or self._scan.tick < tick:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def actuate(self, tick: int, t_us: int, force_body_n: tuple[float, float], mode: str) -> ForceCommand:
        cmd = ForceCommand(self.robot_id, tick, t_us, (float(force_body_n[0]), float(force_body_n[1])), mode)
        self._cmd.put(cmd)
        return cmd
