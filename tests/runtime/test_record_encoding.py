"""The flight record's packed messages are byte for byte what the rosbags type store serializes, and a
recorder's bag is byte for byte the one rosbags writes from the same messages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vcrl.runtime.bagwriter import MESSAGE_HEADER
from vcrl.runtime.loop import TickDiagnostics
from vcrl.runtime.record import (
    CHANNELS,
    CMD_TOPIC,
    DIAGNOSTICS_TOPIC,
    EVENTS_TOPIC,
    ODOM_TOPIC,
    ODOM_TYPE,
    STRING_TYPE,
    TICK_TYPE,
    TOPICS,
    TWIST_TYPE,
    FlightRecorder,
    _odom_record,
    _string_record,
    _tick_record,
    _twist_record,
    decode_tick,
    record_typestore,
)

STORE = record_typestore()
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


def _data(channel: int, stamp: int, record: bytes) -> bytes:
    """The CDR of a queued message: its whole MCAP record, checked and stripped of the record header."""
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
    odometry = _odom_record(stamp, x, y, psi, v, omega)
    assert _data(CHANNELS[ODOM_TOPIC], stamp, odometry) == _odometry(stamp, x, y, psi, v, omega)
    twist = _twist_record(stamp, v, omega)
    assert _data(CHANNELS[CMD_TOPIC], stamp, twist) == bytes(STORE.serialize_cdr(_twist(v, omega), TWIST_TYPE))


def test_string_bytes_equal_the_type_store() -> None:
    payload = {"state": "executing", "subtask": "c0", "detail": "héllo ✓", "x": math.nan, "stamp": 42}
    data = _data(CHANNELS[EVENTS_TOPIC], 42, _string_record(CHANNELS[EVENTS_TOPIC], 42, payload))
    text = STORE.deserialize_cdr(data, STRING_TYPE).data
    assert data == bytes(STORE.serialize_cdr(T[STRING_TYPE](data=text), STRING_TYPE))
    assert '"detail":"h\\u00e9llo \\u2713"' in text and '"stamp":42' in text


def _tick_message(tick: TickDiagnostics, dropped: int) -> bytes:
    """The type store's serialization of what the recorder writes for `tick` (None as NaN, -1, empty)."""
    nan = math.nan
    message = T[TICK_TYPE](
        tick=-1 if tick.tick is None else tick.tick, lateness=nan if tick.lateness is None else tick.lateness,
        obs_age=nan if tick.obs_age is None else tick.obs_age,
        inference_us=nan if tick.inference_us is None else tick.inference_us, send_us=tick.send_us,
        state=tick.state, subtask=tick.subtask or "",
        obs=np.asarray([] if tick.obs is None else tick.obs, dtype=np.float32),
        command_v=tick.command[0], command_omega=tick.command[1], odom=-1 if tick.odom is None else tick.odom,
        record_dropped=dropped,
    )
    return bytes(STORE.serialize_cdr(message, TICK_TYPE))


TICKS = [
    TickDiagnostics(0, 1e-5, 0.0125, 9.75, 3.5, "executing", "c0", np.arange(8, dtype=np.float32) / 3, (1.5, -0.25), 0),
    TickDiagnostics(None, None, None, None, 0.0, "ready", None, None, (0.0, 0.0), None),
    TickDiagnostics(2**40, -0.5, math.inf, 1e300, -0.0, "fault", "subtask ✓ é", [math.nan, -math.inf, 5e-40],
                    (math.nan, math.inf), 2**62),
    # Every string length mod 8 moves the obs and the float64s after them: each alignment case once.
    *(TickDiagnostics(i, 0.1, 0.2, 0.3, 0.4, "s" * i, "c" * (7 - i), [float(i)] * (i % 3 * 4), (0.5, 0.5), i)
      for i in range(8)),
]


@pytest.mark.parametrize("tick", TICKS)
def test_tick_bytes_equal_the_type_store_and_read_back(tick: TickDiagnostics) -> None:
    obs = None if tick.obs is None else [float(o) for o in np.asarray(tick.obs, dtype=np.float32)]
    data = _data(CHANNELS[DIAGNOSTICS_TOPIC], 42, _tick_record(42, tick, obs, 17))
    assert data == _tick_message(tick, 17)
    values = decode_tick(data)
    expected = {**tick._asdict(), "subtask": tick.subtask or None, "obs": obs or None, "command": list(tick.command),
                "record_dropped": 17}
    # NaN means "none" on the wire: a NaN command component stays NaN (compared as text).
    assert repr(values) == repr(expected)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=200) | st.builds(lambda head, tail: b"\x00\x01\x00\x00" + head + tail,
                                           st.binary(min_size=40, max_size=40), st.binary(max_size=120)))
def test_decode_tick_refuses_hostile_bytes_with_value_error(raw: bytes) -> None:
    """Whatever the bytes, a TickDiagnostics or a ValueError naming what does not fit: never another error."""
    try:
        values = decode_tick(raw)
    except ValueError as exc:
        assert str(exc)
    else:
        assert set(values) == {"tick", "lateness", "obs_age", "inference_us", "send_us", "state", "subtask", "obs",
                               "command", "odom", "record_dropped"}


def test_decode_tick_names_what_does_not_fit() -> None:
    tick = TICKS[0]
    data = _tick_message(tick, 0)
    with pytest.raises(ValueError, match="expected little-endian CDR"):
        decode_tick(b"\x00\x00" + data[2:])
    with pytest.raises(ValueError, match="expected 140 bytes, got 148"):
        decode_tick(data + bytes(8))
    with pytest.raises(ValueError, match="ends early"):
        decode_tick(data[:-4])
    broken = bytearray(data)
    broken[44:48] = (10**6).to_bytes(4, "little")  # the state string's length
    with pytest.raises(ValueError, match="a string of 1000000 bytes at offset 44 does not fit"):
        decode_tick(bytes(broken))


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
            recorder.diagnostics(stamp, TickDiagnostics(i, None if i == 7 else 1e-5, 0.003, 10.0 + i, 2.0, "executing",
                                                        f"c{i % 11}", obs if i % 5 else None, (1.0, -0.5), i))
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
        elif topic == DIAGNOSTICS_TOPIC:
            d = STORE.deserialize_cdr(bytes(raw), TICK_TYPE)
            data = bytes(STORE.serialize_cdr(d, TICK_TYPE))
            assert data == bytes(raw)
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
