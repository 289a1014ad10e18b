"""Reading a ``run.mcap`` back (written by ``deploy.record.record``): its metadata, attachments, the JSON channels
(ground truth, telemetry) and the raw channels, with the ``mcap`` library's indexed reader.

Every failure to read is a :class:`RecordingError` with a one-line reason (missing file, not an MCAP,
no shoreline metadata, a missing channel), which the commands turn into exit status 2.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from protocol.scenario import ScenarioError, parse_scenario

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    pass


@dataclass
class RawMessage:
    """One sample as the recorder heard it: ``key`` (the concrete Zenoh key), the bytes, the arrival index."""

    seq: int
    key: str
    data: bytes
    log_time_ns: int


@dataclass
class Recording:
    path: Path
    metadata: dict[str, str]
    attachments: dict[str, bytes]
    topics: dict[str, int] = field(default_factory=dict)    # topic → message count (from the summary)
    schemas: dict[str, str] = field(default_factory=dict)   # topic → schema name

    def attachment_json(self, name: str):
        if name not in self.attachments:
            raise RecordingError(f"{self.path}: no attachment {name!r}")
        return json.loads(self.attachments[name])


def _reader(f):
    return make_reader(f)


def open_recording(path) -> Recording:
    """Metadata, attachments and the channel table of ``path`` (no messages read)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            r = _reader(f)
            summary = r.get_summary()
            meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
            atts = {a.name: bytes(a.data) for a in r.iter_attachments()}
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
            raise RecordingError(f"{path}: unreadable MCAP ({type(exc).__name__}: {str(exc)[:80]})") from None
    if "shoreline" not in meta:
        raise RecordingError(f"{path}: not a shoreline recording (no 'shoreline' metadata)")
    topics, schemas = {}, {}
    if summary is not None:
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in summary.channels.items():
            topics[ch.topic] = counts.get(cid, 0)
            sch = summary.schemas.get(ch.schema_id)
            schemas[ch.topic] = sch.name if sch is not None else ""
    return Recording(path, meta["shoreline"], atts, topics, schemas)


def iter_topic_messages(path, topics: list[str]):
    """(topic, log_time ns, bytes, channel metadata) of the given topics, in file order."""
    with open(path, "rb") as f:
        r = _reader(f)
        for _, ch, msg in r.iter_messages(topics=topics, log_time_order=False):
            yield ch.topic, msg.log_time, msg.data, ch.metadata, msg.sequence


def raw_messages(rec: Recording) -> list[RawMessage]:
    """Every raw sample, in the order the recorder heard them."""
    topics = [t for t in rec.topics if t.startswith("/raw/")]
    out = [RawMessage(seq, meta.get("zenoh_key", t[len("/raw/"):]), bytes(data), lt)
           for t, lt, data, meta, seq in iter_topic_messages(rec.path, topics)]
    out.sort(key=lambda m: m.seq)
    return out


def json_messages(rec: Recording, topic: str) -> list[dict]:
    if topic not in rec.topics:
        raise RecordingError(f"{rec.path}: no channel {topic!r}")
    return [json.loads(data) for _, _, data, _, _ in iter_topic_messages(rec.path, [topic])]


def scenario_of(rec: Recording):
    """The recorded scenario (attachment ``scenario.json``)."""
    try:
        return parse_scenario(rec.attachment_json("scenario.json"))
    except ScenarioError as exc:
        raise RecordingError(f"{rec.path}: scenario.json: {exc}") from None


def truth_arrays(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t s, P (T, N, 2), V (T, N, 2)) from the ``/truth`` channel, by tick (what truth.csv holds)."""
    rows = sorted(json_messages(rec, "/truth"), key=lambda r: r["tick"])
    if not rows:
        raise RecordingError(f"{rec.path}: the /truth channel is empty")
    t = np.array([r["t_us"] for r in rows], dtype=float) / 1e6
    P = np.array([r["positions_lab_m"] for r in rows], dtype=float)
    V = np.array([r["velocities_lab_m_s"] for r in rows], dtype=float)
    return t, P, V
