"""Reading ROS bags of any kind: ROS 1 `.bag`, ROS 2 sqlite3 and ROS 2 MCAP.

`open_bag(path)` accepts a ROS 1 `.bag` file, a ROS 2 bag directory (with its
`metadata.yaml`), or a bare ROS 2 storage file (`.db3`, `.mcap`), including the
directory of a recording that was killed before it wrote `metadata.yaml`. Reading
goes through `rosbags.highlevel.AnyReader`, which uses the message definitions the
bag embeds; bags without them (older ROS 2 sqlite3) fall back to the type store of
the bag's ROS distribution (ROS 1: Noetic, ROS 2: from `metadata.yaml`, else Humble).

An MCAP file cut short (no footer and summary, as after a kill) cannot be opened by
rosbags; it is salvaged here record by record up to the last complete chunk, with a
warning, so a flight record that ended abruptly still replays up to where it ends.

A complete single-file MCAP bag of up to `FAST_MCAP_MAX_BYTES` is read in one pass from
memory with `runtime.mcapio` instead, in the order rosbags reads it, with the type store rosbags
would build from the definitions it embeds: opening it takes half the time. Only a bag whose file,
metadata.yaml (when there is one) and records agree in every point rosbags checks is read so;
anything else goes to rosbags, which reports it. Odometry is decoded for all messages at once
with numpy when they share one layout.

Messages come out as columnar tracks (`OdometryTrack`, `CommandTrack`) in bag order
with both clocks kept: the header stamp and the log (receive) time, in integer ns.
Every failure of the bag libraries is reported as one `BagError` naming the file
(and the topic), never as a traceback.
"""

from __future__ import annotations

import collections
import math
import operator
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from vcrl.runtime import mcapio
from vcrl.sil.errors import SilError

ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
STRING = "std_msgs/msg/String"
COMMAND_TYPES = (TWIST, TWIST_STAMPED)

BagFormat = Literal["ros1", "ros2-sqlite3", "ros2-mcap"]
Clock = Literal["header", "receive"]

_ROS1_MAGIC = b"#ROSBAG V"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_SUFFIX_OF_FORMAT: Mapping[BagFormat, str] = {"ros1": ".bag", "ros2-sqlite3": ".db3", "ros2-mcap": ".mcap"}


class BagError(SilError):
    """A bag that cannot be read, or lacks the topic asked for; the CLI exits 2."""


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str
    """Message type in ROS 2 spelling (`nav_msgs/msg/Odometry`), also for ROS 1 bags."""
    count: int


I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class OdometryTrack:
    """The nav_msgs/Odometry messages of one topic, in bag order.

    REP 105: the pose is in `frame_id` (odom or map, ENU), the twist in
    `child_frame_id` (the base frame), so v is twist.linear.x and omega
    twist.angular.z, positive turning left.
    """

    topic: str
    frame_id: str
    child_frame_id: str
    header_ns: I64
    """header.stamp (ns): sim time or epoch, whatever the publisher used."""
    log_ns: I64
    """Time the recorder received the message (ns since the epoch)."""
    x: F64
    y: F64
    psi: F64
    """Yaw from the orientation quaternion (rad, counter-clockwise from +x, in (-pi, pi])."""
    v: F64
    omega: F64

    def __len__(self) -> int:
        return len(self.log_ns)

    def stamps_ns(self, clock: Clock) -> I64:
        return self.header_ns if clock == "header" else self.log_ns


@dataclass(frozen=True)
class CommandTrack:
    """Recorded velocity commands (Twist or TwistStamped), in bag order."""

    topic: str
    msgtype: str
    header_ns: I64 | None
    """header.stamp (ns) for TwistStamped; None for a plain Twist, which has no stamp."""
    log_ns: I64
    v: F64
    omega: F64

    def __len__(self) -> int:
        return len(self.log_ns)


@dataclass(frozen=True)
class StringMessage:
    log_ns: int
    data: str


def yaw_of_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """Yaw (rotation about +z) of a unit quaternion, in (-pi, pi]."""
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return math.pi if yaw == -math.pi else yaw


def _stamp_ns(header: Any) -> int:
    stamp = header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _odometry_fields(msg: Any) -> tuple[int, float, float, float, float, float, float, float, float]:
    """(stamp ns, x, y, qx, qy, qz, qw, v, omega) of a deserialized Odometry."""
    position, q, twist = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    return (
        _stamp_ns(msg.header), float(position.x), float(position.y), float(q.x), float(q.y), float(q.z), float(q.w),
        float(twist.linear.x), float(twist.angular.z),
    )


