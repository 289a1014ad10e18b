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
# One BLAS thread per process, set before numpy is first imported. The firmware's matrices are small
# (at most 4N + 1 = 81 rows at N = 20): OpenBLAS's thread pool gains nothing there and, with N agent
# processes on 2 cores, its spinning threads made an 81 x 81 product 22x slower (19.5 ms instead of
# 0.9 ms, measured under load). Single-threaded BLAS also keeps a run's arithmetic the same whatever
# the host's core count. A caller's own setting wins.
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
