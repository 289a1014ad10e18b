"""The ``shoreline`` command.

    shoreline run [SCENARIO.toml] [--out DIR] [--clock lockstep|realtime] [--set section.key=value ...]
    shoreline study [SCENARIO.toml] --vary section.key=v1,v2,... [--vary ...] [--set ...] [--out DIR]
    shoreline world --scenario FILE --run-id ID [--out DIR] [zenoh options]
    shoreline agent --id K --scenario FILE --run-id ID [zenoh options]

``run`` with no scenario runs the bundled paper experiment (Section V: Table I start, Table II plan).
Invalid scenarios and flags get a one-line error naming the problem and exit status 2; nothing starts.
"""
from __future__ import annotations

import argparse
import functools
import importlib
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from deploy.params import PAPER_SCENARIO, agent_params, error_line, load_scenario_file  # noqa: F401 (re-exported)
from deploy.params import bundled_scenarios, describe_scenario
from deploy.run.engine import ENGINES
from deploy.run.lifecycle import STOP_SIGNALS, StopRequest, die_with_parent, handle_stop_signals
from protocol.auth import KeyRing, generate_keys
from protocol.keys import validate_run_id
from protocol.scenario import PROCESS_FAULTS, ScenarioError
from protocol.schema import ClockMode
from protocol.zenoh_config import add_cli_arguments, config_from_args, config_mode, load_config_file, validate_endpoint



class UsageError(Exception):
    pass


_DELEGATED = {"record": "deploy.record.record", "plot": "deploy.analysis.plots", "replay": "deploy.record.replay",
              "soak": "deploy.bench.soak"}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors in one line with exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise UsageError(f"{self.prog}: {message}")


def _logging(name: str) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stdout,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")


def build_parser() -> argparse.ArgumentParser:
    """Every command's parser, in the order ``shoreline --help`` lists them."""
    p = _Parser(prog="shoreline", description="GPS-free boundary following by robot formations "
                "(Zhang & Haq): a pymunk world process and one agent process per robot over Zenoh.")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    _add_run_parser(sub)
    _add_study_parser(sub)
    _add_process_parsers(sub)
    _add_hosts_parser(sub)
    _add_tool_parsers(sub)
    return p


def _add_run_parser(sub) -> None:
    r = sub.add_parser("run", help="run a scenario end to end (default: the paper's Section V experiment)")
    r.add_argument("scenario", nargs="?", type=Path, default=PAPER_SCENARIO,
                   help="scenario TOML file or bundled name (`shoreline scenarios`; default: paper)")
    r.add_argument("--out", type=Path, default=None, help="run directory (default: a new folder under runs/)")
    r.add_argument("--clock", choices=tuple(ClockMode), default=None, help="override run.clock")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one scenario field, e.g. --set link.delay_s=0.05 (repeatable)")
    r.add_argument("--repeat-plan", type=int, default=None, metavar="M",
                   help="cycle the plan M times (run.repeat; every segment of every cycle is judged)")
    r.add_argument("--fault", dest="faults", action="append", default=[], metavar="KIND:ROBOT:T_S[:DURATION_S[:VALUE]]",
                   help="schedule a fault (repeatable), e.g. --fault kill:2:10, --fault pause:1:10:1 or "
                        "--fault speed_bias:1:2:1:0.3 (VALUE: the bias, m/s); ROBOT empty for world_kill "
                        "(world_kill::3); "
                        "kinds: kill pause restart scan_dropout scan_freeze speed_dropout speed_bias link_partition "
                        "burst_loss world_kill (see docs/guide/faults.md)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--run-id", default=None, help="the run's id, first segment of every key (default: random)")
    r.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="the world's listen endpoint, e.g. tcp/127.0.0.1:7447, so that others can join the run "
                        "(default: a free loopback port)")
    r.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="an endpoint every process of the run also connects to (a recorder's or viewer's listener, "
                        "this host's router), repeatable")
    r.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE.json5",
                   help="JSON5 zenoh config, the base of every process's session (peer mode; listen ports 0)")
    r.add_argument("--no-auth", action="store_true",
                   help="send messages without authentication tags (for measuring what authentication costs)")
    r.add_argument("--no-mcap", action="store_true", help="do not record run.mcap (see `shoreline record`)")
    r.add_argument("--no-figures", action="store_true",
                   help="do not draw fig3-5.png at the end (`shoreline plot RUN` draws them later)")
    r.add_argument("--engine", choices=ENGINES, default="processes",
                   help="processes (default): the world and one agent process per robot over Zenoh; inprocess: the "
                        "same world and firmware objects in one process on an in-memory bus (lockstep only; "
                        "truth.csv byte-identical to the processes' run)")


