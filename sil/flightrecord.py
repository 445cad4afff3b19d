"""The daemon's flight record read back for the harness in one pass: the record and its trace.

`runtime.record.read_record` deserializes every message with rosbags (its type store
alone costs a tenth of a second), and `sil.assess.assess_record` opens the same bag
again for the poses; per SIL run that was about half a CPU second of the harness's.
The record is vcrl's own, so its four topics have known CDR layouts: here its one
MCAP file is walked with `runtime.mcapio` and each message decoded with `struct`
(Odometry with `sil.bags.OdometryLayout`), once for both uses, in rosbags' order
(stable by log time over the file's order). The same bytes give the same numbers:
the poses' yaw is computed with each reader's own formula.

Anything this reader does not expect (no metadata, a compressed or damaged chunk,
counts that differ from `metadata.yaml`, a message of another layout) sends the
record to the two rosbags readers as before (the caller then asks `assess_record`
for the trace), so their checks and errors apply.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.runtime import mcapio
from vcrl.runtime.record import (
    CMD_TOPIC,
    DIAGNOSTICS_TOPIC,
    EVENTS_TOPIC,
    ODOM_TOPIC,
    TICK_TYPE,
    TOPICS,
    CommandSample,
    FlightRecord,
    OdomSample,
    decode_tick,
    read_record,
)
from vcrl.sil.assess import Course, RecordTrace, trace_of_poses
from vcrl.sil.bags import OdometryLayout, yaw_of_quaternion

_CDR_LE = b"\x00\x01"
_TWIST = struct.Struct("<6d")
_TWIST_SIZE = 4 + _TWIST.size


@dataclass(frozen=True)
class _Decoded:
    record: FlightRecord
    header_ns: Any
    """Odometry header stamps (int64 ns), x, y, yaw (sil.bags' formula), v, omega: numpy columns."""
    columns: tuple[Any, Any, Any, Any, Any]
    events_text: list[tuple[int, str]]


def _single_mcap(path: Path) -> Path | None:
    """The one MCAP file of a closed record (a rosbag2 directory with metadata.yaml), else None."""
    if not path.is_dir() or not (path / "metadata.yaml").is_file():
        return None
    files = sorted(path.glob("*.mcap"))
    return files[0] if len(files) == 1 else None


def _metadata_counts(path: Path) -> dict[str, int] | None:
    import yaml

    try:
        # libyaml's safe loader when PyYAML was built with it (the same tree, a tenth of the time).
        loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
        tree = yaml.load((path / "metadata.yaml").read_text(encoding="utf-8"), Loader=loader)
        topics = tree["rosbag2_bagfile_information"]["topics_with_message_count"]
        return {str(t["topic_metadata"]["name"]): int(t["message_count"]) for t in topics}
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError):
        return None


def _string(raw: bytes) -> str | None:
    """A CDR std_msgs/String's data (length with its NUL, then the bytes), or None when it does not fit."""
    if len(raw) < 9 or raw[:2] != _CDR_LE:
        return None
    (n,) = struct.unpack_from("<I", raw, 4)
    if n < 1 or len(raw) < 8 + n or raw[8 + n - 1] != 0:
        return None
    return raw[8 : 8 + n - 1].decode("utf-8")


