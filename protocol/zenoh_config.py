"""Zenoh session configuration shared by every process (world, agents, recorder, launcher).

The embedded default is safe on a shared machine and follows the measured pitfalls in
/work/shared/ZENOH-NOTES.md:

* ``mode = "peer"``, listening on ``tcp/127.0.0.1:0`` (loopback, an OS-chosen port);
* multicast scouting **off** (a test never discovers strangers);
* gossip scouting **on** (peers that connect to one hub still form a full mesh — each peer must
  also listen, which the default does);
* shared memory **off** (it caught 360-ray scans, bloated RSS and leaked ``/dev/shm``);
* explicit ``listen`` and ``connect`` endpoints; a client waits for its router forever
  (``connect/timeout_ms = -1``) instead of failing at once.

A JSON5 file (``--zenoh-config``) replaces the embedded default as the base; endpoints and mode
given on the command line then override the file's. Remember: close every session in the main
flow, and never fork after ``zenoh.open``.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import socket
from pathlib import Path
from typing import Sequence

import zenoh

__all__ = ["make_config", "validate_endpoint", "load_config_file", "config_mode", "free_tcp_port", "add_cli_arguments", "config_from_args", "MODES", "DEFAULT_LISTEN"]

MODES = ("peer", "client", "router")
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
"""Listen endpoints of a peer/router when none are given. Clients listen on nothing by default."""


def _insert(conf: zenoh.Config, key: str, value) -> None:
    conf.insert_json5(key, json.dumps(value))


IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
"""Link protocols whose address is ``host:port``."""
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
_HOST_PORT = re.compile(r"(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[A-Za-z0-9._-]+)):(?P<port>[0-9]{1,5})")


def validate_endpoint(name: str, endpoint: str) -> str:
    """``endpoint`` if it is ``PROTOCOL/ADDRESS`` (optional ``?metadata`` and ``#config`` kept) with a
    known protocol and, for the IP ones, ``host:port`` with port 0..65535; else ``ValueError`` naming
    ``name`` and the endpoint. Zenoh itself accepts anything at configuration time and fails only when
    the session opens (or, for an unknown host, never), so a typo would otherwise start processes that
    never meet."""
    bad = f"{name}: endpoint {endpoint!r} must look like 'tcp/127.0.0.1:7447'"
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(bad)
    proto, _, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto in IP_PROTOCOLS:
        m = _HOST_PORT.fullmatch(address)
        if m is None or int(m["port"]) > 65535:
            raise ValueError(bad)
    elif proto not in OTHER_PROTOCOLS or not address:
        raise ValueError(f"{bad} (protocol {proto!r} is not one of {', '.join(IP_PROTOCOLS + OTHER_PROTOCOLS)})")
    return endpoint


def _endpoints(name: str, eps: Sequence[str]) -> list[str]:
    if isinstance(eps, str):
        eps = (eps,)
    return [validate_endpoint(name, e) for e in eps]


def load_config_file(path) -> zenoh.Config:
    """``zenoh.Config.from_file`` with a one-line ``ValueError`` naming the file when it is missing or is
    not valid JSON5 (zenoh raises a multi-line ``ZError``)."""
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh.ZError: missing file, parse error, unknown field
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = first.split(" at /")[0]
        if "-->" in first or not first:
            first = "not a valid JSON5 zenoh configuration"
        raise ValueError(f"--zenoh-config {path}: {first}") from None


def config_mode(conf: zenoh.Config) -> str:
    """The session mode a config will open in (zenoh's default is peer)."""
    return json.loads(conf.get_json("mode") or "null") or "peer"


def make_config(
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config``.

    Without ``config_file``: the embedded default above with ``mode`` (``None`` = ``"peer"``) and
    the given endpoints (``listen=None`` = ``DEFAULT_LISTEN`` for peer/router, nothing for a
    client; ``connect=None`` = none).
    With ``config_file`` (JSON5, read by ``zenoh.Config.from_file``): the file is the base and only
    the arguments that are not ``None`` override it; pass ``None`` to keep the file's value.
    In client mode ``connect/timeout_ms`` is set to -1 (wait for the router) in both cases.
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh mode: {mode!r} is not one of {', '.join(map(repr, MODES))}")
    if config_file is not None:
        conf = load_config_file(config_file)
        if mode is not None:
            _insert(conf, "mode", mode)
        effective = config_mode(conf)
    else:
        conf = zenoh.Config()
        effective = mode or "peer"
        _insert(conf, "mode", effective)
        _insert(conf, "scouting/multicast/enabled", False)
        _insert(conf, "scouting/gossip/enabled", True)
        _insert(conf, "transport/shared_memory/enabled", False)
        if listen is None:
            listen = () if effective == "client" else DEFAULT_LISTEN
        if connect is None:
            connect = ()
    if listen is not None:
        _insert(conf, "listen/endpoints", _endpoints("--listen", listen))
    if connect is not None:
        _insert(conf, "connect/endpoints", _endpoints("--connect", connect))
    if effective == "client":
        _insert(conf, "connect/timeout_ms", -1)
    return conf


def _ephemeral_ports() -> tuple[int, int]:
    """The kernel's ephemeral port range (Linux's file, else its default)."""
    try:
        lo, hi = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago: drawn at random outside the kernel's ephemeral
    range and checked bindable. The kernel hands ports of that range to every ``bind(0)`` and outgoing
    connection (every Zenoh peer listening on ``tcp/127.0.0.1:0``), so one from it could be taken by
    another session before the world binds it; one outside it only by another such draw."""
    lo, hi = _ephemeral_ports()
    start, stop = (max(1024, lo - 12000), lo) if lo > 2048 else (hi + 1, 65536)
    draw = random.SystemRandom()
    for _ in range(64):
        port = draw.randrange(start, stop)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:   # (a range all taken: any free port)
        s.bind((host, 0))
        return int(s.getsockname()[1])


def add_cli_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--zenoh-mode --listen --connect --zenoh-config`` to ``parser`` (returns it).
    ``--listen``/``--connect`` may be repeated; omitted options keep the file's or the embedded
    default's value."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-mode", choices=MODES, default=None,
                   help="session mode (default: peer, or the config file's)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="listen endpoint, repeatable (default: tcp/127.0.0.1:0 for a peer)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, repeatable, e.g. tcp/127.0.0.1:7447 (default: none)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="JSON5 zenoh config used as the base instead of the embedded loopback default")
    return parser


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The ``zenoh.Config`` for arguments parsed by a parser set up with ``add_cli_arguments``."""
    return make_config(
        mode=args.zenoh_mode,
        listen=args.listen,
        connect=args.connect,
        config_file=args.zenoh_config,
    )
