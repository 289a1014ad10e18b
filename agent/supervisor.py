"""The agent's supervisor: a pure state machine over input freshness (no clock reads, time passed in).

    BOOT ─▶ WAIT ──(world and every peer alive, first world tick)──▶ WARMUP ──(estimate ok, inputs fresh)──▶ ACTIVE
                                                                     ▲                     │
                                       (estimate ok and inputs fresh) │                     ▼ (stale input)
                                                                     └────── FAILSAFE ◀────┘
    any ──(stop command, or the world gone)──▶ STOPPED

Failsafe (and warm-up): the agent commands zero force, so its robot coasts while the agent still talks.
Braking needs the velocity's direction, which is exactly what a robot without a valid estimate does not
know. Braking is the motor driver's (the world's) failsafe instead, ``physics.failsafe``: when a robot's
commands stop arriving (``physics.command_timeout_s``) or its agent is gone, the driver brakes it to rest
at ``physics.brake_decel_m_s2`` by default, or coasts it (``"coast"``); an agent left without a formation
(fewer than 3 members) asks for the brake itself with a command in mode ``"brake"``.

Every input has a named timeout: ``scan_timeout_us`` (newest scan), ``speed_timeout_us`` (newest
speedometer reading) and ``estimate_timeout_us`` (newest valid estimate).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field


class Mode(enum.StrEnum):
    """The supervisor's modes (the diagram above); a ``StrEnum``, so telemetry and logs carry the plain string."""

    BOOT = "boot"
    WAIT = "wait"
    WARMUP = "warmup"
    ACTIVE = "active"
    FAILSAFE = "failsafe"
    STOPPED = "stopped"


BOOT, WAIT, WARMUP, ACTIVE, FAILSAFE, STOPPED = Mode


@dataclass(frozen=True)
class Inputs:
    now_us: int
    world_alive: bool
    peers_alive: bool
    ticking: bool                 # at least one world tick received
    stop: bool
    last_scan_us: int | None
    last_speed_us: int | None
    last_estimate_ok_us: int | None


@dataclass
class Supervisor:
    """Timeouts (µs) come from the firmware parameters (``[agent].scan_timeout_s``): no defaults here."""

    scan_timeout_us: int
    speed_timeout_us: int
    estimate_timeout_us: int
    mode: str = BOOT
    events: list[tuple[int, str, str, str]] = field(default_factory=list)

    def _go(self, now_us: int, mode: str, reason: str) -> None:
        if mode != self.mode:
            self.events.append((now_us, self.mode, mode, reason))
            self.mode = mode

    def _stale(self, i: Inputs) -> str | None:
        def old(t, limit):
            return t is None or i.now_us - t > limit
        if old(i.last_scan_us, self.scan_timeout_us):
            return "scan stale"
        if old(i.last_speed_us, self.speed_timeout_us):
            return "speed stale"
        if old(i.last_estimate_ok_us, self.estimate_timeout_us):
            return "estimate invalid"
        return None

    def step(self, i: Inputs) -> str:
        if self.mode == STOPPED:
            return self.mode
        if i.stop:
            self._go(i.now_us, STOPPED, "stop command")
            return self.mode
        if self.mode == BOOT:
            self._go(i.now_us, WAIT, "booted")
        if self.mode == WAIT:
            if i.world_alive and i.peers_alive and i.ticking:
                self._go(i.now_us, WARMUP, "world and peers alive")
            return self.mode
        if not i.world_alive:
            self._go(i.now_us, STOPPED, "world gone")
            return self.mode
        fresh_ok = i.last_estimate_ok_us is not None and i.last_estimate_ok_us == i.now_us
        if self.mode == WARMUP and fresh_ok and self._stale(i) is None:
            self._go(i.now_us, ACTIVE, "estimate ready")
        elif self.mode == ACTIVE:
            why = self._stale(i)
            if why:
                self._go(i.now_us, FAILSAFE, why)
        elif self.mode == FAILSAFE and fresh_ok and self._stale(i) is None:
            self._go(i.now_us, ACTIVE, "inputs recovered")
        return self.mode

    @property
    def may_actuate(self) -> bool:
        return self.mode == ACTIVE
