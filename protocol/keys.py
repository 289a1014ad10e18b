"""Every Zenoh key expression of a run, built in one place.

The run id is the first segment of every key, so two runs (or two tests) with different ids
never hear each other on a shared Zenoh network. Layout::

    {run}/robot/{k}/scan        world -> agent k      Scan
    {run}/robot/{k}/speed       world -> agent k      Speed
    {run}/robot/{k}/cmd         agent k -> world      ForceCommand
    {run}/peer/{k}              agent k -> agents     PeerObservation
    {run}/telemetry/{k}         agent k -> recorder   Telemetry
    {run}/clock                 world -> everyone     Clock
    {run}/control               launcher -> everyone  RunControl
    {run}/truth                 world -> recorder     GroundTruth (no agent subscribes)
    {run}/fault                 world -> launcher     FaultRequest (scheduled process faults)
    {run}/alive/world           liveliness token of the world
    {run}/alive/agent/{k}       liveliness token of agent k

Ground truth deliberately lives outside ``{run}/robot/**`` and ``{run}/peer/**`` so that no agent
subscription can match it (tested with ``zenoh.KeyExpr.intersects``).
"""

from __future__ import annotations

import re

__all__ = ["Keys", "validate_run_id", "RUN_ID_PATTERN"]

RUN_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]+")
"""Allowed run ids: letters, digits, ``_`` and ``-`` (no ``/``, ``*``, ``$`` or spaces, which
would change the meaning of a key expression)."""


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` if it matches ``[A-Za-z0-9_-]+``, else raise ``ValueError`` naming it."""
    if not isinstance(run_id, str) or RUN_ID_PATTERN.fullmatch(run_id) is None:
        raise ValueError(f"run_id: {run_id!r} must match [A-Za-z0-9_-]+")
    return run_id


def _robot(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"robot id: must be an int >= 0, got {k!r}")
    return k


class Keys:
    """Key expressions for run ``run_id``. Methods take a robot index k (0..N-1)."""

    __slots__ = ("run_id",)

    def __init__(self, run_id: str):
        self.run_id = validate_run_id(run_id)

    def __repr__(self) -> str:
        return f"Keys({self.run_id!r})"

    # world <-> agent k
    def scan(self, k: int) -> str:
        """Scans of robot k (world -> agent k)."""
        return f"{self.run_id}/robot/{_robot(k)}/scan"

    def speed(self, k: int) -> str:
        """Speeds of robot k (world -> agent k), one per world tick."""
        return f"{self.run_id}/robot/{_robot(k)}/speed"

    def cmd(self, k: int) -> str:
        """Force commands of agent k (agent k -> world)."""
        return f"{self.run_id}/robot/{_robot(k)}/cmd"

    @property
    def cmd_all(self) -> str:
        """All agents' commands: what the world subscribes to."""
        return f"{self.run_id}/robot/*/cmd"

    # agent <-> agent
    def peer(self, k: int) -> str:
        """Peer observations published by agent k."""
        return f"{self.run_id}/peer/{_robot(k)}"

    @property
    def peer_all(self) -> str:
        """Every agent's peer observations (an agent drops its own by ``robot_id``)."""
        return f"{self.run_id}/peer/*"

    # recorder
    def telemetry(self, k: int) -> str:
        """Telemetry of agent k."""
        return f"{self.run_id}/telemetry/{_robot(k)}"

    @property
    def telemetry_all(self) -> str:
        return f"{self.run_id}/telemetry/*"

    @property
    def truth(self) -> str:
        """Ground truth (lab frame) for the recorder and oracles; never for agents."""
        return f"{self.run_id}/truth"

    @property
    def fault(self) -> str:
        """Scheduled process faults, world -> launcher (no agent subscribes)."""
        return f"{self.run_id}/fault"

    # everyone
    @property
    def clock(self) -> str:
        return f"{self.run_id}/clock"

    @property
    def control(self) -> str:
        """Run control (start/stop) from the launcher."""
        return f"{self.run_id}/control"

    # liveliness
    @property
    def alive_world(self) -> str:
        return f"{self.run_id}/alive/world"

    def alive_agent(self, k: int) -> str:
        return f"{self.run_id}/alive/agent/{_robot(k)}"

    @property
    def alive_agents(self) -> str:
        return f"{self.run_id}/alive/agent/*"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of the run (world and agents)."""
        return f"{self.run_id}/alive/**"

    def agent_subscriptions(self, k: int) -> list[str]:
        """Exactly the *data* key expressions agent k may subscribe to: its scan and speed, all
        peer observations, the clock and run control. Nothing else (in particular not ``truth``
        and not another robot's sensors). Liveliness (``alive_*``) is watched separately."""
        return [self.scan(k), self.speed(k), self.peer_all, self.clock, self.control]

    def robot_id_from_key(self, key: str) -> int:
        """Robot index k from a concrete key of this run: ``robot/{k}/...``, ``peer/{k}``,
        ``telemetry/{k}`` or ``alive/agent/{k}``. Raises ``ValueError`` naming the key otherwise
        (other run, wildcard, no robot segment)."""
        key = str(key)
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != self.run_id:
            raise ValueError(f"key: {key!r} is not a robot key of run {self.run_id!r}")
        if parts[1] == "robot" and len(parts) == 4:
            seg = parts[2]
        elif parts[1] in ("peer", "telemetry") and len(parts) == 3:
            seg = parts[2]
        elif parts[1] == "alive" and len(parts) == 4 and parts[2] == "agent":
            seg = parts[3]
        else:
            raise ValueError(f"key: {key!r} has no robot id segment")
        if not seg.isdigit() or not seg.isascii():
            raise ValueError(f"key: {key!r} robot id segment {seg!r} is not a non-negative integer")
        return int(seg)
