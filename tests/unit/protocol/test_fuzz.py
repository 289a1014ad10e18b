"""Property tests of everything that parses outside input: the wire decoder (with and without
authentication tags), the scenario schema and the firmware parameter file.

Each input either parses or is rejected with a one-line reason; nothing else may happen (no other
exception, no crash). The default profile runs a few hundred inputs per property; the slow set,
``HYPOTHESIS_PROFILE=slow python -m pytest tests/unit/protocol/test_fuzz.py --hypothesis-show-statistics``, runs
25 000 per property (6 properties: 150 000 inputs).
"""
from __future__ import annotations

import copy
import json
import math
import os
import tomllib

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.node import AgentParams
from deploy.params import PAPER_SCENARIO, agent_params, load_scenario_file
from protocol.auth import MAGIC, KeyRing, split
from protocol.codec import Decoder, encode
from protocol.messages import MESSAGE_TYPES, PeerObservation, Speed
from protocol.scenario import ScenarioError, parse_scenario

settings.register_profile("default", max_examples=300, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("slow", max_examples=25_000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

PAPER_DATA = tomllib.loads(PAPER_SCENARIO.read_text())
PARAMS_JSON = agent_params(load_scenario_file(PAPER_SCENARIO), 1, "fuzz", "lockstep").to_json()

scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                    st.text(max_size=20), st.binary(max_size=40))
values = st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=6),
                                                      st.dictionaries(st.text(max_size=12), kids, max_size=6)),
                      max_leaves=30)


def _one_line(reason: str) -> None:
    assert reason and "\n" not in reason, repr(reason)


def _valid_bodies():
    peer = PeerObservation(1, 4, 80_000, True, False, (0.1, -1.2, -0.5, -1.4, 0.4, -1.1), (1e-5,) * 3, 4e-5,
                           1e-5, 0.4, 0.01, 1.0, 3, (0.5, -2.0), True)
    return [("peer_observation", 2, peer.to_body()), ("speed", 1, Speed(0, 10, 200_000, 1.25, 10).to_body())]


@given(st.binary(max_size=2000))
def test_decoder_takes_any_bytes(data):
    d = Decoder()
    out = d.decode(data)
    if out is None:
        _one_line(d.last_error)


@given(type_=st.sampled_from(sorted(MESSAGE_TYPES) + ["warp"]), v=st.integers(-3, 5), src=values, seq=values,
       body=st.dictionaries(st.text(max_size=24), values, max_size=12))
def test_decoder_takes_any_envelope(type_, v, src, seq, body):
    d = Decoder()
    data = msgpack.packb({"type": type_, "v": v, "src": src, "seq": seq, "body": body}, use_bin_type=True)
    if d.decode(data) is None:
        _one_line(d.last_error)


@given(which=st.integers(0, 1), field=st.integers(0, 20), value=values, drop=st.booleans())
def test_decoder_takes_valid_bodies_with_one_field_broken(which, field, value, drop):
    type_, v, body = _valid_bodies()[which]
    body = dict(body)
    key = sorted(body)[field % len(body)]
    if drop:
        del body[key]
    else:
        body[key] = value
    d = Decoder()
    if d.decode(msgpack.packb({"type": type_, "v": v, "src": "agent/1", "seq": 1, "body": body},
                              use_bin_type=True)) is None:
        _one_line(d.last_error)


@given(st.binary(max_size=300), st.integers(0, 200), st.integers(0, 255))
def test_authenticated_path_takes_any_bytes_and_any_tampering(data, pos, flip):
    ring = KeyRing("agent/1", b"k" * 32, {"agent/1": b"k" * 32, "world": b"w" * 32})
    tagged = ring.sign(encode(Speed(1, 2, 3, 1.0, 2), "agent/1", 7))
    for candidate in (data, MAGIC + bytes(32) + data,
                      tagged[:pos] + bytes([tagged[pos % len(tagged)] ^ flip]) + tagged[pos + 1:]):
        env = split(candidate)
        if env is None:
            continue
        d = Decoder()
        out = d.decode(env)
        if out is None:
            _one_line(d.last_error)
            continue
        why = ring.verify(candidate, out.src)
        assert why in (None, "bad_mac", "unknown_sender")
        if candidate != tagged:
            assert why is not None or env == split(tagged)


def _paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


PAPER_PATHS = list(_paths(PAPER_DATA))


@given(idx=st.integers(0, len(PAPER_PATHS) - 1), value=values, extra=st.text(min_size=1, max_size=10))
def test_scenario_schema_takes_any_one_field_changed(idx, value, extra):
    data = copy.deepcopy(PAPER_DATA)
    path = PAPER_PATHS[idx]
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    if isinstance(node, dict) and idx % 3 == 0:
        node[extra] = value              # an unknown key too
    try:
        parse_scenario(data)
    except ScenarioError as exc:
        _one_line(str(exc))


@given(st.one_of(values, st.text(max_size=200)), st.integers(0, 40), st.booleans())
def test_firmware_parameter_file_takes_any_json(value, field, as_text):
    if as_text:
        text = value if isinstance(value, str) else json.dumps(value, default=repr)
    else:
        d = json.loads(PARAMS_JSON)
        key = sorted(d)[field % len(d)]
        d[key] = value if not isinstance(value, float) or math.isfinite(value) else 0.5
        text = json.dumps(d, default=repr)
    try:
        AgentParams.from_json(text)
    except ValueError as exc:
        _one_line(str(exc))
