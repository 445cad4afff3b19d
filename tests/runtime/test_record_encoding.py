"""The flight record's packed messages are byte for byte what the rosbags type store serializes, and a
recorder's bag is byte for byte the one rosbags writes from the same messages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vcrl.runtime.bagwriter import MESSAGE_HEADER
from vcrl.runtime.record import (
    CHANNELS,
    CMD_TOPIC,
    DIAGNOSTICS_TOPIC,
    EVENTS_TOPIC,
    ODOM_TOPIC,
    ODOM_TYPE,
    STRING_TYPE,
    TOPICS,
    TWIST_TYPE,
    FlightRecorder,
    _encode,
    _typestore,
)

STORE = _typestore()
T = STORE.types


def _twist(v: float, omega: float) -> object:
    vector = T["geometry_msgs/msg/Vector3"]
    return T[TWIST_TYPE](linear=vector(x=v, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=omega))


def _odometry(stamp: int, x: float, y: float, psi: float, v: float, omega: float) -> bytes:
    return _odometry_quaternion(stamp, x, y, math.sin(psi / 2.0), math.cos(psi / 2.0), v, omega)


def _odometry_quaternion(stamp: int, x: float, y: float, qz: float, qw: float, v: float, omega: float) -> bytes:
    sec, nanosec = divmod(stamp, 1_000_000_000)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=qw),
    )
    msg = T[ODOM_TYPE](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="site"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(v, omega), covariance=np.zeros(36)),
    )
    return bytes(STORE.serialize_cdr(msg, ODOM_TYPE))


def _data(channel: int, stamp: int, payload: object) -> bytes:
    """The CDR of a queued message: its whole MCAP record, checked and stripped of the record header."""
    record = _encode(channel, stamp, payload)
    opcode, length, cid, sequence, log_time, publish_time = MESSAGE_HEADER.unpack_from(record)
    assert (opcode, length, cid, sequence, log_time, publish_time) == (0x05, len(record) - 9, channel, 0, stamp, stamp)
    return record[MESSAGE_HEADER.size:]


@pytest.mark.parametrize(
    "values",
    [(0, 0.0, 0.0, 0.0, 0.0, 0.0), (1_717_000_000_123_456_789, -26.5, 11.25, math.pi, 1.5, -0.3),
     (999_999_999, 1e300, -1e-300, -3.0, math.inf, -math.inf)],
)
def test_odometry_and_twist_bytes_equal_the_type_store(values: tuple[int, float, float, float, float, float]) -> None:
    stamp, x, y, psi, v, omega = values
    assert _data(CHANNELS[ODOM_TOPIC], stamp, (x, y, psi, v, omega)) == _odometry(stamp, x, y, psi, v, omega)
    assert _data(CHANNELS[CMD_TOPIC], stamp, (v, omega)) == bytes(STORE.serialize_cdr(_twist(v, omega), TWIST_TYPE))


def test_string_bytes_equal_the_type_store() -> None:
    payload = {"state": "executing", "subtask": "c0", "detail": "héllo ✓", "x": math.nan, "stamp": 42}
    data = _data(CHANNELS[DIAGNOSTICS_TOPIC], 42, payload)
    text = STORE.deserialize_cdr(data, STRING_TYPE).data
    assert data == bytes(STORE.serialize_cdr(T[STRING_TYPE](data=text), STRING_TYPE))
    assert '"detail":"h\\u00e9llo \\u2713"' in text and '"stamp":42' in text


@pytest.mark.parametrize("background", [True, False])
def test_a_recorders_bag_is_the_one_rosbags_writes(tmp_path: Path, background: bool) -> None:
    """Each message the recorder wrote, written again one by one with rosbags' own Writer from the
    type store's serialization, gives the same MCAP bytes and the same metadata.yaml: several chunks
    (past 1 MiB each), out-of-order stamps, events among the ticks, with and without the writer thread."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    recorder = FlightRecorder(tmp_path / "ours" / "bag", queue_size=1 << 20, background=background)
    (tmp_path / "ours").mkdir()
    obs = np.zeros(8, dtype=np.float32)
    with recorder:
        for i in range(2500):
            stamp = 1_717_000_000.0 + i / 80.0
            recorder.odom(stamp - 0.003, i * 0.1, -i * 0.2, math.remainder(i * 0.01, math.tau), 1.5, -0.1)
            recorder.command(stamp, 1.0 + i * 1e-3, -0.5)
            obs[:] = i
            recorder.diagnostics(stamp, {"tick": i, "obs": obs, "lateness": math.nan if i == 7 else 1e-5})
            if i % 700 == 0:
                recorder.event(stamp - 1e-6, {"from": None, "to": "executing", "detail": "é"})
    assert recorder.close().error is None
    ours = tmp_path / "ours" / "bag"
    with Reader(ours) as reader:
        messages = [(c.topic, stamp, bytes(raw)) for c, stamp, raw in reader.messages()]
    # Bag order is time order; the writer's was arrival order: rebuild that from the MCAP's own order.
    from vcrl.runtime.mcapio import scan

    scanned = scan((ours / "bag.mcap").read_bytes())
    assert sorted(messages, key=lambda m: m[1]) == sorted(
        ((scanned.channels[c][0], stamp, bytes(raw)) for c, stamp, raw in scanned.messages), key=lambda m: m[1])
    (tmp_path / "rosbags").mkdir()
    writer = Writer(tmp_path / "rosbags" / "bag", version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connections = {t: writer.add_connection(t, m, typestore=STORE) for t, m in TOPICS.items()}
    for cid, stamp, raw in scanned.messages:
        topic = scanned.channels[cid][0]
        if topic == ODOM_TOPIC:  # each message again from the type store, not from our bytes
            m = STORE.deserialize_cdr(bytes(raw), ODOM_TYPE)
            q = m.pose.pose.orientation
            data = _odometry_quaternion(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.pose.pose.position.x,
                                        m.pose.pose.position.y, q.z, q.w, m.twist.twist.linear.x, m.twist.twist.angular.z)
        elif topic == CMD_TOPIC:
            t = STORE.deserialize_cdr(bytes(raw), TWIST_TYPE)
            data = bytes(STORE.serialize_cdr(_twist(t.linear.x, t.angular.z), TWIST_TYPE))
        else:
            text = STORE.deserialize_cdr(bytes(raw), STRING_TYPE).data
            data = bytes(STORE.serialize_cdr(T[STRING_TYPE](data=text), STRING_TYPE))
        writer.write(connections[topic], stamp, data)
    writer.close()
    theirs = tmp_path / "rosbags" / "bag"
    assert len((ours / "bag.mcap").read_bytes()) > 2**21
    assert (ours / "bag.mcap").read_bytes() == (theirs / "bag.mcap").read_bytes()
    assert (ours / "metadata.yaml").read_text() == (theirs / "metadata.yaml").read_text()
    counts = {t: sum(1 for m in messages if m[0] == t) for t in TOPICS}
    assert counts == {ODOM_TOPIC: 2500, CMD_TOPIC: 2500, DIAGNOSTICS_TOPIC: 2500, EVENTS_TOPIC: 5}  # 4 + closing
