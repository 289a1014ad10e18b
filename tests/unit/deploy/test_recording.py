"""run.mcap: what a lockstep run records, reading it back (mcap's reader, ``shoreline plot``), replaying
one agent's firmware on it (``shoreline replay``), and the standalone ``shoreline record``.

One short lockstep run (3.5 s of the short scenario, with a lossy, delayed, jittery link so that replay
must re-apply the link model) is shared by the tests that read it. Every run has its own run id and free
loopback port; processes are waited on with deadlines and killed if they outlive them.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from protocol.auth import KeyRing, split
from protocol.codec import Decoder, encode
from protocol.zenoh_config import free_tcp_port
from once import once_per_suite

ROOT = Path(__file__).resolve().parents[3]
SHORT = ROOT / "tests" / "scenarios" / "short.toml"
LAYOUT = ROOT / "deploy" / "foxglove" / "shoreline-layout.json"
DURATION = ["--set", "run.duration_s=3.5"]
LINK = ["--set", "link.delay_s=0.04", "--set", "link.jitter_s=0.02", "--set", "link.loss=0.2"]
N_ROBOTS = 3
N_TICKS = 175                      # 3.5 s at 50 Hz: ticks 0..175, a scan every tick (scan_hz = tick_hz)
TIMEOUT_S = 240


def shoreline(*args: str, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory) -> Path:
    """One recorded run, made once for the suite (``conftest.once_per_suite``); the tests only read it."""

    def make(folder: Path) -> None:
        res = shoreline("run", str(SHORT), *DURATION, *LINK, "--out", str(folder / "run"), "--no-progress",
                        "--run-id", f"rec-{time.time_ns() % 10**9}", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}")
        assert res.returncode == 0, f"shoreline run failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
        assert "run.mcap:" in res.stdout and " MB" in res.stdout, res.stdout

    return once_per_suite(tmp_path_factory, "recording", make) / "run"


def _summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def _topic_counts(path: Path) -> dict[str, int]:
    s = _summary(path)
    return {ch.topic: s.statistics.channel_message_counts.get(cid, 0) for cid, ch in s.channels.items()}


def _schema_of(path: Path) -> dict[str, str]:
    s = _summary(path)
    return {ch.topic: (s.schemas[ch.schema_id].name if ch.schema_id else "") for ch in s.channels.values()}


@pytest.mark.system
def test_run_mcap_has_an_indexed_summary_section(run_dir):
    s = _summary(run_dir / "run.mcap")
    assert s is not None and s.statistics is not None
    assert s.chunk_indexes and s.statistics.message_count > 0
    assert len(s.channels) >= 6


@pytest.mark.system
def test_one_laser_scan_per_robot_per_scan_tick_in_its_sensor_frame(run_dir):
    counts, schemas = _topic_counts(run_dir / "run.mcap"), _schema_of(run_dir / "run.mcap")
    for k in range(N_ROBOTS):
        assert schemas[f"/robot_{k}/scan"] == "foxglove.LaserScan"
        assert counts[f"/robot_{k}/scan"] == N_TICKS + 1
    with open(run_dir / "run.mcap", "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/robot_1/scan"]):
            assert b"sensor_1" in msg.data      # the frame_id (protobuf string field)
            break


@pytest.mark.system
def test_robot_poses_are_frame_transforms_of_every_tick_and_the_truth_matches_truth_csv(run_dir):
    from deploy.record.mcap_read import open_recording, truth_arrays
    from deploy.analysis.summary import read_truth_csv
    path = run_dir / "run.mcap"
    counts, schemas = _topic_counts(path), _schema_of(path)
    assert schemas["/tf"] == "foxglove.FrameTransforms" and counts["/tf"] == N_TICKS + 1
    assert schemas["/scene"] == "foxglove.SceneUpdate" and counts["/scene"] >= 2
    with open(path, "rb") as f:
        _, _, msg = next(make_reader(f).iter_messages(topics=["/tf"]))
    for k in range(N_ROBOTS):
        assert f"robot_{k}".encode() in msg.data and f"sensor_{k}".encode() in msg.data
    t, P, V = truth_arrays(open_recording(path))
    t_csv, P_csv, V_csv = read_truth_csv(run_dir / "truth.csv")
    assert np.array_equal(P, P_csv) and np.array_equal(V, V_csv) and np.allclose(t, t_csv, atol=1e-9)


@pytest.mark.system
def test_json_channels_events_and_attachments_make_the_file_self_contained(run_dir):
    from deploy.record.mcap_read import json_messages, open_recording
    rec = open_recording(run_dir / "run.mcap")
    schemas = _schema_of(run_dir / "run.mcap")
    for k in range(N_ROBOTS):
        assert schemas[f"/robot_{k}/cmd"] == "shoreline.ForceCommand"
        assert schemas[f"/robot_{k}/peer"] == "shoreline.PeerObservation"
        assert schemas[f"/robot_{k}/telemetry"] == "shoreline.Telemetry"
        assert rec.attachments[f"agent-{k}.params.json"] == (run_dir / f"agent-{k}.params.json").read_bytes()
    assert schemas["/events"] == "foxglove.Log" and schemas["/supervisor"] == "shoreline.ModeChange"
    assert json.loads(rec.attachments["scenario.json"]) == json.loads((run_dir / "scenario.json").read_text())
    assert rec.metadata["clock"] == "lockstep" and rec.metadata["raw_encoding"] == "shoreline-msgpack"
    tel = [m for m in json_messages(rec, "/robot_0/telemetry") if m["tick"] >= 0 and "d_c" in m["estimates"]]
    assert tel and all(m["estimates"]["Z_m"] > 0 for m in tel)
    modes = {m["mode"] for m in json_messages(rec, "/supervisor")}
    assert "active" in modes


@pytest.mark.system
def test_raw_channels_hold_the_exact_signed_envelopes(run_dir):
    """Every command the world received is on its raw channel as sent: tag and envelope, verifiable."""
    from deploy.record.mcap_read import open_recording, raw_messages
    rec = open_recording(run_dir / "run.mcap")
    ring = KeyRing.load(run_dir / "keys", "world")
    dec = Decoder()
    raws = [m for m in raw_messages(rec) if m.key.endswith("/robot/0/cmd")]
    assert len(raws) >= N_TICKS
    for m in raws:
        d = dec.decode(split(m.data))
        assert d is not None and d.src == "agent/0" and ring.verify(m.data, d.src) is None
    assert [m.seq for m in raws] == sorted(m.seq for m in raws)


def test_the_foxglove_layout_is_valid_json_with_a_3d_panel_and_plots_of_dc_z_and_s():
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    assert any(p.startswith("3D!") for p in panels)
    paths = [s["value"] for p, cfg in panels.items() if p.startswith("Plot!") for s in cfg["paths"]]
    for wanted in (".estimates.d_c", ".estimates.Z_m", ".estimates.s[0]"):
        assert any(wanted in p and p.startswith("/robot_") for p in paths), wanted


@pytest.mark.system
def test_plot_redraws_figs_3_to_5_from_the_mcap_and_from_the_run_directory(run_dir, tmp_path):
    for source, out in ((run_dir / "run.mcap", tmp_path / "from_mcap"), (run_dir, tmp_path / "from_dir")):
        res = shoreline("plot", str(source), "--out", str(out))
        assert res.returncode == 0, res.stderr
        for name in ("fig3.png", "fig4.png", "fig5.png"):
            assert (out / name).stat().st_size > 0


@pytest.mark.parametrize("what", ["missing", "not_mcap", "empty_dir"])
@pytest.mark.system
def test_plot_of_bad_input_is_one_line_and_exit_2(tmp_path, what):
    target = {"missing": tmp_path / "nope", "not_mcap": tmp_path / "x.mcap", "empty_dir": tmp_path}[what]
    if what == "not_mcap":
        target.write_text("hello")
    res = shoreline("plot", str(target))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


@pytest.mark.system
def test_replay_gives_identical_commands_for_every_agent_of_a_lockstep_recording(run_dir):
    for k in range(N_ROBOTS):
        res = shoreline("replay", str(run_dir / "run.mcap"), "--agent", str(k))
        assert res.returncode == 0, res.stdout + res.stderr
        line = res.stdout.strip()
        assert "0 mismatches" in line and "identical, bit for bit" in line and "tags not checked" not in line, line
        assert f"{N_TICKS + 1} ticks compared" in line or f"{N_TICKS} ticks compared" in line, line


def _copy_with_one_command_changed(src: Path, dst: Path, robot: int, tick: int, ring: KeyRing) -> None:
    """The recording with robot's command of ``tick`` altered by one ulp in x and re-signed (a recording
    whose firmware would now disagree with what it says was commanded)."""
    dec = Decoder()
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        schema_ids, channel_ids = {}, {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            if ch.id not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            data = msg.data
            if ch.topic.endswith(f"/robot/{robot}/cmd"):
                d = dec.decode(split(data))
                if d.msg.tick == tick:
                    body = d.msg
                    fx, fy = body.force_body_n
                    changed = type(body)(body.robot_id, body.tick, body.t_us, (float(np.nextafter(fx, np.inf)), fy),
                                         body.mode)
                    data = ring.sign(encode(changed, d.src, d.seq))
            w.add_message(channel_ids[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()


@pytest.mark.system
def test_replay_reports_a_tampered_recording_as_a_mismatch(run_dir, tmp_path):
    (tmp_path / "keys").symlink_to(run_dir / "keys")
    tampered = tmp_path / "run.mcap"
    _copy_with_one_command_changed(run_dir / "run.mcap", tampered, 1, 100, KeyRing.load(run_dir / "keys", "agent/1"))
    res = shoreline("replay", str(tampered), "--agent", "1")
    assert res.returncode == 1, res.stdout + res.stderr
    assert "1 mismatches" in res.stdout and "first mismatch: tick 100" in res.stdout, res.stdout


@pytest.mark.parametrize("what", ["missing", "not_mcap", "agent_out_of_range", "negative_agent"])
@pytest.mark.system
def test_replay_of_bad_input_is_one_line_and_exit_2(run_dir, tmp_path, what):
    args = {"missing": [str(tmp_path / "nope.mcap"), "--agent", "0"],
            "not_mcap": [str(run_dir / "truth.csv"), "--agent", "0"],
            "agent_out_of_range": [str(run_dir / "run.mcap"), "--agent", str(N_ROBOTS)],
            "negative_agent": [str(run_dir / "run.mcap"), "--agent", "-1"]}[what]
    res = shoreline("replay", *args)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and res.stderr.startswith("shoreline: error: replay:"), res.stderr


@pytest.mark.system
def test_standalone_record_joins_a_run_and_no_mcap_turns_the_launchers_recording_off(tmp_path):
    run_id = f"join-{time.time_ns() % 10**9}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "joined.mcap"
    recorder = subprocess.Popen([sys.executable, "-m", "deploy.cli", "record", "--run-id", run_id, "--connect", endpoint,
                                 "--out", str(out), "--scenario", str(SHORT)], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        res = shoreline("run", str(SHORT), *DURATION, "--no-mcap", "--run-id", run_id, "--listen", endpoint,
                        "--out", str(tmp_path / "run"), "--no-progress")
        assert res.returncode == 0, res.stdout + res.stderr
        assert not (tmp_path / "run" / "run.mcap").exists() and "run.mcap:" not in res.stdout
        text, _ = recorder.communicate(timeout=60)     # it ends when the run's world has gone
        assert recorder.returncode == 0, text
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    counts = _topic_counts(out)
    assert counts.get("/robot_0/scan", 0) > N_TICKS // 2 and counts.get("/tf", 0) > N_TICKS // 2, counts
    assert _summary(out).statistics.message_count > 0


def test_ground_truth_sensor_headings_are_optional_and_round_trip():
    from protocol.messages import GroundTruth
    P = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    m = GroundTruth(3, 60000, P, -P, (0.1, -2.0, 3.0))
    d = Decoder(expect=GroundTruth).decode(encode(m, "world", 1))
    assert d.msg == m and d.msg.sensor_headings_lab_rad == (0.1, -2.0, 3.0)
    old = m.to_body()
    del old["sensor_headings_lab_rad"]                       # a sender from before the field was added
    assert GroundTruth.from_body(old).sensor_headings_lab_rad == ()
    with pytest.raises(ValueError, match="sensor_headings_lab_rad"):
        GroundTruth(3, 60000, P, -P, (0.1, 0.2))


def test_desired_formation_has_the_plan_shape_at_the_plan_distance():
    from agent.shape import shape_from_positions
    from deploy.record.record import desired_formation_lab
    from world.geometry import Obstacle
    ob = Obstacle.ellipse((0.0, 0.0), (10.0, 5.0))
    P = np.array([[-14.0, 1.0], [-14.0, -1.0], [-13.0, 0.0]])
    s0 = [2.0, 2.0, np.pi / 3]
    D = desired_formation_lab(P, s0, 2.3, ob)
    assert np.allclose(shape_from_positions(D), s0, atol=1e-12)
    assert ob.distances(D.mean(axis=0))[0] == pytest.approx(2.3, abs=1e-9)


@pytest.mark.system
@pytest.mark.realtime_policy
def test_replay_of_a_real_time_recording_reports_agreement_labelled_as_not_bit_identical(tmp_path):
    out = tmp_path / "rt"
    res = shoreline("run", str(SHORT), *DURATION, "--clock", "realtime", "--out", str(out), "--no-progress",
                    "--run-id", f"rt-{time.time_ns() % 10**9}", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}")
    assert (out / "run.mcap").is_file(), res.stdout + res.stderr
    rep = shoreline("replay", str(out / "run.mcap"), "--agent", "0")
    assert rep.returncode == 0, rep.stdout + rep.stderr
    line = rep.stdout.strip()
    assert "real-time recording: agreement only, not expected bit-identical" in line and "ticks compared" in line, line


def _layout_topics(layout: dict) -> set[str]:
    """Every topic a layout names: any string value that starts with "/" (a message path's topic is the
    part before its first "."), except the 3-D panel's "publish" targets (what a click would send)."""
    found: set[str] = set()

    def walk(x, key=None):
        if key == "publish":
            return
        if isinstance(x, dict):
            for k, v in x.items():
                if isinstance(k, str) and k.startswith("/"):
                    found.add(k.split(".")[0])
                walk(v, k)
        elif isinstance(x, list):
            for v in x:
                walk(v, key)
        elif isinstance(x, str) and x.startswith("/"):
            found.add(x.split(".")[0])

    walk(layout)
    return found


