"""A user-space TCP forwarder that delays every byte by a fixed time: link delay between hosts where the
kernel has no netem (ZENOH-NOTES, "Faults").

    python -m deploy.run.delay_proxy --listen 127.0.0.1:7501 --to 10.77.0.1:7447 --delay-ms 5

Each accepted connection is forwarded to ``--to``; in each direction every chunk read at time t is
written at t + delay, in order (a FIFO per direction), so the stream stays intact and a message of any
size arrives ``delay`` later plus the time to read it. It adds no loss: a TCP stream cannot lose bytes
without breaking the Zenoh session on top (packet loss is the kernel's job; here only ``tbf``
queue-overflow drops are available). In ``shoreline hosts`` a router dials the other routers through
one of these in its own namespace, so every router-to-router hop carries the delay once each way.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from deploy.run.lifecycle import die_with_parent

log = logging.getLogger("shoreline.delay_proxy")

CHUNK_BYTES = 65536


def parse_host_port(name: str, text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{name}: {text!r} must look like 127.0.0.1:7501")
    return host, int(port)


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> int:
    """Forward ``reader`` to ``writer``, each chunk released ``delay_s`` after it was read; returns bytes."""
    loop = asyncio.get_running_loop()
    fifo: asyncio.Queue = asyncio.Queue()
    total = 0

    async def release() -> None:
        while True:
            due, data = await fifo.get()
            wait_s = due - loop.time()
            if wait_s > 0:
                await asyncio.sleep(wait_s)
            if not data:
                break
            writer.write(data)
            await writer.drain()

    sender = asyncio.create_task(release())
    try:
        while True:
            data = await reader.read(CHUNK_BYTES)
            fifo.put_nowait((loop.time() + delay_s, data))
            total += len(data)
            if not data:
                break
        await sender
    except (ConnectionError, asyncio.IncompleteReadError):
        sender.cancel()
    finally:
        writer.close()
    return total


async def serve(listen: tuple[str, int], to: tuple[str, int], delay_s: float, stop: asyncio.Event) -> None:
    async def on_client(c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        try:
            u_reader, u_writer = await asyncio.open_connection(*to)
        except OSError as exc:
            log.info("upstream %s:%d: %s", *to, exc)
            c_writer.close()
            return
        log.info("connection from %s forwarded to %s:%d", c_writer.get_extra_info("peername"), *to)
        try:
            await asyncio.gather(_pump(c_reader, u_writer, delay_s), _pump(u_reader, c_writer, delay_s),
                                 return_exceptions=True)
        except asyncio.CancelledError:   # shutdown: end quietly (a cancelled handler task is logged as an error)
            c_writer.close()
            u_writer.close()

    server = await asyncio.start_server(on_client, *listen)
    log.info("delay proxy %s:%d -> %s:%d, %.1f ms each way", *listen, *to, delay_s * 1e3)
    async with server:
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="delay_proxy", description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, metavar="HOST:PORT")
    p.add_argument("--to", required=True, metavar="HOST:PORT")
    p.add_argument("--delay-ms", type=float, required=True)
    args = p.parse_args(argv)
    die_with_parent()                  # a proxy of `shoreline hosts` ends with it
    try:
        listen, to = parse_host_port("--listen", args.listen), parse_host_port("--to", args.to)
        if not args.delay_ms >= 0:
            raise ValueError(f"--delay-ms: must be >= 0, got {args.delay_ms}")
    except ValueError as exc:
        print(f"delay_proxy: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, stream=sys.stdout, format="%(asctime)s proxy %(levelname)s %(message)s")

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            loop.add_signal_handler(sig, stop.set)
        await serve(listen, to, args.delay_ms / 1e3, stop)

    asyncio.run(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