def _add_study_parser(sub) -> None:
    st = sub.add_parser("study", help="run a scenario over a grid of overrides; writes study.csv")
    st.add_argument("scenario", nargs="?", type=Path, default=PAPER_SCENARIO,
                    help="scenario TOML file or bundled name (default: paper)")
    st.add_argument("--vary", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                    help="values of one field to sweep, e.g. --vary link.delay_s=0,0.05,0.1 (repeatable: grid); "
                         "--vary scenario=paper,square4,hexagon6 sweeps scenario files (bundled names or paths)")
    st.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a fixed override for every run (repeatable)")
    st.add_argument("--out", type=Path, default=None, help="study directory (default: a new folder under runs/)")
    st.add_argument("--clock", choices=tuple(ClockMode), default=None, help="override run.clock")
    st.add_argument("--jobs", type=int, default=1, metavar="J",
                    help="grid points run at a time on this host (each with its own run id and ports; default 1)")
    st.add_argument("--dask", default=None, metavar="SCHEDULER_ADDRESS",
                    help="run every grid point as a task on a Dask cluster, e.g. --dask tcp://10.0.0.1:8786 "
                         "(`dask scheduler` and `dask worker` on each host, the [cluster] extra: docs/guide/studies.md, \"Studies on "
                         "a Dask cluster\"); the results are written here as with --jobs")
    st.add_argument("--dask-timeout-s", type=float, default=None, metavar="S",
                    help="how long to wait for the scheduler to answer (default 10)")
    st.add_argument("--fault", dest="faults", action="append", default=[], metavar="KIND:ROBOT:T_S[:DURATION_S[:VALUE]]",
                    help="a fault scheduled in every run (repeatable; see shoreline run --help)")
    st.add_argument("--seeds", type=int, default=None, metavar="N",
                    help="run every grid point with run.seed = 1..N; study_summary.csv aggregates over seeds")
    st.add_argument("--engine", choices=ENGINES, default="inprocess",
                    help="inprocess (default, lockstep only): each grid point in one process (see shoreline run "
                         "--engine); processes: full multi-process runs")


