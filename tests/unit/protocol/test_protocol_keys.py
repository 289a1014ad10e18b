"""Key expressions: run id first, agents can never hear ground truth."""

import pytest
import zenoh

from protocol.keys import Keys, validate_run_id


def test_key_layout_has_run_id_first():
    k = Keys("run-7_a")
    assert k.scan(2) == "run-7_a/robot/2/scan"
    assert k.speed(2) == "run-7_a/robot/2/speed"
    assert k.cmd(2) == "run-7_a/robot/2/cmd"
    assert k.cmd_all == "run-7_a/robot/*/cmd"
    assert k.peer(1) == "run-7_a/peer/1"
    assert k.peer_all == "run-7_a/peer/*"
    assert k.telemetry(0) == "run-7_a/telemetry/0"
    assert k.telemetry_all == "run-7_a/telemetry/*"
    assert k.clock == "run-7_a/clock"
    assert k.control == "run-7_a/control"
    assert k.truth == "run-7_a/truth"
    assert k.alive_world == "run-7_a/alive/world"
    assert k.alive_agent(3) == "run-7_a/alive/agent/3"
    assert k.alive_agents == "run-7_a/alive/agent/*"
    assert k.alive_all == "run-7_a/alive/**"
    for key in (k.scan(0), k.cmd_all, k.truth, k.alive_all, *k.agent_subscriptions(0)):
        zenoh.KeyExpr(key)  # every key is a valid key expression
        assert key.split("/")[0] == "run-7_a"


@pytest.mark.parametrize("bad", ["", "a/b", "run*", "r$x", "with space", "ü", None, 7])
def test_invalid_run_id_raises_naming_it(bad):
    with pytest.raises(ValueError, match="run_id"):
        Keys(bad)


def test_valid_run_id_is_returned():
    assert validate_run_id("Abc_09-x") == "Abc_09-x"


@pytest.mark.parametrize("bad", [-1, True, 1.0, "1"])
def test_invalid_robot_id_raises(bad):
    with pytest.raises(ValueError, match="robot id"):
        Keys("r").scan(bad)


def intersects(a, b):
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


@pytest.mark.parametrize("k", range(4))
def test_truth_does_not_intersect_any_agent_subscription(k):
    keys = Keys("r1")
    subs = keys.agent_subscriptions(k)
    assert not any(intersects(keys.truth, s) for s in subs)


def test_agent_subscriptions_are_exactly_own_sensors_peers_clock_control():
    keys = Keys("r1")
    subs = keys.agent_subscriptions(1)
    assert subs == [keys.scan(1), keys.speed(1), keys.peer_all, keys.clock, keys.control]
    # nothing of another robot's sensors, no commands, no telemetry, no other run
    for other in (keys.scan(0), keys.speed(2), keys.cmd(1), keys.cmd_all, keys.telemetry_all,
                  keys.alive_all, Keys("r2").peer(0), Keys("r2").scan(1)):
        assert not any(intersects(other, s) for s in subs), other
    assert all(any(intersects(want, s) for s in subs) for want in (keys.peer(0), keys.peer(1), keys.peer(2)))


def test_wildcards_match_their_concrete_keys():
    keys = Keys("r")
    assert intersects(keys.cmd_all, keys.cmd(5))
    assert intersects(keys.alive_agents, keys.alive_agent(0))
    assert intersects(keys.alive_all, keys.alive_world) and intersects(keys.alive_all, keys.alive_agent(9))
    assert intersects(keys.telemetry_all, keys.telemetry(3))


def test_robot_id_from_key_parses_every_robot_key():
    keys = Keys("r")
    for k in (0, 7, 12):
        for key in (keys.scan(k), keys.speed(k), keys.cmd(k), keys.peer(k), keys.telemetry(k), keys.alive_agent(k)):
            assert keys.robot_id_from_key(key) == k


@pytest.mark.parametrize("key", ["r/clock", "r/truth", "r/robot/*/cmd", "other/robot/1/cmd", "r/peer/x",
                                 "r/peer/1/extra", "r/alive/world", "r/robot/-1/cmd", ""])
def test_robot_id_from_key_rejects_non_robot_keys(key):
    with pytest.raises(ValueError, match="key"):
        Keys("r").robot_id_from_key(key)
