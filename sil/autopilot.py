"""The autopilot on the wire: ArduPilot Rover or PX4 as the companion computer sees them.

An `Autopilot` parses the runtime's MAVLink 2, keeps the mode, arming, stream
intervals and motion targets, and produces the vehicle's MAVLink (heartbeat,
streams, acks, status texts) from the state estimate. It never touches the
physics: `tick()` returns a `DriveTarget` for the drive controller.

Personalities (from ArduPilot Rover SITL observations and the ArduPilot and PX4 sources and docs):
- `ArduPilotRover` (default): HEARTBEAT as MAV_TYPE_GROUND_ROVER /
  MAV_AUTOPILOT_ARDUPILOTMEGA with Rover custom modes; a 50 Hz main loop
  (SCHED_LOOP_RATE) that handles input, runs the controllers and sends streams;
  every stream 1 Hz until SET_MESSAGE_INTERVAL asks otherwise; intervals under
  25 ms (faster than 40 Hz = 0.8 x the loop rate) denied; no ODOMETRY
  ("No ap_message for mavlink id (331)"); SET_POSITION_TARGET_LOCAL_NED in GUIDED
  only, speed = |(vx, vy)| capped at WP_SPEED with the sign of vx, acceleration
  bits not ignored rejected with "set ACC_IGNORE in mask", frames other than
  LOCAL_NED / LOCAL_OFFSET_NED / BODY_NED / BODY_OFFSET_NED silently ignored;
  SET_ATTITUDE_TARGET (thrust x WP_SPEED, body yaw rate); the guided timeout
  (target older than 3 s: "target not received last 3secs, stopping", then a
  stop at ATC_DECEL_MAX); the GCS failsafe (FS_GCS_ENABLE, FS_ACTION, FS_TIMEOUT,
  SYSID_MYGCS at Rover 4.x's defaults, see `ArduPilotRover.supervise`).
- `Px4Rover` (`--personality px4`): MAV_AUTOPILOT_PX4 with PX4's custom mode
  encoding (main mode << 16 | sub mode << 24); ODOMETRY (and the onboard link's
  other default streams) at PX4's onboard rates; OFFBOARD accepted only after
  setpoints have flowed at > 2 Hz for 1 s; a differential rover ignores yaw and
  yaw rate and steers to the direction of the velocity vector; offboard loss
  (no setpoint for COM_OF_LOSS_T, default 1 s) runs COM_OBL_RC_ACT: without an RC
  link the modes that need sticks fall back to HOLD, as PX4's failsafe does.

Frames: the estimate is in the site frame (ENU); the wire is NED / FRD of the
autopilot's local frame (EKF origin): x_ned = north, y_ned = east,
yaw_ned = pi/2 - yaw_enu, body rates (p, -q, -r). This module does the
conversion itself rather than reuse runtime's, so a sign error on either side of
the wire shows up in SIL instead of cancelling out.
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vcrl.core.frames import METRES_PER_DEGREE, MIN_LONGITUDE_SCALE, FrameTransform
from vcrl.core.regions import wrap_angle
from vcrl.runtime import wire
from vcrl.sil.errors import SilError
from vcrl.sil.estimator import Estimate, NoiseSpec
from vcrl.sil.faults import TelemetryState

MAV = mavlink
Message = Any
"""A pymavlink message object (the generated classes are untyped)."""

# COMMAND_ACK results (typed: pymavlink's constants are untyped).
RESULT_ACCEPTED: int = MAV.MAV_RESULT_ACCEPTED
RESULT_TEMPORARILY_REJECTED: int = MAV.MAV_RESULT_TEMPORARILY_REJECTED
RESULT_DENIED: int = MAV.MAV_RESULT_DENIED
RESULT_UNSUPPORTED: int = MAV.MAV_RESULT_UNSUPPORTED
RESULT_FAILED: int = MAV.MAV_RESULT_FAILED

# SET_POSITION_TARGET_LOCAL_NED type_mask groups (MAVLink POSITION_TARGET_TYPEMASK).
POS_IGNORE = 0b111
VEL_IGNORE = 0b111000
ACC_IGNORE = 0b111000000
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048
# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK).
ATT_YAW_RATE_IGNORE = 4
ATT_THRUST_IGNORE = 64

STATE_MESSAGES = frozenset(
    {
        MAV.MAVLINK_MSG_ID_ATTITUDE,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MAV.MAVLINK_MSG_ID_ODOMETRY,
    }
)
DEFAULT_LOCATION = (-35.363261, 149.165230, 584.0)
"""Where a mission without a geodetic anchor lies: ArduPilot SITL's default home (CMAC)."""


class MotionCommand(NamedTuple):
    """A motion setpoint as it arrived, in site-frame semantics, and what the autopilot made of it."""

    t: float
    """Vehicle time of arrival (s)."""
    message: str
    """SET_POSITION_TARGET_LOCAL_NED or SET_ATTITUDE_TARGET."""
    frame: int | None
    type_mask: int
    speed: float
    """Commanded speed (m/s): signed forward speed (ArduPilot) or the velocity vector's length (PX4)."""
    yaw_rate: float
    """Commanded yaw rate, positive left (rad/s), as sent (even where it is ignored)."""
    accepted: bool
    reason: str
    stamp_ms: int
    """The message's own time_boot_ms (the sender's clock)."""


class DriveTarget(NamedTuple):
    armed: bool
    speed: float
    """Desired forward speed (m/s)."""
    yaw_rate: float
    """Desired yaw rate, positive left (rad/s)."""


@dataclass
class _Target:
    """A motion target of GUIDED / OFFBOARD: a yaw rate or a heading to hold, and a speed."""

    speed: float
    yaw_rate: float | None
    heading: float | None
    """Site-frame heading to steer to (rad), when not a yaw-rate target."""
    received: float


@dataclass(frozen=True)
class Geodesy:
    """Where the site and the autopilot's local (EKF) origin lie on the Earth."""

    site_to_local: FrameTransform
    """Site pose -> local ENU (east, north of the EKF origin)."""
    origin: tuple[float, float, float]
    """EKF origin latitude, longitude (deg), altitude AMSL (m)."""

    def latlon(self, east: float, north: float) -> tuple[float, float]:
        """Inverse of runtime.frames.local_offset (ArduPilot's flat Earth), to well under a millimetre."""
        lat0, lon0, _ = self.origin
        lat = lat0 + north / METRES_PER_DEGREE
        scale = max(math.cos(math.radians((lat + lat0) / 2.0)), MIN_LONGITUDE_SCALE)
        return lat, lon0 + east / (METRES_PER_DEGREE * scale)


