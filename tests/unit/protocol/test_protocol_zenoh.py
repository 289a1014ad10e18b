"""Zenoh configuration: loopback-safe defaults, file base with CLI overrides, a real exchange."""

import argparse
import json
import threading
import time

import pytest
import zenoh

from protocol.keys import Keys
from protocol.zenoh_config import add_cli_arguments, config_from_args, free_tcp_port, make_config


def get(conf, key):
    return json.loads(conf.get_json(key))


def test_embedded_default_is_loopback_peer_without_multicast_or_shm():
    c = make_config()
    assert get(c, "mode") == "peer"
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(c, "connect/endpoints") == []
    assert get(c, "scouting/multicast/enabled") is False
    assert get(c, "scouting/gossip/enabled") is True
    assert get(c, "transport/shared_memory/enabled") is False


def test_client_mode_waits_for_its_router_and_listens_nowhere_by_default():
    c = make_config(mode="client", connect=["tcp/127.0.0.1:7447"])
    assert get(c, "mode") == "client"
    assert get(c, "connect/timeout_ms") == -1
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(c, "listen/endpoints") == []


def test_invalid_mode_and_endpoint_raise_naming_them():
    with pytest.raises(ValueError, match="mode"):
        make_config(mode="hub")
    with pytest.raises(ValueError, match="connect"):
        make_config(connect=["127.0.0.1:7447"])


def test_config_file_is_the_base_and_cli_endpoints_override_it(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{
      // a comment: this is JSON5
      mode: "peer",
      listen: { endpoints: ["tcp/127.0.0.1:17447"] },
      connect: { endpoints: ["tcp/127.0.0.1:17448"] },
      scouting: { multicast: { enabled: false } },
    }""")
    kept = make_config(config_file=str(f))
    assert get(kept, "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert get(kept, "connect/endpoints") == ["tcp/127.0.0.1:17448"]
    over = make_config(connect=["tcp/127.0.0.1:9"], config_file=str(f))
    assert get(over, "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert get(over, "connect/endpoints") == ["tcp/127.0.0.1:9"]
    client = make_config(mode="client", config_file=str(f))
    assert get(client, "mode") == "client" and get(client, "connect/timeout_ms") == -1


def test_cli_arguments_map_onto_make_config():
    p = add_cli_arguments(argparse.ArgumentParser())
    args = p.parse_args(["--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"])
    c = config_from_args(args)
    assert get(c, "mode") == "client"
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    d = config_from_args(p.parse_args([]))
    assert get(d, "mode") == "peer" and get(d, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    with pytest.raises(SystemExit):
        p.parse_args(["--zenoh-mode", "hub"])


def test_free_tcp_port_is_bindable_and_outside_the_ephemeral_range():
    """Outside the kernel's ephemeral range, which every bind(0) and outgoing connection draws from (a
    port from it was once taken by another run's session before the world could bind it)."""
    import socket
    from protocol.zenoh_config import _ephemeral_ports
    lo, hi = _ephemeral_ports()
    ports = {free_tcp_port() for _ in range(20)}
    assert all(1024 <= p < 65536 and not lo <= p <= hi for p in ports) and len(ports) > 1, ports
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", ports.pop()))


def exchange(listener_conf, talker_conf, key, deadline_s=10.0):
    """Open two sessions, publish on key from the talker until the listener has it or the deadline."""
    a = zenoh.open(listener_conf)
    try:
        b = zenoh.open(talker_conf)
        try:
            got: list = []
            arrived = threading.Event()

            def on_sample(sample):
                got.append((sample.payload.to_bytes(), str(sample.key_expr)))
                arrived.set()

            sub = a.declare_subscriber(key, on_sample)
            pub = b.declare_publisher(key)
            end = time.monotonic() + deadline_s
            try:
                while time.monotonic() < end:
                    pub.put(b"ping")  # re-sent: the first puts may precede the route
                    if arrived.wait(0.05):  # wait on the condition (first sample), bounded per attempt
                        return got[0]
                return None, None
            finally:
                sub.undeclare()
        finally:
            b.close()
    finally:
        a.close()


def test_two_peers_on_a_loopback_port_exchange_a_message():
    port = free_tcp_port()
    key = Keys(f"test-zc-{port}").clock
    payload, got_key = exchange(make_config(listen=[f"tcp/127.0.0.1:{port}"]),
                                make_config(connect=[f"tcp/127.0.0.1:{port}"]), key)
    assert payload == b"ping" and got_key == key


def test_client_of_a_peer_exchanges_a_message():
    port = free_tcp_port()
    key = Keys(f"test-zc-client-{port}").control
    payload, _ = exchange(make_config(mode="peer", listen=[f"tcp/127.0.0.1:{port}"]),
                          make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]), key)
    assert payload == b"ping"
