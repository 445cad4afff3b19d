"""Reading bags of all three formats written with rosbags from known values, and bad bags."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from tests.sil.bagfactory import (
    EPOCH_NS,
    FORMATS,
    arc,
    odometry_message,
    odometry_stream,
    string_stream,
    twist_stream,
    typestore_of,
    write_bag,
)
from vcrl.sil.bags import (
    ODOMETRY_MD5,
    ODOMETRY_RIHS01,
    BagError,
    OdometryLayout,
    _odometry_fields,
    _RosbagsStorage,
    _ScannedMcap,
    open_bag,
    yaw_of_quaternion,
)

ODOM_TYPE = "nav_msgs/msg/Odometry"


@pytest.mark.parametrize("fmt", FORMATS)
def test_odometry_round_trip_is_exact(tmp_path: Path, fmt: str) -> None:
    trajectory = arc(n=120, omega=0.9)  # turns past +-pi, so yaw wraps
    path = write_bag(tmp_path / "bag", fmt, [odometry_stream(fmt, trajectory, header_origin_ns=5_000_000)])
    with open_bag(path) as bag:
        assert bag.format == fmt
        assert bag.warnings == []
        track = bag.odometry(bag.find_odometry_topic())
    assert (track.frame_id, track.child_frame_id) == ("odom", "base_link")
    np.testing.assert_array_equal(track.x, trajectory.x)
    np.testing.assert_array_equal(track.y, trajectory.y)
    np.testing.assert_allclose(np.angle(np.exp(1j * (track.psi - trajectory.psi))), 0.0, atol=1e-12)
    np.testing.assert_array_equal(track.v, trajectory.v)
    np.testing.assert_array_equal(track.omega, trajectory.omega)
    expected_offsets = np.round(trajectory.t * 1e9).astype(np.int64)
    np.testing.assert_array_equal(track.header_ns, 5_000_000 + expected_offsets)
    np.testing.assert_array_equal(track.log_ns, EPOCH_NS + 3_000_000 + expected_offsets)


def test_yaw_of_quaternion_covers_all_quadrants() -> None:
    for psi in np.linspace(-math.pi + 1e-9, math.pi, 37):
        got = yaw_of_quaternion(0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2))
        assert abs(math.remainder(got - psi, 2 * math.pi)) < 1e-12
    # The same rotation from the negated quaternion, and yaw read past a roll.
    assert yaw_of_quaternion(0.0, 0.0, -math.sin(0.35), -math.cos(0.35)) == pytest.approx(0.7)
    roll = 0.2
    qx, qw = math.sin(roll / 2), math.cos(roll / 2)
    yaw = 1.1
    cz, sz = math.cos(yaw / 2), math.sin(yaw / 2)
    # q = q_yaw * q_roll (ZYX): yaw survives a roll.
    assert yaw_of_quaternion(cz * qx, sz * qx, sz * qw, cz * qw) == pytest.approx(yaw)
    assert yaw_of_quaternion(0.0, 0.0, 1.0, 0.0) == math.pi


@pytest.mark.parametrize("fmt", FORMATS)
def test_commands_plain_and_stamped(tmp_path: Path, fmt: str) -> None:
    commands = [(0.1 * i, 0.5 + 0.01 * i, -0.2 + 0.03 * i) for i in range(12)]
    streams = [
        odometry_stream(fmt, arc(n=10)),
        twist_stream(fmt, commands, topic="/cmd_vel"),
        twist_stream(fmt, commands[:5], topic="/stamped", stamped=True, header_origin_ns=7),
    ]
    path = write_bag(tmp_path / "bag", fmt, streams)
    with open_bag(path) as bag:
        plain = bag.commands("/cmd_vel")
        stamped = bag.commands("/stamped")
        topic, why = bag.find_command_topic()
        assert bag.find_command_topic("/stamped") == ("/stamped", None)
    assert topic is None and "/cmd_vel" in why and "/stamped" in why and "--cmd-topic" in why
    assert plain.header_ns is None
    np.testing.assert_array_equal(plain.v, [c[1] for c in commands])
    np.testing.assert_array_equal(plain.omega, [c[2] for c in commands])
    assert stamped.header_ns is not None
    np.testing.assert_array_equal(stamped.header_ns, [7 + round(c[0] * 1e9) for c in commands[:5]])


def test_strings_come_back_in_order(tmp_path: Path) -> None:
    items = [(EPOCH_NS + i, f'{{"n": {i}}}') for i in range(5)]
    path = write_bag(tmp_path / "bag", "ros2-mcap", [string_stream("ros2-mcap", "/vcrl/events", items)])
    with open_bag(path) as bag:
        got = bag.strings("/vcrl/events")
    assert [(m.log_ns, m.data) for m in got] == items


def test_topic_discovery_names_candidates(tmp_path: Path) -> None:
    fmt = "ros2-sqlite3"
    streams = [
        odometry_stream(fmt, arc(n=5), topic="/wheel/odom"),
        odometry_stream(fmt, arc(n=5), topic="/ekf/odom"),
    ]
    path = write_bag(tmp_path / "two", fmt, streams)
    with open_bag(path) as bag:
        with pytest.raises(
            BagError, match=r"several nav_msgs/msg/Odometry topics \(/ekf/odom, /wheel/odom\).*--odom-topic"
        ):
            bag.find_odometry_topic()
        assert bag.find_odometry_topic("/ekf/odom") == "/ekf/odom"
        with pytest.raises(
            BagError, match=r"--odom-topic /odom: no such topic \(topics: /ekf/odom .*/wheel/odom"
        ):
            bag.find_odometry_topic("/odom")
        with pytest.raises(
            BagError,
            match="--cmd-topic /wheel/odom: expected geometry_msgs/msg/Twist or geometry_msgs/msg/TwistStamped, got nav_msgs/msg/Odometry",
        ):
            bag.find_command_topic("/wheel/odom")
        assert bag.find_command_topic() == (None, "the bag has no Twist or TwistStamped topic")


def test_bag_without_odometry(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "bag", "ros1", [twist_stream("ros1", [(0.0, 1.0, 0.0)])])
    with (
        open_bag(path) as bag,
        pytest.raises(
            BagError,
            match=r"bag\.bag: no nav_msgs/msg/Odometry topic \(topics: /cmd_vel \(geometry_msgs/msg/Twist\)\)",
        ),
    ):
        bag.find_odometry_topic()


def test_foreign_odometry_type_is_named(tmp_path: Path) -> None:
    """A custom message type on /odom (with its definition embedded) is reported, not misread."""
    path = tmp_path / "custom"
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(
            "/odom",
            "acme_msgs/msg/Pose2D",
            msgdef="float64 x\nfloat64 y\nfloat64 theta\n",
            rihs01="RIHS01_" + "0" * 64,
        )
        writer.write(connection, EPOCH_NS, b"\x00\x01\x00\x00" + bytes(24))
    with pytest.raises(BagError, match=r"custom: cannot open the ros2-mcap bag: .*acme_msgs/msg/Pose2D"):
        open_bag(path)


def test_unknown_type_without_definition(tmp_path: Path) -> None:
    """A type without an embedded definition and unknown to the type store fails on read, naming the topic."""
    path = write_bag(tmp_path / "bag", "ros2-mcap", [odometry_stream("ros2-mcap", arc(n=5))])
    mcap = path / "bag.mcap"
    salvaged = _ScannedMcap.salvaged(mcap)
    salvaged.topics = {
        name: dataclasses.replace(t, msgtype="acme_msgs/msg/Odom") for name, t in salvaged.topics.items()
    }
    _, _, raw = next(salvaged.raw(["/odom"]))
    with pytest.raises(BagError, match="topic /odom: unknown message type acme_msgs/msg/Odom"):
        salvaged.deserialize("/odom", raw)


def _long_mcap(tmp_path: Path) -> tuple[Path, int]:
    """An MCAP bag with several chunks (rosbags flushes a chunk at 1 MiB)."""
    n = 4000
    path = write_bag(tmp_path / "long", "ros2-mcap", [odometry_stream("ros2-mcap", arc(n=n, omega=0.05))])
    return path, n


def test_truncated_mcap_is_salvaged_up_to_where_it_ends(tmp_path: Path) -> None:
    path, n = _long_mcap(tmp_path)
    with open_bag(path) as bag:
        full = bag.odometry("/odom")
    killed = tmp_path / "killed"
    killed.mkdir()
    data = (path / "long.mcap").read_bytes()
    (killed / "killed.mcap").write_bytes(data[: int(len(data) * 0.7)])  # no metadata.yaml, no footer
    with open_bag(killed) as bag:
        assert bag.truncated
        assert len(bag.warnings) == 2
        assert "no metadata.yaml" in bag.warnings[0] and "truncated MCAP" in bag.warnings[1]
        track = bag.odometry(bag.find_odometry_topic())
    assert 0 < len(track) < n
    np.testing.assert_array_equal(track.x, full.x[: len(track)])
    np.testing.assert_array_equal(track.log_ns, full.log_ns[: len(track)])


def test_mcap_cut_inside_its_first_chunk_is_read_up_to_the_cut(tmp_path: Path) -> None:
    path, _ = _long_mcap(tmp_path)
    with open_bag(path) as bag:
        full = bag.odometry("/odom")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((path / "long.mcap").read_bytes()[:5000])
    with open_bag(cut) as bag:
        assert "from a chunk cut short; the file ends inside a record: 4957 bytes from offset 43 of 5000" in (
            bag.warnings[0]
        ), bag.warnings
        track = bag.odometry(bag.find_odometry_topic())
    assert 0 < len(track) < 10
    np.testing.assert_array_equal(track.x, full.x[: len(track)])


def test_mcap_cut_before_any_message_says_what_was_cut(tmp_path: Path) -> None:
    path, _ = _long_mcap(tmp_path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((path / "long.mcap").read_bytes()[:200])
    with open_bag(cut) as bag:
        assert "no complete message" in bag.warnings[0]
        with pytest.raises(
            BagError, match=r"no nav_msgs/msg/Odometry topic \(the bag has no topics; truncated MCAP .*no complete message"
        ):
            bag.find_odometry_topic()


def test_truncated_mcap_with_its_metadata_is_read_as_far_as_it_goes(tmp_path: Path) -> None:
    path, n = _long_mcap(tmp_path)
    with open_bag(path) as bag:
        full = bag.odometry("/odom")
    mcap = path / "long.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 10])  # metadata.yaml stays
    with open_bag(path) as bag:
        assert len(bag.warnings) == 1 and f"of the {n} metadata.yaml lists" in bag.warnings[0], bag.warnings
        track = bag.odometry(bag.find_odometry_topic())
    assert n // 20 < len(track) < n // 5
    np.testing.assert_array_equal(track.log_ns, full.log_ns[: len(track)])


@pytest.mark.parametrize("fmt", FORMATS)
def test_corrupt_and_truncated_bags_give_one_clear_error(tmp_path: Path, fmt: str) -> None:
    path = write_bag(tmp_path / "bag", fmt, [odometry_stream(fmt, arc(n=300))])
    storage = path if fmt == "ros1" else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    data = storage.read_bytes()
    # Garbage over the middle of the file: the index, records or pages no longer parse.
    damaged = bytearray(data)
    damaged[len(data) // 3 : len(data) // 3 + 4000] = bytes(range(256)) * 15 + bytes(160)
    storage.write_bytes(bytes(damaged))
    with pytest.raises(BagError, match=re.escape(str(path))), open_bag(path) as bag:
        bag.odometry(bag.find_odometry_topic())
    if fmt == "ros1":
        storage.write_bytes(data[: len(data) // 2])
        with pytest.raises(BagError, match=r"bag\.bag: cannot open the ros1 bag: .*rosbag reindex"):
            open_bag(path)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.bag", b"", "empty file, not a bag"),
        ("noise.bag", b"hello, not a bag at all", "not a ROS bag"),
        ("renamed.db3", b"#ROSBAG V2.0\n" + bytes(100), "looks like a ros1 bag but is not named \\*.bag"),
        ("header.mcap", b"\x89MCAP0\r\n" + bytes(3), "header.mcap"),
        ("pages.db3", b"SQLite format 3\x00" + bytes(200), "cannot open the ros2-sqlite3 bag"),
    ],
)
def test_not_a_bag(tmp_path: Path, name: str, content: bytes, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(BagError, match=message), open_bag(path) as bag:
        bag.find_odometry_topic()


def test_missing_paths_and_empty_directories(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="nothing: no such file or directory"):
        open_bag(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="not a ROS 2 bag directory"):
        open_bag(tmp_path / "empty")


def test_directory_bag_with_metadata_removed_still_reads(tmp_path: Path) -> None:
    fmt = "ros2-sqlite3"
    trajectory = arc(n=20)
    path = write_bag(tmp_path / "bag", fmt, [odometry_stream(fmt, trajectory)])
    (path / "metadata.yaml").unlink()
    with open_bag(path) as bag:
        assert "no metadata.yaml" in bag.warnings[0]
        np.testing.assert_array_equal(bag.odometry("/odom").x, trajectory.x)
    shutil.copy(path / "bag.db3", path / "other.db3")
    with pytest.raises(BagError, match=r"no metadata\.yaml and 2 storage files"):
        open_bag(path)


def test_ros1_typestore_reads_header_seq(tmp_path: Path) -> None:
    """ROS 1 Header has seq; the conversion reads the same stamp either way."""
    store = typestore_of("ros1")
    assert "seq" in store.types["std_msgs/msg/Header"].__dataclass_fields__
    path = write_bag(
        tmp_path / "b", "ros1", [odometry_stream("ros1", arc(n=3), header_origin_ns=1_500_000_000)]
    )
    with open_bag(path) as bag:
        track = bag.odometry("/odom")
    assert track.header_ns[0] == 1_500_000_000


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    ("frame_id", "child"),
    [("odom", "base_link"), ("", ""), ("map", "b"), ("a_long_frame/x", "base_footprint_"), ("öd", "bäse")],
)
def test_fast_odometry_decoding_matches_rosbags(tmp_path: Path, fmt: str, frame_id: str, child: str) -> None:
    """Every string length (so every CDR alignment case) decodes to exactly what rosbags deserializes."""
    store = typestore_of(fmt)
    stream = odometry_stream(fmt, arc(n=8, omega=-0.7), frame_id=frame_id, header_origin_ns=1_234_567_891)
    for _, message in stream.messages:
        message.child_frame_id = child
    path = write_bag(tmp_path / "bag", fmt, [stream])
    layout = OdometryLayout.ROS1 if fmt == "ros1" else OdometryLayout.CDR
    with open_bag(path) as bag:
        raws = [raw for _, raw in bag._raw("/odom")]
        track = bag.odometry("/odom")
    assert len(raws) == 8
    for raw in raws:
        expected = _odometry_fields(
            store.deserialize_ros1(raw, "nav_msgs/msg/Odometry")
            if fmt == "ros1"
            else store.deserialize_cdr(raw, "nav_msgs/msg/Odometry")
        )
        assert layout.decode(raw) == expected
    assert (track.frame_id, track.child_frame_id) == (frame_id, child)
    # Bytes of another layout are refused, not misread.
    assert layout.decode(raws[0][:-8]) is None
    assert layout.decode(raws[0] + bytes(8)) is None


def test_standard_odometry_digests_are_rosbags_own() -> None:
    from rosbags.typesys import Stores, get_typestore

    for store in (Stores.ROS2_FOXY, Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY):
        assert get_typestore(store).hash_rihs01(ODOM_TYPE) == ODOMETRY_RIHS01
    assert get_typestore(Stores.ROS1_NOETIC).generate_msgdef(ODOM_TYPE)[1] == ODOMETRY_MD5


@pytest.mark.parametrize("fmt", FORMATS)
def test_standard_odometry_is_read_without_rosbags_deserializer(tmp_path: Path, fmt: str) -> None:
    """The bag's digest proves the standard layout: no message goes through rosbags (whose code generation is slow)."""
    path = write_bag(tmp_path / "bag", fmt, [odometry_stream(fmt, arc(n=30), frame_id="ödom")])
    with open_bag(path) as bag:
        def refuse(topic: str, raw: bytes) -> None:
            raise AssertionError("deserialized by rosbags")

        bag._storage.deserialize = refuse  # type: ignore[method-assign]
        track = bag.odometry("/odom")
    assert (track.frame_id, track.child_frame_id, len(track)) == ("ödom", "base_link", 30)


