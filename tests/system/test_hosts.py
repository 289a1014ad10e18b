"""Several hosts (issue 9, part 5): the plan, the network commands, and a whole run in three network
namespaces (world on host a, agents 0 and 1 on b, agent 2 on c), each with its own Zenoh router.

The namespace run needs root and iproute2; elsewhere it is skipped with the reason. It uses its own
namespace names (``sl-<pid><random>-*``, made by ``shoreline hosts``) and addresses inside 10.77.0.0/16
that exist only in those namespaces; it waits on the run with a deadline and, whatever happens, deletes
any namespace of the run that is still there.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from processes import kill_mentioning
from deploy.run.hosts import (HostsError, load_hosts_file, mesh_complete, namespace_names, network_commands,
                          parse_hosts, process_plan, with_network)

ROOT = Path(__file__).resolve().parents[2]
HOSTS3 = ROOT / "deploy" / "zenoh" / "hosts3.toml"
HOSTS_RUN_TIMEOUT_S = 300


def hosts3() -> dict:
    return tomllib.loads(HOSTS3.read_text())


def test_hosts3_puts_the_world_on_a_and_the_agents_on_b_and_c():
    plan = load_hosts_file(HOSTS3, 3)
    assert [(h.name, h.address, h.world, h.agents) for h in plan.hosts] == [
        ("a", "10.77.0.1", True, ()), ("b", "10.77.0.2", False, (0, 1)), ("c", "10.77.0.3", False, (2,))]
    assert plan.router_links() == [(1, 0), (2, 0), (2, 1)]


@pytest.mark.parametrize("change, named", [
    (lambda d: d["host"][1].update(world=True), "exactly one host"),
    (lambda d: d["host"][2].update(agents=[1]), "robot 1 is already on host 'b'"),
    (lambda d: d["host"][2].update(agents=[]), "robot(s) [2] are on no host"),
    (lambda d: d["host"][2].update(agents=[3]), "robot 3 is not in 0..2"),
    (lambda d: d["host"][2].update(name="a"), "'a' is used twice"),
    (lambda d: d["host"][2].update(name="Host C"), "host[2].name"),
    (lambda d: d["network"].update(subnet="192.168.1.0/24"), "must lie inside 10.77.0.0/16"),
    (lambda d: d["network"].update(delay_ms=-1), "network.delay_ms"),
    (lambda d: d["network"].update(jitter_ms=1), "network.jitter_ms: unknown key"),
    (lambda d: d["host"][0].update(robots=[0]), "host[0].robots: unknown key"),
])
def test_a_bad_hosts_table_is_refused_naming_the_field(change, named):
    data = hosts3()
    change(data)
    with pytest.raises(HostsError) as err:
        parse_hosts(data, 3)
    assert named in str(err.value) and "\n" not in str(err.value)


def test_network_commands_touch_only_the_runs_own_namespaces():
    plan = with_network(load_hosts_file(HOSTS3, 3), rate_mbit=10.0)
    ns = namespace_names(plan, "t1")
    ours = set(ns.values())
    cmds = network_commands(plan, ns)
    for cmd in cmds:
        if cmd[:3] == ["ip", "netns", "add"]:
            assert cmd[3] in ours
        else:
            assert cmd[1] == "-n" and cmd[2] in ours, cmd           # never the root namespace
    tbf = [c for c in cmds if "tbf" in c]
    assert len(tbf) == 3 and all("10mbit" in c for c in tbf)   # the switch port towards each host


def test_process_plan_makes_clients_of_the_local_router_and_routes_through_the_delay_proxies(tmp_path):
    plan = with_network(load_hosts_file(HOSTS3, 3), delay_ms=2.0)
    procs = {p.name: p for p in process_plan(plan, tmp_path, "r1", "lockstep", tmp_path / "keys", python="py")}
    assert procs["world"].host == "a" and {procs[f"agent-{k}"].host for k in (0, 1)} == {"b"}
    assert procs["agent-2"].host == "c"
    for name in ("world", "agent-0", "agent-2"):
        argv = procs[name].argv
        assert argv[argv.index("--connect") + 1] == "tcp/127.0.0.1:7447" and "--key-dir" in argv
    assert "--autostart" in procs["world"].argv
    c = procs["router-c"].argv
    assert [c[i + 1] for i, x in enumerate(c) if x == "--connect"] == ["tcp/127.0.0.1:7500", "tcp/127.0.0.1:7501"]
    proxy = procs["proxy-c-b"].argv
    assert proxy[proxy.index("--to") + 1] == "10.77.0.2:7447" and proxy[proxy.index("--delay-ms") + 1] == "2"
    direct = {p.name: p for p in process_plan(with_network(plan, delay_ms=0.0), tmp_path, "r1", "lockstep", None)}
    assert not any(n.startswith("proxy") for n in direct)
    b = direct["router-b"].argv
    assert b[b.index("--connect") + 1] == "tcp/10.77.0.1:7447"


def test_the_mesh_is_complete_only_when_every_router_sees_all_the_others():
    assert mesh_complete({"a": {"routers": ["b", "c"]}, "b": {"routers": ["a", "c"]}, "c": {"routers": ["a", "b"]}}, 3)
    assert not mesh_complete({"a": {"routers": ["b", "c"]}, "b": {"routers": ["a"]}, "c": {"routers": ["a", "b"]}}, 3)
    assert not mesh_complete({"a": {"routers": ["b", "c"]}, "b": None, "c": {"routers": ["a", "b"]}}, 3)


def _shoreline(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_bad_hosts_input_gets_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(HOSTS3.read_text().replace('agents = [2]', 'agents = [7]'))
    for args, named in ((["--hosts", str(tmp_path / "missing.toml")], "missing.toml"),
                        (["--hosts", str(bad)], "robot 7"),
                        (["--hosts", str(HOSTS3), "--delay-ms", "-3"], "network.delay_ms"),
                        ([], "--hosts")):
        res = _shoreline("hosts", *args, "--out", str(tmp_path / "never"))
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and named in lines[0], (args, res.stderr)
    assert not (tmp_path / "never").exists()
    faulty = tmp_path / "kill.toml"
    faulty.write_text((ROOT / "tests" / "scenarios" / "short.toml").read_text()
                      + '\n[[fault]]\nkind = "kill"\nrobot = 2\nt_s = 3.0\n')
    res = _shoreline("hosts", str(faulty), "--hosts", str(HOSTS3), "--out", str(tmp_path / "never"))
    assert res.returncode == 2 and "fault 'kill'" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = _shoreline("router", "--zenoh-mode", "client")
    assert res.returncode == 2 and "router mode" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = _shoreline("router", "--connect", "tcp/10.77.0.1")
    assert res.returncode == 2 and "--connect" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def _namespaces_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "needs iproute2 (ip, tc)"
    probe = f"sl-probe-{os.getpid():x}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if res.returncode != 0:
        return f"cannot create a network namespace here: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _existing_namespaces() -> set[str]:
    res = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    return {line.split()[0] for line in res.stdout.splitlines() if line.strip()}


def test_the_paper_plan_is_met_with_world_and_agents_in_three_namespaces(tmp_path):
    """The world in namespace a, agents 0 and 1 in b, agent 2 in c, a router per namespace, a 100 Mbit/s
    tbf on every link (hosts3.toml as shipped). The plan is met to 1 % on ground truth, as on one host
    (tests/system/test_integration.py's bars), and every namespace and process of the run is gone afterwards.
    (The proxy delay is tested on its own below: 1 ms per hop more than doubles this run's wall time.)"""
    why = _namespaces_unavailable()
    if why:
        pytest.skip(why)
    out = tmp_path / "run"
    left: set[str] = set()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "hosts", "--hosts", str(HOSTS3),
                             "--out", str(out), "--run-id", f"hosts{os.getpid()}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        log, _ = proc.communicate(timeout=HOSTS_RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)            # shoreline hosts ends its processes and deletes its namespaces
        try:
            log, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            log, _ = proc.communicate()
        pytest.fail(f"shoreline hosts did not finish within {HOSTS_RUN_TIMEOUT_S} s:\n{log}")
    finally:
        record = out / "hosts.json"
        if record.exists():
            left = set(json.loads(record.read_text())["namespaces"].values()) & _existing_namespaces()
            for name in left:
                subprocess.run(["ip", "netns", "del", name], capture_output=True)
    assert proc.returncode == 0, log
    assert not left, f"namespaces left behind: {left}"
    rec = json.loads(record.read_text())
    assert all(code == 0 for code in rec["exit_codes"].values()), rec["exit_codes"]
    assert {p["host"] for p in rec["processes"] if p["role"] == "agent"} == {"b", "c"}
    assert rec["links"]["a"]["tx_packets"] > 1000 and rec["links"]["c"]["rx_packets"] > 1000   # it crossed the links
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "lockstep" and s["sim_s"] == pytest.approx(30.0)
    assert s["collisions"] == 0 and s["min_dc_minus_Z"] > 0.0
    for seg in s["segments"]:
        assert abs(seg["dc_final"] - seg["dc_desired"]) <= 0.01 * seg["dc_desired"], seg
        assert seg["pair_error_final"] <= 0.01, seg
        for k in (0, 1):
            assert abs(seg["s_final"][k] - seg["s_desired"][k]) <= 0.01 * seg["s_desired"][k], seg
        assert abs(seg["s_final"][2] - seg["s_desired"][2]) <= 0.02, seg
    world = json.loads((out / "world.json").read_text())
    assert world["command_waits_timed_out"] == 0 and world["authenticated"]
    for name in ("truth.csv", "fig3.png", "world.log", "agent-2.log", "router-c.log"):
        assert (out / name).stat().st_size > 0, name


def test_the_delay_proxy_delays_each_direction_and_keeps_the_bytes():
    """deploy.run.delay_proxy on loopback: an echo through it comes back intact and no sooner than two
    delays (one each way)."""
    import socket
    import threading
    import time

    from protocol.zenoh_config import free_tcp_port

    delay_ms = 40.0
    echo = socket.socket()
    echo.bind(("127.0.0.1", 0))
    echo.listen(1)

    def serve_echo() -> None:
        conn, _ = echo.accept()
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=serve_echo, daemon=True).start()
    port = free_tcp_port()
    proxy = subprocess.Popen([sys.executable, "-m", "deploy.run.delay_proxy", "--listen", f"127.0.0.1:{port}",
                              "--to", f"127.0.0.1:{echo.getsockname()[1]}", "--delay-ms", str(delay_ms)],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while True:                                   # the proxy is up when it accepts
            try:
                client = socket.create_connection(("127.0.0.1", port), timeout=1)
                break
            except OSError:
                assert proxy.poll() is None and time.monotonic() < deadline, "the proxy did not come up"
                time.sleep(0.05)
        with client:
            client.settimeout(10)
            payload = bytes(range(256)) * 400        # 100 kB: several chunks, order must hold
            t0 = time.monotonic()
            client.sendall(payload)
            got = b""
            while len(got) < len(payload):
                got += client.recv(65536)
            rtt_s = time.monotonic() - t0
        assert got == payload
        assert rtt_s >= 2 * delay_ms / 1e3
    finally:
        proxy.send_signal(signal.SIGTERM)
        try:
            out, _ = proxy.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proxy.kill()
            out, _ = proxy.communicate()
        echo.close()
    assert proxy.returncode == 0 and "Traceback" not in out, out


def test_the_delay_proxy_refuses_a_bad_address_with_exit_2():
    res = subprocess.run([sys.executable, "-m", "deploy.run.delay_proxy", "--listen", "nowhere", "--to", "127.0.0.1:1",
                          "--delay-ms", "1"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "--listen" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def _start_hosts(out: Path, run_id: str, signal_at: str | None = None) -> subprocess.Popen:
    from deploy.run.lifecycle import TEST_SIGNAL_ENV
    env = dict(os.environ)
    env.pop(TEST_SIGNAL_ENV, None)
    if signal_at is not None:
        env[TEST_SIGNAL_ENV] = signal_at      # the launcher sends itself SIGTERM right after this point
    return subprocess.Popen([sys.executable, "-m", "deploy.cli", "hosts", str(ROOT / "tests" / "scenarios" / "short.toml"),
                             "--hosts", str(HOSTS3), "--out", str(out), "--run-id", run_id, "--no-progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def _finish_interrupted(proc: subprocess.Popen, out: Path, run_id: str) -> tuple[str, dict]:
    """After SIGTERM: what must hold at whatever moment it landed. Exit 143; hosts.json gives an exit
    code to every process that was started (and lists no other); no process of the run is left in the
    process table; no namespace of the run is left. (Cleans up whatever it finds left, then fails.)"""
    names: set[str] = set()
    try:
        log, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        record = json.loads((out / "hosts.json").read_text()) if (out / "hosts.json").exists() else {}
        names = set(record.get("namespaces", {}).values())
        left_ns = names & _existing_namespaces()
        left_pids = kill_mentioning(run_id)     # (the run id: in the world's argv, in every other's run directory)
        for name in left_ns:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
    assert proc.returncode == 143, log
    assert not left_pids, f"processes of the run left: {left_pids}\n{log}"
    assert names and not left_ns, f"namespaces left: {left_ns}"
    codes = record["exit_codes"]
    assert list(codes) == record["started"], record
    assert all(isinstance(c, int) for c in codes.values()), codes
    planned = [p["name"] for p in record["processes"]]
    assert record["started"] == planned[:len(record["started"])], record["started"]   # in start order, none skipped
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    return log, record


def test_sigterm_during_a_namespace_run_ends_every_process_and_deletes_the_namespaces(tmp_path):
    """SIGTERM once the world has been started (its log exists; on a slow host the agents may or may not
    be running yet): only what holds at any moment of the start-up is asserted."""
    why = _namespaces_unavailable()
    if why:
        pytest.skip(why)
    run_id = f"hsig{os.getpid()}"
    out = tmp_path / run_id
    proc = _start_hosts(out, run_id)
    try:
        deadline = time.monotonic() + 120
        while not (out / "world.log").exists():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the world was never started"
            time.sleep(0.05)
        names = set(json.loads((out / "hosts.json").read_text())["namespaces"].values())
        assert names <= _existing_namespaces()
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        try:
            _finish_interrupted(proc, out, run_id)      # (ends and removes what is left)
        except Exception:
            pass
        raise
    proc.send_signal(signal.SIGTERM)
    _, record = _finish_interrupted(proc, out, run_id)
    assert {"router-a", "router-b", "router-c", "world"} <= set(record["started"])


@pytest.mark.parametrize("point", ["routers", "world", "agent-0"])
def test_sigterm_at_a_chosen_point_of_the_namespace_start_up_starts_nothing_more(tmp_path, point):
    """The launcher signals itself right after the router mesh is complete, after starting the world,
    and after starting the first agent (of three): nothing after that point is started, everything
    before it is ended and has an exit code, and no process or namespace is left."""
    why = _namespaces_unavailable()
    if why:
        pytest.skip(why)
    run_id = f"hpt{os.getpid()}{point.replace('-', '')}"
    out = tmp_path / run_id
    _, record = _finish_interrupted(_start_hosts(out, run_id, signal_at=point), out, run_id)
    last = {"routers": "router-c", "world": "world", "agent-0": "agent-0"}[point]
    assert record["started"][-1] == last, record["started"]