def geodesy_for(
    anchor: tuple[float, float, float, float] | None, spawn_xy: tuple[float, float] | None
) -> Geodesy:
    """The local frame of an autopilot whose EKF origin is the site origin (spawn_xy None) or the spawn point.

    `anchor` is the mission's (latitude, longitude, altitude, rotation) or None for
    DEFAULT_LOCATION with the site's +x pointing east.
    """
    lat, lon, alt, rotation = anchor if anchor is not None else (*DEFAULT_LOCATION, 0.0)
    if spawn_xy is None:
        return Geodesy(FrameTransform(0.0, 0.0, rotation), (lat, lon, alt))
    c, s = math.cos(rotation), math.sin(rotation)
    east, north = c * spawn_xy[0] - s * spawn_xy[1], s * spawn_xy[0] + c * spawn_xy[1]
    site_origin = Geodesy(FrameTransform(0.0, 0.0, rotation), (lat, lon, alt))
    origin_lat, origin_lon = site_origin.latlon(east, north)
    return Geodesy(FrameTransform(-east, -north, rotation), (origin_lat, origin_lon, alt))


class Packed(NamedTuple):
    """An outgoing message of a high-rate stream, kept as its fields: framed by `vcrl.runtime.wire`'s
    encoder (the bytes pymavlink's packing gives, at a fraction of the cost), again when a stuck
    stream repeats it."""

    name: str
    """pymavlink's lower-case message name, e.g. `attitude`."""
    fields: dict[str, Any]

    def get_type(self) -> str:
        return self.name.upper()


_FAST_DECODE: dict[int, Any] = {
    cls.id: cls for cls in (mavlink.MAVLink_set_position_target_local_ned_message,)
}
"""Messages the runtime sends at its control rate, decoded without pymavlink's byte-wise parser
(array-free layouts only: the unpacked tuple maps straight onto the constructor's order)."""


def fast_message(frame: wire.Frame) -> Message | None:
    """The pymavlink message object of an unsigned, CRC-checked frame of a `_FAST_DECODE` type, built as
    pymavlink's own decoder builds it (fields, header); None for any other frame."""
    cls = _FAST_DECODE.get(frame.msg_id)
    if cls is None or frame.signed:
        return None
    unpacker = cls.unpacker
    payload = frame.payload
    if len(payload) < unpacker.size:
        payload = payload + bytes(unpacker.size - len(payload))  # MAVLink 2 trailing-zero truncation
    values = unpacker.unpack(payload[: unpacker.size])
    msg = cls(*[values[i] for i in cls.orders])
    msg._msgbuf = bytearray(frame.raw)
    msg._header = mavlink.MAVLink_header(
        frame.msg_id, 0, frame.raw[3], len(frame.payload), frame.seq, frame.system_id, frame.component_id
    )
    return msg


