"""``shoreline router``: a Zenoh router in a Python process (no zenohd binary needed).

One router per host (ZENOH-NOTES, "Multi-host"): the host's processes are clients of it on 127.0.0.1,
and it connects to the other hosts' routers at their routable addresses. It runs until SIGINT/SIGTERM
and closes its session in the main flow (a session left open hangs the interpreter at exit). It logs
each change of the set of routers it is linked to, which is the first thing to look at when the hosts
of a run do not meet.
"""
from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path

import zenoh

from protocol.signals import on_stop_signals

log = logging.getLogger("shoreline.router")

LINK_POLL_S = 0.2


def write_status(path: Path, zid: str, routers: set[str]) -> None:
    """``{"zid": ..., "routers": [...]}`` to ``path``, replaced atomically (a reader never sees half)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"zid": zid, "routers": sorted(routers)}))
    os.replace(tmp, path)


def run_router(config: zenoh.Config, status_file: Path | None = None) -> int:
    """Open ``config`` (its mode is forced to router) and route until a signal; returns 0. With
    ``status_file``, the set of routers it is linked to is written there on every change, so that
    whoever starts the hosts can wait for the full mesh before starting the clients (a route that
    changes under a lockstep run can lose a command)."""
    config.insert_json5("mode", json.dumps("router"))
    stop = threading.Event()
    on_stop_signals(lambda _sig: stop.set())          # (no lock in the handler: protocol.signals)
    session = zenoh.open(config)
    try:
        zid = str(session.info.zid())
        log.info("router %s up: listen %s, connect %s", zid, config.get_json("listen/endpoints"),
                 config.get_json("connect/endpoints"))
        linked: set[str] | None = None
        while True:
            now = {str(z) for z in session.info.routers_zid()}
            if now != linked:
                log.info("linked routers: %d %s", len(now), sorted(now))
                linked = now
                if status_file is not None:
                    write_status(Path(status_file), zid, now)
            if stop.wait(LINK_POLL_S):
                break
        return 0
    finally:
        session.close()
