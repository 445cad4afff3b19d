"""Writing a rosbag2 bag with MCAP storage, with the standard library alone: the flight record's files.

The bag is byte for byte the one rosbags 0.11 (pinned) writes for the same
messages: uncompressed chunks of at most 1 MiB, schema and channel records at the
head of the first chunk and again in the summary, a message index after each
chunk, statistics, chunk indexes, the rosbag2 metadata record and the footer, then
`metadata.yaml` beside the MCAP (rosbag2 metadata version 8; tests/runtime/
test_bagwriter.py compares the bytes). rosbags stays the reader; writing without it
keeps its import and its type store (a quarter of a CPU-second) out of the start
of every daemon that records, and lets a replay write its record at the speed
it replays.

Messages come in as whole MCAP Message records (`message_record`, or a caller's
own `struct` layout of the same bytes): the writer only indexes them.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from vcrl.core.errors import ConfigError

CHUNK_LIMIT = 2**20
"""A chunk closes once its records pass this many bytes (as rosbags does)."""
LIBRARY = "rosbags-0.11.9"
"""The MCAP header's library string: the writer whose bytes these are."""
METADATA_VERSION = 8
"""rosbag2 metadata version: the older of the two rosbags writes, which older ROS 2 tools read."""
MAGIC = b"\x89MCAP0\r\n"
MESSAGE_HEADER = struct.Struct("<BQHIQQ")
"""An MCAP Message record before its data: opcode 0x05, body length, channel id, sequence (0), log and
publish time (both the bag time)."""

_SEPARATOR = "=" * 80
_DEFINITIONS = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
}


def _msgdef(own: str, *dependencies: str) -> str:
    """A ros2msg schema: the type's own fields, then each type it uses (depth first, once each)."""
    return "\n".join([own, *(f"{_SEPARATOR}\nMSG: {name}\n{_DEFINITIONS[name]}" for name in dependencies)]) + "\n"


class Schema(NamedTuple):
    """A message type as a bag declares it."""

    definition: str
    """ros2msg text (the format rosbags generates from ROS 2 Jazzy's definitions)."""
    rihs01: str
    """ROS 2's type description hash, for metadata.yaml."""


SCHEMAS: Mapping[str, Schema] = {
    "nav_msgs/msg/Odometry": Schema(
        _msgdef(
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
            "geometry_msgs/TwistWithCovariance twist",
            "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose",
            "geometry_msgs/Point", "geometry_msgs/Quaternion", "geometry_msgs/TwistWithCovariance",
            "geometry_msgs/Twist", "geometry_msgs/Vector3",
        ),
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    ),
    "geometry_msgs/msg/Twist": Schema(
        _msgdef(_DEFINITIONS["geometry_msgs/Twist"], "geometry_msgs/Vector3"),
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    ),
    "std_msgs/msg/String": Schema(
        "string data\n", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    ),
    # vcrl's own: one control tick (runtime.record.TickDiagnostics, then the recorder's drop count).
    "vcrl_msgs/msg/TickDiagnostics": Schema(
        "int64 tick\nfloat64 lateness\nfloat64 obs_age\nfloat64 inference_us\nfloat64 send_us\nstring state\n"
        "string subtask\nfloat32[] obs\nfloat64 command_v\nfloat64 command_omega\nint64 odom\n"
        "uint64 record_dropped\n",
        "RIHS01_6476d335ae351875b788893d98ff17ebea4e911b1a85592259943610a77959fb",
    ),
}
"""The message types a bag written here may hold."""


def _string(text: str) -> bytes:
    data = text.encode("utf-8")
    return struct.pack("<I", len(data)) + data


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def message_record(channel: int, stamp: int, data: bytes) -> bytes:
    """The MCAP Message record of `data` (serialized message) on `channel` at bag time `stamp` (ns)."""
    return MESSAGE_HEADER.pack(0x05, 22 + len(data), channel, 0, stamp, stamp) + data


class Channel(NamedTuple):
    id: int
    topic: str
    msgtype: str