_TIMESYNC = wire.PACKERS["timesync"]
_TIMESYNC_STRUCT = struct.Struct("<qq")
"""TIMESYNC's payload (tc1, ts1), packed directly: the beacon goes out every control period."""
assert _TIMESYNC.payload({"tc1": 1, "ts1": 2}) == _TIMESYNC_STRUCT.pack(1, 2)


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of roll-pitch-yaw (ZYX) Euler angles."""
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


class NedState(NamedTuple):
    """An estimate as the autopilot reports it: local NED / body FRD."""

    time_boot_ms: int
    x: float
    """North of the EKF origin (m)."""
    y: float
    """East (m)."""
    z: float
    """Down (m)."""
    vx: float
    """Velocity north (m/s)."""
    vy: float
    """Velocity east (m/s)."""
    roll: float
    pitch: float
    yaw: float
    """Clockwise from north (rad)."""
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    """About body z down, positive turning right (rad/s)."""
    v_forward: float
    v_right: float


def ned_state(est: Estimate, geo: Geodesy, nan: bool = False) -> NedState:
    ms = round(est.t * 1000.0)
    if nan:
        return NedState(ms, *(math.nan,) * 13)
    east, north, psi_local = geo.site_to_local.site_to_local(est.x, est.y, est.psi)
    rot = geo.site_to_local.yaw
    c, s = math.cos(rot), math.sin(rot)
    v_east, v_north = c * est.vx - s * est.vy, s * est.vx + c * est.vy
    return NedState(
        time_boot_ms=ms,
        x=north,
        y=east,
        z=-est.z,
        vx=v_north,
        vy=v_east,
        roll=est.roll,
        pitch=-est.pitch,
        yaw=wrap_angle(math.pi / 2.0 - psi_local),
        rollspeed=est.roll_rate,
        pitchspeed=-est.pitch_rate,
        yawspeed=-est.omega,
        v_forward=est.v,
        v_right=-est.v_lateral,
    )


class Autopilot:
    """What both personalities share: parsing, acks, status texts, streams, parameters."""

    name: ClassVar[str]
    autopilot_type: ClassVar[int]
    loop_hz: ClassVar[float | None]
    """Main-loop rate (Hz), or None to run every physics step."""
    default_intervals: ClassVar[Mapping[int, float]]
    """Stream intervals (s) at boot, by message id."""
    default_params: ClassVar[Mapping[str, float]]
    optional_params: ClassVar[frozenset[str]] = frozenset()
    """Parameters only some firmware versions have: absent unless given (`--param`)."""

    def __init__(
        self,
        *,
        system_id: int = 1,
        component_id: int = 1,
        geodesy: Geodesy,
        noise: NoiseSpec,
        ekf_delay: float = 1.0,
        params: Mapping[str, float] | None = None,
        seed: int = 0,
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.geodesy = geodesy
        self.noise = noise
        self.ekf_delay = ekf_delay
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.params: dict[str, float] = dict(self.default_params)
        for key, value in (params or {}).items():
            if key not in self.params and key not in self.optional_params:
                names = sorted(set(self.params) | self.optional_params)
                msg = f"--param: {key}: expected one of {', '.join(names)}, got an unknown name"
                raise SilError(msg)
            self.params[key] = float(value)
        self.mode = self.boot_mode
        self.armed = False
        self.intervals: dict[int, float | None] = dict(self.default_intervals)
        self._next_due: dict[int, float] = dict.fromkeys(self.intervals, 0.0)
        self._last_state_msgs: dict[int, Message | Packed] = {}
        self._requested: list[int] = []
        self._outbox: list[bytes] = []
        self.sent_counts: dict[str, int] = {}
        """Messages sent so far, by name."""
        self.events: list[dict[str, object]] = []
        """Mode changes, arming, status texts, failsafes: drained into the truth log."""
        self.target: _Target | None = None
        self._origin_sent = False
        self._estimate: Estimate | None = None
        self._phases = random.Random(seed)
        """Where in its interval a stream starts when asked for (each stream keeps its own schedule)."""
        self._streams = self._builders()

    # -- to be provided by a personality ------------------------------------------------
    boot_mode: ClassVar[str]
    modes: ClassVar[Mapping[str, int]]

    def custom_mode(self) -> int:
        return self.modes[self.mode]

    def base_mode(self) -> int:
        raise NotImplementedError

    def handle_set_mode(self, custom_mode: int, now: float) -> int:
        raise NotImplementedError

    def handle_set_position_target(self, msg: Message, now: float) -> MotionCommand:
        raise NotImplementedError

    def handle_set_attitude_target(self, msg: Message, now: float) -> MotionCommand:
        raise NotImplementedError

    arm_refusal: ClassVar[tuple[str, int]]
    """The autopilot's STATUSTEXT and COMMAND_ACK result when arming before the EKF has a position."""

    def handle_arm(self, arm: bool, force: bool, now: float) -> int:
        if not arm:
            self.set_armed(False, now, "command")
            return RESULT_ACCEPTED
        if not self.ekf_ready and not force:
            text, result = self.arm_refusal
            self.statustext(MAV.MAV_SEVERITY_CRITICAL, text, now)
            return result
        self.set_armed(True, now, "command")
        return RESULT_ACCEPTED

    def handle_message_interval(self, msg_id: int, interval_us: float) -> int:
        raise NotImplementedError

    def motion(self, now: float, est: Estimate) -> tuple[float, float]:
        """(speed, yaw rate) the mode wants now, armed."""
        raise NotImplementedError

    def supervise(self, now: float) -> None:
        """Timeouts and failsafes, once per loop."""

    def handle_heartbeat(self, system_id: int, now: float) -> None:
        """A HEARTBEAT from another system (a GCS or the companion)."""

    def drive_limits(self) -> tuple[float, float, float, float]:
        """(accel, decel, yaw rate, yaw accel) limits of the drive controller, SI units, from the parameters."""
        raise NotImplementedError

    def mode_for_command(self, base_mode: int, main: float, sub: float) -> int | None:
        """custom_mode of MAV_CMD_DO_SET_MODE's parameters, None if not a custom mode."""
        if not int(base_mode) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return int(main)

    # -- common machinery ----------------------------------------------------------------
    def _now(self) -> float:
        """Vehicle time of the loop's last pass."""
        return self._estimate.t if self._estimate is not None else 0.0

    @property
    def ekf_ready(self) -> bool:
        return self._estimate is not None and self._estimate.t >= self.ekf_delay

    def statustext(self, severity: int, text: str, now: float) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))
        self.events.append({"event": "statustext", "t": now, "severity": severity, "text": text})

    def _send(self, msg: Message | Packed) -> None:
        if isinstance(msg, Packed):
            self._outbox.append(self._frame(msg))
        else:
            self._outbox.append(msg.pack(self.mav))
        name = msg.get_type()
        self.sent_counts[name] = self.sent_counts.get(name, 0) + 1

    def _frame(self, msg: Packed) -> bytes:
        """`msg` framed as pymavlink's `pack` frames it (with the parser's sequence number, which only
        pymavlink's `send` would advance)."""
        return wire.encode(msg.name, self.mav.seq, self.system_id, self.component_id, **msg.fields)

    def timesync_request(self, ns: int) -> bytes:
        """A TIMESYNC request carrying the vehicle's time (ns): the lockstep clock's beacon."""
        return wire.frame_bytes(_TIMESYNC, _TIMESYNC_STRUCT.pack(0, ns), self.mav.seq, self.system_id,
                                self.component_id)

    def drain(self) -> list[bytes]:
        """Datagrams to send (one MAVLink frame each), oldest first."""
        out, self._outbox = self._outbox, []
        return out

    def set_mode(self, name: str, now: float, reason: str) -> None:
        if name != self.mode:
            self.events.append({"event": "mode", "t": now, "from": self.mode, "to": name, "reason": reason})
            self.mode = name
            self.target = None

    def set_armed(self, armed: bool, now: float, reason: str) -> None:
        if armed != self.armed:
            self.armed = armed
            self.events.append({"event": "armed" if armed else "disarmed", "t": now, "reason": reason})
            if not armed:
                self.target = None

    def force_mode(self, name: str, now: float) -> None:
        """Switch modes as a pilot's RC switch would (the mode fault)."""
        if name not in self.modes:
            msg = f"mode fault: value: expected one of {', '.join(self.modes)}, got {name!r}"
            raise SilError(msg)
        self.set_mode(name, now, "fault")

    def receive(self, datagram: bytes, now: float) -> list[MotionCommand]:
        """Parse and act on one datagram from the runtime; returns the motion setpoints in it."""
        messages = None
        if not self.mav.buf_len():
            # The runtime's one well-formed frame per datagram: pymavlink's parser holds nothing back,
            # so decoding it here gives what the parser would (anything else still goes through it).
            parsed = wire.parse(datagram)
            if len(parsed.frames) == 1 and not parsed.bad:
                fast = fast_message(parsed.frames[0])
                messages = None if fast is None else [fast]
        if messages is None:
            try:
                messages = self.mav.parse_buffer(datagram) or []
            except mavlink.MAVError:
                return []
        commands = []
        for msg in messages:
            command = self._handle(msg, now)
            if command is not None:
                commands.append(command)
        return commands

    def _for_me(self, msg: Message) -> bool:
        return msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id)

    def _handle(self, msg: Message, now: float) -> MotionCommand | None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.handle_heartbeat(msg.get_srcSystem(), now)
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):
            self._command(msg, now)
        elif kind == "SET_MODE" and msg.target_system in (0, self.system_id):
            result = RESULT_FAILED
            if msg.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = self.handle_set_mode(msg.custom_mode, now)
            self._ack(self.set_mode_ack_id, result, msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self._for_me(msg):
            return self.handle_set_position_target(msg, now)
        elif kind == "SET_ATTITUDE_TARGET" and self._for_me(msg):
            return self.handle_set_attitude_target(msg, now)
        elif kind == "PARAM_REQUEST_READ" and self._for_me(msg):
            self._param_read(msg)
        elif kind == "PARAM_REQUEST_LIST" and self._for_me(msg):
            for index, name in enumerate(sorted(self.params)):
                self._param_value(name, index)
        elif kind == "PARAM_SET" and self._for_me(msg):
            name = (
                msg.param_id.rstrip("\x00")
                if isinstance(msg.param_id, str)
                else msg.param_id.decode().rstrip("\x00")
            )
            if name in self.params and math.isfinite(msg.param_value):
                self.params[name] = float(msg.param_value)
                self.events.append(
                    {"event": "param", "t": now, "name": name, "value": float(msg.param_value)}
                )
                self._param_value(name, sorted(self.params).index(name))
        return None

    set_mode_ack_id: ClassVar[int] = MAV.MAVLINK_MSG_ID_SET_MODE
    """The command id a SET_MODE message is acknowledged with."""

    def _param_read(self, msg: Message) -> None:
        names = sorted(self.params)
        name = (
            msg.param_id.rstrip("\x00")
            if isinstance(msg.param_id, str)
            else msg.param_id.decode().rstrip("\x00")
        )
        if msg.param_index >= 0 and msg.param_index < len(names):
            name = names[msg.param_index]
        if name in self.params:
            self._param_value(name, names.index(name))

    def _param_value(self, name: str, index: int) -> None:
        self._send(
            self.mav.param_value_encode(
                name.encode(), self.params[name], MAV.MAV_PARAM_TYPE_REAL32, len(self.params), index
            )
        )

    def _ack(self, command: int, result: int, msg: Message) -> None:
        self._send(
            self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _command(self, msg: Message, now: float) -> None:
        cmd = msg.command
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        if cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.handle_message_interval(int(p[0]), p[1])
        elif cmd == MAV.MAV_CMD_REQUEST_MESSAGE:
            result = self._request_message(int(p[0]))
        elif cmd == MAV.MAV_CMD_DO_SET_MODE:
            custom = self.mode_for_command(int(p[0]), p[1], p[2])
            result = RESULT_FAILED if custom is None else self.handle_set_mode(custom, now)
        elif cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.handle_arm(p[0] == 1.0, int(p[1]) == 21196, now)
        else:
            result = RESULT_UNSUPPORTED
        self._ack(cmd, result, msg)

    def _request_message(self, msg_id: int) -> int:
        if msg_id in self._builders() or msg_id in (
            MAV.MAVLINK_MSG_ID_HEARTBEAT,
            MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
        ):
            self._requested.append(msg_id)
            return RESULT_ACCEPTED
        return RESULT_FAILED

    # -- the loop ------------------------------------------------------------------------
    def tick(self, now: float, est: Estimate, telemetry: TelemetryState) -> DriveTarget:
        """One main-loop pass at vehicle time now: failsafes, streams, and the drive target."""
        self._estimate = est
        self.supervise(now)
        if self.ekf_ready and not self._origin_sent:
            self._origin_sent = True
            self._send_global_origin()
        for msg_id in self._requested:
            self._send_one(msg_id, now, est, telemetry)
        self._requested.clear()
        for msg_id, interval in self.intervals.items():
            if interval is None or now < self._next_due[msg_id]:
                continue
            # Deadline scheduling keeps the mean rate even when the loop's period does not divide it.
            due = self._next_due[msg_id] + interval
            self._next_due[msg_id] = due if due > now - interval else now + interval
            self._send_one(msg_id, now, est, telemetry)
        if not self.armed:
            return DriveTarget(False, 0.0, 0.0)
        speed, yaw_rate = self.motion(now, est)
        return DriveTarget(True, speed, yaw_rate)

    def _send_one(self, msg_id: int, now: float, est: Estimate, telemetry: TelemetryState) -> None:
        if msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT:
            self._send(self._heartbeat())
            return
        if msg_id == MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            self._send_global_origin()
            return
        build = self._streams.get(msg_id)
        if build is None:
            return
        if msg_id in STATE_MESSAGES:
            if not self.ekf_ready and msg_id != MAV.MAVLINK_MSG_ID_ATTITUDE:
                return  # no position before the EKF has an origin
            if telemetry is TelemetryState.SILENT:
                return
            if telemetry is TelemetryState.STUCK:
                last = self._last_state_msgs.get(msg_id)
                if last is not None:
                    self._send(last)
                return
            nan = telemetry is TelemetryState.NAN
            if nan and msg_id == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                return  # integers cannot carry NaN
            msg = build(ned_state(est, self.geodesy, nan=nan), est)
            if not nan:
                self._last_state_msgs[msg_id] = msg
            self._send(msg)
            return
        self._send(build(ned_state(est, self.geodesy), est))

    def _builders(self) -> dict[int, Callable[[NedState, Estimate], Message | Packed]]:
        return {
            MAV.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            MAV.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            MAV.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
        }

    def _heartbeat(self) -> Message:
        status = (
            MAV.MAV_STATE_BOOT
            if not self.ekf_ready
            else MAV.MAV_STATE_ACTIVE
            if self.armed
            else MAV.MAV_STATE_STANDBY
        )
        return self.mav.heartbeat_encode(
            MAV.MAV_TYPE_GROUND_ROVER, self.autopilot_type, self.base_mode(), self.custom_mode(), status
        )

    def _attitude(self, s: NedState, est: Estimate) -> Packed:
        return Packed("attitude", {"time_boot_ms": s.time_boot_ms, "roll": s.roll, "pitch": s.pitch, "yaw": s.yaw,
                                   "rollspeed": s.rollspeed, "pitchspeed": s.pitchspeed, "yawspeed": s.yawspeed})

    def _local_position(self, s: NedState, est: Estimate) -> Packed:
        return Packed("local_position_ned", {"time_boot_ms": s.time_boot_ms, "x": s.x, "y": s.y, "z": s.z,
                                             "vx": s.vx, "vy": s.vy, "vz": 0.0})

    def _global_position(self, s: NedState, est: Estimate) -> Message:
        lat, lon = self.geodesy.latlon(s.y, s.x)
        alt = self.geodesy.origin[2] - s.z
        heading_cdeg = round(math.degrees(s.yaw) * 100.0) % 36000
        return self.mav.global_position_int_encode(
            s.time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(-s.z * 1000.0),
            round(s.vx * 100.0),
            round(s.vy * 100.0),
            0,
            heading_cdeg,
        )

    def _odometry(self, s: NedState, est: Estimate) -> Message:
        n = self.noise
        pose_cov = [0.0] * 21
        pose_cov[0] = pose_cov[6] = n.position_sigma**2
        pose_cov[20] = n.heading_sigma**2
        vel_cov = [0.0] * 21
        vel_cov[0] = vel_cov[6] = n.velocity_sigma**2
        vel_cov[20] = n.yaw_rate_sigma**2
        return self.mav.odometry_encode(
            s.time_boot_ms * 1000,
            MAV.MAV_FRAME_LOCAL_NED,
            MAV.MAV_FRAME_BODY_FRD,
            s.x,
            s.y,
            s.z,
            _quaternion(s.roll, s.pitch, s.yaw),
            s.v_forward,
            s.v_right,
            0.0,
            s.rollspeed,
            s.pitchspeed,
            s.yawspeed,
            pose_cov,
            vel_cov,
            0,
            MAV.MAV_ESTIMATOR_TYPE_GPS_INS,
            100,
        )

    def _sys_status(self, s: NedState, est: Estimate) -> Message:
        sensors = MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV.MAV_SYS_STATUS_SENSOR_GPS | MAV.MAV_SYS_STATUS_AHRS
        healthy = sensors if self.ekf_ready else sensors & ~MAV.MAV_SYS_STATUS_AHRS
        return self.mav.sys_status_encode(sensors, sensors, healthy, 100, 12600, 100, 90, 0, 0, 0, 0, 0, 0)

    def _system_time(self, s: NedState, est: Estimate) -> Message:
        return self.mav.system_time_encode(int(time.time() * 1e6), s.time_boot_ms)

    def _send_global_origin(self) -> None:
        if not self.ekf_ready:
            return
        lat, lon, alt = self.geodesy.origin
        now_us = round(self._estimate.t * 1e6) if self._estimate is not None else 0
        self._send(
            self.mav.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000), now_us)
        )

    def heading_rate(self, heading: float, est: Estimate, gain: float, rate_max: float) -> float:
        """Yaw rate (positive left) that steers the estimated heading to `heading` (site frame)."""
        return max(-rate_max, min(rate_max, gain * wrap_angle(heading - est.psi)))