FOREIGN_ODOMETRY = """std_msgs/Header header
string child_frame_id
geometry_msgs/TwistWithCovariance twist
geometry_msgs/PoseWithCovariance pose
"""
"""nav_msgs/Odometry as a fork might define it: the same bytes, the twist first (only the definition tells)."""


def test_a_foreign_odometry_definition_goes_through_rosbags(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types = {name: definition for name, definition in get_typestore(Stores.ROS2_HUMBLE).fielddefs.items()
             if name != ODOM_TYPE}
    store.register({**types, **get_types_from_msg(FOREIGN_ODOMETRY, ODOM_TYPE)})
    digest = store.hash_rihs01(ODOM_TYPE)
    assert digest != ODOMETRY_RIHS01
    standard = typestore_of("ros2-mcap")
    trajectory = arc(n=12, omega=0.4)
    path = tmp_path / "fork"
    # The bag embeds the whole definition (the fork's Odometry and the standard types it uses).
    msgdef, _ = store.generate_msgdef(ODOM_TYPE, ros_version=2)
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/odom", ODOM_TYPE, msgdef=msgdef, rihs01=digest)
        for t, x, y, psi, v, omega in zip(trajectory.t, trajectory.x, trajectory.y, trajectory.psi, trajectory.v,
                                          trajectory.omega, strict=True):
            ns = EPOCH_NS + round(t * 1e9)
            normal = odometry_message(standard, "ros2-mcap", ns, x, y, psi, v, omega)
            fields = {name: getattr(normal, name) for name in ("header", "child_frame_id", "pose", "twist")}
            message = store.types[ODOM_TYPE](**fields)
            writer.write(connection, ns, store.serialize_cdr(message, ODOM_TYPE))
    with open_bag(path) as bag:
        assert bag._storage.definition_digest(ODOM_TYPE) == digest
        track = bag.odometry("/odom")
    np.testing.assert_array_equal(track.x, trajectory.x)
    np.testing.assert_array_equal(track.v, trajectory.v)
    np.testing.assert_array_equal(track.omega, trajectory.omega)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap"])
def test_decode_all_is_decode_of_each_message(fmt: str) -> None:
    store = typestore_of(fmt)
    serialize = store.serialize_ros1 if fmt == "ros1" else store.serialize_cdr
    values = [(EPOCH_NS + i * 12_345_679, i * 0.1, -3.0 * i, math.remainder(0.7 * i, 2 * math.pi), 1.5, -0.25)
              for i in range(50)]
    values += [(0, math.nan, math.inf, 0.0, -math.inf, 1e308), (2**31 * 10**9 - 1, -0.0, 5e-324, 3.0, 0.0, 0.0)]
    raws = [bytes(serialize(odometry_message(store, fmt, *v, frame_id="map" if i % 2 else "odo"), ODOM_TYPE))
            for i, v in enumerate(values)]  # frame ids of one length, different bytes: one layout
    layout = OdometryLayout.ROS1 if fmt == "ros1" else OdometryLayout.CDR
    decoded = layout.decode_all(raws)
    assert decoded is not None
    stamps, rows = decoded
    one_by_one = [layout.decode(raw) for raw in raws]
    assert stamps.tolist() == [row[0] for row in one_by_one if row is not None]
    assert rows.tobytes() == np.array([row[1:] for row in one_by_one if row is not None]).tobytes()  # bit for bit
    longer = bytes(serialize(odometry_message(store, fmt, *values[0], frame_id="odom"), ODOM_TYPE))
    assert layout.decode_all([*raws, longer]) is None  # another layout: decoded one by one instead
    if fmt != "ros1":
        assert layout.decode_all([raws[0], b"\x01\x00" + raws[1][2:]]) is None  # big-endian CDR


def test_a_small_mcap_is_read_in_the_order_rosbags_reads_it(tmp_path: Path) -> None:
    """Three topics, ties across them, stamps out of file order, several chunks: one pass from memory
    gives what rosbags' reader gives."""
    store = typestore_of("ros2-mcap")
    twist = store.types["geometry_msgs/msg/Twist"]
    vector = store.types["geometry_msgs/msg/Vector3"]
    string = store.types["std_msgs/msg/String"]
    path = tmp_path / "mixed"
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        odom = writer.add_connection("/odom", ODOM_TYPE, typestore=store)
        cmd = writer.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=store)
        text = writer.add_connection("/notes", "std_msgs/msg/String", typestore=store)
        for i in range(3000):  # about 2.5 MB: three chunks
            ns = EPOCH_NS + (i if i % 7 else i - 40) * 10_000_000
            writer.write(odom, ns, store.serialize_cdr(odometry_message(store, "ros2-mcap", ns, i, 0.0, 0.0, 1.0, 0.0),
                                                       ODOM_TYPE))
            writer.write(cmd, ns, store.serialize_cdr(twist(linear=vector(x=i, y=0.0, z=0.0),
                                                            angular=vector(x=0.0, y=0.0, z=0.0)), "geometry_msgs/msg/Twist"))
            if i % 100 == 0:
                writer.write(text, ns - 5, store.serialize_cdr(string(data=f"note {i}"), "std_msgs/msg/String"))
    topics = ["/odom", "/cmd_vel", "/notes"]
    rosbags = _RosbagsStorage(path, "ros2-mcap", None)
    try:
        for target in (path, path / "mixed.mcap"):  # the bag directory, and its file alone
            with open_bag(target) as bag:
                storage = bag._storage
                assert isinstance(storage, _ScannedMcap)  # read in one pass, without rosbags' reader
                fast = list(storage.raw(topics))
                assert list(rosbags.raw(topics)) == fast
                assert bag.topics == rosbags.topics and not bag.truncated
                for msgtype in (ODOM_TYPE, "geometry_msgs/msg/Twist", "std_msgs/msg/String"):
                    assert storage.definition_digest(msgtype) == rosbags.definition_digest(msgtype)
                raw = [m for t, _, m in fast if t == "/cmd_vel"][7]
                # Each type store generates its own classes: the same message reads the same.
                assert repr(storage.deserialize("/cmd_vel", raw)) == repr(rosbags.deserialize("/cmd_vel", raw))
                assert [n for _, n, _ in fast] == sorted(n for _, n, _ in fast) and len(fast) == 6030
        assert storage.definition_digest(ODOM_TYPE) == ODOMETRY_RIHS01
    finally:
        rosbags.close()


