"""The run recorder: every message of a run into one MCAP file (``run.mcap``) that Foxglove opens and
``shoreline replay`` feeds back.

Where it runs: inside the launcher process (``deploy.run.launcher``), on the launcher's Bus session, or
standalone (``shoreline record``) joining a running run. One raw Zenoh subscription on ``{run}/**``
hears everything; its callback only appends ``(receive ns, key, bytes)`` to a deque (no Zenoh call, no
blocking). A writer thread decodes, converts and writes; ``close`` (main flow) drains what is left,
writes the attachments and the world's events, and finishes the file (summary section with indexes:
the ``mcap`` writer's default).

Channels (log time = the message's simulated time ``t_us``, the same base for every channel):

* ``/robot_K/scan``: ``foxglove.LaserScan`` in frame ``sensor_K``, one per robot per scan tick;
  intensities carry the scan labels (−2 boundary, −1 no return, k robot k);
* ``/tf``: ``foxglove.FrameTransforms`` lab → ``robot_K`` (position) and lab → ``sensor_K`` (position,
  sensor heading), from the ground truth of every tick;
* ``/scene``: ``foxglove.SceneUpdate``: the obstacle outline and the robot discs (once; the discs are
  locked to ``robot_K``), and the desired formation (every ``FORMATION_EVERY_TICKS``): the plan's shape
  ρ(s⁰), best-rotated onto the robots (2-D Kabsch), at d⁰ from the boundary point closest to the COM;
* JSON channels: ``/robot_K/cmd``, ``/robot_K/peer``, ``/robot_K/telemetry`` (estimates with Z(s) added
  as ``Z_m``), ``/supervisor`` (mode changes), ``/truth`` (lab state and true Z every tick: what
  ``shoreline plot`` reads back; true d_c every ``FORMATION_EVERY_TICKS``);
* ``/events``: ``foxglove.Log``, one per ``events.jsonl`` record;
* ``/raw/<key>``: every sample as received (tag + msgpack envelope), ``message_encoding``
  ``shoreline-msgpack``, the key in the channel's metadata; the MCAP ``sequence`` is the arrival index
  (one counter across the raw channels), ``publish_time`` the recorder's wall clock at arrival.

Metadata ``shoreline`` (run id, clock, robots, format) and attachments (``scenario.json``, every
``agent-K.params.json``) make the file self-contained for plotting and replay.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

import foxglove.messages as fm
import numpy as np
from mcap.writer import CompressionType, Writer

from agent.shape import body_positions, shape_from_positions
from deploy.params import error_line, load_scenario_file
from protocol.auth import KeyRing, split
from protocol.bus import Bus
from protocol.codec import Decoder
from protocol.keys import Keys
from protocol.messages import GroundTruth, Scan
from protocol.signals import on_stop_signals
from protocol.scenario import Scenario, formation_size, scenario_to_dict, segment_index
from protocol.zenoh_config import add_cli_arguments, config_from_args
from world.node import obstacle_from_scenario

RAW_ENCODING = "shoreline-msgpack"
RAW_PREFIX = "/raw/"
FORMAT_VERSION = "1"
FORMATION_EVERY_TICKS = 5          # desired-formation scene updates: 10 Hz at 50 Hz ticks
QUIET_S = 0.3                      # drain: no sample for this long means nothing is in flight
DRAIN_TIMEOUT_S = 5.0
WRITER_POLL_S = 0.01

__all__ = ["Recorder", "laser_scan", "frame_transforms", "static_scene", "desired_formation_lab",
           "formation_scene", "event_log", "json_safe", "RAW_ENCODING", "RAW_PREFIX"]


# --------------------------------------------------------------------------------------------
# Pure conversions: protocol messages → Foxglove well-known schemas and JSON.

def _stamp(t_us: int) -> fm.Timestamp:
    t_us = max(int(t_us), 0)
    return fm.Timestamp(sec=t_us // 1_000_000, nsec=(t_us % 1_000_000) * 1000)


def _quat_z(angle_rad: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(angle_rad / 2), w=math.cos(angle_rad / 2))


def _vec(x: float, y: float, z: float = 0.0) -> fm.Vector3:
    return fm.Vector3(x=float(x), y=float(y), z=float(z))


def _pose(x: float = 0.0, y: float = 0.0, angle_rad: float = 0.0) -> fm.Pose:
    return fm.Pose(position=_vec(x, y), orientation=_quat_z(angle_rad))


def laser_scan(m: Scan) -> fm.LaserScan:
    """The scan in its own sensor frame ``sensor_K``; labels as intensities (none for a ranges-only scan)."""
    end = m.angle_min_rad + m.angle_increment_rad * (m.n_rays - 1)
    return fm.LaserScan(timestamp=_stamp(m.t_us), frame_id=f"sensor_{m.robot_id}", pose=_pose(),
                        start_angle=m.angle_min_rad, end_angle=end, ranges=m.ranges_m.astype(float).tolist(),
                        intensities=[] if m.labels is None else m.labels.astype(float).tolist())


def frame_transforms(m: GroundTruth) -> fm.FrameTransforms:
    """lab → robot_K (translation only: a point robot has no attitude) and lab → sensor_K (its sensor
    heading, when the truth carries it)."""
    ts = _stamp(m.t_us)
    tfs = []
    for k, (x, y) in enumerate(m.positions_lab_m):
        tfs.append(fm.FrameTransform(timestamp=ts, parent_frame_id="lab", child_frame_id=f"robot_{k}",
                                     translation=_vec(x, y), rotation=_quat_z(0.0)))
        if m.sensor_headings_lab_rad:
            tfs.append(fm.FrameTransform(timestamp=ts, parent_frame_id="lab", child_frame_id=f"sensor_{k}",
                                         translation=_vec(x, y), rotation=_quat_z(m.sensor_headings_lab_rad[k])))
    return fm.FrameTransforms(transforms=tfs)


def _color(k: int, a: float = 1.0) -> fm.Color:
    # matplotlib for its palette only, when a scene is drawn: the recorder's import stays light
    from matplotlib import colormaps
    r, g, b, _ = colormaps["tab10"](k % 10)
    return fm.Color(r=r, g=g, b=b, a=a)


def static_scene(vertices_lab_m: np.ndarray, n_robots: int, radius_m: float) -> fm.SceneUpdate:
    """The obstacle outline (lab frame) and one disc per robot, locked to its frame ``robot_K``; both
    stay until replaced (lifetime 0)."""
    pts = [fm.Point3(x=float(x), y=float(y), z=0.0) for x, y in vertices_lab_m]
    outline = fm.SceneEntity(timestamp=_stamp(0), frame_id="lab", id="obstacle", frame_locked=False,
                             lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, pose=_pose(),
                                                     thickness=0.05, scale_invariant=False, points=pts,
                                                     color=fm.Color(r=0.3, g=0.3, b=0.3, a=1.0))])
    discs = [fm.SceneEntity(timestamp=_stamp(0), frame_id=f"robot_{k}", id=f"robot_{k}", frame_locked=True,
                            cylinders=[fm.CylinderPrimitive(pose=_pose(), size=_vec(2 * radius_m, 2 * radius_m, 0.05),
                                                            bottom_scale=1.0, top_scale=1.0, color=_color(k))])
             for k in range(n_robots)]
    return fm.SceneUpdate(entities=[outline, *discs])


def desired_formation_lab(P_lab: np.ndarray, s0, d0_m: float, closest) -> np.ndarray:
    """Where the plan wants the robots (N, 2), lab frame: the shape ρ(s⁰) rotated onto the robots' actual
    configuration (the rotation minimising Σ|R ρ_i − (r_i − r_c)|², 2-D Kabsch; the plan fixes no
    orientation) with its COM at d⁰ along the outward normal of the boundary point closest to the COM.
    ``closest``: that (point, outward normal), or the obstacle to find it on."""
    P = np.asarray(P_lab, dtype=float)
    com = P.mean(axis=0)
    rho, _ = body_positions(np.asarray(s0, dtype=float))
    q = P - com
    theta = math.atan2(float(np.sum(rho[:, 0] * q[:, 1] - rho[:, 1] * q[:, 0])), float(np.sum(rho * q)))
    c, s = math.cos(theta), math.sin(theta)
    point, normal = (closest[0], closest[1]) if isinstance(closest, tuple) else closest.closest_point(com)[::2]
    return np.asarray(point) + d0_m * np.asarray(normal) + rho @ np.array([[c, s], [-s, c]])


def formation_scene(t_us: int, desired_lab_m: np.ndarray, lifetime_us: int) -> fm.SceneUpdate:
    """The desired formation as a dashed-looking closed polygon in the lab frame."""
    pts = [fm.Point3(x=float(x), y=float(y), z=0.02) for x, y in desired_lab_m]
    ent = fm.SceneEntity(timestamp=_stamp(t_us), frame_id="lab", id="formation_desired", frame_locked=False,
                         lifetime=fm.Duration(sec=lifetime_us // 1_000_000, nsec=(lifetime_us % 1_000_000) * 1000),
                         lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, pose=_pose(), thickness=0.03,
                                                 scale_invariant=False, points=pts,
                                                 color=fm.Color(r=0.85, g=0.1, b=0.1, a=0.8))])
    return fm.SceneUpdate(entities=[ent])


_WARN_EVENTS = ("collision", "watchdog_zero", "agent_lost", "command_timeout", "stopped_early")


def event_log(rec: dict) -> fm.Log:
    """One ``events.jsonl`` record as a Foxglove log line (warnings for faults)."""
    name = str(rec.get("event", "?"))
    rest = {k: v for k, v in rec.items() if k not in ("t", "event", "source")}
    level = fm.LogLevel.Warning if name in _WARN_EVENTS else fm.LogLevel.Info
    t_us = int(round(float(rec.get("t", 0.0)) * 1e6))
    return fm.Log(timestamp=_stamp(t_us), level=level, message=f"{name} {json.dumps(json_safe(rest))}",
                  name=str(rec.get("source", "world")), file="events.jsonl", line=0)


def json_safe(x):
    """JSON has no NaN or infinity: they become null (recursively)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.floating, np.integer)):
        return json_safe(x.item())
    return x


