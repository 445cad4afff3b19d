"""Writing real bags with rosbags from known trajectories, in all three formats.

`write_bag(path, fmt, streams)` writes a ROS 1 `.bag` (`fmt="ros1"`, Noetic type
store), a ROS 2 sqlite3 or MCAP bag directory (`"ros2-sqlite3"`, `"ros2-mcap"`,
Humble type store) and returns the path to open. Streams are built with
`odometry_stream`, `twist_stream` and `string_stream` from known values.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")
EPOCH_NS = 1_717_000_000_123_456_789
"""A wall-clock origin (June 2024) for log times and wall-clock header stamps."""


def typestore_of(fmt: str) -> Any:
    return get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)


@dataclass(frozen=True)
class Trajectory:
    """Known robot states at times t (s, from 0), site frame ENU."""

    t: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    psi: npt.NDArray[np.float64]
    v: npt.NDArray[np.float64]
    omega: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.t)


def arc(
    n: int = 200,
    rate_hz: float = 50.0,
    start: tuple[float, float, float] = (-26.0, 0.0, 0.0),
    v: float = 1.5,
    omega: float = 0.3,
) -> Trajectory:
    """Constant speed and yaw rate from `start` (omega > 0 turns left), sampled exactly."""
    t = np.arange(n) / rate_hz
    x0, y0, psi0 = start
    psi = psi0 + omega * t
    if omega == 0.0:
        x = x0 + v * t * math.cos(psi0)
        y = y0 + v * t * math.sin(psi0)
    else:
        x = x0 + v / omega * (np.sin(psi) - math.sin(psi0))
        y = y0 - v / omega * (np.cos(psi) - math.cos(psi0))
    wrapped = np.angle(np.exp(1j * psi))
    return Trajectory(t, x, y, wrapped, np.full(n, v), np.full(n, omega))


def _time(store: Any, ns: int) -> Any:
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(store: Any, fmt: str, ns: int, frame_id: str, seq: int) -> Any:
    header = store.types["std_msgs/msg/Header"]
    if fmt == "ros1":
        return header(seq=seq, stamp=_time(store, ns), frame_id=frame_id)
    return header(stamp=_time(store, ns), frame_id=frame_id)


def odometry_message(
    store: Any,
    fmt: str,
    stamp_ns: int,
    x: float,
    y: float,
    psi: float,
    v: float,
    omega: float,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    seq: int = 0,
) -> Any:
    t = store.types
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(psi / 2.0), w=math.cos(psi / 2.0)
        ),
    )
    twist = t["geometry_msgs/msg/Twist"](
        linear=t["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
        angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=omega),
    )
    return t["nav_msgs/msg/Odometry"](
        header=_header(store, fmt, stamp_ns, frame_id, seq),
        child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


@dataclass(frozen=True)
class Stream:
    topic: str
    msgtype: str
    messages: Sequence[tuple[int, Any]]
    """(log time ns, message object of the format's type store)."""


def odometry_stream(
    fmt: str,
    trajectory: Trajectory,
    *,
    topic: str = "/odom",
    header_origin_ns: int = EPOCH_NS,
    log_origin_ns: int = EPOCH_NS,
    log_delay_ns: int = 3_000_000,
    frame_id: str = "odom",
) -> Stream:
    """Odometry of `trajectory`: header stamps header_origin + t, received log_delay later on the log clock."""
    store = typestore_of(fmt)
    messages = []
    for i in range(len(trajectory)):
        offset = round(float(trajectory.t[i]) * 1e9)
        message = odometry_message(
            store,
            fmt,
            header_origin_ns + offset,
            float(trajectory.x[i]),
            float(trajectory.y[i]),
            float(trajectory.psi[i]),
            float(trajectory.v[i]),
            float(trajectory.omega[i]),
            frame_id=frame_id,
            seq=i,
        )
        messages.append((log_origin_ns + offset + log_delay_ns, message))
    return Stream(topic, "nav_msgs/msg/Odometry", messages)


def twist_stream(
    fmt: str,
    commands: Sequence[tuple[float, float, float]],
    *,
    topic: str = "/cmd_vel",
    stamped: bool = False,
    header_origin_ns: int = EPOCH_NS,
    log_origin_ns: int = EPOCH_NS,
) -> Stream:
    """Velocity commands (t s, v, omega) as Twist, or TwistStamped with header stamps header_origin + t."""
    store = typestore_of(fmt)
    t = store.types
    messages = []
    for i, (when, v, omega) in enumerate(commands):
        offset = round(when * 1e9)
        twist = t["geometry_msgs/msg/Twist"](
            linear=t["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
            angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=omega),
        )
        if stamped:
            twist = t["geometry_msgs/msg/TwistStamped"](
                header=_header(store, fmt, header_origin_ns + offset, "base_link", i), twist=twist
            )
        messages.append((log_origin_ns + offset, twist))
    return Stream(topic, "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist", messages)


def string_stream(fmt: str, topic: str, items: Sequence[tuple[int, str]]) -> Stream:
    string = typestore_of(fmt).types["std_msgs/msg/String"]
    return Stream(topic, "std_msgs/msg/String", [(ns, string(data=text)) for ns, text in items])


def write_bag(path: Path, fmt: str, streams: Sequence[Stream]) -> Path:
    """Write the streams (interleaved in log-time order) and return the path to open."""
    store = typestore_of(fmt)
    events = sorted(
        ((ns, k, message) for k, stream in enumerate(streams) for ns, message in stream.messages),
        key=lambda e: e[0],
    )
    if fmt == "ros1":
        bag = path.with_suffix(".bag")
        with Writer1(bag) as writer:
            connections = [writer.add_connection(s.topic, s.msgtype, typestore=store) for s in streams]
            for ns, k, message in events:
                writer.write(connections[k], ns, store.serialize_ros1(message, streams[k].msgtype))
        return bag
    plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        connections = [writer.add_connection(s.topic, s.msgtype, typestore=store) for s in streams]
        for ns, k, message in events:
            writer.write(connections[k], ns, store.serialize_cdr(message, streams[k].msgtype))
    return path


def route(
    poses: Sequence[tuple[float, float, float]],
    speed: float = 1.5,
    rate_hz: float = 50.0,
    pause: Sequence[tuple[int, float]] = (),
) -> Trajectory:
    """A smooth drive through the poses in order (cubic Hermite legs, tangents along each pose's heading).

    The robot passes every pose exactly, at its heading, at constant `speed`;
    `pause` holds it still for (leg index, seconds) at the start of those legs.
    """
    holds = dict(pause)
    xs: list[float] = []
    ys: list[float] = []
    for leg, ((x0, y0, a0), (x1, y1, a1)) in enumerate(itertools.pairwise(poses)):
        chord = math.hypot(x1 - x0, y1 - y0)
        fine = np.linspace(0.0, 1.0, 4001)
        h00, h10 = 2 * fine**3 - 3 * fine**2 + 1, fine**3 - 2 * fine**2 + fine
        h01, h11 = -2 * fine**3 + 3 * fine**2, fine**3 - fine**2
        px = h00 * x0 + h10 * chord * math.cos(a0) + h01 * x1 + h11 * chord * math.cos(a1)
        py = h00 * y0 + h10 * chord * math.sin(a0) + h01 * y1 + h11 * chord * math.sin(a1)
        arc_length = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))))
        samples = np.arange(0.0, arc_length[-1], speed / rate_hz)
        hold = round(holds.get(leg, 0.0) * rate_hz)
        xs += [float(px[0])] * hold + np.interp(samples, arc_length, px).tolist()
        ys += [float(py[0])] * hold + np.interp(samples, arc_length, py).tolist()
    xs.append(poses[-1][0])
    ys.append(poses[-1][1])
    x, y = np.array(xs), np.array(ys)
    dx, dy = np.gradient(x), np.gradient(y)
    moving = np.hypot(dx, dy) > 1e-9
    psi = np.arctan2(dy, dx)
    # Standing still keeps the last heading (gradient of a pause is zero).
    for i in range(len(psi)):
        if not moving[i]:
            psi[i] = psi[i - 1] if i else poses[0][2]
    t = np.arange(len(x)) / rate_hz
    v = np.where(moving, speed, 0.0)
    omega = np.gradient(np.unwrap(psi)) * rate_hz
    return Trajectory(t, x, y, psi, v, omega)