@dataclass
class _Chunk:
    """The chunk being built: its records, and per channel (bag time, offset) of each message."""

    records: list[bytes] = field(default_factory=list)
    size: int = 0
    start: int = 2**63 - 1
    end: int = 0
    index: dict[int, list[int]] = field(default_factory=dict)
    """Channel id -> flat [stamp, offset, stamp, offset, ...] (packed as the message index as it is)."""


class BagWriter:
    """A rosbag2 directory `PATH/` holding `PATH.mcap`, and `metadata.yaml` once closed.

    `open()` creates it (the path must not exist) and declares the topics;
    `write` / `write_many` add message records; `flush()` closes the chunk being
    built and puts it on disk (a killed process keeps every flushed chunk);
    `close()` writes the summary, the footer and metadata.yaml; `abort()` leaves the
    file as it is (readable up to its last chunk, see `runtime.record.recover`).
    """

    def __init__(self, path: str | Path, topics: Mapping[str, str], *, library: str = LIBRARY) -> None:
        """`topics`: topic -> message type (one of `SCHEMAS`), in the order of their channel ids (from 1)."""
        self.path = Path(path)
        for topic, msgtype in topics.items():
            if msgtype not in SCHEMAS:
                msg = f"{self.path}: topic {topic}: expected a message type in {sorted(SCHEMAS)}, got {msgtype!r}"
                raise ConfigError(msg)
        self.channels = {topic: Channel(n, topic, msgtype) for n, (topic, msgtype) in enumerate(topics.items(), 1)}
        """Topic -> its channel."""
        self.library = library
        self.counts = dict.fromkeys(range(1, len(topics) + 1), 0)
        """Channel id -> messages in closed chunks (`written` adds the chunk being built)."""
        self.start = 2**63 - 1
        """Earliest bag time written (ns)."""
        self.end = 0
        """Latest bag time written (ns)."""
        self._file: io.BufferedWriter | None = None
        self._chunk = _Chunk()
        self._chunk_indexes: list[bytes] = []
        self._schema_ids: dict[str, int] = {}

    @property
    def written(self) -> dict[int, int]:
        """Channel id -> messages written so far (closed chunks and the one being built)."""
        building = self._chunk.index
        return {cid: count + len(building.get(cid, ())) // 2 for cid, count in self.counts.items()}

    @property
    def last_stamp(self) -> int:
        """The latest bag time written so far (ns; 0 before the first message)."""
        return max([self.end, *(max(entries[0::2]) for entries in self._chunk.index.values())])

    @property
    def mcap_path(self) -> Path:
        return self.path / f"{self.path.name}.mcap"

    def open(self) -> BagWriter:
        """Create the directory and the MCAP file, and declare every topic (in the first chunk)."""
        try:
            self.path.mkdir(mode=0o755, parents=True)
        except FileExistsError:
            msg = f"{self.path}: bag: expected a path that does not exist yet, got an existing one"
            raise ConfigError(msg) from None
        self._file = self.mcap_path.open("xb")
        self._file.write(MAGIC + _record(0x01, _string("ros2") + _string(self.library)))
        declarations = []
        for channel in self.channels.values():  # a type's schema just before its first channel
            if channel.msgtype not in self._schema_ids:
                declarations.append(self._schema_record(channel.msgtype))
            declarations.append(self._channel_record(channel))
        self._chunk.records += declarations
        self._chunk.size += sum(map(len, declarations))
        return self

    def _schema_record(self, msgtype: str) -> bytes:
        sid = self._schema_ids.setdefault(msgtype, len(self._schema_ids) + 1)
        body = struct.pack("<H", sid) + _string(msgtype) + _string("ros2msg") + _string(SCHEMAS[msgtype].definition)
        return _record(0x03, body)

    def _channel_record(self, channel: Channel) -> bytes:
        metadata = _string("offered_qos_profiles") + _string("")
        body = (struct.pack("<HH", channel.id, self._schema_ids[channel.msgtype]) + _string(channel.topic)
                + _string("cdr") + struct.pack("<I", len(metadata)) + metadata)
        return _record(0x04, body)

    def write(self, channel: int, stamp: int, record: bytes) -> None:
        """Add one Message record (`message_record`) on `channel` at bag time `stamp` (ns)."""
        self.write_many([(channel, stamp, record)])

    def write_many(self, messages: Iterable[tuple[int, int, bytes]]) -> None:
        """Add Message records: (channel id, bag time ns, the whole record), in the order given."""
        chunk = self._chunk
        index, records, size = chunk.index, chunk.records, chunk.size
        for channel, stamp, record in messages:
            entries = index.get(channel)
            if entries is None:
                entries = index[channel] = []
            entries += (stamp, size)
            records.append(record)
            size += len(record)
            if size > CHUNK_LIMIT:
                chunk.size = size
                self._close_chunk()
                chunk = self._chunk
                index, records, size = chunk.index, chunk.records, chunk.size
        chunk.size = size

    def flush(self) -> None:
        """Close the chunk being built (if it holds messages) and push it to disk, so a kill keeps it."""
        if not self._chunk.index:
            return
        self._close_chunk()
        file = self._require_open()
        file.flush()
        os.fsync(file.fileno())

    def _require_open(self) -> io.BufferedWriter:
        if self._file is None:
            msg = f"{self.path}: bag: not open"
            raise RuntimeError(msg)
        return self._file

    def _close_chunk(self) -> None:
        file = self._require_open()
        chunk = self._chunk
        for entries in chunk.index.values():  # times settled once per chunk
            stamps = entries[0::2]
            chunk.start = min(chunk.start, min(stamps))
            chunk.end = max(chunk.end, max(stamps))
        data = b"".join(chunk.records)
        chunk_start = file.tell()
        file.write(_record(0x06, struct.pack("<QQQI", chunk.start, chunk.end, len(data), 0) + _string("")
                           + struct.pack("<Q", len(data)) + data))
        chunk_end = file.tell()
        offsets = []
        for channel, entries in chunk.index.items():
            offsets.append(struct.pack("<HQ", channel, file.tell()))
            file.write(_record(0x07, struct.pack(f"<HI{len(entries)}Q", channel, len(entries) * 8, *entries)))
        self._chunk_indexes.append(
            struct.pack("<QQQQI", chunk.start, chunk.end, chunk_start, chunk_end - chunk_start, len(offsets) * 10)
            + b"".join(offsets) + struct.pack("<Q", file.tell() - chunk_end) + _string("")
            + struct.pack("<QQ", len(data), len(data))
        )
        # Counted only once its bytes went to the file: a chunk whose write failed stays the one being
        # built, which `abort` discards.
        for channel, entries in chunk.index.items():
            self.counts[channel] += len(entries) // 2
        self.start = min(self.start, chunk.start)
        self.end = max(self.end, chunk.end)
        self._chunk = _Chunk()

    def close(self) -> None:
        """Write the last chunk, the summary and footer, then metadata.yaml (the bag is complete)."""
        file = self._require_open()
        if self._chunk.size:
            self._close_chunk()
        metadata = self._metadata()
        metadata_start = file.tell()
        information = metadata["rosbag2_bagfile_information"]
        assert isinstance(information, dict)
        inner = _yaml(information).strip()
        body = _string("rosbag2")
        pairs = _string("serialized_metadata") + _string(inner)
        file.write(_record(0x0C, body + struct.pack("<I", len(pairs)) + pairs))
        metadata_end = file.tell()
        file.write(_record(0x0F, struct.pack("<I", 0)))
        schema_start = file.tell()
        for msgtype in self._schema_ids:
            file.write(self._schema_record(msgtype))
        channel_start = file.tell()
        for channel in self.channels.values():
            file.write(self._channel_record(channel))
        chunk_start = file.tell()
        for index in self._chunk_indexes:
            file.write(_record(0x08, index))
        metadata_index_start = file.tell()
        file.write(_record(0x0D, struct.pack("<QQ", metadata_start, metadata_end - metadata_start) + _string("rosbag2")))
        statistics_start = file.tell()
        stats = b"".join(struct.pack("<HQ", cid, count) for cid, count in sorted(self.counts.items()))
        file.write(_record(0x0B, struct.pack(
            "<QHIIIIQQI", sum(self.counts.values()), len(self._schema_ids), len(self.channels), 0, 1,
            len(self._chunk_indexes), self.start, self.end, len(stats),
        ) + stats))
        summary_offsets_start = file.tell()
        groups = [(0x03, schema_start, channel_start), (0x04, channel_start, chunk_start),
                  (0x08, chunk_start, metadata_index_start)]
        for opcode, begin, end in groups:
            if begin != end:
                file.write(_record(0x0E, struct.pack("<BQQ", opcode, begin, end - begin)))
        file.write(_record(0x0E, struct.pack("<BQQ", 0x0D, metadata_index_start, statistics_start - metadata_index_start)))
        file.write(_record(0x0E, struct.pack("<BQQ", 0x0B, statistics_start, summary_offsets_start - statistics_start)))
        file.write(_record(0x02, struct.pack("<QQI", schema_start, summary_offsets_start, 0)) + MAGIC)
        file.close()
        self._file = None
        staged = self.path / "metadata.yaml.tmp"
        staged.write_text(_yaml(metadata), "utf-8")
        staged.replace(self.path / "metadata.yaml")

    def abort(self) -> int:
        """Close the file without summary, footer or metadata.yaml; the messages of the chunk being
        built (never written) are discarded, and their number returned."""
        discarded = sum(len(entries) // 2 for entries in self._chunk.index.values())
        self._chunk = _Chunk()
        if self._file is not None:
            file, self._file = self._file, None
            with contextlib.suppress(OSError):  # a full disk fails the buffer's last flush too
                file.close()
        return discarded

    def _metadata(self) -> dict[str, object]:
        duration = max(0, self.end - self.start)
        total = sum(self.counts.values())
        name = self.mcap_path.name
        return {"rosbag2_bagfile_information": {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": self.start},
            "message_count": total,
            "topics_with_message_count": [
                {"topic_metadata": {"name": c.topic, "type": c.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": "", "type_description_hash": SCHEMAS[c.msgtype].rihs01},
                 "message_count": self.counts[c.id]}
                for c in self.channels.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": self.start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": None,
            "ros_distro": "rosbags",
        }}


_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_./-]*\Z")
_RESOLVED = frozenset({"null", "Null", "NULL", "true", "True", "TRUE", "false", "False", "FALSE", "yes", "no",
                       "on", "off", "y", "n", "Yes", "No", "On", "Off", "Y", "N", "YES", "NO", "ON", "OFF"})
_WIDTH = 80


def _scalar(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    text = str(value)
    if text == "":
        return "''"
    if _PLAIN.match(text) and text not in _RESOLVED:
        return text
    return json.dumps(text)  # a JSON string is a YAML double-quoted scalar


def _yaml(value: Mapping[str, object]) -> str:
    """Block-style YAML of nested dicts (keys sorted), lists and scalars, laid out as ruamel's safe dumper
    lays out rosbag2 metadata (a scalar past column 80 goes on its own line, indented two more)."""
    return "\n".join(_lines(value, 0)) + "\n"


def _lines(value: object, indent: int) -> list[str]:
    pad = " " * indent
    lines: list[str] = []
    if isinstance(value, dict):
        for key in sorted(value):
            item = value[key]
            if isinstance(item, dict) and item:
                lines += [f"{pad}{key}:", *_lines(item, indent + 2)]
            elif isinstance(item, list) and item:
                lines += [f"{pad}{key}:", *_lines(item, indent)]
            else:
                text = "{}" if isinstance(item, dict) else "[]" if isinstance(item, list) else _scalar(item)
                head = f"{pad}{key}: "
                lines += [head, f"{pad}  {text}"] if len(head) + len(text) > _WIDTH else [head + text]
        return lines
    assert isinstance(value, list)
    for item in value:
        if isinstance(item, dict) and item:
            first, *rest = _lines(item, indent + 2)
            lines += [f"{pad}- {first[indent + 2:]}", *rest]
        else:
            lines.append(f"{pad}- {_scalar(item)}")
    return lines