def _schema(title: str, props: dict) -> bytes:
    return json.dumps({"title": title, "type": "object", "properties": props}).encode()


_NUM, _INT, _STR = {"type": "number"}, {"type": "integer"}, {"type": "string"}
_NUMS = {"type": "array", "items": _NUM}
JSON_SCHEMAS = {
    "shoreline.ForceCommand": _schema("shoreline.ForceCommand", {
        "robot_id": _INT, "tick": _INT, "t_us": _INT, "force_body_n": _NUMS, "mode": _STR}),
    "shoreline.PeerObservation": _schema("shoreline.PeerObservation", {
        "robot_id": _INT, "tick": _INT, "t_us": _INT, "valid": {"type": "boolean"}, "occluded": {"type": "boolean"},
        "positions_tangent_m": _NUMS, "var_centre_m2": _NUMS, "var_normal_rad2": _NUM, "var_distance_m2": _NUM,
        "curvature_tangent_1_m": _NUM, "var_curvature_1_m2": _NUM, "speed_m_s": _NUM, "force_tick": _INT,
        "force_tangent_n": _NUMS, "force_valid": {"type": "boolean"}}),
    "shoreline.Telemetry": _schema("shoreline.Telemetry", {
        "robot_id": _INT, "tick": _INT, "t_us": _INT, "mode": _STR,
        "estimates": {"type": "object", "properties": {"d_c": _NUM, "Z_m": _NUM, "s": _NUMS, "s_dot": _NUMS,
                                                       "phi_c": _NUM, "kappa_c": _NUM, "V_A": _NUM}},
        "counters": {"type": "object"}, "loops": {"type": "object"}}),
    "shoreline.ModeChange": _schema("shoreline.ModeChange", {
        "robot_id": _INT, "tick": _INT, "t_us": _INT, "mode": _STR, "previous": _STR}),
    "shoreline.Truth": _schema("shoreline.Truth", {
        "tick": _INT, "t_us": _INT, "positions_lab_m": {"type": "array", "items": _NUMS},
        "velocities_lab_m_s": {"type": "array", "items": _NUMS}, "sensor_headings_lab_rad": _NUMS,
        "d_c_m": _NUM, "Z_m": _NUM, "s": _NUMS}),
}


