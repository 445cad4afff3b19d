"""The MAVLink link: the runtime as a companion computer of an ArduPilot Rover or PX4 rover.

`MavlinkLink` is both the loop's `TelemetrySource` and its `CommandSink`, and the
only place that knows MAVLink's frames (frames and units: docs/design.md):

- Bytes move through an owned transport (`runtime.transport`: a udpin link
  latches onto the one autopilot and hears nobody else), frames are parsed per
  datagram and decoded by `runtime.wire`, signatures checked by `runtime.signing`.
- HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID, component
  191, with the vehicle's system id; MAVLink 2, optionally signed. A HEARTBEAT from
  another component 191 with our system id means a second companion drives the
  vehicle: `conflict` is set (the daemon stops).
- Input only from the configured autopilot (system id, component id); with a signing
  key, only frames whose signature verifies and whose timestamp is new count.
- Telemetry asked for with MAV_CMD_SET_MESSAGE_INTERVAL and asked again while the
  measured rate stays short: `ardupilot` LOCAL_POSITION_NED + ATTITUDE (ArduPilot has no
  ODOMETRY and denies more than its 50 Hz main loop allows, so at most 40 Hz), `px4`
  ODOMETRY. Every sample is stamped with its arrival time on the loop's clock;
  repeated or reordered samples (same or older autopilot time) are dropped, and an
  autopilot reboot (time going back) is believed only after a consistent run of
  samples. Non-finite values and invalid quaternions are passed on as NaN, so
  the safety check faults on them, and noticed.
- Commands: `ardupilot` SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED with
  type_mask 1511 (vx and yaw_rate; vy = vz = 0); `px4` a LOCAL_NED velocity vector
  along the heading the yaw rate would reach in `px4_lookahead` seconds (PX4's
  differential rovers ignore yaw_rate over MAVLink).
- The site frame lands on the vehicle's local frame through a `FrameTransform`, or
  through the site's geodetic anchor and the autopilot's GPS_GLOBAL_ORIGIN (asked
  with MAV_CMD_REQUEST_MESSAGE; no telemetry is produced until it is known).
- It arms or changes mode only when `request_arm` / `request_mode` are called.
- Lockstep SIL (`vcrl run --clock vehicle`): the vehicle's TIMESYNC requests (tc1 = 0,
  ts1 = its time in ns) are the clock's beacons (`on_time`, `beacon`). The tick a beacon
  allowed is answered by its command, stamped with the beacon's time
  (`telemetry.lockstep_boot_ms`): the vehicle steps on at that datagram and takes whatever
  the tick sends after it in its next period. A tick that sent no such command is answered
  by `tick_done` (tc1 = our time, ts1 echoed) once it is done, and a request already
  answered is answered again at once (the answer was lost).
"""

from __future__ import annotations

import math
import os
import select
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as _common

from vcrl.core.errors import ConfigError, RuntimeFault
from vcrl.core.frames import (
    IDENTITY,
    FrameTransform,
    anchor_transform,
    enu_from_ned,
    yaw_ned_from_enu,
    yaw_rate_frd_from_flu,
)
from vcrl.core.regions import wrap_angle
from vcrl.runtime.signing import SignatureCheck, SigningState
from vcrl.runtime.telemetry import Clock, Telemetry, VehicleStatus, lockstep_boot_ms
from vcrl.runtime.transport import Transport, open_transport, parse_url
from vcrl.runtime.wire import (
    HEADER_LEN,
    PACKERS,
    SIGNATURE_LEN,
    Attitude,
    CommandAck,
    Frame,
    GpsGlobalOrigin,
    Heartbeat,
    LocalPositionNed,
    Odometry,
    ParamValue,
    StatusText,
    Timesync,
    decode,
    frame_bytes,
    parse,
)

# MAVLink 2 framing (signing needs it) for any pymavlink connection of this process (tests' and SIL peers)
# must be chosen before mavutil builds its dialect; the link itself needs only the common dialect's numbers.
# mavutil is not imported here: it costs the daemon 2.7 MB and about 50 ms (ssl, xml, curses) for one
# mode-name function, which `mode_name` replaces for the two profiles.
os.environ.setdefault("MAVLINK20", "1")
_mavutil: Any = sys.modules.get("pymavlink.mavutil")
if _mavutil is not None and _mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20
    _mavutil.set_dialect(_mavutil.current_dialect)

mavlink: Any = _common

COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
ARDUPILOT_ROVER_GUIDED = 15
PX4_MAIN_MODE_OFFBOARD = 6
ARDUPILOT_ROVER_HOLD = 4
PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_LOITER = 3
# vx, vy and yaw_rate used (vy sent as 0); position, vz, accelerations and yaw ignored.
# ArduPilot rejects the message unless the acceleration bits are set ("set ACC_IGNORE in mask").
ARDUPILOT_VELOCITY_MASK = 1511
# vx, vy, vz used; position, accelerations, yaw and yaw_rate ignored.
PX4_VELOCITY_MASK = 3527
# ArduPilot's main loop is 50 Hz; it denies a 50 Hz stream, grants 40 Hz.
ARDUPILOT_MAX_STREAM_HZ = 40.0
SIGNING_KEY_BYTES = 32
# A sample older than the previous one by more than this may be an autopilot reboot, not a reordering;
# it counts as one only after REBOOT_RUN such samples in a row, each at most REBOOT_STEP after the one before.
REBOOT_BACKSTEP = 5.0
REBOOT_RUN = 10
REBOOT_STEP = 1.0
STREAM_CHECK_PERIOD = 2.0
STREAM_SHORTFALL = 0.8
MIN_STREAM_HZ = 5.0
MAX_STREAM_REQUESTS = 6
"""Requests per stream at most: an autopilot that denies or ignores them is told once, not forever."""
ORIGIN_REQUEST_PERIOD = 1.0
ACK_WAIT = 3.0
"""Seconds of commands without any COMMAND_ACK before the link says the vehicle ignores them."""
PERSIST_PERIOD = 1.0
"""How often the signing timestamps go to the robot's disk (s)."""
HEARTBEAT_ID = 0
GROUND_VEHICLE_TYPES = frozenset({int(mavlink.MAV_TYPE_GROUND_ROVER), int(mavlink.MAV_TYPE_SURFACE_BOAT)})
MAX_FRAME = HEADER_LEN + 255 + 2 + SIGNATURE_LEN
MAX_GROUND_SPEED = 100.0
"""A velocity estimate beyond this (m/s, in any direction) is broken, and used as NaN."""
UNIT_QUATERNION_TOLERANCE = 1e-2
"""|q| may differ from 1 by this much (float32 estimators drift a little); more is an invalid attitude."""


class Profile(Enum):
    """Which autopilot dialect of commands and telemetry the link speaks."""

    ARDUPILOT = "ardupilot"
    """ArduPilot Rover: GUIDED, body-frame velocity and yaw rate."""
    PX4 = "px4"
    """PX4 rover: OFFBOARD, a local velocity vector."""

    @property
    def autopilot_type(self) -> int:
        """The HEARTBEAT `autopilot` field this profile's autopilot sends."""
        return int(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self is Profile.ARDUPILOT else mavlink.MAV_AUTOPILOT_PX4)

    @property
    def expected_mode(self) -> str:
        """Mode the vehicle must report for the runtime to move it."""
        return "GUIDED" if self is Profile.ARDUPILOT else "OFFBOARD"


class StartPose(NamedTuple):
    """Placement: the mission's initial pose (site frame) is where the vehicle stands when telemetry starts."""

    x: float
    y: float
    psi: float


class SiteAnchor(NamedTuple):
    """The site origin on the Earth (degrees) and the rotation of its +x axis from east (rad)."""

    latitude: float
    longitude: float
    rotation: float


@dataclass(frozen=True)
class LinkConfig:
    url: str
    """udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE[:BAUD]."""
    profile: Profile = Profile.ARDUPILOT
    system_id: int = 1
    """The vehicle's system id; the runtime uses it as its own too."""
    autopilot_component: int = 1
    """Component id of the autopilot (MAV_COMP_ID_AUTOPILOT1)."""
    signing_key: bytes | None = None
    signing_store: Path | None = None
    """Where the signing timestamps persist across runs (None: not kept, replays across restarts pass)."""
    placement: FrameTransform | SiteAnchor | StartPose = IDENTITY
    telemetry_hz: float = 40.0
    heartbeat_period: float = 1.0
    px4_lookahead: float = 1.0
    """PX4 profile: the velocity vector points where omega turns the heading in this time (s)."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            msg = f"--system-id: expected 1..255, got {self.system_id}"
            raise ConfigError(msg)
        if self.signing_key is not None and len(self.signing_key) != SIGNING_KEY_BYTES:
            msg = f"signing key: expected {SIGNING_KEY_BYTES} bytes, got {len(self.signing_key)}"
            raise ConfigError(msg)
        parse_url(self.url)
        if not (math.isfinite(self.telemetry_hz) and self.telemetry_hz > 0.0):
            msg = f"LinkConfig.telemetry_hz: expected a finite number > 0, got {self.telemetry_hz!r}"
            raise ConfigError(msg)


def load_signing_key(path: str | Path) -> bytes:
    """A MAVLink 2 signing secret: a file of exactly 32 bytes, or of 64 hex digits (one line)."""
    path = Path(path)
    try:
        with path.open("rb") as stream:  # bounded: a key is never larger (a /dev/zero key reads 66 bytes)
            raw = stream.read(2 * SIGNING_KEY_BYTES + 2)
    except OSError as exc:
        msg = f"{path}: cannot read the signing key: {exc.strerror or exc}"
        raise ConfigError(msg) from exc
    if len(raw) == SIGNING_KEY_BYTES:
        return raw
    text = raw.strip()
    if len(text) == 2 * SIGNING_KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    msg = f"{path}: signing key: expected {SIGNING_KEY_BYTES} raw bytes or {2 * SIGNING_KEY_BYTES} hex digits, got {len(raw)} bytes"
    raise ConfigError(msg)


class Notice(NamedTuple):
    """Something the autopilot told us or the link did, for the log and the record."""

    stamp: float
    kind: str
    """statustext, command_ack, stream_request or origin."""
    text: str


def quaternion_yaw(q: tuple[float, float, float, float]) -> float:
    """Yaw (NED, rad) of an attitude quaternion (w, x, y, z); NaN unless it is a finite unit quaternion."""
    w, qx, qy, qz = q
    norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if not (math.isfinite(norm) and abs(norm - 1.0) <= UNIT_QUATERNION_TOLERANCE):
        return math.nan
    return math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


ROVER_MODES = {
    0: "MANUAL", 1: "ACRO", 2: "LEARNING", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE", 8: "DOCK",
    9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}
"""ArduPilot Rover's custom_mode numbers (boats too), as pymavlink's mavutil names them."""
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS", 8: "FOLLOWME"}
"""PX4's custom main modes (bits 16-23 of custom_mode) and the sub-modes of AUTO (main mode 4, bits 24-31)."""


