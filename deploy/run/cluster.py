"""``shoreline study --dask ADDRESS``: a study's grid points as tasks on a Dask distributed cluster.

A cluster is a ``dask scheduler`` and any number of ``dask worker`` processes on any hosts (the
``distributed`` package, the ``[cluster]`` extra). Every host runs the same shoreline install; nothing
else is shared: no file system, no path. A task carries its grid point whole (the validated
``Scenario`` object, its overrides, the clock and the engine) and runs it in a temporary directory on
the worker; it returns the run directory's files as bytes and the point's row. The client (the host
that ran ``shoreline study``) writes them into the study directory as a local run would have, with
``outcome.json`` last, so a study is resumable whatever ran where.

Two checks keep a study honest across hosts:
- **the same code:** the client sends a fingerprint of its shoreline sources and of the installed
  versions of shoreline's dependencies (``code_fingerprint``); a worker whose own differs refuses the
  task, named, rather than mixing results of other code into the table;
- **one run per worker process at a time** (in-process engine): the engine is bound to the GIL and its
  ``engine.log`` handler is process-wide, so a worker started with more than one thread runs its tasks
  one after another (start workers with ``--nthreads 1`` and one per core).
"""
from __future__ import annotations

import gc
import asyncio
import hashlib
import importlib.metadata
import logging
import re
import socket
import sys
import tempfile
import threading
import uuid
from functools import lru_cache
from pathlib import Path

from deploy.run.point import run_point

PACKAGES = ("agent", "world", "protocol", "deploy")
"""The source trees whose ``.py`` files make the fingerprint (those of ``[tool.setuptools] packages``)."""

CONNECT_TIMEOUT_S = 10.0
"""Default wait for the scheduler to answer (``--dask-timeout-s``)."""

POLL_S = 0.2
"""How often the client looks for finished tasks while they run (a stop request ends the wait at once)."""

QUIET_LOGGERS = ("distributed.client", "distributed.utils", "distributed.comm", "distributed.core")
"""The client's loggers whose tracebacks (a lost scheduler's reconnect attempts) would bury the study's
own one-line account of the points that failed."""

EXTRA_HINT = "pip install 'shoreline[cluster]'"


class ClusterError(Exception):
    """The cluster cannot be used or a task failed there: one line for the user, no traceback."""


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 (first 16 hex digits) of this install's shoreline sources and dependency versions.

    The sources: every ``.py`` file under the packages in ``PACKAGES``, by path relative to the
    project and content. The versions: of each requirement of the ``shoreline`` distribution without an
    extra (numpy, pymunk, numba, ...: a different pymunk is a different integrator)."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    try:
        requires = importlib.metadata.requires("shoreline") or []
    except importlib.metadata.PackageNotFoundError:   # run from a source tree that was never installed
        requires = []
    for req in sorted(r for r in requires if "extra" not in r):
        name = re.match(r"[A-Za-z0-9._-]+", req).group(0)
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            version = "missing"
        h.update(f"{name}=={version}\0".encode())
    return h.hexdigest()[:16]


_ONE_RUN = threading.Lock()


def run_point_task(sc, name: str, overrides: list[str], clock: str | None, engine: str, fingerprint: str) -> dict:
    """A grid point on a worker: ``{"row": the study row, "files": {relative path: bytes}}`` of its
    run directory (``outcome.json`` among them). Raises ``ClusterError`` when this worker's code is not
    the client's (``fingerprint``)."""
    mine = code_fingerprint()
    if mine != fingerprint:
        raise ClusterError(f"worker {socket.gethostname()}: shoreline code or dependencies differ from the "
                           f"client's (fingerprint {mine}, client {fingerprint}); install the same commit on every host")
    with tempfile.TemporaryDirectory(prefix="shoreline-task-") as tmp:
        run_dir = Path(tmp) / name
        if engine == "inprocess":
            with _ONE_RUN:
                row = run_point(sc, run_dir, overrides, clock, engine)
        else:
            row = run_point(sc, run_dir, overrides, clock, engine)
        files = {p.relative_to(run_dir).as_posix(): p.read_bytes()
                 for p in sorted(run_dir.rglob("*")) if p.is_file()}
    return {"row": row, "files": files}