ODOMETRY_RIHS01 = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
"""The type hash of the standard nav_msgs/msg/Odometry (the same from Foxy to Jazzy)."""
ODOMETRY_MD5 = "cd5e73d190d741a2f92e81eda573aca7"
"""The ROS 1 md5sum of nav_msgs/Odometry."""

_POSE_AND_TWIST = 680
"""Bytes from pose.pose.position to the end of twist.covariance: 7 + 36 + 6 + 36 doubles."""
_TWIST_LINEAR_X = 344
_TWIST_ANGULAR_Z = 384


class OdometryLayout:
    """Where nav_msgs/Odometry keeps its fields in the two serializations (little-endian only).

    CDR (ROS 2): a 4-byte encapsulation header, then header.stamp (int32 sec,
    uint32 nanosec), frame_id and child_frame_id (uint32 length with the NUL, then
    the bytes), the doubles aligned to 8 from the payload start. ROS 1: no
    encapsulation, header.seq first, strings without NUL, no alignment.
    """

    CDR: OdometryLayout
    ROS1: OdometryLayout

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1

    def _offsets(self, raw: bytes) -> tuple[int, int] | None:
        """(offset of child_frame_id's length, offset of the first double), or None when the bytes do not fit."""
        try:
            if self.ros1:
                (frame,) = struct.unpack_from("<I", raw, 12)
                (child,) = struct.unpack_from("<I", raw, 16 + frame)
                return 16 + frame, 20 + frame + child
            if raw[:2] != b"\x00\x01":  # CDR little-endian
                return None
            (frame,) = struct.unpack_from("<I", raw, 12)
            child_at = 4 + ((12 + frame + 3) & ~3)
            (child,) = struct.unpack_from("<I", raw, child_at)
            return child_at, 4 + ((child_at - 4 + 4 + child + 7) & ~7)
        except struct.error:
            return None

    def frame_ids(self, raw: bytes) -> tuple[str, str] | None:
        """(header.frame_id, child_frame_id), or None when the bytes do not fit the layout."""
        offsets = self._offsets(raw)
        if offsets is None or len(raw) < offsets[1]:
            return None
        child_at = offsets[0]
        (frame,) = struct.unpack_from("<I", raw, 12)
        (child,) = struct.unpack_from("<I", raw, child_at)
        # CDR strings count and carry their NUL; ROS 1 strings have none.
        nul = 0 if self.ros1 else 1
        if not self.ros1 and (frame < 1 or child < 1 or raw[15 + frame] != 0 or raw[child_at + 3 + child] != 0):
            return None
        try:
            return (bytes(raw[16 : 16 + frame - nul]).decode(), bytes(raw[child_at + 4 : child_at + 4 + child - nul]).decode())
        except UnicodeDecodeError:
            return None

    def decode(self, raw: bytes) -> tuple[int, float, float, float, float, float, float, float, float] | None:
        """(stamp ns, x, y, qx, qy, qz, qw, v, omega), or None when the bytes do not fit the layout."""
        offsets = self._offsets(raw)
        if offsets is None or len(raw) != offsets[1] + _POSE_AND_TWIST:
            return None
        at = offsets[1]
        sec, nanosec = struct.unpack_from("<II" if self.ros1 else "<iI", raw, 4)
        x, y, _, qx, qy, qz, qw = struct.unpack_from("<7d", raw, at)
        (v,) = struct.unpack_from("<d", raw, at + _TWIST_LINEAR_X)
        (omega,) = struct.unpack_from("<d", raw, at + _TWIST_ANGULAR_Z)
        return sec * 1_000_000_000 + nanosec, x, y, qx, qy, qz, qw, v, omega

    def decode_all(self, raws: Sequence[bytes]) -> tuple[I64, F64] | None:
        """`decode` of every message at once: (stamps ns, rows of x, y, qx, qy, qz, qw, v, omega).

        Done with numpy over the joined bytes when every message has the first one's length and
        both frame-id lengths (so each field sits at the same offset in all of them; the same
        bytes give the same numbers); else None, and they are decoded one by one.
        """
        offsets = self._offsets(raws[0]) if raws else None
        size = len(raws[0]) if raws else 0
        if offsets is None or size != offsets[1] + _POSE_AND_TWIST or any(len(raw) != size for raw in raws):
            return None
        child_at, at = offsets
        rows = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), size)
        same = (rows[:, 12:16] == rows[0, 12:16]).all() and (rows[:, child_at : child_at + 4] == rows[0, child_at : child_at + 4]).all()
        if not self.ros1:
            same = same and bool((rows[:, :2] == np.frombuffer(b"\x00\x01", dtype=np.uint8)).all())
        if not same:
            return None

        def column(offset: int, width: int, dtype: str) -> npt.NDArray[Any]:
            return np.ascontiguousarray(rows[:, offset : offset + width]).view(dtype)

        sec = column(4, 4, "<u4" if self.ros1 else "<i4")[:, 0].astype(np.int64)
        stamps = sec * 1_000_000_000 + column(8, 4, "<u4")[:, 0].astype(np.int64)
        pose = column(at, 56, "<f8")  # x, y, z, qx, qy, qz, qw
        v = column(at + _TWIST_LINEAR_X, 8, "<f8")
        omega = column(at + _TWIST_ANGULAR_Z, 8, "<f8")
        return stamps, np.column_stack([pose[:, 0], pose[:, 1], pose[:, 3:7], v, omega]).astype(np.float64)


