"""Which robots make up the formation, and the translation between the run's robot ids and the core's.

Pure functions, no I/O. The firmware's core (``agent.core``) is written for a formation of n robots
numbered 0..n−1. When robots are lost (or come back), the survivors — the *members*, a sorted tuple of
the run's robot ids — form a smaller formation:

* its plan is the full plan's desired configuration with the lost robots removed
  (:func:`reduced_plan`): the survivors keep their places and their pairwise distances, the shape is
  re-expressed as a fan from the first member (re-rooted if robot 0 was lost), d_c stays as planned;
* scan labels are mapped to member indices (:func:`label_lookup`); a non-member's body, still in the
  world and in the scans, gets a label ≥ ``OUTSIDER_LABEL``: the core sees it as a robot that is not in
  its formation (an obstacle to keep clear of, never part of the COM or the frame);
* peer messages go on the wire in the run's ids (2N positions, NaN for non-members), so that two robots
  whose views of the membership differ for a tick still understand each other (:func:`to_wire`,
  :func:`from_wire`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from agent.shape import body_positions, shape_from_positions
from protocol.messages import PeerObservation

OUTSIDER_LABEL = 1000
"""Scan label of a non-member robot j: ``OUTSIDER_LABEL + j``."""


def reduced_plan(plan, members: tuple[int, ...]):
    """The plan of the formation ``members`` (sorted run ids): every segment's desired configuration with
    the other robots removed, as a fan from ``members[0]``; the same d_c. ``plan``: ((t_s, s, d_c), ...).
    With fewer than 3 members there is no shape: s is empty."""
    out = []
    for t_s, s0, dc in plan:
        rho, _ = body_positions(np.asarray(s0, dtype=float))
        if len(members) == rho.shape[0]:
            out.append((t_s, tuple(s0), dc))
            continue
        if len(members) < 3:
            out.append((t_s, (), dc))
            continue
        s = shape_from_positions(rho[list(members)])
        out.append((t_s, tuple(float(v) for v in s), dc))
    return tuple(out)


def label_lookup(n_robots: int, members: tuple[int, ...]) -> np.ndarray:
    """Array ``L`` with ``L[label + 2]`` the core's label for a scan label in −2..N−1: −2 boundary, −1 no
    return, member j → its index, non-member j → OUTSIDER_LABEL + j."""
    lut = np.empty(n_robots + 2, dtype=np.int64)
    lut[0], lut[1] = -2, -1
    for j in range(n_robots):
        lut[j + 2] = OUTSIDER_LABEL + j
    for i, j in enumerate(members):
        lut[j + 2] = i
    return lut


def outsiders_seen(centres_body: dict) -> list[tuple[int, np.ndarray]]:
    """(run id, body-frame centre) of every non-member robot in a perception's centres."""
    return [(j - OUTSIDER_LABEL, p) for j, p in centres_body.items() if j >= OUTSIDER_LABEL]


def to_wire(m: PeerObservation, members: tuple[int, ...], n_robots: int) -> PeerObservation:
    """A core's message (member indices) in the run's ids: 2N positions, NaN for non-members."""
    if len(members) == n_robots:
        return m
    pos = np.full(2 * n_robots, np.nan)
    var = np.ones(n_robots)
    q = np.asarray(m.positions_tangent_m, dtype=float).reshape(-1, 2)
    vc = np.asarray(m.var_centre_m2, dtype=float)
    for i, j in enumerate(members):
        pos[2 * j:2 * j + 2] = q[i]
        var[j] = vc[i]
    return dataclasses.replace(m, robot_id=members[m.robot_id], positions_tangent_m=tuple(pos.tolist()),
                               var_centre_m2=tuple(var.tolist()))


def from_wire(m: PeerObservation, members: tuple[int, ...], n_robots: int) -> PeerObservation | None:
    """A peer's message (run ids) for a core of ``members``; None if the sender is not a member or the
    message is not of this run's size."""
    if m.robot_id not in members or len(m.var_centre_m2) != n_robots:
        return None
    if len(members) == n_robots:
        return m
    q = np.asarray(m.positions_tangent_m, dtype=float).reshape(n_robots, 2)[list(members)]
    vc = np.asarray(m.var_centre_m2, dtype=float)[list(members)]
    return dataclasses.replace(m, robot_id=members.index(m.robot_id), positions_tangent_m=tuple(q.reshape(-1).tolist()),
                               var_centre_m2=tuple(vc.tolist()))