def _add_process_parsers(sub) -> None:
    """``world`` and ``agent``: one process of a run, started by hand (or by ``run`` and ``hosts``)."""
    for name, helptext in (("world", "start the world emulator by hand"), ("agent", "start one agent by hand")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("--scenario", type=Path, default=PAPER_SCENARIO,
                       help="scenario TOML file or bundled name (default: paper)")
        s.add_argument("--run-id", default="shoreline", help="first segment of every key expression")
        s.add_argument("--clock", choices=tuple(ClockMode), default=None)
        s.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
        add_cli_arguments(s)
        s.add_argument("--key-dir", type=Path, default=None,
                       help="the run's key directory (from `shoreline keygen`); without it, messages are not "
                            "authenticated")
        if name == "world":
            s.add_argument("--out", type=Path, default=Path("runs/world"), help="where truth.csv and logs go")
            s.add_argument("--autostart", action="store_true",
                           help="start when all agents are ready instead of waiting for the launcher")
        else:
            s.add_argument("--id", type=int, default=None, help="robot index 0..N-1 (with --scenario)")
            s.add_argument("--params", type=Path, default=None,
                           help="the firmware's parameter file (written by `shoreline run`), instead of --scenario")
            s.add_argument("--rejoin", action="store_true",
                           help="join a run in progress (a restarted agent): ready once the world and the live "
                                "peers' tokens are seen, instead of waiting for every peer's hello")


def _add_hosts_parser(sub) -> None:
    ho = sub.add_parser("hosts", help="a run over several hosts, each a network namespace with its own router (root)")
    ho.add_argument("scenario", nargs="?", type=Path, default=PAPER_SCENARIO,
                    help="scenario TOML file or bundled name (default: paper)")
    ho.add_argument("--hosts", type=Path, required=True, metavar="FILE.toml",
                    help="which host runs the world and which the agents, and the links (e.g. deploy/zenoh/hosts3.toml)")
    ho.add_argument("--out", type=Path, default=None, help="run directory (default: a new folder under runs/)")
    ho.add_argument("--clock", choices=tuple(ClockMode), default=None, help="override run.clock")
    ho.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one scenario field (repeatable)")
    ho.add_argument("--run-id", default=None, help="the run's id (default: random)")
    ho.add_argument("--delay-ms", type=float, default=None, help="override network.delay_ms (one way, per router hop)")
    ho.add_argument("--rate-mbit", type=float, default=None, help="override network.rate_mbit (tbf; 0: none)")
    ho.add_argument("--no-auth", action="store_true", help="send messages without authentication tags")
    ho.add_argument("--timeout-s", type=float, default=600.0, help="give up when the world has not finished by then")
    ho.add_argument("--no-progress", action="store_true", help="no phase messages on stderr")


def _add_tool_parsers(sub) -> None:
    """The commands around runs: scenarios, check, router, keygen, and those with their own parsers."""
    sub.add_parser("scenarios", help="list the bundled scenarios (names usable wherever a scenario file is)")
    ck = sub.add_parser("check", help="validate a scenario (file or bundled name) without running it")
    ck.add_argument("scenario", type=Path, help="scenario TOML file or bundled name")
    ck.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one scenario field, as shoreline run does (repeatable)")
    ck.add_argument("--fault", dest="faults", action="append", default=[], metavar="KIND:ROBOT:T_S[:DURATION_S[:VALUE]]",
                    help="a fault as shoreline run takes it (repeatable)")
    ro = sub.add_parser("router", help="a Zenoh router for this host (several hosts: one per host, clients on 127.0.0.1)")
    add_cli_arguments(ro)
    ro.add_argument("--status-file", type=Path, default=None, metavar="FILE.json",
                    help="keep the set of routers this one is linked to in this file (for waiting on the mesh)")
    sub.add_parser("bench", help="per-stage costs measured side by side (see `shoreline bench --help`)",
                   add_help=False)
    for name, helptext in (("record", "join a running run and record it into an MCAP file"),
                           ("plot", "redraw Figs. 3-5 from a run directory, a run.mcap or a study directory"),
                           ("replay", "feed one agent its recorded inputs; check its commands match the run's"),
                           ("soak", "a plan cycled M times, sampling every process's RSS and fds; judges growth")):
        sub.add_parser(name, help=f"{helptext} (see `shoreline {name} --help`)", add_help=False)
    kg = sub.add_parser("keygen", help="write fresh per-process keys for a by-hand run (0600 files)")
    kg.add_argument("key_dir", type=Path, help="directory for the key files")
    kg.add_argument("--robots", type=int, required=True, help="number of agents N")


def check_run_zenoh_config(path: Path) -> None:
    """A ``shoreline run --zenoh-config`` file must give a peer (the launcher's topology: the world listens
    on the run's endpoint, everyone connects to it) and listen on port 0 only, since every agent and the
    launcher open a session with the file's listen endpoints. ``ValueError`` naming the problem."""
    conf = load_config_file(path)
    mode = config_mode(conf)
    if mode != "peer":
        raise ValueError(f"--zenoh-config {path}: mode {mode!r}: shoreline run starts peers; for clients of a "
                         "router start the world and the agents by hand or use shoreline hosts")
    for ep in json.loads(conf.get_json("listen/endpoints") or "[]") or []:
        validate_endpoint(f"--zenoh-config {path}: listen", ep)
        if not ep.partition("/")[2].split("#")[0].split("?")[0].endswith(":0"):
            raise ValueError(f"--zenoh-config {path}: listen endpoint {ep!r} must use port 0 (every process of "
                             "the run listens with it; the world's endpoint is --listen)")


def check_inprocess(args, clock: str | None) -> None:
    """``--engine inprocess`` takes lockstep runs without Zenoh options (UsageError naming the problem)."""
    if clock == "realtime" or getattr(args, "clock", None) == "realtime":
        raise UsageError(f"shoreline {args.cmd}: --engine inprocess is lockstep only (real time needs the processes: "
                         "--engine processes)")
    for flag, given in (("--listen", getattr(args, "listen", None)), ("--connect", getattr(args, "connect", None)),
                        ("--zenoh-config", getattr(args, "zenoh_config", None))):
        if given:
            raise UsageError(f"shoreline {args.cmd}: {flag}: the in-process engine has no Zenoh session "
                             "(use --engine processes)")


def _keyring(key_dir: Path | None, me: str):
    if key_dir is None:
        logging.getLogger("shoreline").warning("no --key-dir: messages are not authenticated")
        return None
    return KeyRing.load(key_dir, me)


def _exit_on_signal(signum, _frame) -> None:
    raise SystemExit(128 + signum)


def _handle_signals(raw: list[str], own_process: bool) -> StopRequest | None:
    """What a signal does in this process (only when it is the program's, ``own_process``): a process of a
    run exits quietly and dies with its launcher; ``run``, ``study`` and ``hosts`` get the stop request
    their signal handlers set (returned; else None)."""
    if raw[:1] and raw[0] in ("world", "agent", "router") and own_process:
        # a process of a run: it ends with its launcher (SIGKILLed or not), and a stop signal before its
        # own handlers are installed (imports, opening the session) exits quietly, with no traceback
        for sig in STOP_SIGNALS:
            signal.signal(sig, _exit_on_signal)
        die_with_parent()
    stop = None
    if raw[:1] and raw[0] in ("run", "study", "hosts") and own_process:
        # SIGINT, SIGTERM and SIGHUP stop the run: every process ends, what was recorded is summarised,
        # the exit status is 128 + the signal (deploy.run.lifecycle). Installed first: a signal during the
        # checks below still gives that (no process is started once it has come)
        stop = StopRequest()
        handle_stop_signals(stop)
    return stop


def _done() -> int:
    return 0


def _load(args) -> tuple:
    """(the scenario with the command's overrides and faults, the run's clock mode)."""
    sc = load_scenario_file(args.scenario, args.overrides, getattr(args, "faults", []))
    return sc, args.clock or sc.run.clock


# Every command in two steps: its checks (inside main's ``try``: a bad flag or scenario is one line and exit
# status 2, and nothing has started), which return the command itself, run by main outside that ``try``.

def _list_scenarios(args, stop) -> Callable[[], int]:
    rows = [(name, load_scenario_file(path), describe_scenario(path)) for name, path in bundled_scenarios().items()]
    print(f"{'name':10s} {'N':>3s} {'duration [s]':>12s}  description")
    for name, sc, text in rows:
        print(f"{name:10s} {sc.n_robots:3d} {sc.duration_s:12g}  {text}")
    return _done


def _check_scenario(args, stop) -> Callable[[], int]:
    sc = load_scenario_file(args.scenario, args.overrides, args.faults)
    print(f"{args.scenario}: valid ({sc.n_robots} robots, {len(sc.plan)} plan segments, {sc.duration_s:g} s, "
          f"{sc.run.clock}, {len(sc.faults)} faults, plan tolerance {sc.run.plan_tolerance_pct:g} %)")
    return _done


def _keygen(args, stop) -> Callable[[], int]:
    if args.robots < 1:
        raise UsageError(f"--robots: must be >= 1, got {args.robots}")
    print(f"keys in {generate_keys(args.key_dir, args.robots)}")
    return _done


def _prepare_router(args, stop) -> Callable[[], int]:
    if args.zenoh_mode not in (None, "router"):
        raise UsageError(f"shoreline router: --zenoh-mode {args.zenoh_mode}: a router is in router mode")
    args.zenoh_mode = "router"
    return functools.partial(_start_router, args, config_from_args(args))


def _start_router(args, zconf) -> int:
    _logging("router")
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.router import run_router
    return run_router(zconf, args.status_file)


def _prepare_world(args, stop) -> Callable[[], int]:
    sc, clock = _load(args)
    zconf = config_from_args(args)
    return functools.partial(_start_world, args, sc, clock, zconf, _keyring(args.key_dir, "world"))


def _start_world(args, sc, clock: str, zconf, keyring) -> int:
    _logging("world")
    # lazy: an agent's or the world's process starts without the other commands' modules
    from world.node import run_world
    return run_world(sc, args.run_id, args.out, zconf, clock=clock, autostart=args.autostart, keyring=keyring)


def _prepare_agent(args, stop) -> Callable[[], int]:
    """The firmware's parameters from ``--params`` (the launcher's file), else from ``--scenario`` and ``--id``."""
    if args.params is not None:
        # lazy: an agent's or the world's process starts without the other commands' modules
        from agent.node import AgentParams
        try:
            params = AgentParams.from_json(args.params.read_text(encoding="utf-8"))
        except OSError as exc:
            raise UsageError(f"--params {args.params}: cannot read ({exc.strerror})") from None
        zconf = config_from_args(args)
    elif args.id is None:
        raise UsageError("shoreline agent: give --id K (with --scenario) or --params FILE")
    else:
        sc, clock = _load(args)
        params = agent_params(sc, args.id, args.run_id, clock)
        zconf = config_from_args(args)
    return functools.partial(_start_agent, args, params, zconf, _keyring(args.key_dir, f"agent/{params.robot_id}"))


def _start_agent(args, params, zconf, keyring) -> int:
    _logging(f"agent{params.robot_id}")
    # lazy: an agent's or the world's process starts without the other commands' modules
    from agent.node import run_agent
    # an agent started from a parameter file (the launcher's) leaves its loop statistics beside it
    stats = args.params.with_name(f"agent-{params.robot_id}.stats.json") if getattr(args, "params", None) else None
    return run_agent(params, zconf, keyring=keyring, rejoin=getattr(args, "rejoin", False), stats_path=stats)


def _prepare_hosts(args, stop) -> Callable[[], int]:
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.hosts import check_can_create_namespaces, load_hosts_file, with_network
    if args.run_id is not None:
        validate_run_id(args.run_id)
    if not args.timeout_s > 0:
        raise UsageError(f"--timeout-s: must be > 0, got {args.timeout_s}")
    sc, clock = _load(args)
    plan = with_network(load_hosts_file(args.hosts, sc.n_robots), delay_ms=args.delay_ms,
                        rate_mbit=args.rate_mbit)
    owned = [f.kind for f in sc.faults if f.kind in PROCESS_FAULTS]
    if owned:
        raise UsageError(f"shoreline hosts: fault {owned[0]!r} is carried out by shoreline run's launcher, which "
                         "a namespace run does not have (sensor and link faults work)")
    why = check_can_create_namespaces()
    if why is not None:
        raise UsageError(f"shoreline hosts: {why}")
    return functools.partial(_start_hosts, args, sc, plan, clock, stop)


def _start_hosts(args, sc, plan, clock: str, stop) -> int:
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.hosts import run_hosts
    from deploy.analysis.report import format_report
    out = args.out or Path("runs") / time.strftime("hosts-%Y%m%d-%H%M%S")
    res = run_hosts(sc, plan, out, run_id=args.run_id, clock=clock, auth=not args.no_auth,
                    timeout_s=args.timeout_s, progress=not args.no_progress, stop=stop)
    if res.summary is not None:
        print(format_report(res.summary))
    print(f"run directory: {res.run_dir} ({res.wall_s:.1f} s wall)")
    return res.exit_code


def _prepare_study(args, stop) -> Callable[[], int]:
    """The grid (``--vary`` and ``--seeds``), every point of it validated before anything starts."""
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.study import parse_vary, grid
    if not args.vary and args.seeds is None:
        raise UsageError("shoreline study: give --vary SECTION.KEY=V1,V2,... or --seeds N")
    vary = parse_vary(args.vary)
    if args.jobs < 1:
        raise UsageError(f"--jobs: must be >= 1, got {args.jobs}")
    if args.dask is not None and args.jobs != 1:
        raise UsageError("--jobs: runs grid points on this host; with --dask the cluster's workers run them")
    if args.dask_timeout_s is not None and (args.dask is None or not args.dask_timeout_s > 0):
        raise UsageError(f"--dask-timeout-s: must be > 0 and given with --dask, got {args.dask_timeout_s}")
    if args.seeds is not None:
        if args.seeds < 1:
            raise UsageError(f"--seeds: must be >= 1, got {args.seeds}")
        if any(k == "run.seed" for k, _ in vary):
            raise UsageError("--seeds: run.seed is already varied")
        vary.append(("run.seed", [str(i) for i in range(1, args.seeds + 1)]))
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.study import split_point
    for point in grid(vary):   # every grid point validated before anything starts
        load_scenario_file(*split_point(args.scenario, args.overrides + point), getattr(args, "faults", []))
    _, clock = _load(args)   # (the study's own scenario, validated with its fixed overrides)
    if args.engine == "inprocess":
        check_inprocess(args, clock)
    return functools.partial(_start_study, args, vary, stop)


def _start_study(args, vary, stop) -> int:
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.study import run_study
    out = args.out or Path("runs") / time.strftime("study-%Y%m%d-%H%M%S")
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.study import StudyIncomplete, StudyMismatch
    from deploy.run.cluster import ClusterError
    try:
        rows = run_study(args.scenario, args.overrides, vary, out,
                         lambda path, ov: load_scenario_file(path, ov, args.faults), clock=args.clock,
                         jobs=args.jobs, faults=args.faults, engine=args.engine, stop=stop, dask=args.dask,
                         dask_timeout_s=args.dask_timeout_s)
    except (StudyMismatch, ClusterError) as exc:
        print(error_line(f"shoreline study: {exc}"), file=sys.stderr)
        return 2
    except StudyIncomplete as exc:
        print(error_line(f"shoreline study: {exc}"), file=sys.stderr)
        return 1
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.study import study_exit_code, verdict_counts
    print(f"study: {len(rows)} run{'s' if len(rows) != 1 else ''} ({verdict_counts(rows)}), "
          f"table in {out / 'study.csv'}")
    if stop is not None and stop.is_set():
        print(f"shoreline: interrupted ({stop.name}); run the study again with --out {out} to resume",
              file=sys.stderr)
        return stop.exit_code
    return study_exit_code(rows)


def _prepare_run(args, stop) -> Callable[[], int]:
    for ep in [args.listen] if args.listen else []:
        validate_endpoint("--listen", ep)
    for ep in args.connect:
        validate_endpoint("--connect", ep)
    if args.zenoh_config is not None:
        check_run_zenoh_config(args.zenoh_config)
    if args.repeat_plan is not None:
        if args.repeat_plan < 1:
            raise UsageError(f"shoreline run: --repeat-plan: must be >= 1, got {args.repeat_plan}")
        args.overrides.append(f"run.repeat={args.repeat_plan}")
    sc, clock = _load(args)
    if args.engine == "inprocess":
        check_inprocess(args, clock)
    return functools.partial(_start_run, args, sc, clock, stop)


def _start_run(args, sc, clock: str, stop) -> int:
    # lazy: an agent's or the world's process starts without the other commands' modules
    from deploy.run.launcher import launch
    from deploy.analysis.report import format_report
    out = args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    if args.engine == "inprocess":
        from deploy.run.engine import run_inprocess as launch   # noqa: F811 (the same call, one process)
    res = launch(sc, out, progress=not args.no_progress, clock=clock, run_id=args.run_id,
                 world_listen=args.listen, auth=not args.no_auth, connect=tuple(args.connect),
                 zenoh_config=args.zenoh_config, record=not args.no_mcap, figures=not args.no_figures,
                 stop=stop)
    if res.summary is not None:
        print(format_report(res.summary))
    if res.recording is not None:
        print(f"run.mcap: {res.recording['bytes'] / 1e6:.2f} MB, {res.recording['messages']} messages on "
              f"{res.recording['channels']} channels; Foxglove layout {res.recording['layout']}")
    print(f"run directory: {res.run_dir}")
    return res.exit_code


_COMMANDS = {"scenarios": _list_scenarios, "check": _check_scenario, "keygen": _keygen, "router": _prepare_router,
             "world": _prepare_world, "agent": _prepare_agent, "hosts": _prepare_hosts, "study": _prepare_study,
             "run": _prepare_run}


def main(argv: list[str] | None = None) -> int:
    try:
        raw = sys.argv[1:] if argv is None else list(argv)
        stop = _handle_signals(raw, argv is None)
        if raw[:1] == ["bench"]:
            # lazy: an agent's or the world's process starts without the other commands' modules
            from deploy.bench.bench import main as bench_main
            return bench_main(raw[1:])
        if raw[:1] and raw[0] in _DELEGATED:   # commands with their own parser (and --help)
            return importlib.import_module(_DELEGATED[raw[0]]).main(raw[1:])
        args = build_parser().parse_args(argv)
        command = _COMMANDS[args.cmd](args, stop)
    except (UsageError, ScenarioError, ValueError) as exc:
        print(error_line(str(exc) or type(exc).__name__), file=sys.stderr)
        return 2
    return command()


if __name__ == "__main__":
    sys.exit(main())