def _decode(path: Path) -> _Decoded | None:
    mcap = _single_mcap(path)
    if mcap is None:
        return None
    found = mcapio.scan(memoryview(mcap.read_bytes()))
    if not found.complete or found.stopped is not None:
        return None
    topics = {cid: topic for cid, (topic, _, encoding) in found.channels.items() if encoding == "cdr"}
    if set(topics.values()) - set(TOPICS):
        return None
    by_topic: dict[str, list[tuple[int, bytes]]] = {topic: [] for topic in TOPICS}
    for cid, log_ns, raw in sorted(found.messages, key=lambda m: m[1]):  # rosbags' order (a stable sort)
        topic = topics.get(cid)
        if topic is None:
            return None
        by_topic[topic].append((log_ns, raw))
    counts = _metadata_counts(path)
    if counts is None or any(counts.get(topic, 0) != len(messages) for topic, messages in by_topic.items()):
        return None

    odom = by_topic[ODOM_TOPIC]
    layout = OdometryLayout.CDR
    decoded = layout.decode_all([raw for _, raw in odom]) if odom else None
    if decoded is not None:
        header_ns, data = decoded
    else:
        rows = [layout.decode(raw) for _, raw in odom]
        if any(row is None for row in rows):
            return None
        header_ns = np.asarray([row[0] for row in rows if row is not None], dtype=np.int64)
        data = np.asarray([row[1:] for row in rows if row is not None], dtype=np.float64).reshape(len(rows), 8)
    record = FlightRecord(path)
    for stamp, (x, y, _, _, qz, qw, v, omega) in zip(header_ns.tolist(), data.tolist(), strict=True):
        psi = 2.0 * math.atan2(qz, qw)  # runtime.record.read_record's formula
        record.odom.append(OdomSample(stamp, x, y, psi - 2.0 * math.pi if psi > math.pi else psi, v, omega))
    for log_ns, raw in by_topic[CMD_TOPIC]:
        if len(raw) != _TWIST_SIZE or raw[:2] != _CDR_LE:
            return None
        linear_x, _, _, _, _, angular_z = _TWIST.unpack_from(raw, 4)
        record.commands.append(CommandSample(log_ns, linear_x, angular_z))
    msgtypes = {topic: found.schemas.get(found.channels[cid][1], ("",))[0] for cid, topic in topics.items()}
    texts: dict[str, list[tuple[int, str]]] = {}
    # Diagnostics as JSON text: a record written before they were TickDiagnostics.
    for topic in (EVENTS_TOPIC,) if msgtypes.get(DIAGNOSTICS_TOPIC) == TICK_TYPE else (EVENTS_TOPIC, DIAGNOSTICS_TOPIC):
        texts[topic] = []
        for log_ns, raw in by_topic[topic]:
            text = _string(raw)
            if text is None:
                return None
            texts[topic].append((log_ns, text))
    record.events.extend(json.loads(text) for _, text in texts[EVENTS_TOPIC])
    if DIAGNOSTICS_TOPIC in texts:
        record.diagnostics.extend(json.loads(text) for _, text in texts[DIAGNOSTICS_TOPIC])
    else:
        try:
            record.diagnostics.extend({"stamp": log_ns, **decode_tick(raw)} for log_ns, raw in by_topic[DIAGNOSTICS_TOPIC])
        except ValueError:
            return None
    yaw = np.asarray([yaw_of_quaternion(*q) for q in data[:, 2:6].tolist()], dtype=np.float64)
    columns = (data[:, 0].copy(), data[:, 1].copy(), yaw, data[:, 6].copy(), data[:, 7].copy())
    return _Decoded(record, header_ns, columns, texts[EVENTS_TOPIC])


def read_flight_record(path: str | Path) -> FlightRecord:
    """The record as `runtime.record.read_record` reads it (the same values, in the same order)."""
    decoded = _decode(Path(path))
    return read_record(path) if decoded is None else decoded.record


def read_record_and_trace(path: str | Path, course: Course) -> tuple[FlightRecord, RecordTrace | None]:
    """The record (as `read_record` gives it) and its trace (as `sil.assess.assess_record(str(path),
    course)` gives it) from one reading; the trace is None when the record has no poses, or when it
    went to rosbags (then `assess_record` reads it, with its own errors)."""
    decoded = _decode(Path(path))
    if decoded is None:
        return read_record(path), None
    if not decoded.record.odom:
        return decoded.record, None
    x, y, psi, v, omega = decoded.columns
    trace = trace_of_poses(str(path), course, decoded.header_ns, x, y, psi, v, omega, decoded.events_text, [])
    return decoded.record, trace
