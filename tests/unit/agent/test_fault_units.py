"""The pieces of fault handling, one by one: the [[fault]] schedule, the link faults, the driver's brake,
the survivors' reduced plan and the translation between the run's robot ids and a smaller formation's."""
from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core import avoidance_force
from agent.membership import OUTSIDER_LABEL, from_wire, label_lookup, reduced_plan, to_wire
from agent.shape import body_positions, size
from deploy.params import PAPER_SCENARIO, agent_params, load_scenario_file
from protocol.link import LinkFault, LinkModel, LinkReceiver
from protocol.messages import PeerObservation
from protocol.scenario import ScenarioError, parse_scenario, scenario_to_dict
from world.node import sim_from_scenario

SQUARE4 = PAPER_SCENARIO.parent / "square4.toml"
HEX6 = PAPER_SCENARIO.parent / "hexagon6.toml"


@pytest.mark.parametrize("flag, message", [
    ("explode:1:2", "fault[0].kind: 'explode' is not one of"),
    ("kill:3:2", "fault[0].robot: must be in 0..2 (N = 3), got 3"),
    ("kill:1:30", "fault[0].t_s: must be before the end of the run (30 s), got 30"),
    ("pause:1:2", "fault[0].duration_s: required"),
    ("kill:1:2:1", "fault[0].duration_s: not used by kind 'kill'"),
    ("world_kill:1:2", "fault[0].robot: not used by kind 'world_kill'"),
    ("kill:x:1", "ROBOT must be an integer"),
    ("kill:1", "expected KIND:ROBOT:T_S"),
    ("link_partition:0,1/1,2:2:1", "in two groups"),
    ("speed_bias:0:2:1", "speed_bias needs VALUE (the bias, m/s)"),
])
def test_bad_faults_get_one_line_naming_the_field(flag, message):
    with pytest.raises(ScenarioError) as e:
        load_scenario_file(PAPER_SCENARIO, [], [flag])
    assert message in str(e.value) and "\n" not in str(e.value)


def test_faults_round_trip_and_give_their_ticks():
    sc = load_scenario_file(PAPER_SCENARIO, [], ["kill:2:10", "world_kill::12", "link_partition:0/1,2:5:1",
                                                 "burst_loss:1:3:2:0.2,0.5", "speed_bias:0:4:1:0.3", "restart:1:6:1"])
    assert parse_scenario(scenario_to_dict(sc)) == sc
    assert [f.kind for f in sc.faults] == ["burst_loss", "speed_bias", "link_partition", "restart", "kill", "world_kill"]
    by = {f.kind: f for f in sc.faults}
    assert by["kill"].ticks(50) == (500, 501) and by["restart"].ticks(50) == (300, 350)
    assert by["link_partition"].groups == ((0,), (1, 2)) and by["burst_loss"].p_enter == 0.2
    assert agent_params(sc, 0, "r", "lockstep").link_faults == (
        ("burst_loss", 3.0, 2.0, 1, (), 0.2, 0.5), ("link_partition", 5.0, 1.0, -1, ((0,), (1, 2)), 0.1, 0.3))


def test_partition_cuts_exactly_the_links_between_groups_for_its_window():
    f = LinkFault("link_partition", 100, 150, groups=((0, 1), (2, 3)))
    for dst in range(4):
        rx = LinkReceiver(LinkModel(seed=1), dst, faults=(f,))
        for src in range(4):
            kept = [t for t in range(90, 160) if rx.offer(src, t, t, None)]
            cut = (src < 2) != (dst < 2)
            assert len(kept) == (70 - 50 if cut else 70), (src, dst)


def test_gilbert_elliott_bursts_are_deterministic_and_have_the_stationary_loss_rate():
    f = LinkFault("burst_loss", 0, 20_000, robot=-1, p_enter=0.05, p_exit=0.25)
    a, b = (LinkReceiver(LinkModel(seed=9), 1, faults=(f,)) for _ in range(2))
    la = [a.offer(0, t, t, None) for t in range(20_000)]
    assert la == [b.offer(0, t, t, None) for t in range(20_000)]
    lost = 1.0 - np.mean(la)
    assert lost == pytest.approx(0.05 / 0.30, abs=0.02)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[1, la, 1]) != 0))[::2]   # lengths of the loss bursts
    assert runs.mean() == pytest.approx(1 / 0.25, rel=0.15)


def test_brake_stops_a_robot_at_the_given_deceleration_and_never_reverses_it():
    sim = sim_from_scenario(load_scenario_file(PAPER_SCENARIO))
    v0 = float(np.hypot(*sim.velocities()[0]))
    sim.brake(0, 2.0)
    sim.step(0.1)
    assert float(np.hypot(*sim.velocities()[0])) == pytest.approx(v0 - 0.2, abs=1e-9)
    sim.step(1.0)
    assert np.allclose(sim.velocities()[0], 0.0, atol=1e-12)
    sim.set_force_body(0, 1.0, 0.0)
    assert not sim.braking(0)


@pytest.mark.parametrize("path, lost", [(SQUARE4, (0,)), (SQUARE4, (3,)), (HEX6, (5,)), (HEX6, (0, 2))])
def test_reduced_plan_keeps_the_survivors_places_and_the_planned_distance(path, lost):
    sc = load_scenario_file(path)
    members = tuple(j for j in range(sc.n_robots) if j not in lost)
    plan = tuple((g.t_start_s, g.s, g.dc_m) for g in sc.plan)
    for (_, s_full, dc), (_, s_red, dc_red) in zip(plan, reduced_plan(plan, members)):
        assert dc_red == dc and len(s_red) == 2 * len(members) - 3
        rho_full, _ = body_positions(np.asarray(s_full))
        rho_red, _ = body_positions(np.asarray(s_red))
        sub = rho_full[list(members)]
        d_full = np.hypot(*(sub[:, None] - sub[None]).transpose(2, 0, 1))
        d_red = np.hypot(*(rho_red[:, None] - rho_red[None]).transpose(2, 0, 1))
        assert np.allclose(d_full, d_red, atol=1e-12)         # same places, up to a rigid motion
        assert size(np.asarray(s_red)) < dc


def test_labels_and_messages_translate_between_run_ids_and_member_indices():
    members = (1, 2, 3)
    lut = label_lookup(4, members)
    assert lut[np.array([-2, -1, 0, 1, 2, 3]) + 2].tolist() == [-2, -1, OUTSIDER_LABEL, 0, 1, 2]
    local = PeerObservation(1, 7, 0, True, False, (0.0, 1.0, 2.0, 3.0, 4.0, 5.0), (0.1, 0.2, 0.3), 1e-4, 1e-4,
                            -0.1, 1e-3, 1.0, 6, (0.5, 0.0), True)
    wire = to_wire(local, members, 4)
    assert wire.robot_id == 2 and len(wire.positions_tangent_m) == 8 and math.isnan(wire.positions_tangent_m[0])
    back = from_wire(wire, members, 4)
    assert back == local
    assert from_wire(wire, (0, 1, 3), 4) is None          # its sender is not in that formation


def test_avoidance_pushes_away_and_damps_the_approach_only_when_close():
    assert avoidance_force([np.array([2.0, 0.0])], np.array([1.0, 0.0]), 0.1) is None
    f = avoidance_force([np.array([0.4, 0.0])], np.array([1.0, 0.0]), 0.1)
    g = avoidance_force([np.array([0.4, 0.0])], np.array([0.0, 0.0]), 0.1)
    assert f[0] < g[0] < 0.0 and abs(f[1]) < 1e-12