def write_run_dir(run_dir: Path, files: dict[str, bytes], last: str) -> None:
    """A task's files into ``run_dir``; ``last`` (the finished point's mark) written after all others."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for rel in sorted(files, key=lambda r: r == last):
        path = run_dir / rel
        if run_dir.resolve() not in path.resolve().parents:
            raise ClusterError(f"{run_dir.name}: a task returned a file outside its run directory: {rel!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files[rel])


def _check_scheduler(address: str, timeout_s: float) -> None:
    """One clear ``ClusterError`` unless a Dask scheduler answers at ``address`` within ``timeout_s``:
    a malformed address, an unknown host, a closed port, or something else there (a worker, a web
    server: distributed's own client would wait on its handshake for ever)."""
    # distributed is the optional [cluster] extra: imported where a cluster is used
    from distributed.comm import connect as comm_connect, parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import backends
    try:
        scheme, loc = parse_address(address)
        if scheme not in backends or scheme == "inproc":
            raise ValueError(f"unknown scheme {scheme!r}: one of {', '.join(s for s in backends if s != 'inproc')}")
        host, port = parse_host_port(loc)
    except (ValueError, TypeError) as exc:
        raise ClusterError(f"--dask {address}: not a scheduler address ({exc}); e.g. tcp://HOST:8786") from None
    if scheme == "tcp":                              # a closed port or an unknown host in plain words
        try:
            socket.create_connection((host, port), timeout=timeout_s).close()
        except socket.gaierror:
            raise ClusterError(f"--dask {address}: unknown host {host!r}") from None
        except ConnectionRefusedError:
            raise ClusterError(f"--dask {address}: nothing listens there (is `dask scheduler` running?)") from None
        except OSError as exc:
            raise ClusterError(f"--dask {address}: no answer within {timeout_s:g} s ({exc.strerror or exc})") from None

    # distributed is the optional [cluster] extra: imported where a cluster is used
    from distributed.security import Security
    connection_args = Security().get_connection_args("client")   # dask's config, as the client's own

    async def identity() -> dict:
        comm = await comm_connect(address, timeout=timeout_s, **connection_args)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    try:
        reply = asyncio.run(asyncio.wait_for(identity(), timeout_s))
    except (OSError, asyncio.TimeoutError, ValueError, TypeError) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ClusterError(f"--dask {address}: no Dask scheduler answered within {timeout_s:g} s ({why})") from None
    kind = reply.get("type") if isinstance(reply, dict) else None
    if kind != "Scheduler":
        raise ClusterError(f"--dask {address}: that is {'a ' + kind if kind else 'not Dask'}, not a scheduler")


def connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``address``, or ``ClusterError`` in one line."""
    try:
        # distributed is the optional [cluster] extra: imported where a cluster is used
        import distributed
    except ImportError:
        raise ClusterError(f"--dask: the distributed package is not installed ({EXTRA_HINT})") from None
    _check_scheduler(address, timeout_s)
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        return distributed.Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, ValueError, TypeError) as exc:
        why = " ".join(str(exc).split())
    _collect_quietly()
    raise ClusterError(f"--dask {address}: not a Dask scheduler, or it did not answer within {timeout_s:g} s ({why})")


def _collect_quietly() -> None:
    """Collect the half-made client of a failed connect now, without the traceback its ``__del__``
    (a close that times out) would otherwise print at exit."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _unraisable: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


def run_on_cluster(client, points: dict[int, tuple], clock: str | None, engine: str, stop, on_result) -> list[str]:
    """Submit every grid point of ``points`` (index → (name, overrides, Scenario)) through ``client``
    (``connect``) and hand each finished one to ``on_result(index, task result)`` as it arrives (in the
    client's thread). ``stop`` (``deploy.run.lifecycle.StopRequest``): once set, the remaining tasks are
    cancelled. Returns ``NAME: why`` for each grid point that failed on the cluster (each not counted; a resume
    runs it again)."""
    failures: list[str] = []
    if not points:
        return failures
    workers = len(client.nthreads())
    print(f"dask: {client.scheduler.address}: {workers} worker{'s' if workers != 1 else ''}"
          + ("; the grid points wait until one joins" if not workers else ""), flush=True)
    fp = code_fingerprint()
    futures = {client.submit(run_point_task, sc, name, overrides, clock, engine, fp,
                             key=f"shoreline-{name}-{uuid.uuid4().hex[:12]}", pure=False): i
               for i, (name, overrides, sc) in points.items()}
    pending = set(futures)
    while pending:
        if stop.is_set():
            client.cancel(list(pending))
            for f in sorted(pending, key=lambda f: futures[f]):
                print(f"{points[futures[f]][0]}  interrupted: not counted, run again on resume", flush=True)
            break
        done = {f for f in pending if f.done()}
        if not done:
            stop.wait(POLL_S)
            continue
        pending -= done
        for f in sorted(done, key=lambda f: futures[f]):
            i = futures[f]
            if f.status == "finished":
                on_result(i, f.result())
                continue
            if f.status == "error":
                exc = f.exception()
                why = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            elif client.status != "running":
                why = f"the scheduler went away (the task was {f.status})"
            else:                                    # cancelled by another client, or lost
                why = f"the task was {f.status}"
            print(f"{points[i][0]}  failed on the cluster: {why}; not counted, run again on resume", flush=True)
            failures.append(f"{points[i][0]}: {why}")
    return failures