@pytest.mark.system
def test_a_hexagon6_run_writes_a_layout_for_six_robots_whose_every_topic_is_in_its_recording(tmp_path):
    """The bundled six-robot scenario, 2 s: the run directory's foxglove-layout.json names a scan and a
    mode row for robots 0..5, every topic it names is a channel of run.mcap, and no /raw/ channel."""
    out = tmp_path / "hex"
    res = shoreline("run", "hexagon6", "--set", "run.duration_s=2", "--out", str(out), "--no-progress", "--no-figures")
    assert res.returncode in (0, 4), res.stdout + res.stderr       # (2 s of a 10 s segment: missed is fine)
    layout = json.loads((out / "foxglove-layout.json").read_text())
    topics = _layout_topics(layout)
    assert {f"/robot_{k}/scan" for k in range(6)} | {f"/robot_{k}/telemetry" for k in range(6)} <= topics, topics
    assert not any(t.startswith("/raw/") for t in topics)
    channels = set(_topic_counts(out / "run.mcap"))
    assert topics <= channels, f"named by the layout, not in run.mcap: {sorted(topics - channels)}"
    modes = layout["configById"]["StateTransitions!modes"]["paths"]
    assert [p["value"] for p in modes] == [f"/robot_{k}/telemetry.mode" for k in range(6)]
    assert "Foxglove layout" in res.stdout
