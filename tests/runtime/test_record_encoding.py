"""The flight record's packed CDR is byte for byte what the rosbags type store serializes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vcrl.runtime.record import (
    CMD_TOPIC,
    DIAGNOSTICS_TOPIC,
    ODOM_TOPIC,
    ODOM_TYPE,
    STRING_TYPE,
    TWIST_TYPE,
    _Encoder,
    _Message,
    _typestore,
)

STORE = _typestore()
T = STORE.types


def _twist(v: float, omega: float) -> object:
    vector = T["geometry_msgs/msg/Vector3"]
    return T[TWIST_TYPE](linear=vector(x=v, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=omega))


def _odometry(stamp: int, x: float, y: float, psi: float, v: float, omega: float) -> bytes:
    sec, nanosec = divmod(stamp, 1_000_000_000)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(psi / 2.0), w=math.cos(psi / 2.0)),
    )
    msg = T[ODOM_TYPE](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="site"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(v, omega), covariance=np.zeros(36)),
    )
    return bytes(STORE.serialize_cdr(msg, ODOM_TYPE))


@pytest.mark.parametrize(
    "values",
    [(0, 0.0, 0.0, 0.0, 0.0, 0.0), (1_717_000_000_123_456_789, -26.5, 11.25, math.pi, 1.5, -0.3),
     (999_999_999, 1e300, -1e-300, -3.0, math.inf, -math.inf)],
)
def test_odometry_and_twist_bytes_equal_the_type_store(values: tuple[int, float, float, float, float, float]) -> None:
    encode = _Encoder(STORE)
    stamp, x, y, psi, v, omega = values
    assert encode(_Message(ODOM_TOPIC, stamp, (x, y, psi, v, omega))) == _odometry(stamp, x, y, psi, v, omega)
    assert encode(_Message(CMD_TOPIC, stamp, (v, omega))) == bytes(STORE.serialize_cdr(_twist(v, omega), TWIST_TYPE))


def test_string_bytes_equal_the_type_store() -> None:
    encode = _Encoder(STORE)
    payload = {"state": "executing", "subtask": "c0", "detail": "héllo ✓", "x": math.nan}
    data = encode(_Message(DIAGNOSTICS_TOPIC, 42, payload))
    text = STORE.deserialize_cdr(data, STRING_TYPE).data
    assert data == bytes(STORE.serialize_cdr(T[STRING_TYPE](data=text), STRING_TYPE))
    assert '"detail":"h\\u00e9llo \\u2713"' in text and '"stamp":42' in text


def test_the_fast_message_write_makes_the_bag_rosbags_makes(tmp_path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from vcrl.runtime.record import BAG_VERSION, TOPICS, _write_message

    encode = _Encoder(STORE)
    messages = [_Message(ODOM_TOPIC, 1_717_000_000_000_000_000 + i * 12_500_000, (i * 0.1, 0.0, 0.2, 1.0, 0.0))
                for i in range(3000)]
    messages += [_Message(CMD_TOPIC, m.stamp, (1.0, -0.5)) for m in messages]  # out of order, as a queue may be
    files = []
    for name, fast in (("rosbags", False), ("fast", True)):
        (tmp_path / name).mkdir()
        writer = Writer(tmp_path / name / "bag", version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        connections = {t: writer.add_connection(t, m, typestore=STORE) for t, m in TOPICS.items()}
        for message in messages:
            if fast:
                _write_message(writer, writer.storage, connections[message.topic], message.stamp, encode(message))
            else:
                writer.write(connections[message.topic], message.stamp, encode(message))
        writer.close()
        bag = tmp_path / name / "bag"
        files.append(((bag / "bag.mcap").read_bytes(), (bag / "metadata.yaml").read_text()))
    (rosbags_mcap, rosbags_meta), (fast_mcap, fast_meta) = files
    assert len(fast_mcap) > 2**21 and fast_mcap == rosbags_mcap  # several chunks
    assert fast_meta == rosbags_meta


def test_the_batch_write_makes_the_bag_rosbags_makes(tmp_path) -> None:
    """A replay's recorder writes its queue a batch at a time: the bytes must not depend on it."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from vcrl.runtime.record import BAG_VERSION, EVENTS_TOPIC, TOPICS, _write_batch, _WriteState

    encode = _Encoder(STORE)
    messages = []
    for i in range(2500):  # about 2.5 MiB: the batches cross chunk boundaries
        stamp = 1_717_000_000_000_000_000 + i * 12_500_000
        messages.append(_Message(ODOM_TOPIC, stamp, (i * 0.1, -i * 0.2, math.remainder(i * 0.01, math.tau), 1.5, -0.1)))
        messages.append(_Message(CMD_TOPIC, stamp, (1.0 + i * 1e-3, -0.5)))
        messages.append(_Message(DIAGNOSTICS_TOPIC, stamp, {"tick": i, "obs": [0.1 * i, math.nan], "state": "executing"}))
        if i % 700 == 0:
            messages.append(_Message(EVENTS_TOPIC, stamp - 5, {"from": None, "to": "executing", "detail": "é"}))
    files = []
    for name in ("rosbags", "batch"):
        (tmp_path / name).mkdir()
        writer = Writer(tmp_path / name / "bag", version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        connections = {t: writer.add_connection(t, m, typestore=STORE) for t, m in TOPICS.items()}
        if name == "batch":
            state = _WriteState(writer, writer.storage, connections, encode, dict.fromkeys(TOPICS, 0))
            for batch in (messages[:1], messages[1:1001], messages[1001:1001], messages[1001:]):
                _write_batch(state, batch)
            assert state.written == {t: sum(m.topic == t for m in messages) for t in TOPICS}
            assert state.pending == len(messages)
        else:
            for message in messages:
                writer.write(connections[message.topic], message.stamp, encode(message))
        writer.close()
        bag = tmp_path / name / "bag"
        files.append(((bag / "bag.mcap").read_bytes(), (bag / "metadata.yaml").read_text()))
    (rosbags_mcap, rosbags_meta), (batch_mcap, batch_meta) = files
    assert len(batch_mcap) > 2**21 and batch_mcap == rosbags_mcap
    assert batch_meta == rosbags_meta