ROVER_MODES: dict[str, int] = {
    "MANUAL": 0,
    "ACRO": 1,
    "STEERING": 3,
    "HOLD": 4,
    "LOITER": 5,
    "FOLLOW": 6,
    "SIMPLE": 7,
    "DOCK": 8,
    "CIRCLE": 9,
    "AUTO": 10,
    "RTL": 11,
    "SMART_RTL": 12,
    "GUIDED": 15,
    "INITIALISING": 16,
}
_ROVER_SIMULATED = ("MANUAL", "ACRO", "STEERING", "HOLD", "LOITER", "GUIDED")
_ROVER_NEED_POSITION = ("LOITER", "GUIDED")
_ROVER_MANUAL_INPUT = ("MANUAL", "ACRO", "STEERING")
_ROVER_GUIDED_FLAG = ("GUIDED", "AUTO", "RTL", "SMART_RTL", "LOITER")
_ROVER_FRAMES = (
    MAV.MAV_FRAME_LOCAL_NED,
    MAV.MAV_FRAME_LOCAL_OFFSET_NED,
    MAV.MAV_FRAME_BODY_NED,
    MAV.MAV_FRAME_BODY_OFFSET_NED,
)
_BODY_FRAMES = (MAV.MAV_FRAME_BODY_NED, MAV.MAV_FRAME_BODY_OFFSET_NED)
GUIDED_TIMEOUT = 3.0
"""ArduPilot Rover's guided target timeout (s, hard-coded in mode_guided.cpp)."""
GCS_LOSS_DETECT = 2.0
"""Rover 4.0-4.4's gcs_failsafe_check: the GCS counts as lost once its last heartbeat is older than
this (s, hard-coded, `>`); newer firmware's FS_GCS_TIMEOUT replaces it (`>=`). The failsafe then
waits FS_TIMEOUT."""
GCS_CHECK_PERIOD = 0.1
"""gcs_failsafe_check runs at 10 Hz in Rover's scheduler."""
FS_OPTION_ACTIVE_IN_HOLD = 1
"""FS_OPTIONS bit 0: the failsafe also acts in HOLD."""