# --------------------------------------------------------------------------------------------

class _McapFile:
    """The mcap writer with schemas and channels registered on first use (not thread-safe: one writer
    thread, then the closing main flow)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self.w = Writer(self._f, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="shoreline")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self.w.register_schema(name, encoding, data)
        return self._schemas[name]

    def channel(self, topic: str, encoding: str, schema: tuple[str, str, bytes] | None,
                metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = 0 if schema is None else self._schema_id(*schema)
            cid = self._channels[topic] = self.w.register_channel(topic, encoding, sid, metadata or {})
        return cid

    def foxglove(self, topic: str, msg, t_us: int) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            sch = type(msg).get_schema()
            cid = self.channel(topic, "protobuf", (sch.name, sch.encoding, bytes(sch.data)))
        self._add(topic, cid, t_us, msg.encode())

    def json(self, topic: str, schema_name: str, obj: dict, t_us: int) -> None:
        cid = self.channel(topic, "json", (schema_name, "jsonschema", JSON_SCHEMAS[schema_name]))
        text = json.dumps(obj, separators=(",", ":"))
        if "NaN" in text or "Infinity" in text:      # rare (a robot not seen): strict JSON has no NaN
            text = json.dumps(json_safe(obj), separators=(",", ":"))
        self._add(topic, cid, t_us, text.encode())

    def raw(self, key: str, data: bytes, t_us: int, rx_ns: int, seq: int) -> None:
        topic = RAW_PREFIX + key
        cid = self.channel(topic, RAW_ENCODING, None, {"zenoh_key": key})
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.w.add_message(cid, max(int(t_us), 0) * 1000, data, rx_ns, seq)

    def _add(self, topic: str, cid: int, t_us: int, data: bytes) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        ns = max(int(t_us), 0) * 1000
        self.w.add_message(cid, ns, data, ns)

    def close(self) -> int:
        self.w.finish()
        self._f.close()
        return self.path.stat().st_size


class Recorder:
    """Records one run into ``path``. ``listen(bus)`` subscribes; ``close()`` (main flow, after the Bus is
    closed or the run has ended) drains and finishes the file.

    ``scenario``: for the scene (obstacle, discs, desired formation) and the ``/truth`` d_c, Z; without it
    those are left out. ``verify(raw, src)``: the keyring's tag check (``KeyRing.verify``); messages that
    fail it are kept on their raw channel only."""

    def __init__(self, path: Path, run_id: str, scenario: Scenario | None = None,
                 verify: Callable[[bytes, str], str | None] | None = None, clock: str | None = None):
        self.keys = Keys(run_id)
        self.sc = scenario
        self.verify = verify
        self.clock = clock or (scenario.run.clock if scenario is not None else "unknown")
        self._file = _McapFile(path)
        self._q: deque = deque()
        self._last_rx = time.monotonic()
        self._stop = threading.Event()
        self._attachments: list[tuple[str, str, bytes]] = []
        self._decoder = Decoder()
        self._seq = 0
        self._t_us = 0
        self._modes: dict[int, str] = {}
        self.counters = {"heard": 0, "raw": 0, "undecoded": 0, "unverified": 0, "convert_errors": 0}
        self.heard_src: set[str] = set()
        self._heard_cond = threading.Condition()
        self._obstacle = None
        if scenario is not None:
            self._obstacle = obstacle_from_scenario(scenario)
            self._file.foxglove("/scene", static_scene(self._obstacle.vertices_m, scenario.n_robots,
                                                       scenario.robots.radius_m), 0)
            self.attach("scenario.json", json.dumps(scenario_to_dict(scenario), indent=2).encode())
        self.writer_cpu_s = 0.0
        self._thread = threading.Thread(target=self._writer, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- input (Zenoh callback thread: append only) ---------------------------------------------
    def on_sample(self, key: str, data: bytes) -> None:
        self._q.append((time.time_ns(), key, data))
        self._last_rx = time.monotonic()

    def listen(self, bus) -> None:
        bus.subscribe_raw(f"{self.keys.run_id}/**", self.on_sample)

    def attach(self, name: str, data: bytes, media_type: str = "application/json") -> None:
        """Store ``data`` as an MCAP attachment (written at close)."""
        self._attachments.append((name, media_type, bytes(data)))

    def wait_heard(self, sources: list[str], timeout_s: float) -> bool:
        """Wait until a message of every named sender (``agent/K``, ``world``) was heard: evidence that
        Zenoh routes them here (ZENOH-NOTES: a new peer is not linked to everyone at once)."""
        deadline = time.monotonic() + timeout_s
        with self._heard_cond:
            while not set(sources) <= self.heard_src:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._heard_cond.wait(min(left, 0.05))
            return True

    def wait_quiet(self, quiet_s: float = QUIET_S, timeout_s: float = DRAIN_TIMEOUT_S) -> bool:
        """Wait until no sample has arrived for ``quiet_s`` and the queue is written: nothing in flight."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._q or time.monotonic() - self._last_rx < quiet_s:
                self._stop.wait(0.02)
                continue
            return True
        return False

    # -- writer thread ----------------------------------------------------------------------------
    def _writer(self) -> None:
        try:
            while True:
                while self._q:
                    self._write_one(*self._q.popleft())
                if self._stop.is_set():
                    return
                self._stop.wait(WRITER_POLL_S)
        finally:
            self.writer_cpu_s = time.thread_time()   # this thread's CPU: decoding, converting, compressing

    def _write_one(self, rx_ns: int, key: str, data: bytes) -> None:
        self.counters["heard"] += 1
        env = split(data)
        tagged = env is not None
        e = self._decoder.envelope(env if tagged else data)   # envelope only: JSON channels take the plain body
        body = e[4] if e is not None else {}
        tick, t_us = body.get("tick", -1), body.get("t_us")
        if e is not None and type(tick) is int and tick >= 0 and type(t_us) is int:
            if e[0] in ("clock", "speed", "scan"):
                self._t_us = max(self._t_us, t_us)
        else:
            t_us = self._t_us    # run control, hellos, junk: at the recorder's current simulated time
        self._file.raw(key, data, t_us, rx_ns, self._seq)
        self._seq += 1
        self.counters["raw"] += 1
        if e is None:
            self.counters["undecoded"] += 1
            return
        typ, version, src, _, _, cls = e
        if self.verify is not None and (not tagged or self.verify(data, src) is not None):
            self.counters["unverified"] += 1
            return
        with self._heard_cond:
            if src not in self.heard_src:
                self.heard_src.add(src)
                self._heard_cond.notify_all()
        try:
            self._derive(typ, body, lambda: cls.from_body(body, version))
        except Exception:  # noqa: BLE001 - a bad message must not stop the recording
            self.counters["convert_errors"] += 1

    def _derive(self, typ: str, body: dict, message: Callable) -> None:
        """Derived channels of one verified message: its ``body`` as sent for the JSON channels, the parsed
        ``message()`` where arrays are needed (scan, truth)."""
        f = self._file
        if typ == "scan":
            m = message()
            f.foxglove(f"/robot_{m.robot_id}/scan", laser_scan(m), m.t_us)
        elif typ == "ground_truth":
            self._truth(message())
        elif typ == "force_command":
            k = int(body["robot_id"])
            f.json(f"/robot_{k}/cmd", "shoreline.ForceCommand", body, body["t_us"])
            self._mode(k, body["tick"], body["t_us"], body["mode"])
        elif typ == "peer_observation" and body["tick"] >= 0:
            f.json(f"/robot_{int(body['robot_id'])}/peer", "shoreline.PeerObservation", body, body["t_us"])
        elif typ == "telemetry":
            k = int(body["robot_id"])
            s = body["estimates"].get("s")
            if isinstance(s, list) and len(s) >= 3:
                body = dict(body, estimates=dict(body["estimates"], Z_m=formation_size(s)))
            f.json(f"/robot_{k}/telemetry", "shoreline.Telemetry", body, body["t_us"])
            if body["tick"] >= 0:
                self._mode(k, body["tick"], body["t_us"], body["mode"])

    def _mode(self, k: int, tick: int, t_us: int, mode: str) -> None:
        prev = self._modes.get(k)
        if prev != mode:
            self._modes[k] = mode
            self._file.json("/supervisor", "shoreline.ModeChange",
                            {"robot_id": k, "tick": tick, "t_us": t_us, "mode": mode, "previous": prev or ""}, t_us)

    def _truth(self, m: GroundTruth) -> None:
        f = self._file
        f.foxglove("/tf", frame_transforms(m), m.t_us)
        body = m.to_body()
        P = m.positions_lab_m
        if P.shape[0] >= 3:
            s = shape_from_positions(P)
            body.update(s=s.tolist(), Z_m=formation_size(s))
        if self._obstacle is not None and m.tick % FORMATION_EVERY_TICKS == 0:
            # the exact closest point costs ~0.5 ms: true d_c and the desired formation at 10 Hz only
            point, d_c, normal, _ = self._obstacle.closest_point(P.mean(axis=0))
            body["d_c_m"] = d_c
            seg = self.sc.plan[segment_index([g.t_start_s for g in self.sc.plan], m.t_us * 1e-6)]
            tick_us = 1e6 / self.sc.physics.tick_hz
            f.foxglove("/scene", formation_scene(m.t_us, desired_formation_lab(P, seg.s, seg.dc_m, (point, normal)),
                                                 int(2 * FORMATION_EVERY_TICKS * tick_us)), m.t_us)
        f.json("/truth", "shoreline.Truth", body, m.t_us)

    # -- end (main flow) --------------------------------------------------------------------------
    def close(self, events_path: Path | None = None) -> dict:
        """Stop the writer after it has written everything queued, add the events, attachments and metadata,
        finish the file. Returns {path, bytes, messages, channels, counters}."""
        self._stop.set()
        self._thread.join()
        while self._q:
            self._write_one(*self._q.popleft())
        f = self._file
        if events_path is not None and Path(events_path).exists():
            for line in Path(events_path).read_text(encoding="utf-8").splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                f.foxglove("/events", event_log(rec), int(round(float(rec.get("t", 0.0)) * 1e6)))
        now = time.time_ns()
        for name, media, data in self._attachments:
            f.w.add_attachment(create_time=now, log_time=0, name=name, media_type=media, data=data)
        meta = {"format": FORMAT_VERSION, "run_id": self.keys.run_id, "clock": self.clock,
                "raw_encoding": RAW_ENCODING,
                "raw_sequence": "arrival order at the recorder, one counter over all raw channels"}
        if self.sc is not None:
            meta.update(n_robots=str(self.sc.n_robots), tick_hz=repr(self.sc.physics.tick_hz))
        f.w.add_metadata("shoreline", meta)
        n_msgs = sum(f.counts.values())
        size_b = f.close()
        return {"path": str(f.path), "bytes": size_b, "messages": n_msgs, "channels": len(f._channels),
                "writer_cpu_s": round(self.writer_cpu_s, 3), "counters": dict(self.counters)}


