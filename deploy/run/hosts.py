"""``shoreline hosts``: one run spread over several "hosts", each a Linux network namespace.

    shoreline hosts [SCENARIO.toml] --hosts deploy/zenoh/hosts3.toml [--delay-ms D] [--rate-mbit R] [--out DIR]

The hosts file (TOML, ``parse_hosts``) says which host runs the world and which runs which agents, and
what the links between hosts do. The shape is the one that worked across namespaces (ZENOH-NOTES,
"Multi-host"), and the one to use on real machines:

* one Zenoh **router per host** (``shoreline router``, a Python process: no zenohd), listening on the
  host's address and on 127.0.0.1; each router dials every router of an earlier host, so the routers
  form a full mesh;
* the host's **world and agents are clients** of their own router on 127.0.0.1
  (``deploy/zenoh/host-client.json5``), started with ``ip netns exec NS python -m deploy.cli ...`` and
  the same files ``shoreline run`` writes: ``scenario.json`` for the world (``--autostart``: it starts
  when every agent is ready), ``agent-K.params.json`` for agent K, the run's keys.

Network (``network_commands``): a "switch" namespace holds a bridge; every host namespace gets a veth
pair to it and the address ``subnet + i + 1`` (inside 10.77.0.0/16, so that traffic only ever goes to
namespaces this run created). Nothing is added to the root namespace.

Link effects, as far as this kernel allows (no ``netem``, no ``gact`` action, no nftables/iptables):

* **rate limit and loss, in the kernel**: a ``tbf`` qdisc on every host's link (``rate_mbit``,
  ``burst_kb``); a packet that would wait more than ``queue_ms`` in its queue is dropped. That loss is
  congestion loss, not random loss; the drops are counted (``hosts.json``). TCP retransmits them, so the
  run sees latency, not lost messages;
* **delay, in user space**: with ``delay_ms`` > 0 each router dials the others through a
  ``deploy.run.delay_proxy`` in its own namespace, which releases every chunk ``delay_ms`` after reading it,
  in each direction.

Ground truth stays in the world's namespace's files: it writes ``truth.csv`` into the run directory
(one filesystem), and the report is built from it after the run, as ``shoreline run`` does.

The pure parts (the plan, the process list, the ``ip``/``tc`` commands) are separate from the shell
(``Namespaces``, ``run_hosts``) so that they are tested without root.
"""
from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from deploy.analysis.summary import verdict
from deploy.params import agent_params
from deploy.run.lifecycle import StopRequest, child_env, signal_point
from protocol.auth import generate_keys
from protocol.scenario import scenario_to_dict

ROOT = Path(__file__).resolve().parents[2]
ZENOH_DIR = Path(__file__).resolve().parents[1] / "zenoh"
ROUTER_CONFIG = ZENOH_DIR / "host-router.json5"
CLIENT_CONFIG = ZENOH_DIR / "host-client.json5"
ALLOWED_NET = ipaddress.ip_network("10.77.0.0/16")
PROXY_BASE_PORT = 7500          # inside a host namespace: the proxy towards host j listens on 127.0.0.1:PROXY_BASE_PORT+j
HOST_NAME = re.compile(r"[a-z0-9]{1,8}")
SHUTDOWN_TIMEOUT_S = 15.0
MESH_TIMEOUT_S = 30.0
POLL_S = 0.1


class HostsError(ValueError):
    """Bad hosts file or option: one line naming the field."""


@dataclass(frozen=True)
class Network:
    subnet: str = "10.77.0.0/24"
    router_port: int = 7447
    rate_mbit: float = 0.0      # tbf rate on each host's link; 0 = no limit
    burst_kb: float = 32.0      # tbf bucket
    queue_ms: float = 50.0      # tbf latency: a packet that would wait longer is dropped
    delay_ms: float = 0.0       # one way, per router-to-router hop, by the user-space proxy


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    world: bool = False
    agents: tuple[int, ...] = ()


@dataclass(frozen=True)
class HostsPlan:
    hosts: tuple[Host, ...]
    network: Network = field(default_factory=Network)

    @property
    def world_host(self) -> Host:
        return next(h for h in self.hosts if h.world)

    def router_links(self) -> list[tuple[int, int]]:
        """(i, j): host i's router dials host j's, for every j < i (a full mesh, each pair once)."""
        return [(i, j) for i in range(len(self.hosts)) for j in range(i)]


