"""Replay through the real runtime (state machine, observation, ONNX policies) of real bags of all formats."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures.bundles import controller_model, replace_model
from tests.sil.bagfactory import (
    EPOCH_NS,
    FORMATS,
    Trajectory,
    arc,
    odometry_stream,
    string_stream,
    twist_stream,
    write_bag,
)
from tests.sil.recordfactory import fly, with_json_diagnostics
from vcrl.core.cli import main
from vcrl.core.frames import FrameTransform
from vcrl.core.observation import observe
from vcrl.hlm.outcomes import outcomes_from_dict
from vcrl.runtime.bundle import load_bundle
from vcrl.runtime.record import read_record, record_typestore
from vcrl.sil.assess import Poses
from vcrl.sil.replay import ReplayError, prepare_replay, replay

ROOT = Path(__file__).resolve().parents[2]
SOUTH_ROUTE = ["c0", "c6", "c7", "c8", "c9", "c5"]




@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory, bundle_dir: Path) -> Path:
    return fly(bundle_dir, tmp_path_factory.mktemp("flight") / "record")


def _replay(path: Path, bundle, **kwargs: object):
    inp = prepare_replay(path, bundle.manifest.mission.task.initial, **kwargs)  # type: ignore[arg-type]
    return replay(inp, bundle)


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_runtime_sees_exactly_the_bag_observations(
    tmp_path: Path, fmt: str, bundle, south: Trajectory
) -> None:
    path = write_bag(tmp_path / "bag", fmt, [odometry_stream(fmt, south)])
    result = _replay(path, bundle)
    assert result.final_state.value == "succeeded"
    assert [o.subtask for o in result.outcomes] == SOUTH_ROUTE
    assert all(o.result == "succeeded" for o in result.outcomes)
    checked = 0
    for now, out in zip(result.t, result.outputs, strict=True):
        if out.obs is None:
            continue
        k = int(np.searchsorted(south.t, now, side="right")) - 1  # the newest sample at the tick
        goal = bundle.exit(out.subtask)
        expected = observe(
            south.x[k], south.y[k], south.psi[k], south.v[k], south.omega[k], goal.cx, goal.cy, goal.heading
        )
        np.testing.assert_allclose(out.obs, expected, atol=2e-6)
        checked += 1
    assert checked > 0.95 * len(result.t)
    # Ticks at 80 Hz over the bag's time; every odometry message released up to the goal.
    np.testing.assert_allclose(np.diff(result.t), 1.0 / 80.0, atol=1e-12)
    assert result.telemetry_used == int(np.searchsorted(south.t, result.t[-1], side="right"))


def test_sim_time_and_wall_clock_stamps_replay_alike(tmp_path: Path, bundle, south: Trajectory) -> None:
    fmt = "ros2-mcap"
    wall = write_bag(tmp_path / "wall", fmt, [odometry_stream(fmt, south, header_origin_ns=EPOCH_NS)])
    sim = write_bag(tmp_path / "sim", fmt, [odometry_stream(fmt, south, header_origin_ns=12_500_000)])
    a, b = _replay(wall, bundle), _replay(sim, bundle)
    assert a.input.origin_ns == EPOCH_NS and b.input.origin_ns == 12_500_000
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.v, b.v)
    np.testing.assert_array_equal(a.omega, b.omega)
    # The receive clock (log time, 3 ms after the stamp here) gives the same replay when the delay is constant.
    c = _replay(wall, bundle, clock="receive")
    np.testing.assert_array_equal(a.v, c.v)
    assert c.input.origin_ns == EPOCH_NS + 3_000_000


def test_unstamped_odometry_needs_the_receive_clock(tmp_path: Path, bundle) -> None:
    fmt = "ros1"
    trajectory = arc(n=50, start=(-26.0, 0.0, 0.0))
    stream = odometry_stream(fmt, trajectory)
    for _, message in stream.messages:
        message.header.stamp.sec, message.header.stamp.nanosec = 0, 0
    path = write_bag(tmp_path / "bag", fmt, [stream])
    with pytest.raises(ReplayError, match=r"every header stamp is 0 ns.*--clock receive"):
        _replay(path, bundle)
    assert len(_replay(path, bundle, clock="receive").t) > 0


def test_other_topic_names_and_stamped_commands(tmp_path: Path, bundle, south: Trajectory) -> None:
    fmt = "ros1"
    commands = [(float(t), 1.0, 0.0) for t in south.t[::4]]
    streams = [
        odometry_stream(fmt, south, topic="/warthog/platform/odom"),
        twist_stream(fmt, commands, topic="/warthog/cmd_vel_stamped", stamped=True),
        string_stream(fmt, "/rosout_text", [(EPOCH_NS, "hello")]),
    ]
    result = _replay(write_bag(tmp_path / "robot", fmt, streams), bundle)
    assert result.input.odom_topic == "/warthog/platform/odom"
    assert result.comparison is not None and result.comparison.topic == "/warthog/cmd_vel_stamped"


def test_a_left_turn_in_enu_is_a_left_turn_to_the_runtime(tmp_path: Path, bundle) -> None:
    """Driving counter-clockwise (omega > 0) away from c0's goal: the runtime sees it and steers back right."""
    fmt = "ros2-sqlite3"
    turn = arc(n=60, rate_hz=50.0, start=(-26.0, 0.0, 0.0), v=1.0, omega=0.4)
    assert turn.y[-1] > 0.0  # the bag really goes north (left of east)
    result = _replay(write_bag(tmp_path / "turn", fmt, [odometry_stream(fmt, turn)]), bundle)
    obs = np.array([o.obs for o in result.outputs if o.obs is not None])
    assert len(obs) > 50
    assert np.all(obs[:, 7] == np.float32(0.4))  # omega: positive, as recorded
    late = obs[-10:]
    assert np.all(late[:, 1] < 0.0)  # the goal (west waypoint, ahead on +x) is now to the right
    # sin(goal heading - psi) falls as psi grows counter-clockwise (ticks outpace the 50 Hz odometry: steps).
    assert np.all(np.diff(obs[:, 2]) <= 0.0) and obs[-1, 2] < obs[0, 2] - 0.4
    assert np.all(result.omega[-10:] < 0.0)  # and the go-to-goal policy turns right to come back


