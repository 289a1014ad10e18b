"""Messages and codec: exact round trips, validation naming the field, a decoder that never raises."""

import dataclasses
import math

import msgpack
import numpy as np
import pytest

from protocol.codec import COUNTER_NAMES, Decoder, encode
from protocol.messages import (
    MESSAGE_TYPES,
    Clock,
    FaultRequest,
    Message,
    ForceCommand,
    GroundTruth,
    PeerObservation,
    RunControl,
    Scan,
    Speed,
    Telemetry,
)


def make_scan(m=360, tick=3):
    rng = np.random.default_rng(1)
    r = rng.uniform(0.1, 30.0, m)
    r[::5] = np.inf
    lab = np.where(np.isinf(r), -1, -2)
    lab[7] = 2
    return Scan(robot_id=1, tick=tick, t_us=60_000, angle_min_rad=-math.pi, angle_increment_rad=2 * math.pi / m,
                max_range_m=30.0, ranges_m=r, labels=lab)


def samples():
    return [
        make_scan(),
        Speed(robot_id=0, tick=10, t_us=200_000, speed_m_s=1.25, scan_tick=10),
        Speed(robot_id=0, tick=0, t_us=0, speed_m_s=0.0, scan_tick=-1),
        ForceCommand(robot_id=2, tick=11, t_us=220_000, force_body_n=(0.5, -1.5), mode="follow"),
        PeerObservation(robot_id=1, tick=4, t_us=80_000, valid=True, occluded=False,
                        positions_tangent_m=(0.1, -1.2, -0.5, -1.4, float("nan"), float("nan")),
                        var_centre_m2=(1e-5, 1e-10, 2e-5), var_normal_rad2=4e-5, var_distance_m2=1e-5,
                        curvature_tangent_1_m=0.4, var_curvature_1_m2=0.01, speed_m_s=1.0, force_tick=3,
                        force_tangent_n=(0.5, -2.0), force_valid=True),
        Telemetry(robot_id=0, tick=5, t_us=100_000, mode="follow",
                  estimates={"d_c_m": 3.6, "s": [1.0, 1.0, 1.047]},
                  loops={"control": {"runs": 5, "overruns": 0}}, counters={"peer_lost": 2}),
        Clock(tick=7, t_us=140_000, mode="lockstep"),
        GroundTruth(tick=7, t_us=140_000, positions_lab_m=np.array([[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.1]]),
                    velocities_lab_m_s=np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 1e-17]])),
        RunControl(command="start", t_us=123),
        FaultRequest(action="pause", robot_id=1, tick=9, t_us=180_000, duration_s=0.5),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: m.TYPE)
def test_every_message_round_trips_exactly(msg):
    d = Decoder()
    out = d.decode(encode(msg, "src/x", 42))
    assert out is not None, d.last_error
    assert (out.type, out.version, out.src, out.seq) == (msg.TYPE, msg.VERSION, "src/x", 42)
    assert out.msg == msg
    assert type(out.msg) is type(msg)
    assert d.counters["decoded"] == 1


def test_every_message_class_is_registered_with_its_version():
    assert set(MESSAGE_TYPES) == {"scan", "speed", "force_command", "peer_observation", "telemetry", "clock",
                                  "ground_truth", "run_control", "fault_request"}
    assert {t: c.VERSION for t, c in MESSAGE_TYPES.items() if c.VERSION != 1} == {"peer_observation": 3, "scan": 3}


def test_scan_arrays_are_float32_int8_read_only_and_inf_survives():
    s = make_scan()
    out = Decoder().decode(encode(s, "world", 1)).msg
    assert out.ranges_m.dtype == np.dtype("<f4") and out.labels.dtype == np.int8
    assert np.array_equal(out.ranges_m, s.ranges_m) and np.isinf(out.ranges_m[0])
    assert out.labels[7] == 2 and out.labels[0] == -1
    with pytest.raises(ValueError):
        out.ranges_m[0] = 1.0
    assert np.allclose(out.bearings_rad()[:2], [-math.pi, -math.pi + 2 * math.pi / 360])


def test_scan_wire_format_is_little_endian_float32_bytes():
    s = make_scan(m=8)
    env = msgpack.unpackb(encode(s, "world", 0))
    assert env["body"]["ranges_m"] == np.asarray(s.ranges_m, dtype="<f4").tobytes()
    assert len(env["body"]["labels"]) == 8


