"""The standard-library bag writer makes the bytes rosbags' Writer makes, and rosbags reads them back."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
import yaml

from vcrl.core.errors import ConfigError
from vcrl.runtime.bagwriter import SCHEMAS, BagWriter, message_record
from vcrl.runtime.mcapio import scan

TOPICS = {"/odom": "nav_msgs/msg/Odometry", "/cmd_vel": "geometry_msgs/msg/Twist",
          "/vcrl/events": "std_msgs/msg/String", "/vcrl/diagnostics": "vcrl_msgs/msg/TickDiagnostics"}


def _store():  # type: ignore[no-untyped-def]
    """ROS 2 Jazzy's type store, with vcrl's own types parsed from the definitions the bag declares."""
    from vcrl.runtime.record import record_typestore

    return record_typestore()


def test_the_schemas_are_the_type_stores() -> None:
    """The standard types' text and hash are Jazzy's; vcrl's own definition is in the form rosbags
    generates (so a bag rosbags writes is the same) and its hash is the one rosbags computes."""
    store = _store()
    for msgtype, schema in SCHEMAS.items():
        assert schema.definition == store.generate_msgdef(msgtype, ros_version=2)[0], msgtype
        assert schema.rihs01 == store.hash_rihs01(msgtype), msgtype


def _messages(n: int, seed: int) -> list[tuple[int, int, bytes]]:
    rng = random.Random(seed)
    base = 1_717_000_000_000_000_000
    # Stamps a little out of order (as a queue may hand them over), sizes up to ~1 kB: several chunks.
    return [(rng.randint(1, len(TOPICS)), base + i * 12_500_000 + rng.randint(-3_000_000, 3_000_000),
             rng.randbytes(rng.randint(4, 1200))) for i in range(n)]


def _both(tmp_path: Path, topics: dict[str, str], messages: list[tuple[int, int, bytes]],
          flush_at: frozenset[int] = frozenset()) -> tuple[Path, Path]:
    """The same messages through rosbags' Writer and through ours, flushing (closing a chunk) at the same places."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    theirs, ours = tmp_path / "rosbags" / "bag", tmp_path / "vcrl" / "bag"
    writer = Writer(theirs, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    store = _store()
    connections = [writer.add_connection(t, m, typestore=store) for t, m in topics.items()]
    ours_writer = BagWriter(ours, topics).open()
    for i, (channel, stamp, data) in enumerate(messages):
        writer.write(connections[channel - 1], stamp, data)
        ours_writer.write(channel, stamp, message_record(channel, stamp, data))
        if i in flush_at:
            writer.storage.close_chunk()  # type: ignore[union-attr]
            ours_writer.flush()
    writer.close()
    ours_writer.close()
    return theirs, ours


def test_bytes_equal_rosbags_over_several_chunks_and_flushes(tmp_path: Path) -> None:
    messages = _messages(4000, seed=3)
    theirs, ours = _both(tmp_path, TOPICS, messages, flush_at=frozenset({0, 1500, 1501}))
    mcap = (ours / "bag.mcap").read_bytes()
    assert len(mcap) > 2**21
    assert mcap == (theirs / "bag.mcap").read_bytes()
    assert (ours / "metadata.yaml").read_text() == (theirs / "metadata.yaml").read_text()

    from rosbags.rosbag2 import Reader

    with Reader(ours) as reader:
        assert reader.message_count == len(messages)
        got = sorted((c.id, stamp, bytes(raw)) for c, stamp, raw in reader.messages())
    assert got == sorted(messages)


def test_an_empty_bag_equals_rosbags(tmp_path: Path) -> None:
    theirs, ours = _both(tmp_path, {"/cmd_vel": "geometry_msgs/msg/Twist"}, [])
    assert (ours / "bag.mcap").read_bytes() == (theirs / "bag.mcap").read_bytes()
    assert (ours / "metadata.yaml").read_text() == (theirs / "metadata.yaml").read_text()


def test_unusual_topic_names_give_the_same_metadata(tmp_path: Path) -> None:
    """Names that ruamel lays out its own way (quoted, wrapped) still mean the same to a YAML reader."""
    topics = {"/a/" + "very_long_topic_name_" * 4: "std_msgs/msg/String", "/odom: 8": "nav_msgs/msg/Odometry",
              "/true": "geometry_msgs/msg/Twist", "/é #x": "std_msgs/msg/String"}
    theirs, ours = _both(tmp_path, topics, _messages(50, seed=5))
    assert yaml.safe_load((ours / "metadata.yaml").read_text()) == yaml.safe_load((theirs / "metadata.yaml").read_text())
    from rosbags.highlevel import AnyReader

    with AnyReader([ours]) as reader:
        assert sorted(c.topic for c in reader.connections) == sorted(topics)
        assert sum(1 for _ in reader.messages()) == 50


def test_a_bag_cut_after_a_flush_keeps_the_flushed_messages(tmp_path: Path) -> None:
    messages = _messages(300, seed=7)
    writer = BagWriter(tmp_path / "bag", TOPICS).open()
    for channel, stamp, data in messages[:200]:
        writer.write(channel, stamp, message_record(channel, stamp, data))
    writer.flush()
    for channel, stamp, data in messages[200:]:
        writer.write(channel, stamp, message_record(channel, stamp, data))
    writer.abort()  # as a kill would leave it: no summary, no footer, no metadata.yaml
    assert not (tmp_path / "bag" / "metadata.yaml").exists()
    found = scan((tmp_path / "bag" / "bag.mcap").read_bytes())
    assert [(c, s, bytes(d)) for c, s, d in found.messages] == messages[:200]


def test_bad_declarations_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"topic /x: expected a message type in .*got 'sensor_msgs/msg/Imu'"):
        BagWriter(tmp_path / "bag", {"/x": "sensor_msgs/msg/Imu"})
    (tmp_path / "taken").mkdir()
    with pytest.raises(ConfigError, match=r"taken: bag: expected a path that does not exist yet"):
        BagWriter(tmp_path / "taken", TOPICS).open()
