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
import signal
import threading

import zenoh

log = logging.getLogger("shoreline.router")

LINK_POLL_S = 0.5


def run_router(config: zenoh.Config) -> int:
    """Open ``config`` (its mode is forced to router) and route until a signal; returns 0."""
    config.insert_json5("mode", json.dumps("router"))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(config)
    try:
        log.info("router %s up: listen %s, connect %s", session.info.zid(), config.get_json("listen/endpoints"),
                 config.get_json("connect/endpoints"))
        linked: set[str] = set()
        while not stop.wait(LINK_POLL_S):
            now = {str(z) for z in session.info.routers_zid()}
            if now != linked:
                log.info("linked routers: %d %s", len(now), sorted(now))
                linked = now
        return 0
    finally:
        session.close()
