"""shoreline's wire contract, shared by world, agents and deploy (imports neither agent nor world).

* :mod:`protocol.messages` — one frozen, versioned dataclass per message;
* :mod:`protocol.codec` — msgpack envelope ``{type, v, src, seq, body}``; a decoder that never raises;
* :mod:`protocol.keys` — every Zenoh key expression, run id first;
* :mod:`protocol.zenoh_config` — loopback-safe session configuration and CLI options;
* :mod:`protocol.link` — seeded per-link delay/jitter/loss model for agent-to-agent messages;
* :mod:`protocol.scenario` — the TOML scenario, validated into frozen dataclasses.

Only :mod:`protocol.zenoh_config` (and :mod:`protocol.bus`, the session wrapper) import zenoh;
messages, codec, keys, link and scenario need just numpy and msgpack.
"""