def test_peer_observation_nan_positions_of_unseen_robots_round_trip():
    p = samples()[4]
    out = Decoder().decode(encode(p, "agent/1", 0)).msg
    assert math.isnan(out.positions_tangent_m[4]) and out.positions_tangent_m[:4] == p.positions_tangent_m[:4]


def test_peer_observation_relays_envelopes_byte_for_byte_and_a_version_2_message_still_decodes():
    p = samples()[4]
    inner = encode(dataclasses.replace(p, robot_id=2), "agent/2", 7)
    outer = dataclasses.replace(p, relayed=(inner,))
    out = Decoder().decode(encode(outer, "agent/1", 0))
    assert out.version == 3 and out.msg.relayed == (inner,)
    assert Decoder().decode(out.msg.relayed[0]).msg.robot_id == 2
    env = msgpack.unpackb(encode(p, "agent/1", 1))
    env["v"] = 2
    del env["body"]["relayed"]
    old = Decoder().decode(msgpack.packb(env, use_bin_type=True))
    assert old is not None and old.version == 2 and old.msg.relayed == ()
    d = Decoder()
    env["body"]["relayed"] = ["not bytes"]
    assert d.decode(msgpack.packb(env, use_bin_type=True)) is None and "relayed" in d.last_error
    env["body"]["relayed"] = [b"x"] * (PeerObservation.MAX_RELAYED + 1)
    assert d.decode(msgpack.packb(env, use_bin_type=True)) is None and "at most" in d.last_error


def test_numpy_scalars_are_normalised_so_messages_pack():
    sp = Speed(robot_id=np.int64(1), tick=np.int32(2), t_us=np.int64(3), speed_m_s=np.float32(0.5), scan_tick=np.int64(2))
    assert type(sp.tick) is int and type(sp.speed_m_s) is float
    assert Decoder().decode(encode(sp, "w", 0)).msg == sp


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: Speed(robot_id=-1, tick=0, t_us=0, speed_m_s=0.0, scan_tick=0), "robot_id"),
        (lambda: Speed(robot_id=True, tick=0, t_us=0, speed_m_s=0.0, scan_tick=0), "robot_id"),
        (lambda: Speed(robot_id=0, tick=0, t_us=0, speed_m_s="fast", scan_tick=0), "speed_m_s"),
        (lambda: Speed(robot_id=0, tick=0, t_us=0, speed_m_s=1.0, scan_tick=-2), "scan_tick"),
        (lambda: Scan(0, 0, 0, 0.0, 0.1, 30.0, np.zeros((2, 3)), np.zeros((2, 3), int)), "ranges_m"),
        (lambda: Scan(0, 0, 0, 0.0, 0.1, 30.0, np.zeros(4), np.zeros(5, int)), "labels"),
        (lambda: Scan(0, 0, 0, 0.0, 0.1, 30.0, np.zeros(4), np.zeros(4)), "labels"),
        (lambda: Scan(0, 0, 0, 0.0, 0.1, 30.0, np.zeros(4), np.array([0, 1, 200, -1])), "labels"),
        (lambda: ForceCommand(0, 0, 0, (1.0, 2.0, 3.0), "follow"), "force_body_n"),
        (lambda: ForceCommand(0, 0, 0, (1.0, 2.0), 3), "mode"),
        (lambda: PeerObservation(0, 0, 0, 1, False, (), (), 0.0, 0.0, 0.0, 0.0, 1.0, 0, (0.0, 0.0), False), "valid"),
        (lambda: PeerObservation(0, 0, 0, True, False, (0.0,), (), 0.0, 0.0, 0.0, 0.0, 1.0, 0, (0.0, 0.0), False),
         "positions_tangent_m"),
        (lambda: PeerObservation(0, 0, 0, True, False, "ab", (), 0.0, 0.0, 0.0, 0.0, 1.0, 0, (0.0, 0.0), False),
         "positions_tangent_m"),
        (lambda: PeerObservation(0, 0, 0, True, False, (), (), 0.0, 0.0, 0.0, 0.0, 1.0, 0, (0.0,), False),
         "force_tangent_n"),
        (lambda: Telemetry(0, 0, 0, "m", {"x": "y"}, {}, {}), "estimates"),
        (lambda: Telemetry(0, 0, 0, "m", {}, {"control": 3}, {}), "loops"),
        (lambda: Telemetry(0, 0, 0, "m", {}, {}, {"n": 1.5}), "counters"),
        (lambda: Clock(0, 0, "fast"), "mode"),
        (lambda: GroundTruth(0, 0, np.zeros((3, 3)), np.zeros((3, 2))), "positions_lab_m"),
        (lambda: GroundTruth(0, 0, np.zeros((3, 2)), np.zeros((2, 2))), "velocities_lab_m_s"),
        (lambda: RunControl("pause", 0), "command"),
    ],
)
def test_invalid_field_raises_value_error_naming_it(build, field):
    with pytest.raises(ValueError, match=field):
        build()