# --------------------------------------------------------------------------------------------
# ``shoreline record``: join a running run and record it until its world is gone.

WORLD_WAIT_S = 60.0


def main(argv: list[str] | None = None) -> int:
    """``shoreline record --run-id ID --connect ENDPOINT --out FILE``: records from the moment it has joined
    until the run's world has gone (its liveliness token) or SIGINT/SIGTERM."""


    class _Parser(argparse.ArgumentParser):
        def error(self, message: str):  # one line, exit status 2
            raise ValueError(f"{self.prog}: {message}")

    ap = _Parser(prog="shoreline record", description="join a running run and record it into an MCAP file")
    ap.add_argument("--run-id", required=True, help="the run's id (first segment of its keys)")
    ap.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    ap.add_argument("--scenario", type=Path, default=None,
                    help="the run's scenario (TOML or scenario.json): adds the scene, true d_c and Z")
    ap.add_argument("--key-dir", type=Path, default=None, help="the run's keys: only verified messages are decoded")
    ap.add_argument("--wait-s", type=float, default=WORLD_WAIT_S, help="how long to wait for the run's world")
    add_cli_arguments(ap)
    try:
        args = ap.parse_args(argv)
        keys = Keys(args.run_id)
        sc = None
        if args.scenario is not None:
            sc = load_scenario_file(args.scenario)
        keyring = None
        if args.key_dir is not None:
            keyring = KeyRing.load(args.key_dir, "launcher")   # for its peers' keys: the recorder signs nothing
        zconf = config_from_args(args)
    except Exception as exc:  # noqa: BLE001 - ValueError, ScenarioError: bad input
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(error_line(msg if msg.startswith("shoreline") else f"shoreline record: {msg}"), file=sys.stderr)
        return 2
    stop = threading.Event()
    on_stop_signals(lambda _sig: stop.set(), (signal.SIGINT, signal.SIGTERM))   # (no lock in the handler)
    bus = Bus(zconf, "recorder", None)
    rec = None
    code = 0
    try:
        rec = Recorder(args.out, args.run_id, sc, verify=keyring.verify if keyring else None)
        rec.listen(bus)
        live = bus.liveliness(keys.alive_world)
        if not live.wait_for([keys.alive_world], args.wait_s):
            print(f"shoreline: error: record: no world of run {args.run_id!r} within {args.wait_s:g} s", file=sys.stderr)
            code = 1
        while code == 0 and not stop.is_set() and keys.alive_world in live.snapshot():
            stop.wait(0.1)
        rec.wait_quiet()
    finally:
        bus.close()
        if rec is not None:
            info = rec.close()
            print(f"{info['path']}: {info['bytes'] / 1e6:.2f} MB, {info['messages']} messages on "
                  f"{info['channels']} channels")
    return code