@pytest.mark.parametrize(
    ("edit", "why"),
    [
        (lambda info: info.update(message_count=info["message_count"] + 1), "a total the file does not hold"),
        (lambda info: info["topics_with_message_count"][0].update(message_count=4), "a topic count it does not hold"),
        (lambda info: info.update(relative_file_paths=["other.mcap"]), "another file"),
        (lambda info: info.update(version=10), "a version rosbags does not read"),
        (lambda info: info["topics_with_message_count"][0]["topic_metadata"].update(type="acme_msgs/msg/Odom"),
         "another type"),
        (lambda info: info["topics_with_message_count"][0]["topic_metadata"].update(
            type_description_hash="RIHS01_" + "0" * 64), "another definition hash"),
        (lambda info: info.pop("topics_with_message_count"), "no topics"),
    ],
)
def test_a_bag_whose_metadata_disagrees_with_its_file_goes_to_rosbags(tmp_path: Path, edit: object, why: str) -> None:
    """What rosbags would check is checked: any disagreement and rosbags reads (or refuses) the bag itself."""
    import yaml

    path = write_bag(tmp_path / "bag", "ros2-mcap", [odometry_stream("ros2-mcap", arc(n=5))])
    with open_bag(path) as bag:
        assert isinstance(bag._storage, _ScannedMcap), "the unedited bag is read in one pass"
    metadata = path / "metadata.yaml"
    tree = yaml.safe_load(metadata.read_text())
    edit(tree["rosbag2_bagfile_information"])  # type: ignore[operator]
    metadata.write_text(yaml.safe_dump(tree))
    try:
        with open_bag(path) as bag:
            assert isinstance(bag._storage, _RosbagsStorage), why
    except BagError as exc:
        assert str(exc).startswith(f"{path}: cannot open the ros2-mcap bag: "), why


def test_a_topic_on_channels_of_two_types_goes_to_rosbags(tmp_path: Path) -> None:
    """The one-pass reader takes a topic to have one type; a bag that says otherwise is rosbags' to read."""
    store = typestore_of("ros2-mcap")
    string = store.types["std_msgs/msg/String"]
    path = tmp_path / "mixed"
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        odom = writer.add_connection("/odom", ODOM_TYPE, typestore=store)
        notes = writer.add_connection("/odom", "std_msgs/msg/String", typestore=store)
        writer.write(odom, EPOCH_NS, store.serialize_cdr(
            odometry_message(store, "ros2-mcap", EPOCH_NS, 0, 0.0, 0.0, 1.0, 0.0), ODOM_TYPE))
        writer.write(notes, EPOCH_NS + 1, store.serialize_cdr(string(data="not odometry"), "std_msgs/msg/String"))
    for target in (path, path / "mixed.mcap"):  # its metadata.yaml lists both; the file alone says it too
        try:
            with open_bag(target) as bag:
                assert isinstance(bag._storage, _RosbagsStorage)
        except BagError as exc:
            assert str(exc).startswith(f"{target}: cannot open the ros2-mcap bag: ")