def test_first_pose_alignment_replays_a_bag_in_its_own_odom_frame(
    tmp_path: Path, bundle, south: Trajectory
) -> None:
    fmt = "ros2-mcap"
    # The robot's odom frame starts at its own pose: (0, 0, 0) here, while the site start is (-26, 0, 0).
    frame = FrameTransform(-26.0, 0.0, 0.7)  # site pose in... a frame rotated by -0.7 and shifted
    c, s = math.cos(-frame.yaw), math.sin(-frame.yaw)
    dx, dy = south.x - frame.x, south.y - frame.y
    odom = dataclasses.replace(
        south, x=c * dx - s * dy, y=s * dx + c * dy, psi=np.angle(np.exp(1j * (south.psi - frame.yaw)))
    )
    assert abs(odom.x[0]) < 1e-12 and abs(odom.y[0]) < 1e-12
    site = _replay(write_bag(tmp_path / "site", fmt, [odometry_stream(fmt, south)]), bundle)
    robot_bag = write_bag(tmp_path / "robot", fmt, [odometry_stream(fmt, odom)])
    aligned = _replay(robot_bag, bundle, align="first-pose")
    assert [o.subtask for o in aligned.outcomes] == [o.subtask for o in site.outcomes] == SOUTH_ROUTE
    n = min(len(site.v), len(aligned.v))
    np.testing.assert_allclose(aligned.v[:n], site.v[:n], atol=1e-5)
    np.testing.assert_allclose(aligned.omega[:n], site.omega[:n], atol=1e-5)
    unaligned = _replay(robot_bag, bundle)
    assert unaligned.final_state.value != "succeeded"


@pytest.mark.parametrize("stamped", [True, False])
def test_recorded_commands_are_compared_tick_by_tick(
    tmp_path: Path, bundle, south: Trajectory, stamped: bool
) -> None:
    fmt = "ros2-mcap"
    reference = _replay(write_bag(tmp_path / "ref", fmt, [odometry_stream(fmt, south)]), bundle)
    offset_v = 0.1
    commands = [
        (float(t), float(v) + offset_v, float(w))
        for t, v, w in zip(reference.t, reference.v, reference.omega, strict=True)
    ]
    streams = [
        odometry_stream(fmt, south, log_delay_ns=0),
        twist_stream(fmt, commands, stamped=stamped),
    ]
    result = _replay(write_bag(tmp_path / "bag", fmt, streams), bundle)
    comparison = result.comparison
    assert comparison is not None
    assert comparison.overall.ticks == len(result.t)
    assert comparison.overall.rms_v == pytest.approx(offset_v, abs=1e-9)
    assert comparison.overall.max_v == pytest.approx(offset_v, abs=1e-9)
    assert comparison.overall.rms_omega == pytest.approx(0.0, abs=1e-9)
    assert set(comparison.per_subtask) >= set(SOUTH_ROUTE)
    assert len(comparison.over_time) == math.ceil(result.t[-1] + 1e-9)