OdometryLayout.CDR = OdometryLayout(ros1=False)
OdometryLayout.ROS1 = OdometryLayout(ros1=True)


class _Storage:
    """What both readers (rosbags, and the MCAP salvager) offer."""

    topics: dict[str, Topic]
    warnings: list[str]
    ros1: bool
    """ROS 1 serialization (else CDR)."""
    diagnosis: str | None = None
    """For an MCAP file cut short: what was read and what was cut, one line (without the file name)."""

    def raw(self, topics: Sequence[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, serialized message), in log-time order."""
        raise NotImplementedError

    def definition_digest(self, msgtype: str) -> str | None:
        """The digest of the definition messages of `msgtype` are read with (RIHS01, or ROS 1's MD5); None if unknown."""
        raise NotImplementedError

    def deserialize(self, topic: str, raw: bytes) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class Bag:
    """An open bag; use as a context manager (`with open_bag(path) as bag:`)."""

    def __init__(self, path: Path, bag_format: BagFormat, storage: _Storage) -> None:
        self.path = path
        self.format: BagFormat = bag_format
        self._storage = storage
        self.topics: Mapping[str, Topic] = storage.topics
        self.warnings: list[str] = storage.warnings
        """Things the user should know (salvaged truncated file, missing metadata)."""

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._storage.close()

    @property
    def truncated(self) -> bool:
        return self._storage.diagnosis is not None

    def topics_of_type(self, *msgtypes: str) -> list[Topic]:
        return [t for t in self.topics.values() if t.msgtype in msgtypes]

    def _listing(self) -> str:
        listing = "topics: " + ", ".join(
            f"{t.name} ({t.msgtype})" for t in sorted(self.topics.values(), key=lambda t: t.name)
        ) if self.topics else "the bag has no topics"
        if self._storage.diagnosis is not None:
            listing += f"; {self._storage.diagnosis}"
        return listing

    def require_topic(self, name: str, msgtypes: Sequence[str], option: str) -> Topic:
        """The topic `name`, checked to be of one of `msgtypes` (error names the file and topic)."""
        topic = self.topics.get(name)
        if topic is None:
            msg = f"{self.path}: {option} {name}: no such topic ({self._listing()})"
            raise BagError(msg)
        if topic.msgtype not in msgtypes:
            msg = f"{self.path}: {option} {name}: expected {' or '.join(msgtypes)}, got {topic.msgtype}"
            raise BagError(msg)
        return topic

    def find_odometry_topic(self, requested: str | None = None) -> str:
        """The Odometry topic: `requested`, else the only one in the bag (error listing candidates)."""
        if requested is not None:
            return self.require_topic(requested, (ODOMETRY,), "--odom-topic").name
        candidates = self.topics_of_type(ODOMETRY)
        if len(candidates) == 1:
            return candidates[0].name
        if not candidates:
            msg = f"{self.path}: no {ODOMETRY} topic ({self._listing()})"
            raise BagError(msg)
        names = ", ".join(sorted(t.name for t in candidates))
        msg = f"{self.path}: several {ODOMETRY} topics ({names}); choose one with --odom-topic"
        raise BagError(msg)

    def find_command_topic(self, requested: str | None = None) -> tuple[str | None, str | None]:
        """(topic or None, why there is none): `requested`, else the only Twist/TwistStamped topic."""
        if requested is not None:
            return self.require_topic(requested, COMMAND_TYPES, "--cmd-topic").name, None
        candidates = self.topics_of_type(*COMMAND_TYPES)
        if len(candidates) == 1:
            return candidates[0].name, None
        if not candidates:
            return None, "the bag has no Twist or TwistStamped topic"
        names = ", ".join(sorted(t.name for t in candidates))
        return None, f"several velocity command topics ({names}); choose one with --cmd-topic"

    def _named(self, exc: BagError) -> BagError:
        """The storage's error, with this bag's path in front when it does not name it yet."""
        return exc if str(exc).startswith(str(self.path)) else BagError(f"{self.path}: {exc}")

    def _raw(self, topic: str) -> Iterator[tuple[int, bytes]]:
        try:
            for _, log_ns, raw in self._storage.raw([topic]):
                yield log_ns, raw
        except BagError as exc:
            raise self._named(exc) from exc
        except Exception as exc:
            # rosbags, apsw and the (de)compressors raise assorted types on damaged files.
            msg = f"{self.path}: topic {topic}: cannot read the messages: {_reason(exc)}"
            raise BagError(msg) from exc

    def _deserialize(self, topic: str, raw: bytes) -> Any:
        try:
            return self._storage.deserialize(topic, raw)
        except BagError as exc:
            raise self._named(exc) from exc
        except Exception as exc:
            msg = f"{self.path}: topic {topic}: cannot deserialize a message: {_reason(exc)}"
            raise BagError(msg) from exc

    def _read(self, topic: str) -> Iterator[tuple[int, Any]]:
        for log_ns, raw in self._raw(topic):
            yield log_ns, self._deserialize(topic, raw)

    def _field(self, topic: str, msg: Any, get: Callable[[Any], Any]) -> Any:
        """`get(msg)` of a deserialized message; a message without the field (a foreign definition) is a `BagError`."""
        try:
            return get(msg)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            msg = f"{self.path}: topic {topic}: a message without the fields its ROS type has: {_reason(exc)}"
            raise BagError(msg) from exc

    def odometry(self, topic: str) -> OdometryTrack:
        """All messages of an Odometry topic as a track.

        The fields needed sit at fixed offsets once the two frame-id strings are
        skipped, so messages are decoded with `struct` (`OdometryLayout`), about ten
        times faster than a full deserialization. That needs the standard definition,
        which the type's digest in the bag proves (RIHS01 for ROS 2, MD5 for ROS 1), and
        messages that all share one layout; then rosbags' deserializer is never built
        (its code generation alone takes longer than decoding a few thousand messages).
        Otherwise the first message is deserialized by rosbags and must agree with the
        layout to the bit, else (a foreign definition) every message goes through
        rosbags; so does any message of another length.
        """
        self.require_topic(topic, (ODOMETRY,), "topic")
        layout = OdometryLayout.ROS1 if self._storage.ros1 else OdometryLayout.CDR
        messages = list(self._raw(topic))
        if not messages:
            msg = f"{self.path}: topic {topic}: has no messages"
            raise BagError(msg)
        standard = self._storage.definition_digest(ODOMETRY) == (ODOMETRY_MD5 if self._storage.ros1 else ODOMETRY_RIHS01)
        frames = layout.frame_ids(messages[0][1]) if standard else None
        decoded = layout.decode_all([raw for _, raw in messages]) if frames is not None else None
        if frames is not None and decoded is not None:
            frame_id, child_frame_id = frames
            stamps, data = decoded
        else:
            first = self._deserialize(topic, messages[0][1])
            frame_id, child_frame_id = self._field(
                topic, first, lambda m: (str(m.header.frame_id), str(m.child_frame_id)))
            full = self._field(topic, first, _odometry_fields)
            fast = layout.decode(messages[0][1]) == full
            header_ns: list[int] = [int(full[0])]
            rows: list[tuple[float, ...]] = [full[1:]]
            for _, raw in messages[1:]:
                row = layout.decode(raw) if fast else None
                if row is None:
                    row = self._field(topic, self._deserialize(topic, raw), _odometry_fields)
                header_ns.append(int(row[0]))
                rows.append(row[1:])
            stamps, data = np.asarray(header_ns, dtype=np.int64), np.asarray(rows, dtype=np.float64)
        psi = [yaw_of_quaternion(qx, qy, qz, qw) for qx, qy, qz, qw in data[:, 2:6].tolist()]
        return OdometryTrack(
            topic=topic,
            frame_id=frame_id,
            child_frame_id=child_frame_id,
            header_ns=stamps,
            log_ns=np.asarray([log for log, _ in messages], dtype=np.int64),
            x=data[:, 0].copy(),
            y=data[:, 1].copy(),
            psi=np.asarray(psi, dtype=np.float64),
            v=data[:, 6].copy(),
            omega=data[:, 7].copy(),
        )

    def commands(self, topic: str) -> CommandTrack:
        """All messages of a Twist or TwistStamped topic as a track (may be empty)."""
        msgtype = self.require_topic(topic, COMMAND_TYPES, "topic").msgtype
        stamped = msgtype == TWIST_STAMPED
        header_ns: list[int] = []
        log_ns: list[int] = []
        v: list[float] = []
        omega: list[float] = []
        for log, msg in self._read(topic):
            stamp, linear, angular = self._field(topic, msg, lambda m: (
                _stamp_ns(m.header) if stamped else 0, float((m.twist if stamped else m).linear.x),
                float((m.twist if stamped else m).angular.z)))
            if stamped:
                header_ns.append(stamp)
            log_ns.append(log)
            v.append(linear)
            omega.append(angular)
        return CommandTrack(
            topic=topic,
            msgtype=msgtype,
            header_ns=np.asarray(header_ns, dtype=np.int64) if stamped else None,
            log_ns=np.asarray(log_ns, dtype=np.int64),
            v=np.asarray(v, dtype=np.float64),
            omega=np.asarray(omega, dtype=np.float64),
        )

    def serialized(self, topic: str, msgtype: str) -> list[tuple[int, bytes]]:
        """(log time ns, serialized bytes) of every message of a topic of type `msgtype`, for a caller's own decoder."""
        self.require_topic(topic, (msgtype,), "topic")
        return list(self._raw(topic))

    def strings(self, topic: str) -> list[StringMessage]:
        """All messages of a std_msgs/String topic."""
        self.require_topic(topic, (STRING,), "topic")
        return [StringMessage(log, str(self._field(topic, msg, lambda m: m.data))) for log, msg in self._read(topic)]


def _reason(exc: BaseException) -> str:
    """An exception as a short one-line reason (bag libraries quote whole schemas in theirs)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200] + '...' if len(text) > 200 else text}"


def _magic(path: Path) -> bytes:
    with path.open("rb") as f:
        return f.read(16)


def _format_of_file(path: Path) -> BagFormat:
    try:
        head = _magic(path)
    except OSError as exc:
        msg = f"{path}: cannot read: {exc.strerror or exc}"
        raise BagError(msg) from exc
    if not head:
        msg = f"{path}: empty file, not a bag"
        raise BagError(msg)
    bag_format: BagFormat
    if head.startswith(_ROS1_MAGIC):
        bag_format = "ros1"
    elif head.startswith(_SQLITE_MAGIC):
        bag_format = "ros2-sqlite3"
    elif head.startswith(mcapio.MAGIC):
        bag_format = "ros2-mcap"
    else:
        msg = f"{path}: not a ROS bag (expected a ROS 1 .bag, a ROS 2 .db3 or .mcap file, got file magic {head[:8]!r})"
        raise BagError(msg)
    suffix = _SUFFIX_OF_FORMAT[bag_format]
    if path.suffix != suffix:
        # rosbags picks the reader from the suffix.
        msg = f"{path}: looks like a {bag_format} bag but is not named *{suffix}; rename it"
        raise BagError(msg)
    return bag_format


def _mcap_footer_ok(path: Path) -> bool:
    """True when the file ends in a well-formed MCAP footer (else it was cut short)."""
    size = path.stat().st_size
    if size < 8 + 37:
        return False
    with path.open("rb") as f:
        f.seek(-37, 2)
        tail = f.read(37)
    return tail[:9] == b"\x02\x14\x00\x00\x00\x00\x00\x00\x00" and tail[-8:] == mcapio.MAGIC


def _metadata(directory: Path) -> Any:
    """metadata.yaml's tree, read with libyaml's safe loader where PyYAML has it (a tenth of the time);
    raises OSError or yaml.YAMLError."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    return yaml.load((directory / "metadata.yaml").read_text(encoding="utf-8"), Loader=loader)


def _ros_distro(directory: Path) -> str | None:
    import yaml

    try:
        distro = _metadata(directory)["rosbag2_bagfile_information"].get("ros_distro")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None  # rosbags reports a bad metadata.yaml itself, with its reason
    return str(distro) if distro else None


def _metadata_count(directory: Path) -> int | None:
    """The message count metadata.yaml gives, if it gives one."""
    import yaml

    try:
        count = _metadata(directory)["rosbag2_bagfile_information"]["message_count"]
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
        return None
    return count if isinstance(count, int) and not isinstance(count, bool) else None


def _default_typestore(bag_format: BagFormat, distro: str | None) -> Any:
    from rosbags.typesys import Stores, get_typestore

    if bag_format == "ros1":
        return get_typestore(Stores.ROS1_NOETIC)
    store = getattr(Stores, f"ROS2_{distro.upper()}", None) if distro else None
    return get_typestore(store if store is not None else Stores.ROS2_HUMBLE)


def _digest(typestore: Any, msgtype: str, *, ros1: bool) -> str | None:
    try:
        return str(typestore.generate_msgdef(msgtype)[1] if ros1 else typestore.hash_rihs01(msgtype))
    except Exception:  # an unknown type, or a definition rosbags cannot resolve: no fast path
        return None


ROSBAG2_VERSION_MAX = 9
"""The newest metadata.yaml version rosbags reads (a newer one goes to rosbags, which refuses it)."""
FAST_MCAP_MAX_BYTES = 64 << 20
"""A complete single-file MCAP bag up to this size is read in one pass from memory (`_ScannedMcap`)."""


class _RosbagsStorage(_Storage):
    def __init__(self, path: Path, bag_format: BagFormat, distro: str | None) -> None:
        from rosbags.highlevel import AnyReader

        self._reader = AnyReader([path], default_typestore=_default_typestore(bag_format, distro))
        self._reader.open()
        self.ros1 = bag_format == "ros1"
        self.warnings = []
        self.topics = {
            name: Topic(name, info.msgtype or "", info.msgcount) for name, info in self._reader.topics.items()
        }

    def raw(self, topics: Sequence[str]) -> Iterator[tuple[str, int, bytes]]:
        connections = [c for c in self._reader.connections if c.topic in topics]
        for connection, log_ns, raw in self._reader.messages(connections=connections):
            yield connection.topic, log_ns, raw

    def definition_digest(self, msgtype: str) -> str | None:
        return _digest(self._reader.typestore, msgtype, ros1=self.ros1)

    def deserialize(self, topic: str, raw: bytes) -> Any:
        msgtype = self.topics[topic].msgtype
        try:
            return self._reader.deserialize(raw, msgtype)
        except KeyError as exc:
            msg = f"topic {topic}: unknown message type {msgtype} (the bag embeds no definition for it)"
            raise BagError(msg) from exc

    def close(self) -> None:
        self._reader.close()


class _ScannedMcap(_Storage):
    """An MCAP file's messages, read in one pass with `runtime.mcapio` (no rosbags reader).

    `complete` builds it for a whole single-file bag, or declines; `salvaged` for a file cut short (no
    footer, no summary): read up to the first record that does not fit and on into a chunk cut short,
    to the last message whole in the file (what the writer still held in memory is lost), with a
    `diagnosis` that is also the warning. Messages come in rosbags' order: stable by log time over the
    file's order (it sorts each chunk and merges the chunks, earlier chunk first on a tie).
    """

    def __init__(self, found: mcapio.Scan) -> None:
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        self._topic_of = {cid: topic for cid, (topic, sid, _) in found.channels.items() if sid in found.schemas}
        # The definitions the file embeds, as rosbags' AnyReader builds its type store from them.
        types: dict[str, Any] = {}
        for name, encoding, text in found.schemas.values():
            if encoding == "ros2msg":
                types.update(get_types_from_msg(text, name))
            elif encoding == "ros2idl":
                types.update(get_types_from_idl(text))
        self._typestore = get_typestore(Stores.EMPTY)
        self._typestore.register(types)
        self.ros1 = False
        self._messages = sorted(found.messages, key=operator.itemgetter(1))
        self._counts = counts = collections.Counter(map(operator.itemgetter(0), self._messages))
        """Messages per channel id."""
        self.topics = {}
        for channel_id, topic in self._topic_of.items():
            known = self.topics.get(topic)
            count = counts.get(channel_id, 0) + (known.count if known else 0)
            msgtype = found.schemas[found.channels[channel_id][1]][0]
            self.topics[topic] = Topic(topic, msgtype, count)
        self.warnings = []

    @classmethod
    def salvaged(cls, path: Path, expected: int | None = None) -> _ScannedMcap:
        """The readable part of the cut file `path` (`expected`: the message count metadata.yaml lists)."""
        from rosbags.rosbag2.storage_mcap import decompress

        data = path.read_bytes()
        found = mcapio.scan(data, decompress=decompress, read_cut_chunk=True)
        storage = cls(found)
        diagnosis = _salvage_diagnosis(len(data), found, storage._messages, expected)
        storage.diagnosis, storage.warnings = diagnosis, [f"{path}: {diagnosis}"]
        return storage

    @classmethod
    def complete(cls, target: Path, file: Path) -> _ScannedMcap | None:
        """The whole bag `target` (its directory, or the file itself) whose one storage file is `file`;
        None when rosbags should read it: a larger file, records that end early or that it would read
        differently (a channel or message without its schema or channel, a topic of two types, a
        definition that is not a .msg text, another encoding), or a metadata.yaml that disagrees with
        the file in any point rosbags checks (files, storage, counts, types, definition hashes)."""
        from rosbags.rosbag2.storage_mcap import decompress

        if file.stat().st_size > FAST_MCAP_MAX_BYTES:
            return None
        found = mcapio.scan(memoryview(file.read_bytes()), decompress=decompress)
        channels, schemas = found.channels, found.schemas
        if (not found.complete or found.stopped is not None
                or any(sid not in schemas or encoding != "cdr" for _, sid, encoding in channels.values())
                or any(encoding != "ros2msg" or not text for _, encoding, text in schemas.values())):
            return None
        storage = cls(found)
        if not storage._counts.keys() <= channels.keys():
            return None  # a message on a channel the file never declares
        if len({(topic, schemas[sid][0]) for topic, sid, _ in channels.values()}) != len(storage.topics):
            return None  # a topic on channels of different types: rosbags says what it makes of that
        if target.is_dir() and not storage._agrees_with_metadata(target, file):
            return None
        return storage

    def _agrees_with_metadata(self, directory: Path, file: Path) -> bool:
        """metadata.yaml lists this one file in MCAP storage, and this file's topics with their types,
        counts and (where given) definition hashes."""
        import yaml

        try:
            info = _metadata(directory)["rosbag2_bagfile_information"]
            version, listed = info["version"], info["topics_with_message_count"]
            if (not isinstance(version, int) or not 1 <= version <= ROSBAG2_VERSION_MAX or info["storage_identifier"] != "mcap"
                    or info.get("relative_file_paths") != [file.name] or info.get("compression_mode") not in (None, "")
                    or info["message_count"] != sum(t.count for t in self.topics.values())):
                return False
            seen: dict[str, int] = {}
            for entry in listed:
                meta = entry["topic_metadata"]
                topic = self.topics.get(meta["name"])
                if topic is None or meta["type"] != topic.msgtype or meta.get("serialization_format", "cdr") != "cdr":
                    return False
                seen[topic.name] = seen.get(topic.name, 0) + int(entry["message_count"])
                digest = meta.get("type_description_hash")
                if digest and digest != _digest(self._typestore, topic.msgtype, ros1=False):
                    return False
        except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
            return False
        return seen == {name: topic.count for name, topic in self.topics.items()}

    def raw(self, topics: Sequence[str]) -> Iterator[tuple[str, int, bytes]]:
        topic_of = self._topic_of
        wanted = {cid for cid, topic in topic_of.items() if topic in topics}
        for channel_id, log_ns, raw in self._messages:
            if channel_id in wanted:
                yield topic_of[channel_id], log_ns, raw

    def definition_digest(self, msgtype: str) -> str | None:
        return _digest(self._typestore, msgtype, ros1=False)

    def deserialize(self, topic: str, raw: bytes) -> Any:
        msgtype = self.topics[topic].msgtype
        try:
            return self._typestore.deserialize_cdr(raw, msgtype)
        except KeyError as exc:
            msg = f"topic {topic}: unknown message type {msgtype} (no schema in the file)"
            raise BagError(msg) from exc

    def close(self) -> None:
        self._messages.clear()


def _salvage_diagnosis(
    size: int, found: mcapio.Scan, messages: Sequence[tuple[int, int, bytes]], expected: int | None
) -> str:
    """One line: what of a truncated MCAP was read, and what was cut."""
    listed = f" of the {expected} metadata.yaml lists" if expected is not None and expected > len(messages) else ""
    if messages:
        span = (messages[-1][1] - messages[0][1]) * 1e-9
        read = f"read {len(messages)} messages{listed} ({span:.2f} s)"
        if found.cut_chunk_messages:
            read += f", {found.cut_chunk_messages} of them from a chunk cut short"
    else:
        read = f"no complete message in it{listed.replace(' of the', ', of the')}"
    cut = f"the file ends inside a record: {size - found.valid_end} bytes from offset {found.valid_end} of {size}"
    if found.stopped:
        cut += f"; stopped at {found.stopped}"
    return f"truncated MCAP (no footer; the recording was not closed): {read}; {cut}"


def _storage_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.suffix in (".db3", ".mcap"))


def _resolve(path: Path) -> tuple[Path, BagFormat, str | None, list[str]]:
    """(what to hand to rosbags, its format, ROS distro, warnings) for a bag path."""
    if not path.exists():
        msg = f"{path}: no such file or directory"
        raise BagError(msg)
    if not path.is_dir():
        return path, _format_of_file(path), None, []
    files = _storage_files(path)
    if not files:
        msg = f"{path}: not a ROS 2 bag directory (no .db3 or .mcap file in it)"
        raise BagError(msg)
    formats = {_format_of_file(f) for f in files}
    if len(formats) > 1:
        msg = f"{path}: mixes storage formats ({', '.join(sorted(formats))})"
        raise BagError(msg)
    bag_format = formats.pop()
    if (path / "metadata.yaml").exists():
        return path, bag_format, _ros_distro(path), []
    if len(files) > 1:
        msg = f"{path}: no metadata.yaml and {len(files)} storage files; cannot tell their order"
        raise BagError(msg)
    warning = f"{path}: no metadata.yaml (the recording was not closed); reading {files[0].name} directly"
    return files[0], bag_format, None, [warning]


def open_bag(path: str | Path) -> Bag:
    """Open any ROS 1 or ROS 2 bag for reading (see the module docstring)."""
    path = Path(path)
    target, bag_format, distro, warnings = _resolve(path)
    candidates = _storage_files(target) if target.is_dir() else [target]
    mcap_files = [f for f in candidates if f.suffix == ".mcap"]
    cut_short = [f for f in mcap_files if not _mcap_footer_ok(f)]
    storage: _Storage
    if cut_short:
        if len(mcap_files) > 1:
            msg = f"{cut_short[0]}: truncated MCAP in a split bag; salvaging split bags is not supported"
            raise BagError(msg)
        try:
            expected = _metadata_count(path) if path.is_dir() and (path / "metadata.yaml").is_file() else None
            storage = _ScannedMcap.salvaged(cut_short[0], expected)
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            msg = f"{cut_short[0]}: damaged MCAP: {_reason(exc)}"
            raise BagError(msg) from exc
        except Exception as exc:
            # rosbags' decompressor and type parser raise their own error types.
            msg = f"{cut_short[0]}: damaged MCAP: {_reason(exc)}"
            raise BagError(msg) from exc
    else:
        try:
            scanned = _ScannedMcap.complete(target, mcap_files[0]) if len(candidates) == 1 and mcap_files else None
        except Exception:  # a file rosbags may read, or fail to read with its own reason
            scanned = None
        try:
            storage = scanned if scanned is not None else _RosbagsStorage(target, bag_format, distro)
        except Exception as exc:
            # The bag libraries raise many types (ReaderError, apsw errors, struct.error...).
            hint = "; an unindexed ROS 1 bag needs `rosbag reindex`" if bag_format == "ros1" else ""
            msg = f"{path}: cannot open the {bag_format} bag: {_reason(exc)}{hint}"
            raise BagError(msg) from exc
    storage.warnings = warnings + storage.warnings
    return Bag(path, bag_format, storage)