@pytest.mark.parametrize("msg", samples(), ids=lambda m: m.TYPE)
def test_every_declared_field_is_checked(msg):
    """Each field of each message, set to a value of no type it takes, is refused by name: every field is
    checked from its declaration (or by its class, if it says so), none is forgotten."""
    for f in dataclasses.fields(msg):
        with pytest.raises(ValueError, match=rf"{type(msg).__name__}\.{f.name}"):
            dataclasses.replace(msg, **{f.name: object()})


def test_a_message_field_without_a_check_is_refused_at_its_first_use():
    @dataclasses.dataclass(frozen=True, slots=True)
    class Odd(Message):
        TYPE = "odd"
        tick: int
        shape: complex

    with pytest.raises(TypeError, match="Odd.shape"):
        Odd(1, 1j)


def envelope(**over):
    env = {"type": "speed", "v": 1, "src": "world", "seq": 1,
           "body": {"robot_id": 0, "tick": 1, "t_us": 20_000, "speed_m_s": 1.0, "scan_tick": 1}}
    env.update(over)
    return msgpack.packb(env, use_bin_type=True)


@pytest.mark.parametrize(
    "data, counter, words",
    [
        (b"\xc1\xc1garbage", "malformed", "msgpack"),
        (b"", "malformed", "msgpack"),
        (msgpack.packb([1, 2, 3]), "malformed", "not a map"),
        (msgpack.packb({(1, 2): 0, "type": "speed"}), "malformed", "msgpack"),  # unhashable map key
        (msgpack.packb({"v": 1, "src": "w", "seq": 1, "body": {}}), "malformed", "type"),
        (envelope(v="1"), "malformed", "envelope.v"),
        (envelope(src=None), "malformed", "envelope.src"),
        (envelope(seq=1.5), "malformed", "envelope.seq"),
        (envelope(body=[1]), "malformed", "envelope.body"),
        (envelope(type="warp_drive"), "unknown_type", "warp_drive"),
        (envelope(v=2), "newer_version", "version 2"),
        (envelope(body={"robot_id": 0, "tick": 1, "t_us": 0, "speed_m_s": 1.0}), "malformed", "scan_tick"),
        (envelope(body={"robot_id": 0, "tick": 1, "t_us": 0, "speed_m_s": "x", "scan_tick": 0}), "malformed", "speed_m_s"),
        (msgpack.packb({"type": "scan", "v": 1, "src": "w", "seq": 0,
                        "body": {**msgpack.unpackb(encode(make_scan(8), "w", 0))["body"], "ranges_m": b"\x00" * 5}}),
         "malformed", "ranges_m"),
        (msgpack.packb({"type": "scan", "v": 1, "src": "w", "seq": 0,
                        "body": {**msgpack.unpackb(encode(make_scan(8), "w", 0))["body"], "labels": b"\x00" * 3}}),
         "malformed", "labels"),
        (msgpack.packb({"type": "peer_observation", "v": 1, "src": "a", "seq": 0,
                        "body": msgpack.unpackb(encode(samples()[4], "a", 0))["body"]}),
         "malformed", "version 1"),
        (msgpack.packb({"type": "peer_observation", "v": 2, "src": "a", "seq": 0,
                        "body": {**msgpack.unpackb(encode(samples()[4], "a", 0))["body"], "var_centre_m2": [1.0]}}),
         "malformed", "positions_tangent_m"),
    ],
)
def test_decoder_rejects_bad_input_without_raising(data, counter, words):
    d = Decoder()
    assert d.decode(data) is None
    assert d.counters[counter] == 1
    assert sum(d.counters.values()) == 1
    assert words in d.last_error and "\n" not in d.last_error