def mode_name(msg: Heartbeat) -> str:
    """The flight mode of a HEARTBEAT, named as pymavlink's `mavutil.mode_string_v10` names it for PX4 and
    for ArduPilot's ground vehicles (the only ones the link accepts)."""
    if msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_MODE_AUTO:
            return PX4_AUTO_SUB_MODES.get(sub, "UNKNOWN")
        return PX4_MAIN_MODES.get(main, "UNKNOWN")
    if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"Mode(0x{msg.base_mode:08x})"
    if msg.type in GROUND_VEHICLE_TYPES and msg.custom_mode in ROVER_MODES:
        return ROVER_MODES[msg.custom_mode]
    return f"Mode({msg.custom_mode})"


class _Position(NamedTuple):
    stamp: float
    received: float
    north: float
    east: float
    v_north: float
    v_east: float


class _Attitude(NamedTuple):
    stamp: float
    received: float
    yaw_ned: float
    yaw_rate_frd: float


@dataclass
class _Stream:
    message_id: int
    hz: float
    count: int = 0
    """Messages received in the current check window."""
    requests: int = 0


@dataclass
class LinkCounters:
    received: int = 0
    """Messages parsed from the autopilot."""
    foreign: int = 0
    """Messages from another system or component, ignored."""
    foreign_datagrams: int = 0
    """Datagrams from another address than the latched autopilot, dropped unparsed."""
    bad: int = 0
    """Corrupt, or rejected by signing."""
    invalid_samples: int = 0
    """Telemetry with non-finite values or an invalid quaternion (used, so safety faults on it)."""
    signed_without_key: int = 0
    """Signed frames accepted unverified because the daemon has no key (the vehicle may ignore our commands)."""
    dropped_samples: int = 0
    """Telemetry samples dropped as repeated or reordered."""
    commands: int = 0
    """Velocity setpoints sent (zero ones included)."""
    stream_requests: int = 0
    commands_long: int = 0
    """COMMAND_LONGs sent (stream and origin requests, mode, arming)."""
    acks: int = 0
    """COMMAND_ACKs received."""
    send_failures: int = 0
    """Frames the transport could not send (no autopilot latched yet, buffer full)."""
    per_type: dict[str, int] = field(default_factory=dict)


class _SampleClock:
    """Which samples of one kind count: newer than the last, or a consistent run after an autopilot reboot.

    A single sample far older than the last one is never used: it may be a replay
    or a stray. A reboot is accepted only after `REBOOT_RUN` samples in a row that
    are each older than the last accepted one by more than `REBOOT_BACKSTEP` and
    increase among themselves by less than `REBOOT_STEP` each.
    """

    def __init__(self) -> None:
        self.last: float | None = None
        self._run: list[float] = []
        self.reboots = 0

    def accept(self, stamp: float) -> bool:
        last = self.last
        if last is None or stamp > last:
            self.last = stamp
            self._run.clear()
            return True
        if stamp >= last - REBOOT_BACKSTEP:
            return False  # a repeat or a reordering
        run = self._run
        if run and not (run[-1] < stamp <= run[-1] + REBOOT_STEP):
            run.clear()
        run.append(stamp)
        if len(run) < REBOOT_RUN:
            return False
        self.last = stamp
        self.reboots += 1
        run.clear()
        return True