def _number(where: str, v, lo: float, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise HostsError(f"{where}: must be a number {rng}, got {v!r}")
    return float(v)


def parse_hosts(data: dict, n_robots: int) -> HostsPlan:
    """The hosts table (see ``deploy/zenoh/hosts3.toml``) checked against a formation of ``n_robots``:
    host names unique ``[a-z0-9]{1,8}``, exactly one world, every agent 0..N-1 on exactly one host, a
    subnet inside 10.77.0.0/16 with room for every host. ``HostsError`` names the first bad field."""
    if not isinstance(data, dict):
        raise HostsError("hosts file: not a table")
    unknown = set(data) - {"network", "host"}
    if unknown:
        raise HostsError(f"hosts file: unknown key {sorted(unknown)[0]!r} (expected [network] and [[host]])")
    net, subnet = _parse_network(data.get("network", {}))
    raw_hosts = data.get("host")
    if not isinstance(raw_hosts, list) or not raw_hosts:
        raise HostsError("host: give at least one [[host]] table")
    if len(raw_hosts) > min(254, subnet.num_addresses - 2):
        raise HostsError(f"host: {len(raw_hosts)} hosts do not fit network.subnet {subnet}")
    hosts, owner = [], {}
    for i, h in enumerate(raw_hosts):
        hosts.append(_parse_host(i, h, subnet, n_robots, hosts, owner))
    worlds = [h.name for h in hosts if h.world]
    if len(worlds) != 1:
        raise HostsError(f"host: exactly one host must have world = true, got {len(worlds)} ({', '.join(worlds)})")
    missing = [k for k in range(n_robots) if k not in owner]
    if missing:
        raise HostsError(f"host: robot(s) {missing} are on no host")
    return HostsPlan(tuple(hosts), net)


def _parse_network(net_raw) -> tuple[Network, ipaddress.IPv4Network]:
    """The ``[network]`` table, and its subnet as a network."""
    if not isinstance(net_raw, dict):
        raise HostsError("network: must be a table")
    defaults = Network()
    unknown = set(net_raw) - set(asdict(defaults))
    if unknown:
        raise HostsError(f"network.{sorted(unknown)[0]}: unknown key (known: {', '.join(asdict(defaults))})")
    subnet_text = net_raw.get("subnet", defaults.subnet)
    try:
        subnet = ipaddress.ip_network(subnet_text)
    except (TypeError, ValueError):
        raise HostsError(f"network.subnet: {subnet_text!r} is not a network such as 10.77.0.0/24") from None
    if subnet.version != 4 or not subnet.subnet_of(ALLOWED_NET):
        raise HostsError(f"network.subnet: {subnet_text!r} must lie inside {ALLOWED_NET} (this run's own namespaces)")
    port = net_raw.get("router_port", defaults.router_port)
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535 \
            or PROXY_BASE_PORT <= port < PROXY_BASE_PORT + 256:
        raise HostsError(f"network.router_port: must be an int in 1..65535 outside "
                         f"{PROXY_BASE_PORT}..{PROXY_BASE_PORT + 255} (the proxies' ports), got {port!r}")
    net = Network(subnet=str(subnet), router_port=port,
                  rate_mbit=_number("network.rate_mbit", net_raw.get("rate_mbit", 0.0), 0.0, 100_000.0),
                  burst_kb=_number("network.burst_kb", net_raw.get("burst_kb", defaults.burst_kb), 2.0, 1e6),
                  queue_ms=_number("network.queue_ms", net_raw.get("queue_ms", defaults.queue_ms), 1.0, 10_000.0),
                  delay_ms=_number("network.delay_ms", net_raw.get("delay_ms", 0.0), 0.0, 1000.0))
    return net, subnet


def _parse_host(i: int, h, subnet: ipaddress.IPv4Network, n_robots: int, hosts: list[Host],
                owner: dict[int, str]) -> Host:
    """The ``i``-th ``[[host]]`` table, at address ``subnet + i + 1``; ``hosts`` are those before it and
    ``owner`` (robot -> host name, updated here) their agents."""
    where = f"host[{i}]"
    if not isinstance(h, dict):
        raise HostsError(f"{where}: must be a table")
    unknown = set(h) - {"name", "world", "agents"}
    if unknown:
        raise HostsError(f"{where}.{sorted(unknown)[0]}: unknown key (known: name, world, agents)")
    name = h.get("name")
    if not isinstance(name, str) or not HOST_NAME.fullmatch(name) or name == "sw":
        raise HostsError(f"{where}.name: must match [a-z0-9]{{1,8}} and not be 'sw', got {name!r}")
    if any(o.name == name for o in hosts):
        raise HostsError(f"{where}.name: {name!r} is used twice")
    world = h.get("world", False)
    if not isinstance(world, bool):
        raise HostsError(f"{where}.world: must be true or false, got {world!r}")
    agents = h.get("agents", [])
    if not isinstance(agents, list) or not all(isinstance(k, int) and not isinstance(k, bool) for k in agents):
        raise HostsError(f"{where}.agents: must be a list of robot indices, got {agents!r}")
    for k in agents:
        if not 0 <= k < n_robots:
            raise HostsError(f"{where}.agents: robot {k} is not in 0..{n_robots - 1} (the scenario has {n_robots})")
        if k in owner:
            raise HostsError(f"{where}.agents: robot {k} is already on host {owner[k]!r}")
        owner[k] = name
    return Host(name, str(subnet.network_address + i + 1), world, tuple(agents))


def load_hosts_file(path: Path, n_robots: int) -> HostsPlan:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise HostsError(f"--hosts {path}: cannot read ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise HostsError(f"--hosts {path}: not valid TOML: {exc}") from None
    return parse_hosts(data, n_robots)


def with_network(plan: HostsPlan, **changes) -> HostsPlan:
    """The plan with some ``Network`` fields replaced (the command line's ``--delay-ms``, ``--rate-mbit``),
    checked like the file's."""
    net = asdict(plan.network)
    net.update({k: v for k, v in changes.items() if v is not None})
    data = {"network": net, "host": [{"name": h.name, "world": h.world, "agents": list(h.agents)} for h in plan.hosts]}
    n = 1 + max((k for h in plan.hosts for k in h.agents), default=-1)
    return parse_hosts(data, n)


# -- the pure plan: names, commands, processes ----------------------------------------------------

def namespace_names(plan: HostsPlan, tag: str) -> dict[str, str]:
    """Namespace of each host, and of the switch (key ``"sw"``): ``sl-TAG-NAME``, unique per run."""
    names = {h.name: f"sl-{tag}-{h.name}" for h in plan.hosts}
    names["sw"] = f"sl-{tag}-sw"
    return names


def network_commands(plan: HostsPlan, ns: dict[str, str]) -> list[list[str]]:
    """The ``ip``/``tc`` commands that build the network, in order (``Namespaces.up`` runs them)."""
    sw, prefix = ns["sw"], ipaddress.ip_network(plan.network.subnet).prefixlen
    cmds = [["ip", "netns", "add", sw], ["ip", "-n", sw, "link", "add", "br0", "type", "bridge"],
            ["ip", "-n", sw, "link", "set", "br0", "up"]]
    net = plan.network
    for i, h in enumerate(plan.hosts):
        n, port = ns[h.name], f"p{i}"
        cmds += [["ip", "netns", "add", n],
                 ["ip", "-n", sw, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", n],
                 ["ip", "-n", sw, "link", "set", port, "master", "br0"],
                 ["ip", "-n", sw, "link", "set", port, "up"],
                 ["ip", "-n", n, "addr", "add", f"{h.address}/{prefix}", "dev", "eth0"],
                 ["ip", "-n", n, "link", "set", "eth0", "up"],
                 ["ip", "-n", n, "link", "set", "lo", "up"]]
        if net.rate_mbit > 0:
            # on the switch's port towards the host, as on a congested switch: forwarded packets that
            # overflow the queue are lost. (On the host's own egress the sender's TCP stack backs off
            # instead, TCP small queues: measured, 844 overlimits and no drop.)
            cmds.append(["tc", "-n", sw, "qdisc", "add", "dev", port, "root", "tbf", "rate", f"{net.rate_mbit:g}mbit",
                         "burst", f"{int(net.burst_kb * 1024)}b", "latency", f"{net.queue_ms:g}ms"])
    return cmds


@dataclass(frozen=True)
class Proc:
    host: str
    name: str          # log file stem: router-a, proxy-b-a, world, agent-0
    role: str          # proxy | router | world | agent
    argv: tuple[str, ...]


def process_plan(plan: HostsPlan, run_dir: Path, run_id: str, clock: str, key_dir: Path | None,
                 python: str = sys.executable) -> list[Proc]:
    """Every process of the run, in start order (proxies, routers, world, agents), as the argv to run
    inside its host's namespace."""
    net, port = plan.network, plan.network.router_port
    py = (python, "-m")
    keys = ("--key-dir", str(key_dir)) if key_dir is not None else ()
    procs: list[Proc] = []
    dial: dict[int, list[str]] = {i: [] for i in range(len(plan.hosts))}
    for i, j in plan.router_links():
        a, b = plan.hosts[i], plan.hosts[j]
        if net.delay_ms > 0:
            local = PROXY_BASE_PORT + j
            procs.append(Proc(a.name, f"proxy-{a.name}-{b.name}", "proxy",
                              (*py, "deploy.run.delay_proxy", "--listen", f"127.0.0.1:{local}",
                               "--to", f"{b.address}:{port}", "--delay-ms", f"{net.delay_ms:g}")))
            dial[i].append(f"tcp/127.0.0.1:{local}")
        else:
            dial[i].append(f"tcp/{b.address}:{port}")
    for i, h in enumerate(plan.hosts):
        argv = [*py, "deploy.cli", "router", "--zenoh-config", str(ROUTER_CONFIG),
                "--listen", f"tcp/{h.address}:{port}", "--listen", f"tcp/127.0.0.1:{port}"]
        for ep in dial[i]:
            argv += ["--connect", ep]
        argv += ["--status-file", str(run_dir / f"router-{h.name}.status.json")]
        procs.append(Proc(h.name, f"router-{h.name}", "router", tuple(argv)))
    client = ("--zenoh-config", str(CLIENT_CONFIG), "--connect", f"tcp/127.0.0.1:{port}")
    w = plan.world_host
    procs.append(Proc(w.name, "world", "world",
                      (*py, "deploy.cli", "world", "--scenario", str(run_dir / "scenario.json"), "--run-id", run_id,
                       "--clock", clock, "--out", str(run_dir), "--autostart", *keys, *client)))
    for h in plan.hosts:
        for k in h.agents:
            procs.append(Proc(h.name, f"agent-{k}", "agent",
                              (*py, "deploy.cli", "agent", "--params", str(run_dir / f"agent-{k}.params.json"),
                               *keys, *client)))
    return procs


# -- the shell: namespaces and processes ------------------------------------------------------------

def check_can_create_namespaces() -> str | None:
    """None if this process can build the network (root, ``ip`` and ``tc`` on PATH), else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"{tool!r} (iproute2) is not installed"
    return None


class Namespaces:
    """Runs ``network_commands`` and, on ``down`` (also after a failed ``up``), deletes every namespace
    it created; deleting a namespace removes its veth end, which removes the pair."""

    def __init__(self, commands: list[list[str]]):
        self.commands = commands
        self.created: list[str] = []

    def up(self) -> None:
        for cmd in self.commands:
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)}: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}")
            if cmd[:3] == ["ip", "netns", "add"]:
                self.created.append(cmd[3])

    def down(self) -> list[str]:
        """Delete the namespaces (hosts first, the switch last), each once no process is left inside it
        (``ip netns pids``: what is still there is killed first); returns those that could not be deleted."""
        failed = []
        for name in reversed(self.created):
            left = kill_inside(name)
            if left:
                sys.stderr.write(f"shoreline: error: hosts: processes {left} still in namespace {name}\n")
            if left or subprocess.run(["ip", "netns", "del", name], capture_output=True).returncode != 0:
                failed.append(name)
        self.created = [n for n in self.created if n in failed]
        return failed


def pids_inside(ns: str) -> list[int]:
    """The processes in network namespace ``ns`` (``ip netns pids``)."""
    res = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
    return [int(x) for x in res.stdout.split() if x.isdigit()] if res.returncode == 0 else []


def kill_inside(ns: str, timeout_s: float = 5.0) -> list[int]:
    """SIGKILL every process still in ``ns`` and wait (deadline) until none is listed; returns those left."""
    by = time.monotonic() + timeout_s
    while True:
        pids = pids_inside(ns)
        if not pids or time.monotonic() > by:
            return pids
        for pid in pids:
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(pid, os.WNOHANG)      # (reaps it if it is a child of ours)
            except ChildProcessError:
                pass
        time.sleep(POLL_S)


def _tbf_stats(ns: str, dev: str) -> dict:
    res = subprocess.run(["tc", "-s", "-j", "-n", ns, "qdisc", "show", "dev", dev], capture_output=True, text=True)
    if res.returncode == 0:
        for q in json.loads(res.stdout or "[]"):
            if q.get("kind") == "tbf":
                return {"packets": q.get("packets"), "drops": q.get("drops"), "overlimits": q.get("overlimits")}
    return {}


def link_stats(ns: str, switch_ns: str, port: str) -> dict:
    """Counters of a host's link: the veth's packets and bytes, and the tbf queue's packets, drops and
    overlimits on the switch port towards the host (``tbf_in``)."""
    out: dict = {}
    res = subprocess.run(["ip", "-s", "-j", "-n", ns, "link", "show", "dev", "eth0"], capture_output=True, text=True)
    if res.returncode == 0:
        st = json.loads(res.stdout)[0].get("stats64", {})
        out.update({f"tx_{k}": v for k, v in st.get("tx", {}).items() if k in ("bytes", "packets", "dropped")})
        out.update({f"rx_{k}": v for k, v in st.get("rx", {}).items() if k in ("bytes", "packets", "dropped")})
    st = _tbf_stats(switch_ns, port)
    if st:
        out["tbf_in"] = st
    return out


def mesh_complete(statuses: dict[str, dict | None], n_hosts: int) -> bool:
    """Every router's status (``deploy.run.router.write_status``) names all n_hosts − 1 others."""
    return len(statuses) == n_hosts and all(st is not None and len(st.get("routers", ())) == n_hosts - 1
                                            for st in statuses.values())


def _read_status(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _start(proc: Proc, ns: str, log_path: Path) -> subprocess.Popen:
    # `ip netns exec` enters the namespace and execs the command: the Popen's pid is the Python process,
    # a child of this one (its parent-death signal is this process's death: deploy.run.lifecycle)
    with open(log_path, "w", encoding="utf-8") as log:
        return subprocess.Popen(["ip", "netns", "exec", ns, *proc.argv], cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=child_env(),
                                start_new_session=True)


def _end(popens: list[subprocess.Popen], grace_s: float) -> None:
    for p in popens:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in popens:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@dataclass
class HostsRun:
    run_dir: Path
    exit_code: int
    wall_s: float
    summary: dict | None
    record: dict


def _say(progress: bool, text: str) -> None:
    if progress:
        sys.stderr.write(f"hosts: {text}\n")
        sys.stderr.flush()


class _Stopped(Exception):
    """A stop request (signal) seen between two steps of the run."""


class _Processes:
    """The run's processes in their namespaces: start them by role, watch them with deadlines, end them.
    Every wait polls ``stop``; a process is recorded in ``running`` the moment it is started, and none is
    started once a stop is requested."""

    def __init__(self, run_dir: Path, ns: dict[str, str], stop: StopRequest):
        self.run_dir, self.ns, self.stop = run_dir, ns, stop
        self.running: dict[str, subprocess.Popen] = {}

    def _check(self) -> None:
        if self.stop.is_set():
            raise _Stopped

    def start(self, procs: list[Proc]) -> None:
        for p in procs:
            self._check()
            self.running[p.name] = _start(p, self.ns[p.host], self.run_dir / f"{p.name}.log")
            signal_point(p.name)

    def _died(self, ignore=lambda name, code: False) -> None:
        for n, p in self.running.items():
            if p.poll() is not None and not ignore(n, p.returncode):
                raise RuntimeError(f"{n} exited ({p.returncode}) early (see {self.run_dir}/{n}.log)")

    def wait_mesh(self, plan: HostsPlan, timeout_s: float) -> None:
        """Until every router's status file names all the others (the routers must stay up meanwhile)."""
        status = {h.name: self.run_dir / f"router-{h.name}.status.json" for h in plan.hosts}
        by = time.monotonic() + timeout_s
        while not mesh_complete({n: _read_status(f) for n, f in status.items()}, len(plan.hosts)):
            self._died()
            if time.monotonic() > by:
                raise RuntimeError(f"the routers did not all link within {timeout_s:.0f} s (see {self.run_dir}/router-*.log)")
            self.stop.wait(POLL_S)
            self._check()

    def wait_world(self, deadline: float) -> int:
        """Until the world exits (its status returned); an agent may end first only with status 0 (it stops
        when the world's token goes), any other process ending first is a failure."""
        world = self.running["world"]
        while world.poll() is None:
            self._died(lambda n, code: n == "world" or (n.startswith("agent-") and code == 0))
            if time.monotonic() > deadline:
                raise RuntimeError(f"the world did not finish in time (see {self.run_dir}/world.log)")
            self.stop.wait(POLL_S)
            self._check()
        return world.returncode

    def wait_agents(self, timeout_s: float) -> None:
        """The agents stop by themselves once the world's liveliness token is gone; wait for that."""
        agents = [p for n, p in self.running.items() if n.startswith("agent-")]
        by = time.monotonic() + timeout_s
        while any(p.poll() is None for p in agents) and time.monotonic() < by and not self.stop.is_set():
            self.stop.wait(POLL_S)

    def end(self) -> None:
        """Agents, world, then routers and proxies: terminate, and kill what has not exited within 5 s;
        every one is waited for."""
        rank = {"agent": 0, "world": 1}
        order = sorted(self.running, key=lambda n: rank.get(n.split("-")[0], 2))
        _end([self.running[n] for n in order], 5.0)

    def exit_codes(self) -> dict[str, int | None]:
        return {n: p.returncode for n, p in self.running.items()}


def _write_run_files(sc, run_dir: Path, run_id: str, mode: str, auth: bool) -> Path | None:
    """What ``shoreline run`` gives the processes: scenario.json (world), agent-K.params.json, keys/."""
    (run_dir / "scenario.json").write_text(json.dumps(scenario_to_dict(sc), indent=2))
    for k in range(sc.n_robots):
        (run_dir / f"agent-{k}.params.json").write_text(agent_params(sc, k, run_id, mode).to_json())
    return generate_keys(run_dir / "keys", sc.n_robots) if auth else None


def _host_roles(plan: HostsPlan) -> str:
    def roles(h: Host) -> str:
        parts = (["world"] if h.world else []) + ([f"agents {','.join(map(str, h.agents))}"] if h.agents else [])
        return " + ".join(parts) or "router only"
    return ", ".join(f"{h.name} {h.address} ({roles(h)})" for h in plan.hosts)


def _write_record(run_dir: Path, record: dict) -> None:
    (run_dir / "hosts.json").write_text(json.dumps(record, indent=2))


def _plan_run(sc, plan: HostsPlan, run_dir: Path, run_id: str, mode: str,
              auth: bool) -> tuple[dict[str, str], list[Proc], dict]:
    """The run's files, namespace names and process list, and its record (written to hosts.json)."""
    key_dir = _write_run_files(sc, run_dir, run_id, mode, auth)
    ns = namespace_names(plan, f"{os.getpid():x}{secrets.token_hex(2)}")
    procs = process_plan(plan, run_dir, run_id, mode, key_dir)
    record = {"run_id": run_id, "namespaces": ns, "network": asdict(plan.network),
              "hosts": [asdict(h) for h in plan.hosts], "processes": [asdict(p) for p in procs]}
    _write_record(run_dir, record)
    return ns, procs, record


def _network_up(net: Namespaces, run: _Processes, run_dir: Path, record: dict) -> None:
    """Build the namespaces unless a stop has come (``_Stopped``); hosts.json then names those made, also
    after a failed ``up``."""
    try:
        run._check()
        net.up()
    finally:
        # the namespaces made so far, for whoever cleans up after a crash of this process
        record["namespaces_created"] = list(net.created)
        _write_record(run_dir, record)


def _start_and_run(run: _Processes, plan: HostsPlan, procs: list[Proc], wall0: float, timeout_s: float,
                   progress: bool) -> int:
    """The network's processes, the router mesh, then the world and the agents; the world's exit status."""
    # the network first: clients start only on a complete router mesh (a route that changes under a
    # lockstep run lost a command once: the world waited 10 s for it and the run was not reproducible)
    run.start([p for p in procs if p.role in ("proxy", "router")])
    run.wait_mesh(plan, MESH_TIMEOUT_S)
    signal_point("routers")
    _say(progress, f"router mesh complete after {time.monotonic() - wall0:.1f} s; starting the world and the agents")
    run.start([p for p in procs if p.role in ("world", "agent")])
    return run.wait_world(wall0 + timeout_s)


def run_hosts(sc, plan: HostsPlan, run_dir: Path, *, run_id: str | None = None, clock: str | None = None,
              auth: bool = True, timeout_s: float = 600.0, progress: bool = True,
              stop: StopRequest | None = None) -> HostsRun:
    """Build the namespaces, start the proxies and routers, wait for the router mesh, start the world and
    the agents, wait for the world to finish the plan (deadline ``timeout_s`` from the start), end every
    process, delete the namespaces (also on failure and Ctrl-C), write the report. ``hosts.json`` in the
    run directory records the plan, the namespaces, every process planned, those started (``started``)
    and each one's exit status, and each link's counters.

    ``stop`` (the CLI's SIGINT/SIGTERM/SIGHUP): once set, no further process is started; every started
    one is ended and waited for, then anything still inside a namespace is killed, then the namespaces
    are deleted; the exit status is 128 + the signal."""
    stop = stop if stop is not None else StopRequest()
    run_dir = Path(run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    mode = clock or sc.run.clock
    run_id = run_id or f"run-{secrets.token_hex(4)}"
    ns, procs, record = _plan_run(sc, plan, run_dir, run_id, mode, auth)
    net = Namespaces(network_commands(plan, ns))
    run = _Processes(run_dir, ns, stop)
    code, interrupted = 0, False
    wall0 = time.monotonic()
    try:
        _network_up(net, run, run_dir, record)
        _say(progress, f"namespaces up: {_host_roles(plan)}")
        world_code = _start_and_run(run, plan, procs, wall0, timeout_s, progress)
        if world_code != 0:
            code = 1
            sys.stderr.write(f"shoreline: error: hosts: the world exited {world_code} (see {run_dir}/world.log)\n")
        _say(progress, f"world done after {time.monotonic() - wall0:.1f} s; ending the agents and the routers")
        run.wait_agents(SHUTDOWN_TIMEOUT_S)
        record["links"] = {h.name: link_stats(ns[h.name], ns["sw"], f"p{i}") for i, h in enumerate(plan.hosts)}
    except KeyboardInterrupt:          # run_hosts called without the CLI's handlers
        stop.set(signal.SIGINT)
    except _Stopped:
        pass
    except RuntimeError as exc:
        code = 1
        sys.stderr.write(f"shoreline: error: hosts: {exc}\n")
    finally:
        if stop.is_set():
            sys.stderr.write(f"\ninterrupted ({stop.name}): ending every process and deleting the namespaces\n")
        run.end()
        left = net.down()
        if left:
            sys.stderr.write(f"shoreline: error: hosts: could not delete namespaces {left}\n")
    if stop.is_set():
        interrupted, code = True, stop.exit_code
    wall_s = time.monotonic() - wall0
    record.update(wall_s=wall_s, started=list(run.running), exit_codes=run.exit_codes())
    _write_record(run_dir, record)
    return _report(sc, run_dir, mode, wall_s, record, code, interrupted)


def _report(sc, run_dir: Path, mode: str, wall_s: float, record: dict, code: int, interrupted: bool) -> HostsRun:
    """summary.json and the figures from the world's record, and the exit status as ``shoreline run``'s."""
    summary = None
    if interrupted or ((run_dir / "truth.csv").exists() and (run_dir / "world.json").exists()):
        # matplotlib loads only once the run is over (report draws the figures)
        from deploy.analysis.report import write_report
        summary = write_report(run_dir, sc, wall_s=wall_s, mode=mode, interrupted=interrupted,
                               exit_codes={n: c for n, c in record["exit_codes"].items()
                                           if n == "world" or n.startswith("agent-")})
    if not interrupted and code == 0:
        if summary is None:
            code = 1
            sys.stderr.write(f"shoreline: error: hosts: no record of the run in {run_dir}\n")
        else:
            code, reason = verdict(summary)
            if code == 3:        # (a missed plan, 4, is the table's last line)
                sys.stderr.write(f"shoreline: error: {reason}\n")
    return HostsRun(run_dir, code, wall_s, summary, record)