def test_decoder_survives_random_bytes_and_truncations():
    d = Decoder()
    rng = np.random.default_rng(0)
    good = encode(make_scan(), "world", 9)
    for i in range(300):
        d.decode(rng.bytes(int(rng.integers(0, 200))))
        d.decode(good[: int(rng.integers(0, len(good)))])
    d.decode(None)
    d.decode(12345)
    assert d.counters["decoded"] <= 1  # a truncation could, in principle, still be complete
    assert set(d.counters) == set(COUNTER_NAMES)


def test_unknown_body_fields_are_ignored_for_forward_compatibility():
    d = Decoder()
    env = msgpack.unpackb(envelope())
    env["body"]["acceleration_m_s2"] = 3.0
    env["extra_envelope_field"] = "x"
    out = d.decode(msgpack.packb(env))
    assert out is not None and out.msg.speed_m_s == 1.0


def test_older_version_is_accepted_when_fields_are_present():
    d = Decoder()
    out = d.decode(envelope(v=0))
    assert out is not None and out.version == 0


def test_expect_rejects_other_types_and_counts_them():
    d = Decoder(expect=Scan)
    assert d.decode(envelope()) is None
    assert d.counters["unexpected_type"] == 1 and "expected 'scan'" in d.last_error
    assert d.decode(encode(make_scan(), "world", 0)).msg.tick == 3


def test_decode_accepts_zenoh_zbytes_payload():
    zenoh = pytest.importorskip("zenoh")
    out = Decoder().decode(zenoh.ZBytes(encode(samples()[1], "world", 1)))
    assert out is not None and out.msg.robot_id == 0


def test_encode_rejects_non_messages_and_bad_envelope_fields():
    with pytest.raises(TypeError):
        encode({"type": "speed"}, "w", 0)
    with pytest.raises(ValueError, match="seq"):
        encode(samples()[1], "w", "1")
    with pytest.raises(ValueError, match="src"):
        encode(samples()[1], 3, 1)


def test_a_scan_carries_its_ticks_speed_and_a_version_1_scan_still_decodes():
    base = make_scan(tick=12)
    with_speed = Scan(base.robot_id, 12, base.t_us, base.angle_min_rad, base.angle_increment_rad, base.max_range_m,
                      base.ranges_m, base.labels, speed_m_s=0.75, applied_cmd_tick=11)
    out = Decoder().decode(encode(with_speed, "world", 1))
    assert out is not None and out.version == 3 and out.msg == with_speed
    sp = out.msg.speed()
    assert (sp.tick, sp.scan_tick, sp.speed_m_s, sp.applied_cmd_tick) == (12, 12, 0.75, 11)
    dropped = Scan(0, 3, 0, 0.0, 0.1, 30.0, base.ranges_m, base.labels, speed_m_s=float("nan"))   # no reading
    assert math.isnan(Decoder().decode(encode(dropped, "world", 2)).msg.speed().speed_m_s)
    # a version-1 sender's scan: no speed inside (the tick's Speed comes on its own key)
    body = base.to_body()
    del body["speed_m_s"], body["applied_cmd_tick"]
    import msgpack
    old = msgpack.packb({"type": "scan", "v": 1, "src": "world", "seq": 2, "body": body}, use_bin_type=True)
    out = Decoder().decode(old)
    assert out is not None and out.msg.speed() is None and out.msg == base
    # a version-2 recording (labels always inside) decodes as it did; a version-3 scan without labels has none
    v2 = msgpack.packb({"type": "scan", "v": 2, "src": "world", "seq": 3, "body": with_speed.to_body()},
                       use_bin_type=True)
    assert Decoder().decode(v2).msg == with_speed
    bare = Scan(base.robot_id, 12, base.t_us, base.angle_min_rad, base.angle_increment_rad, base.max_range_m,
                base.ranges_m, None, speed_m_s=0.75, applied_cmd_tick=11)
    out = Decoder().decode(encode(bare, "world", 4))
    assert out.version == 3 and out.msg.labels is None and out.msg == bare
    with pytest.raises(ValueError, match="speed_m_s"):
        Scan(0, 0, 0, 0.0, 0.1, 30.0, base.ranges_m, base.labels, speed_m_s="fast")