class MavlinkLink:
    """Telemetry source and command sink over one owned transport (single-threaded)."""

    def __init__(self, config: LinkConfig, clock: Clock) -> None:
        self.config = config
        self.clock = clock
        self.counters = LinkCounters()
        self.notices: deque[Notice] = deque(maxlen=256)
        self.transport: Transport | None = None
        self.signing: SigningState | None = (
            None if config.signing_key is None else SigningState(config.signing_key, config.signing_store)
        )
        self.params: dict[str, float] = {}
        """Autopilot parameters by name, as PARAM_VALUE answered (read, or echoed after a set)."""
        self.identity_error: str | None = None
        """Set when the autopilot's HEARTBEAT is not what --profile expects (autopilot or vehicle type)."""
        self.conflict: str | None = None
        """Set when another companion drives this vehicle (a HEARTBEAT from our system id and component)."""
        self._opened = 0.0
        self._seq = 0
        self._sent_heartbeats: deque[bytes] = deque(maxlen=4)
        self._buffer = b""
        self._position: _Position | None = None
        self._attitude: _Attitude | None = None
        self._position_clock = _SampleClock()
        self._attitude_clock = _SampleClock()
        self._latest: Telemetry | None = None
        self._dirty = False
        self._vehicle: VehicleStatus | None = None
        self._transform: FrameTransform | None = (
            config.placement if isinstance(config.placement, FrameTransform) else None
        )
        self._origin: tuple[float, float] | None = None
        self._last_heartbeat_sent = -math.inf
        self._last_origin_request = -math.inf
        self._last_persist = -math.inf
        self._last_invalid_notice = -math.inf
        self._stream_window_start = 0.0
        self._rate_denied = False
        self._denial_reported = False
        self._first_command_long: float | None = None
        self._signing_text: str | None = None
        hz = config.telemetry_hz
        ids: tuple[int, ...]
        if config.profile is Profile.ARDUPILOT:
            hz = min(hz, ARDUPILOT_MAX_STREAM_HZ)
            ids = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE)
        else:
            ids = (mavlink.MAVLINK_MSG_ID_ODOMETRY,)
        self._streams = {message_id: _Stream(message_id, hz) for message_id in ids}
        skip = {mavlink.MAVLINK_MSG_ID_ODOMETRY} if config.profile is Profile.ARDUPILOT else {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE}
        self._handlers = {msg_id: handler for msg_id, handler in _HANDLERS.items() if msg_id not in skip}
        self.on_time: Callable[[float], None] | None = None
        """Called with the vehicle's time (s) of each new TIMESYNC request (the lockstep clock's beacon)."""
        self._beacon_ns: int | None = None
        self._answered_ns: int | None = None

    # -- connection -------------------------------------------------------------------------

    def open(self) -> None:
        """Open the transport (and the signing timestamps); `ConfigError` names what the operator must fix."""
        self.transport = open_transport(self.config.url)
        try:
            if self.signing is not None:
                self.signing.open()
        except BaseException:
            self.transport.close()
            self.transport = None
            raise
        self._opened = self.clock.now()
        self._stream_window_start = self._opened
        self.service(self._opened)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.signing is not None:
            self.signing.close()

    # -- TelemetrySource --------------------------------------------------------------------

    def latest(self) -> Telemetry | None:
        return self._latest

    def vehicle(self) -> VehicleStatus | None:
        return self._vehicle

    # -- receiving --------------------------------------------------------------------------

    def wait(self, timeout: float) -> None:
        """Wait up to `timeout` s for input and parse whatever arrives meanwhile (the loop's idle)."""
        transport = self.transport
        assert transport is not None, "MavlinkLink.wait before open()"
        end = time.monotonic() + timeout
        while (remaining := end - time.monotonic()) > 0.0:
            # The transport's descriptor now, not one kept from open(): tcpin changes it on accept.
            ready, _, _ = select.select([transport.fileno()], [], [], remaining)
            if not ready:
                return
            self.poll()

    def wait_input(self, timeout: float) -> None:
        """Wait up to `timeout` s for input, parse it, and return as soon as some came (the lockstep loop's idle)."""
        transport = self.transport
        assert transport is not None, "MavlinkLink.wait_input before open()"
        ready, _, _ = select.select([transport.fileno()], [], [], max(0.0, timeout))
        if ready:
            self.poll()

    def poll(self) -> int:
        """Parse everything waiting on the transport, stamped with its arrival now. Returns the frames handled."""
        transport = self.transport
        assert transport is not None, "MavlinkLink.poll before open()"
        try:
            items = transport.receive()
        except RuntimeFault as exc:
            msg = f"--connect {self.config.url}: {exc}"
            raise RuntimeFault(msg) from exc
        count = 0
        if items:
            now = self.clock.now()
            counters = self.counters
            for data, source in items:
                if transport.datagrams:
                    if source is not None and transport.peer is not None and source != transport.peer:
                        counters.foreign_datagrams += 1
                        continue
                    result = parse(data)  # every datagram on its own: no state carried over
                else:
                    buffer = self._buffer + data
                    result = parse(buffer, final=False)
                    # Keep an unfinished frame for the next read, but never more than one frame's worth.
                    self._buffer = buffer[result.rest :][-MAX_FRAME:]
                counters.bad += result.bad
                for frame in result.frames:
                    count += self._frame(frame, source, now)
        if self._dirty:
            self._combine()
        return count

    def feed(self, data: bytes, now: float) -> None:
        """Handle one datagram as if it had arrived from the latched peer at `now` (benchmarks, property tests)."""
        result = parse(data)
        self.counters.bad += result.bad
        for frame in result.frames:
            self._frame(frame, None, now)
        if self._dirty:
            self._combine()

    def _frame(self, frame: Frame, source: object, now: float) -> int:
        counters = self.counters
        config = self.config
        if frame.system_id != config.system_id or frame.component_id != config.autopilot_component:
            if (frame.msg_id == HEARTBEAT_ID and frame.system_id == config.system_id
                    and frame.component_id == COMPANION_COMPONENT and frame.raw not in self._sent_heartbeats):
                self._on_conflict(frame, now)
            counters.foreign += 1
            return 0
        signing = self.signing
        if signing is not None:
            check = signing.check(frame)
            if check is not SignatureCheck.ACCEPTED:
                counters.bad += 1
                return 0
        elif frame.signed:
            counters.signed_without_key += 1
        transport = self.transport
        if transport is not None and transport.peer is None and source is not None:
            transport.latch(source)
            self.notices.append(Notice(now, "link", f"autopilot {frame.system_id}/{frame.component_id} at {source}"))
        counters.received += 1
        msg_id = frame.msg_id
        per_type = counters.per_type
        kind = _NAMES.get(msg_id) or str(msg_id)
        per_type[kind] = per_type.get(kind, 0) + 1
        stream = self._streams.get(msg_id)
        if stream is not None:
            stream.count += 1
        handler = self._handlers.get(msg_id)
        if handler is not None:
            msg = decode(frame)
            if msg is not None:
                handler(self, msg, now)
        return 1

    def _on_conflict(self, frame: Frame, now: float) -> None:
        if self.conflict is None:
            self.conflict = (
                f"another companion computer (system {frame.system_id}, component {frame.component_id}) "
                "is heartbeating to this vehicle: only one daemon may drive it"
            )
            self.notices.append(Notice(now, "conflict", self.conflict))

    def _on_heartbeat(self, msg: Heartbeat, now: float) -> None:
        if self.identity_error is None and (
            msg.autopilot != self.config.profile.autopilot_type or msg.type not in GROUND_VEHICLE_TYPES
        ):
            self.identity_error = (
                f"--profile {self.config.profile.value}: expected a {_enum_name('MAV_AUTOPILOT', self.config.profile.autopilot_type)} "
                f"ground vehicle, got a HEARTBEAT from {_enum_name('MAV_AUTOPILOT', msg.autopilot)} "
                f"({_enum_name('MAV_TYPE', msg.type)})"
            )
            self.notices.append(Notice(now, "identity", self.identity_error))
            return
        first = self._vehicle is None
        self._vehicle = VehicleStatus(
            received=now,
            mode=mode_name(msg),
            armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            system_id=self.config.system_id,
            component_id=self.config.autopilot_component,
            custom_mode=int(msg.custom_mode),
        )
        if first:
            self._stream_window_start = now
            self._request_streams(now)

    def _invalid(self, now: float, what: str) -> None:
        """An invalid sample: counted, and noticed at most once a second (safety turns it into a fault)."""
        self.counters.invalid_samples += 1
        if now - self._last_invalid_notice >= 1.0:
            self._last_invalid_notice = now
            self.notices.append(Notice(now, "invalid_telemetry", what))

    def _on_local_position(self, msg: LocalPositionNed, now: float) -> None:
        stamp = msg.time_boot_ms * 1e-3
        if not self._position_clock.accept(stamp):
            self.counters.dropped_samples += 1
            return
        v_north, v_east = msg.vx, msg.vy
        if not math.isfinite(msg.x + msg.y + v_north + v_east):
            self._invalid(now, f"LOCAL_POSITION_NED x={msg.x} y={msg.y} vx={v_north} vy={v_east}")
        elif math.hypot(v_north, v_east) > MAX_GROUND_SPEED:
            self._invalid(now, f"LOCAL_POSITION_NED velocity ({v_north:g}, {v_east:g}) m/s: no ground robot")
            v_north = v_east = math.nan
        self._position = _Position(stamp, now, msg.x, msg.y, v_north, v_east)
        self._dirty = True

    def _on_attitude(self, msg: Attitude, now: float) -> None:
        stamp = msg.time_boot_ms * 1e-3
        if not self._attitude_clock.accept(stamp):
            self.counters.dropped_samples += 1
            return
        yaw = msg.yaw
        if not math.isfinite(yaw + msg.yawspeed):
            self._invalid(now, f"ATTITUDE yaw={yaw} yawspeed={msg.yawspeed}")
            yaw = math.nan
        self._attitude = _Attitude(stamp, now, yaw, msg.yawspeed)
        self._dirty = True

    def _on_odometry(self, msg: Odometry, now: float) -> None:
        stamp = msg.time_usec * 1e-6
        if msg.frame_id != mavlink.MAV_FRAME_LOCAL_NED:
            self.counters.dropped_samples += 1
            return
        if not self._position_clock.accept(stamp):
            self.counters.dropped_samples += 1
            return
        yaw = quaternion_yaw(msg.q)
        if math.isnan(yaw):
            self._invalid(now, f"ODOMETRY quaternion {list(msg.q)}: expected a finite unit quaternion")
        if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
            # Body-frame velocity: rotate to NED so both paths store the same thing.
            c, s = math.cos(yaw), math.sin(yaw)
            v_north, v_east = c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy
        else:
            v_north, v_east = msg.vx, msg.vy
        if math.hypot(msg.vx, msg.vy) > MAX_GROUND_SPEED:
            self._invalid(now, f"ODOMETRY velocity ({msg.vx:g}, {msg.vy:g}) m/s: no ground robot")
            v_north = v_east = math.nan
        self._position = _Position(stamp, now, msg.x, msg.y, v_north, v_east)
        self._attitude = _Attitude(stamp, now, yaw, msg.yawspeed)
        self._dirty = True

    def _on_origin(self, msg: GpsGlobalOrigin, now: float) -> None:
        origin = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        anchor = self.config.placement
        if origin == self._origin or not isinstance(anchor, SiteAnchor):
            return
        if not (-90.0 <= origin[0] <= 90.0 and -180.0 <= origin[1] <= 180.0):
            self._invalid(now, f"GPS_GLOBAL_ORIGIN {origin}: not a latitude/longitude")
            return
        self._origin = origin
        self._transform = anchor_transform(anchor.latitude, anchor.longitude, anchor.rotation, *origin)
        self._dirty = True
        t = self._transform
        self.notices.append(
            Notice(now, "origin", f"EKF origin {origin[0]:.7f}, {origin[1]:.7f}: site at E {t.x:.2f} m, N {t.y:.2f} m, yaw {t.yaw:.4f} rad")
        )

    def diagnosis(self, now: float) -> str | None:
        """Why the link may not work although bytes arrive (signing, a vehicle that ignores us); None if nothing."""
        c = self.counters
        signing = self.signing
        if signing is not None and self._vehicle is None:
            bad = signing.counts[SignatureCheck.BAD_SIGNATURE]
            unsigned = signing.counts[SignatureCheck.UNSIGNED]
            if bad:
                return f"{bad} messages from the autopilot failed the signature check: wrong --signing-key?"
            if unsigned:
                return (f"{unsigned} unsigned messages from the autopilot were refused: is signing set up on the "
                        "autopilot with this key?")
        if signing is None and c.signed_without_key:
            return (f"the autopilot signs its messages ({c.signed_without_key} so far) but no --signing-key was "
                    "given: it will ignore our commands")
        if c.commands_long and not c.acks and self._first_command_long is not None \
                and now - self._first_command_long >= ACK_WAIT:
            return (f"the autopilot answered none of our {c.commands_long} commands (no COMMAND_ACK in "
                    f"{now - self._first_command_long:.0f} s): does it require signed commands?")
        if self._signing_text is not None:
            return f"the autopilot says: {self._signing_text!r}"
        return None

    def _on_param_value(self, msg: ParamValue, now: float) -> None:
        name = msg.param_id.split(b"\x00", 1)[0].decode("ascii", "replace")
        if math.isfinite(msg.param_value):
            self.params[name] = float(msg.param_value)

    def _on_command_ack(self, msg: CommandAck, now: float) -> None:
        self.counters.acks += 1
        result = msg.result
        name = mavlink.enums["MAV_CMD"][msg.command].name if msg.command in mavlink.enums["MAV_CMD"] else str(msg.command)
        outcome = mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else str(result)
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and result != mavlink.MAV_RESULT_ACCEPTED:
            self._rate_denied = True  # acted on once per tick in service(), however many acks say so
            if not self._denial_reported:  # said once, clearly; the requests themselves are bounded
                self._denial_reported = True
                self.notices.append(Notice(now, "command_ack", (
                    f"{name}: {outcome}: the autopilot refuses a telemetry rate; asking for half, at most "
                    f"{MAX_STREAM_REQUESTS} times per stream")))
            return
        self.notices.append(Notice(now, "command_ack", f"{name}: {outcome}"))

    def _on_statustext(self, msg: StatusText, now: float) -> None:
        text = msg.text.decode("utf-8", "replace").rstrip("\x00")
        self.notices.append(Notice(now, "statustext", text))
        if "sign" in text.lower():
            self._signing_text = text

    def _place_at_start(self, start: StartPose, east: float, north: float, psi_local: float, now: float) -> None:
        """Lay the site frame so the mission's initial pose is the vehicle's pose now (finite samples only)."""
        if not math.isfinite(east + north + psi_local):
            return
        yaw = wrap_angle(psi_local - start.psi)
        c, s = math.cos(yaw), math.sin(yaw)
        self._transform = t = FrameTransform(east - (c * start.x - s * start.y), north - (s * start.x + c * start.y), yaw)
        self.notices.append(Notice(now, "placement", (
            f"placed at start: vehicle at E {east:.2f} m, N {north:.2f} m, heading {psi_local:.4f} rad (local) is the "
            f"mission's initial pose ({start.x:g}, {start.y:g}, {start.psi:g}); site origin at E {t.x:.3f} m, "
            f"N {t.y:.3f} m, rotated {t.yaw:.4f} rad (--frame-offset={t.x:.3f},{t.y:.3f},{t.yaw:.4f})")))

    def _on_timesync(self, msg: Timesync, now: float) -> None:
        del now
        if msg.tc1 != 0:
            return  # an answer to someone else's request
        ns = int(msg.ts1)
        if self._answered_ns is not None and ns <= self._answered_ns:
            self._answer_timesync(ns)
            return
        self._beacon_ns = ns if self._beacon_ns is None else max(self._beacon_ns, ns)
        if self.on_time is not None:
            self.on_time(ns * 1e-9)

    def beacon(self) -> float | None:
        """The vehicle's newest time beacon (s), None before the first."""
        return None if self._beacon_ns is None else self._beacon_ns * 1e-9

    def tick_done(self) -> None:
        """Answer the newest beacon (once): every tick due by it is done and sent. A command stamped
        with the beacon's time was its answer already (`_send_target`): nothing more is sent."""
        ns = self._beacon_ns
        if ns is None or (self._answered_ns is not None and ns <= self._answered_ns):
            return
        self._answered_ns = ns
        self._answer_timesync(ns)

    def _answer_timesync(self, ns: int) -> None:
        # tc1 = 0 marks a request: an answer at time 0 says 1 ns.
        self._write(self._encode("timesync", tc1=max(1, round(self.clock.now() * 1e9)), ts1=ns))

    def _combine(self) -> None:
        """The newest position and attitude as one site-frame estimate (once per poll, not per message)."""
        self._dirty = False
        position, attitude, transform = self._position, self._attitude, self._transform
        if position is None or attitude is None:
            return
        east, north = enu_from_ned(position.north, position.east)
        psi_local = yaw_ned_from_enu(attitude.yaw_ned)
        if transform is None and isinstance(self.config.placement, StartPose):
            self._place_at_start(self.config.placement, east, north, psi_local, position.received)
            transform = self._transform
        if transform is None:
            return
        x, y, psi = transform.local_to_site(east, north, psi_local)
        v = position.v_north * math.cos(attitude.yaw_ned) + position.v_east * math.sin(attitude.yaw_ned)
        # The estimate is as old as its older half.
        self._latest = Telemetry(  # positional: keywords cost a NamedTuple twice as much, every tick
            min(position.stamp, attitude.stamp),  # stamp
            min(position.received, attitude.received),  # received
            x, y, psi, v,
            yaw_rate_frd_from_flu(attitude.yaw_rate_frd),  # omega
        )

    # -- periodic duties --------------------------------------------------------------------

    def service(self, now: float) -> None:
        """Heartbeat, stream and origin requests when due, signing timestamps to disk; call once per tick."""
        if now - self._last_heartbeat_sent >= self.config.heartbeat_period:
            self._last_heartbeat_sent = now
            frame = self._encode(
                "heartbeat", type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=mavlink.MAV_AUTOPILOT_INVALID,
                base_mode=0, custom_mode=0, system_status=mavlink.MAV_STATE_ACTIVE, mavlink_version=3,
            )
            self._sent_heartbeats.append(frame)
            self._write(frame)
        if self.signing is not None and now - self._last_persist >= PERSIST_PERIOD:
            self._last_persist = now
            self.signing.persist()
        if self._vehicle is None:
            return
        if self._rate_denied:
            self._rate_denied = False
            for stream in self._streams.values():
                stream.hz = max(MIN_STREAM_HZ, stream.hz / 2.0)
            self._request_streams(now)
        window = now - self._stream_window_start
        if window >= STREAM_CHECK_PERIOD:
            short = [s for s in self._streams.values() if s.count / window < STREAM_SHORTFALL * s.hz]
            for stream in self._streams.values():
                stream.count = 0
            self._stream_window_start = now
            if short:
                self._request_streams(now, short)
        if (
            isinstance(self.config.placement, SiteAnchor)
            and self._origin is None
            and now - self._last_origin_request >= ORIGIN_REQUEST_PERIOD
        ):
            self._last_origin_request = now
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))

    def _request_streams(self, now: float, streams: list[_Stream] | None = None) -> None:
        for stream in streams if streams is not None else list(self._streams.values()):
            name = mavlink.mavlink_map[stream.message_id].msgname
            if stream.requests >= MAX_STREAM_REQUESTS:
                continue
            stream.requests += 1
            interval_us = 1e6 / stream.hz
            self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(stream.message_id), interval_us)
            self.counters.stream_requests += 1
            self.notices.append(Notice(now, "stream_request", f"{name} at {stream.hz:g} Hz"))
            if stream.requests == MAX_STREAM_REQUESTS:
                self.notices.append(Notice(now, "stream_request", (
                    f"{name}: asked {MAX_STREAM_REQUESTS} times without getting the rate; asking no more "
                    "(is --profile right for this autopilot?)")))

    def _encode(self, name: str, **fields: Any) -> bytes:
        packer = PACKERS[name]
        self._seq = (self._seq + 1) & 0xFF
        return frame_bytes(packer, packer.payload(fields), self._seq, self.config.system_id, COMPANION_COMPONENT,
                           self.signing)

    def _write(self, frame: bytes) -> None:
        transport = self.transport
        if transport is not None and not transport.send(frame):
            self.counters.send_failures += 1

    def _command(self, command: int, *params: float) -> None:
        self.counters.commands_long += 1
        if self._first_command_long is None:
            self._first_command_long = self.clock.now()
        p = (list(params) + [0.0] * 7)[:7]
        self._write(self._encode(
            "command_long", target_system=self.config.system_id, target_component=self.config.autopilot_component,
            command=command, confirmation=0, param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4],
            param6=p[5], param7=p[6],
        ))

    def request_arm(self) -> None:
        """Ask the autopilot to arm (only when the operator said --arm)."""
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def request_mode(self) -> None:
        """Ask for the profile's mode: GUIDED (custom_mode 15) or PX4 OFFBOARD (only with --set-mode)."""
        if self.config.profile is Profile.ARDUPILOT:
            mode = float(ARDUPILOT_ROVER_GUIDED)
        else:
            mode = float(PX4_MAIN_MODE_OFFBOARD)
        self._command(mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), mode)

    def request_hold(self) -> None:
        """Ask the autopilot to hold position: ArduPilot Rover HOLD (custom_mode 4), PX4 AUTO.LOITER."""
        flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.config.profile is Profile.ARDUPILOT:
            self._command(mavlink.MAV_CMD_DO_SET_MODE, flag, float(ARDUPILOT_ROVER_HOLD))
        else:
            self._command(mavlink.MAV_CMD_DO_SET_MODE, flag, float(PX4_MAIN_MODE_AUTO), float(PX4_SUB_MODE_LOITER))

    def request_param(self, name: str) -> None:
        """PARAM_REQUEST_READ by name; the answer lands in `params` (PARAM_VALUE)."""
        self._write(self._encode(
            "param_request_read", target_system=self.config.system_id,
            target_component=self.config.autopilot_component, param_id=name.encode("ascii"), param_index=-1,
        ))

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET (as REAL32, which ArduPilot and PX4 both take); the autopilot echoes a PARAM_VALUE."""
        self._write(self._encode(
            "param_set", target_system=self.config.system_id, target_component=self.config.autopilot_component,
            param_id=name.encode("ascii"), param_value=value, param_type=mavlink.MAV_PARAM_TYPE_REAL32,
        ))

    def request_disarm(self) -> None:
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    # -- CommandSink ------------------------------------------------------------------------

    def send(self, stamp: float, v: float, omega: float) -> None:
        """Command forward speed v (m/s) and yaw rate omega (rad/s, positive left)."""
        del stamp  # MAVLink carries the sender's boot time instead
        if self.config.profile is Profile.ARDUPILOT:
            self._send_target(mavlink.MAV_FRAME_BODY_NED, ARDUPILOT_VELOCITY_MASK, v, 0.0, yaw_rate_frd_from_flu(omega))
        else:
            self._send_px4(v, omega)

    def stop(self, stamp: float) -> None:
        del stamp
        if self.config.profile is Profile.ARDUPILOT:
            self._send_target(mavlink.MAV_FRAME_BODY_NED, ARDUPILOT_VELOCITY_MASK, 0.0, 0.0, 0.0)
        else:
            self._send_target(mavlink.MAV_FRAME_LOCAL_NED, PX4_VELOCITY_MASK, 0.0, 0.0, 0.0)

    def _boot_ms(self) -> int:
        return int((self.clock.now() - self._opened) * 1e3) & 0xFFFFFFFF

    def _send_px4(self, v: float, omega: float) -> None:
        attitude = self._attitude
        if attitude is None or not math.isfinite(attitude.yaw_ned):
            self._send_target(mavlink.MAV_FRAME_LOCAL_NED, PX4_VELOCITY_MASK, 0.0, 0.0, 0.0)
            return
        heading_ned = attitude.yaw_ned + yaw_rate_frd_from_flu(omega) * self.config.px4_lookahead
        self._send_target(mavlink.MAV_FRAME_LOCAL_NED, PX4_VELOCITY_MASK, v * math.cos(heading_ned),
                          v * math.sin(heading_ned), 0.0)

    def _send_target(self, frame: int, mask: int, vx: float, vy: float, yaw_rate: float) -> None:
        self.counters.commands += 1
        boot_ms = self._boot_ms()
        payload = _TARGET_STRUCT.pack(
            boot_ms, 0.0, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate, mask,
            self.config.system_id, self.config.autopilot_component, frame,
        )
        self._seq = (self._seq + 1) & 0xFF
        self._write(frame_bytes(_TARGET, payload, self._seq, self.config.system_id, COMPANION_COMPONENT, self.signing))
        ns = self._beacon_ns
        if (self.on_time is not None and ns is not None and (self._answered_ns is None or ns > self._answered_ns)
                and boot_ms == lockstep_boot_ms(ns)):
            self._answered_ns = ns  # lockstep: this command is the beacon's answer (no TIMESYNC for it)

    # -- reporting --------------------------------------------------------------------------

    def stats(self) -> dict[str, object]:
        c = self.counters
        out: dict[str, object] = {
            "received": c.received,
            "foreign": c.foreign,
            "foreign_datagrams": c.foreign_datagrams,
            "bad": c.bad,
            "invalid_samples": c.invalid_samples,
            "dropped_samples": c.dropped_samples,
            "reboots": self._position_clock.reboots + self._attitude_clock.reboots,
            "commands": c.commands,
            "send_failures": c.send_failures,
            "stream_requests": c.stream_requests,
            "signed_without_key": c.signed_without_key,
            "commands_long": c.commands_long,
            "acks": c.acks,
            "identity_error": self.identity_error,
            "per_type": dict(c.per_type),
            "conflict": self.conflict,
        }
        if self.signing is not None:
            out["signing"] = {check.value: count for check, count in self.signing.counts.items()}
        return out


_TARGET = PACKERS["set_position_target_local_ned"]
# The command's payload in wire order (pymavlink's ordered fields), packed directly: it goes out every tick.
_TARGET_STRUCT = struct.Struct("<IfffffffffffHBBB")
assert _TARGET.payload({name: 0 for name in (
    "time_boot_ms", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate", "type_mask",
    "target_system", "target_component", "coordinate_frame")}) == _TARGET_STRUCT.pack(*[0] * 16)

def _enum_name(enum: str, value: int) -> str:
    entry = mavlink.enums[enum].get(value)
    return f"{entry.name} ({value})" if entry is not None else f"{enum} {value}"


_NAMES: dict[int, str] = {msg_id: cls.msgname for msg_id, cls in mavlink.mavlink_map.items()}
_HANDLERS: dict[int, Any] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: MavlinkLink._on_heartbeat,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: MavlinkLink._on_local_position,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: MavlinkLink._on_attitude,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: MavlinkLink._on_odometry,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: MavlinkLink._on_origin,
    mavlink.MAVLINK_MSG_ID_COMMAND_ACK: MavlinkLink._on_command_ack,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT: MavlinkLink._on_statustext,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE: MavlinkLink._on_param_value,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: MavlinkLink._on_timesync,
}