def test_a_flight_record_is_reproduced_tick_for_tick(record: Path, bundle) -> None:
    result = _replay(record, bundle)
    flight = read_record(record)
    determinism = result.determinism
    assert determinism is not None
    assert determinism.reproduced, determinism.first_divergence
    assert determinism.ticks == len(flight.diagnostics) == len(result.t)
    assert determinism.max_command_difference <= 1e-6
    np.testing.assert_allclose(result.v, [c.v for c in flight.commands], atol=1e-6)
    assert [o.subtask for o in result.outcomes] == SOUTH_ROUTE


def test_vehicle_waits_and_an_operator_stop_are_replayed_as_recorded(
    tmp_path: Path, bundle_dir: Path, bundle
) -> None:
    record = fly(bundle_dir, tmp_path / "record", ready_after=2.0, abort_after=12.0)
    flight = read_record(record)
    states = [d["state"] for d in flight.diagnostics]
    assert "waiting_for_vehicle" in states and states[-1] == "aborted"
    determinism = _replay(record, bundle).determinism
    assert determinism is not None and determinism.reproduced, determinism.first_divergence


def test_json_report_has_no_nan(tmp_path: Path, bundle_dir: Path, capsys) -> None:
    """Recorded commands entirely after the mission ended: nothing to compare, reported as null."""
    fmt = "ros2-mcap"
    short = arc(n=50, rate_hz=50.0, start=(-26.0, 0.0, 0.0), v=1.0, omega=0.0)
    path = write_bag(
        tmp_path / "bag", fmt, [odometry_stream(fmt, short), twist_stream(fmt, [(30.0, 1.0, 0.0)])]
    )
    assert main(["replay", str(path), "--bundle", str(bundle_dir), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["commands"]["overall"] == {
        "ticks": 0,
        "rms_v": None,
        "rms_omega": None,
        "max_v": None,
        "max_omega": None,
    }


def test_a_different_policy_is_caught_at_the_first_tick_it_acts(
    tmp_path: Path, record: Path, bundle_dir: Path
) -> None:
    other = shutil.copytree(bundle_dir, tmp_path / "other")
    replace_model(other, "c7", controller_model((0.0, -1.0), (1.8, 1.0), subtask_id="c7"))
    result = _replay(record, load_bundle(other))
    first = result.determinism.first_divergence
    assert first is not None
    assert "from the same observation (a different policy or bundle?)" in first.reason
    flight = read_record(record)
    assert flight.diagnostics[first.tick]["subtask"] == "c7"
    assert flight.diagnostics[first.tick - 1]["subtask"] == "c6"  # the first c7 tick


def test_different_odometry_and_state_divergences_are_named(record: Path, bundle) -> None:
    inp = prepare_replay(record, bundle.manifest.mission.task.initial)
    p = inp.poses
    moved = dataclasses.replace(
        inp, poses=Poses(p.t, p.x + np.where(p.t > 10.0, 0.2, 0.0), p.y, p.psi, p.v, p.omega)
    )
    first = replay(moved, bundle).determinism.first_divergence
    assert first is not None and first.reason.startswith("different observation: goal_")
    assert first.t == pytest.approx(10.0, abs=0.05)
    stale = replay(inp, bundle, stale_after=0.005).determinism.first_divergence
    assert stale is not None and "in the record, fault in the replay" in stale.reason


def test_a_record_with_json_diagnostics_replays_tick_for_tick(tmp_path: Path, record: Path, bundle) -> None:
    """A record from before ticks were TickDiagnostics gives the replay the same ticks, and reproduces."""
    legacy = with_json_diagnostics(record, tmp_path / "legacy")
    initial = bundle.manifest.mission.task.initial
    old, new = prepare_replay(legacy, initial), prepare_replay(record, initial)
    assert old.ticks is not None and new.ticks is not None
    np.testing.assert_array_equal(old.ticks.t, new.ticks.t)
    assert dataclasses.replace(old.ticks, t=new.ticks.t) == new.ticks
    assert replay(old, bundle).determinism.reproduced


def _killed_copy(record: Path, killed: Path, chunk_every: int = 400) -> Path:
    """The record as a recorder killed mid-flight leaves it: MCAP chunks flushed so far, no footer, no metadata."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    with Reader(record) as reader:
        messages = [(c.topic, c.msgtype, t, raw) for c, t, raw in reader.messages()]
    store = record_typestore()
    with Writer(killed, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for n, (topic, msgtype, stamp, raw) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], stamp, raw)
            if n % chunk_every == chunk_every - 1:
                writer.storage.close_chunk()  # what the recorder's periodic flush does
    (killed / "metadata.yaml").unlink()
    mcap = killed / f"{killed.name}.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    return killed


def test_a_killed_flight_record_replays_up_to_where_it_ends(
    tmp_path: Path, record: Path, bundle_dir: Path, capsys
) -> None:
    killed = _killed_copy(record, tmp_path / "killed")
    code = main(["replay", str(killed), "--bundle", str(bundle_dir), "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    assert "truncated MCAP" in captured.err and "no metadata.yaml" in captured.err
    assert report["determinism"]["reproduced"]
    full = len(read_record(record).diagnostics)
    assert 0.3 * full < report["determinism"]["ticks"] < 0.7 * full


def test_cli_replay_writes_a_flight_record_that_replays_and_assesses(
    tmp_path: Path, record: Path, bundle_dir: Path, capsys
) -> None:
    out = tmp_path / "replayed"
    assert main(["replay", str(record), "--bundle", str(bundle_dir), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "flight record reproduced tick for tick" in text and "wrote" in text
    written = read_record(out)
    assert len(written.commands) == len(read_record(record).commands)
    assert any(e.get("reason") == "bundle" for e in written.events)
    assert main(["replay", str(out), "--bundle", str(bundle_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["determinism"]["reproduced"]
    assert (
        main(["assess", str(out), str(record), "--bundle", str(bundle_dir), "--json"]) == 0
    )
    outcome = outcomes_from_dict(json.loads(capsys.readouterr().out))
    assert {sid: (o.successes, o.trials) for sid, o in outcome.subtasks.items()} == {
        sid: (2, 2) for sid in SOUTH_ROUTE
    }


def test_cli_exit_codes_and_one_line_errors(tmp_path: Path, bundle_dir: Path, record: Path, capsys) -> None:
    fmt = "ros2-sqlite3"
    two = write_bag(
        tmp_path / "two",
        fmt,
        [
            odometry_stream(fmt, arc(n=5), topic="/a"),
            odometry_stream(fmt, arc(n=5), topic="/b"),
            string_stream(fmt, "/chatter", [(EPOCH_NS, "x")]),
        ],
    )
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + bytes(300))
    other = shutil.copytree(bundle_dir, tmp_path / "other")
    replace_model(other, "c0", controller_model((0.0, -1.0), (1.5, 1.0), subtask_id="c0"))
    cases = [
        (
            ["replay", str(two), "--bundle", str(bundle_dir)],
            2,
            "several nav_msgs/msg/Odometry topics (/a, /b)",
        ),
        (
            ["replay", str(two), "--bundle", str(bundle_dir), "--odom-topic", "/c"],
            2,
            "--odom-topic /c: no such topic",
        ),
        (
            ["replay", str(two), "--bundle", str(bundle_dir), "--odom-topic", "/chatter"],
            2,
            "expected nav_msgs/msg/Odometry, got std_msgs/msg/String",
        ),
        (["replay", str(garbage), "--bundle", str(bundle_dir)], 2, "garbage.bag: cannot open the ros1 bag"),
        (
            ["replay", str(tmp_path / "nope"), "--bundle", str(bundle_dir)],
            2,
            "nope: no such file or directory",
        ),
        (
            ["replay", str(record), "--bundle", str(other)],
            1,
            "flight record NOT reproduced: first divergence at tick",
        ),
        (["assess", str(record)], 2, "needs --mission M or --bundle B"),
    ]
    for argv, code, message in cases:
        assert main(argv) == code, argv
        captured = capsys.readouterr()
        assert message in captured.err + captured.out, (argv, captured)
        assert "Traceback" not in captured.err
        if code == 2:
            assert captured.err.count("\n") == 1 and captured.err.startswith("error: ")


def test_speed_paces_the_output_only(tmp_path: Path, bundle_dir: Path, capsys) -> None:
    fmt = "ros2-mcap"
    short = arc(n=50, rate_hz=50.0, start=(-26.0, 0.0, 0.0), v=1.0, omega=0.0)  # one second of bag
    path = write_bag(tmp_path / "short", fmt, [odometry_stream(fmt, short)])
    results = []
    for extra in (["--speed", "4"], ["--as-fast-as-possible"]):
        start = time.monotonic()
        assert main(["replay", str(path), "--bundle", str(bundle_dir), "--json", *extra]) == 0
        results.append((time.monotonic() - start, json.loads(capsys.readouterr().out)))
    (paced, a), (fast, b) = results
    assert paced >= 0.98 / 4
    assert a["events"] == b["events"] and a["ticks"] == b["ticks"]
    assert fast < paced + 1.0