class ArduPilotRover(Autopilot):
    name = "ardupilot"
    autopilot_type = MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    loop_hz = 50.0
    boot_mode = "MANUAL"
    modes = ROVER_MODES
    arm_refusal = ("PreArm: AHRS: waiting for home", RESULT_FAILED)
    default_intervals: ClassVar[Mapping[int, float]] = {
        MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        MAV.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        MAV.MAVLINK_MSG_ID_ATTITUDE: 1.0,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0,
    }
    default_params: ClassVar[Mapping[str, float]] = {
        "WP_SPEED": 2.0,
        "ATC_ACCEL_MAX": 1.0,
        "ATC_DECEL_MAX": 1.1,
        "ATC_STR_RAT_MAX": 120.0,
        "ATC_STR_ACC_MAX": 120.0,
        "ATC_STR_ANG_P": 2.0,
        "SCHED_LOOP_RATE": 50.0,
        "FS_GCS_ENABLE": 0.0,
        "FS_ACTION": 2.0,
        "FS_TIMEOUT": 1.5,
        "FS_OPTIONS": 0.0,
        "SYSID_MYGCS": 255.0,
    }
    """WP_SPEED and the steering limits are ArduPilot's defaults; ATC_ACCEL_MAX is 1.0 in
    current Rover; ATC_DECEL_MAX (0 = same as accel in ArduPilot) is set to the 1.1 m/s^2
    stop observed on Rover SITL. The failsafe parameters are Rover 4.x's defaults: GCS
    failsafe off, action Hold (0 none, 1 RTL, 2 Hold, 3/4 SmartRTL, 5 disarm), FS_TIMEOUT
    1.5 s, GCS system id 255; no FS_GCS_TIMEOUT unless given with `--param` (then the personality
    is the newer firmware, whose default is 5 s)."""
    optional_params = frozenset({"FS_GCS_TIMEOUT"})

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._gcs_seen: float | None = None
        """Vehicle time of the last heartbeat from SYSID_MYGCS (None: never seen, never a failsafe)."""
        self._gcs_check_due = 0.0
        self._failsafe_since: float | None = None
        self._failsafe_triggered = False

    def handle_heartbeat(self, system_id: int, now: float) -> None:
        if system_id == int(self.params["SYSID_MYGCS"]):
            self._gcs_seen = now
            self._gcs_failsafe(False, now)

    def base_mode(self) -> int:
        flags: int = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in _ROVER_MANUAL_INPUT:
            flags |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        else:
            flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in _ROVER_GUIDED_FLAG:
            flags |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def handle_set_mode(self, custom_mode: int, now: float) -> int:
        names = [n for n, number in self.modes.items() if number == custom_mode]
        if not names:
            return RESULT_FAILED
        name = names[0]
        if name not in _ROVER_SIMULATED:
            self.statustext(MAV.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: not simulated", now)
            return RESULT_FAILED
        if name in _ROVER_NEED_POSITION and not self.ekf_ready:
            self.statustext(MAV.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position", now)
            return RESULT_FAILED
        self.set_mode(name, now, "command")
        return RESULT_ACCEPTED

    def handle_message_interval(self, msg_id: int, interval_us: float) -> int:
        streamable = set(self._builders()) | {MAV.MAVLINK_MSG_ID_HEARTBEAT}
        if msg_id not in streamable:
            self.statustext(MAV.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})", self._now())
            return RESULT_DENIED
        if interval_us == -1:
            self.intervals[msg_id] = None
            return RESULT_ACCEPTED
        if interval_us == 0:
            interval = self.default_intervals.get(msg_id)
        elif interval_us < 0:
            return RESULT_DENIED
        else:
            interval_ms = max(1, min(60000, int(interval_us // 1000)))
            # cap_message_interval: no faster than 0.8 x the main loop rate.
            if interval_ms * 800 < 1e6 / self.params["SCHED_LOOP_RATE"]:
                self.statustext(
                    MAV.MAV_SEVERITY_WARNING,
                    f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE",
                    self._now(),
                )
                return RESULT_DENIED
            interval = interval_ms / 1000.0
        self.intervals[msg_id] = interval
        # Each stream keeps its own schedule, as on a real Rover: LOCAL_POSITION_NED and ATTITUDE asked
        # for at once still go out in different loop passes, in separate datagrams, stamped apart.
        self._next_due[msg_id] = self._now() + (0.0 if interval is None else self._phases.random() * interval)
        return RESULT_ACCEPTED

    def _command_record(
        self,
        msg: Message,
        now: float,
        frame: int | None,
        speed: float,
        yaw_rate: float,
        accepted: bool,
        reason: str,
    ) -> MotionCommand:
        return MotionCommand(
            now, msg.get_type(), frame, msg.type_mask, speed, yaw_rate, accepted, reason, msg.time_boot_ms
        )

    def handle_set_position_target(self, msg: Message, now: float) -> MotionCommand:
        mask, frame = msg.type_mask, msg.coordinate_frame
        wp_speed = self.params["WP_SPEED"]
        speed = math.copysign(min(math.hypot(msg.vx, msg.vy), wp_speed), msg.vx)
        yaw_rate = -msg.yaw_rate

        def record(accepted: bool, reason: str) -> MotionCommand:
            return self._command_record(msg, now, frame, speed, yaw_rate, accepted, reason)

        if self.mode != "GUIDED":
            return record(False, f"not in GUIDED ({self.mode})")
        if frame not in _ROVER_FRAMES:
            return record(False, f"frame {frame} ignored")
        if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
            return record(False, "non-finite")
        pos_ignore = mask & POS_IGNORE == POS_IGNORE
        vel_ignore = mask & VEL_IGNORE == VEL_IGNORE
        acc_ignore = mask & ACC_IGNORE == ACC_IGNORE
        yaw_ignore = bool(mask & YAW_IGNORE)
        rate_ignore = bool(mask & YAW_RATE_IGNORE)
        if not acc_ignore:
            self.statustext(MAV.MAV_SEVERITY_WARNING, "set ACC_IGNORE in mask", now)
            return record(False, "acceleration not ignored")
        if not (pos_ignore and not vel_ignore):
            return record(False, "only velocity targets are simulated")
        est = self._estimate
        if not yaw_ignore and rate_ignore:
            heading = wrap_angle(math.pi / 2.0 - msg.yaw - self.geodesy.site_to_local.yaw)
            self.target = _Target(speed, None, heading, now)
        elif yaw_ignore and not rate_ignore:
            self.target = _Target(speed, yaw_rate, None, now)
        elif yaw_ignore and rate_ignore:
            if frame in _BODY_FRAMES:
                heading = (est.psi if est else 0.0) + math.atan2(-msg.vy, msg.vx)
            else:
                heading = math.atan2(msg.vx, msg.vy) - self.geodesy.site_to_local.yaw
            self.target = _Target(speed, None, wrap_angle(heading), now)
        else:
            return record(False, "yaw and yaw rate both set")
        return record(True, "accepted")

    def handle_set_attitude_target(self, msg: Message, now: float) -> MotionCommand:
        thrust = max(-1.0, min(1.0, msg.thrust)) if math.isfinite(msg.thrust) else math.nan
        speed = self.params["WP_SPEED"] * thrust
        yaw_rate = -msg.body_yaw_rate
        record = MotionCommand(
            now, msg.get_type(), None, msg.type_mask, speed, yaw_rate, False, "", msg.time_boot_ms
        )
        if self.mode != "GUIDED":
            return record._replace(reason=f"not in GUIDED ({self.mode})")
        if msg.type_mask & ATT_THRUST_IGNORE:
            return record._replace(reason="thrust ignored")
        if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
            return record._replace(reason="non-finite")
        if msg.type_mask & ATT_YAW_RATE_IGNORE:
            w, x, y, z = msg.q
            yaw_ned = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            heading = wrap_angle(math.pi / 2.0 - yaw_ned - self.geodesy.site_to_local.yaw)
            self.target = _Target(speed, None, heading, now)
        else:
            self.target = _Target(speed, yaw_rate, None, now)
        return record._replace(accepted=True, reason="accepted")

    def supervise(self, now: float) -> None:
        if self.target is not None and now - self.target.received > GUIDED_TIMEOUT:
            self.statustext(MAV.MAV_SEVERITY_WARNING, "target not received last 3secs, stopping", now)
            self.events.append({"event": "guided_timeout", "t": now, "last_target": self.target.received})
            self.target = None
        if now >= self._gcs_check_due:
            self._gcs_check_due = now + GCS_CHECK_PERIOD
            if self.params["FS_GCS_ENABLE"] != 0.0 and self._gcs_seen is not None:
                age = now - self._gcs_seen
                timeout = self.params.get("FS_GCS_TIMEOUT")
                self._gcs_failsafe(age > GCS_LOSS_DETECT if timeout is None else age >= timeout - 1e-9, now)

    def _gcs_failsafe(self, lost: bool, now: float) -> None:
        """Rover's failsafe_trigger for the GCS event: act once the loss has lasted FS_TIMEOUT."""
        if not lost:
            if self._failsafe_triggered:
                self.statustext(MAV.MAV_SEVERITY_INFO, "GCS Failsafe Cleared", now)
            self._failsafe_since, self._failsafe_triggered = None, False
            return
        if self._failsafe_since is None:
            self._failsafe_since = now
        in_hold = self.mode == "HOLD" and not int(self.params["FS_OPTIONS"]) & FS_OPTION_ACTIVE_IN_HOLD
        if self._failsafe_triggered or now - self._failsafe_since <= self.params["FS_TIMEOUT"] or in_hold:
            return
        self._failsafe_triggered = True
        self.statustext(MAV.MAV_SEVERITY_WARNING, "GCS Failsafe", now)
        action = int(self.params["FS_ACTION"])
        self.events.append({"event": "gcs_failsafe", "t": now, "last_heartbeat": self._gcs_seen, "action": action})
        if action == 5:
            self.set_armed(False, now, "gcs failsafe")
        elif action != 0:
            # RTL and SmartRTL are not simulated: the firmware falls back to Hold when it cannot enter them.
            self.set_mode("HOLD", now, "gcs failsafe")

    def motion(self, now: float, est: Estimate) -> tuple[float, float]:
        t = self.target
        if self.mode != "GUIDED" or t is None:
            return 0.0, 0.0
        if t.yaw_rate is not None:
            return t.speed, t.yaw_rate
        rate_max = math.radians(self.params["ATC_STR_RAT_MAX"])
        return t.speed, self.heading_rate(t.heading or 0.0, est, self.params["ATC_STR_ANG_P"], rate_max)

    def drive_limits(self) -> tuple[float, float, float, float]:
        p = self.params
        decel = p["ATC_DECEL_MAX"] if p["ATC_DECEL_MAX"] > 0.0 else p["ATC_ACCEL_MAX"]
        return (
            p["ATC_ACCEL_MAX"],
            decel,
            math.radians(p["ATC_STR_RAT_MAX"]),
            math.radians(p["ATC_STR_ACC_MAX"]),
        )


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: a union of {reserved: 16 bits, main_mode: 8, sub_mode: 8}."""
    return (main << 16) | (sub << 24)


PX4_MODES: dict[str, int] = {
    "MANUAL": px4_custom_mode(1),
    "ALTCTL": px4_custom_mode(2),
    "POSCTL": px4_custom_mode(3),
    "MISSION": px4_custom_mode(4, 4),
    "HOLD": px4_custom_mode(4, 3),
    "RTL": px4_custom_mode(4, 5),
    "ACRO": px4_custom_mode(5),
    "OFFBOARD": px4_custom_mode(6),
    "STABILIZED": px4_custom_mode(7),
}
_PX4_SIMULATED = ("MANUAL", "POSCTL", "HOLD", "ACRO", "OFFBOARD", "STABILIZED")
_PX4_FRAMES = (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_NED)
OFFBOARD_SIGNAL_RATE = 2.0
"""Setpoints must arrive faster than this (Hz) to count as a live offboard signal."""
OFFBOARD_SIGNAL_SETTLE = 1.0
"""...for at least this long (s) before OFFBOARD can be entered."""
PX4_OBL_DISARM = (6, 7)
"""COM_OBL_RC_ACT values that cut the motors: Terminate, Disarm (0 Position, 1 Altitude, 2 Manual,
3 Return, 4 Land, 5 Hold)."""


class Px4Rover(Autopilot):
    name = "px4"
    autopilot_type = MAV.MAV_AUTOPILOT_PX4
    loop_hz = None
    boot_mode = "MANUAL"
    modes = PX4_MODES
    arm_refusal = ("Arming denied: no valid position estimate", RESULT_TEMPORARILY_REJECTED)
    set_mode_ack_id = MAV.MAV_CMD_DO_SET_MODE
    default_intervals: ClassVar[Mapping[int, float]] = {
        MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0 / 5.0,
        MAV.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        MAV.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 100.0,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 50.0,
        MAV.MAVLINK_MSG_ID_ODOMETRY: 1.0 / 30.0,
    }
    """PX4's defaults for an onboard (companion) MAVLink instance."""
    default_params: ClassVar[Mapping[str, float]] = {
        "RD_MAX_SPEED": 2.0,
        "RD_MAX_ACCEL": 1.0,
        "RD_MAX_DECEL": 1.1,
        "RD_MAX_YAW_RATE": 90.0,
        "RD_MAX_YAW_ACCEL": 120.0,
        "RD_YAW_P": 2.0,
        "RD_TRANS_DRV_TRN": 0.349,
        "RD_TRANS_TRN_DRV": 0.0872,
        "COM_OF_LOSS_T": 1.0,
        "COM_OBL_RC_ACT": 0.0,
        "NAV_DLL_ACT": 0.0,
        "COM_DL_LOSS_T": 10.0,
    }
    """Differential-rover limits (PX4 names, SI units: m/s, m/s^2, deg/s, deg/s^2, rad, s);
    RD_TRANS_*: heading errors to start and stop turning on the spot. Failsafes at PX4's
    defaults: offboard loss after COM_OF_LOSS_T 1 s runs COM_OBL_RC_ACT 0 (Position mode);
    data link loss (NAV_DLL_ACT 0) is off, COM_DL_LOSS_T 10 s."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._stream_since: float | None = None
        self._last_setpoint: float | None = None
        self._spot_turning = False

    def base_mode(self) -> int:
        flags: int = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in ("MANUAL", "ACRO", "STABILIZED", "POSCTL"):
            flags |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in ("OFFBOARD", "HOLD", "MISSION", "RTL"):
            flags |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED | MAV.MAV_MODE_FLAG_AUTO_ENABLED
        if self.mode != "MANUAL":
            flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def mode_for_command(self, base_mode: int, main: float, sub: float) -> int | None:
        if not int(base_mode) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return px4_custom_mode(int(main), int(sub))

    def offboard_signal(self, now: float) -> bool:
        """Setpoints flowing at > 2 Hz for at least a second."""
        return (
            self._last_setpoint is not None
            and self._stream_since is not None
            and now - self._last_setpoint < 1.0 / OFFBOARD_SIGNAL_RATE
            and now - self._stream_since >= OFFBOARD_SIGNAL_SETTLE
        )

    def handle_set_mode(self, custom_mode: int, now: float) -> int:
        names = [n for n, number in self.modes.items() if number == custom_mode]
        if not names or names[0] not in _PX4_SIMULATED:
            return RESULT_FAILED
        name = names[0]
        if name in ("OFFBOARD", "HOLD", "POSCTL") and not self.ekf_ready:
            self.statustext(
                MAV.MAV_SEVERITY_CRITICAL, "Switching to mode is currently not available: no position", now
            )
            return RESULT_TEMPORARILY_REJECTED
        if name == "OFFBOARD" and not self.offboard_signal(now):
            self.statustext(
                MAV.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available", now
            )
            return RESULT_TEMPORARILY_REJECTED
        self.set_mode(name, now, "command")
        return RESULT_ACCEPTED

    def handle_message_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in set(self._builders()) | {MAV.MAVLINK_MSG_ID_HEARTBEAT}:
            return RESULT_FAILED
        if interval_us == -1:
            self.intervals[msg_id] = None
        elif interval_us == 0:
            self.intervals[msg_id] = self.default_intervals.get(msg_id)
        elif interval_us > 0:
            self.intervals[msg_id] = interval_us / 1e6
        else:
            return RESULT_DENIED
        self._next_due[msg_id] = self._now()
        return RESULT_ACCEPTED

    def _builders(self) -> dict[int, Callable[[NedState, Estimate], Message]]:
        builders = super()._builders()
        builders[MAV.MAVLINK_MSG_ID_ODOMETRY] = self._odometry
        return builders

    def handle_set_position_target(self, msg: Message, now: float) -> MotionCommand:
        frame = msg.coordinate_frame
        speed = min(math.hypot(msg.vx, msg.vy), self.params["RD_MAX_SPEED"])
        record = MotionCommand(
            now, msg.get_type(), frame, msg.type_mask, speed, -msg.yaw_rate, False, "", msg.time_boot_ms
        )
        if frame not in _PX4_FRAMES:
            return record._replace(reason=f"frame {frame} ignored")
        # Any setpoint in a supported frame is the offboard "proof of life".
        if self._last_setpoint is None or now - self._last_setpoint >= 1.0 / OFFBOARD_SIGNAL_RATE:
            self._stream_since = now
        self._last_setpoint = now
        if msg.type_mask & VEL_IGNORE == VEL_IGNORE:
            return record._replace(reason="only velocity setpoints are simulated")
        if not (math.isfinite(msg.vx) and math.isfinite(msg.vy)):
            return record._replace(reason="non-finite")
        if self.mode != "OFFBOARD":
            return record._replace(reason=f"not in OFFBOARD ({self.mode})")
        est = self._estimate
        heading: float | None = None
        if speed > 0.0:
            if frame == MAV.MAV_FRAME_BODY_NED:
                heading = (est.psi if est else 0.0) + math.atan2(-msg.vy, msg.vx)
            else:
                heading = math.atan2(msg.vx, msg.vy) - self.geodesy.site_to_local.yaw
            heading = wrap_angle(heading)
        self.target = _Target(speed, None, heading, now)
        return record._replace(accepted=True, reason="accepted (yaw and yaw rate ignored)")

    def handle_set_attitude_target(self, msg: Message, now: float) -> MotionCommand:
        return MotionCommand(
            now,
            msg.get_type(),
            None,
            msg.type_mask,
            math.nan,
            -msg.body_yaw_rate,
            False,
            "not supported by a PX4 rover",
            msg.time_boot_ms,
        )

    def supervise(self, now: float) -> None:
        if self.mode == "OFFBOARD" and (
            self._last_setpoint is None or now - self._last_setpoint > self.params["COM_OF_LOSS_T"]
        ):
            action = int(self.params["COM_OBL_RC_ACT"])
            self.events.append(
                {"event": "offboard_loss", "t": now, "last_setpoint": self._last_setpoint, "action": action}
            )
            if action in PX4_OBL_DISARM:
                self.statustext(MAV.MAV_SEVERITY_CRITICAL, "Failsafe: no offboard signal, disarming", now)
                self.set_armed(False, now, "offboard loss")
                self.set_mode("HOLD", now, "offboard loss")
            else:
                # Position, Altitude and Manual need sticks and Return / Land are not simulated: with
                # no RC link PX4's failsafe falls back to Hold.
                self.statustext(MAV.MAV_SEVERITY_CRITICAL, "Failsafe: no offboard signal, switching to Hold", now)
                self.set_mode("HOLD", now, "offboard loss")

    def motion(self, now: float, est: Estimate) -> tuple[float, float]:
        t = self.target
        if self.mode != "OFFBOARD" or t is None or t.heading is None:
            self._spot_turning = False
            return 0.0, 0.0
        p = self.params
        error = abs(wrap_angle(t.heading - est.psi))
        if error > p["RD_TRANS_DRV_TRN"]:
            self._spot_turning = True
        elif error < p["RD_TRANS_TRN_DRV"]:
            self._spot_turning = False
        rate = self.heading_rate(t.heading, est, p["RD_YAW_P"], math.radians(p["RD_MAX_YAW_RATE"]))
        return (0.0 if self._spot_turning else t.speed), rate

    def drive_limits(self) -> tuple[float, float, float, float]:
        p = self.params
        return (
            p["RD_MAX_ACCEL"],
            p["RD_MAX_DECEL"],
            math.radians(p["RD_MAX_YAW_RATE"]),
            math.radians(p["RD_MAX_YAW_ACCEL"]),
        )


PERSONALITIES: dict[str, type[ArduPilotRover] | type[Px4Rover]] = {
    "ardupilot": ArduPilotRover,
    "px4": Px4Rover,
}
