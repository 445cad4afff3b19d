"""A scripted autopilot for runtime tests: pymavlink on a real UDP socket, a kinematic rover.

It behaves like ArduPilot Rover where the runtime depends on it (as observed on ArduPilot Rover SITL):
HEARTBEAT as a ground rover with custom_mode (GUIDED = 15) and the armed flag;
every stream at 1 Hz until SET_MESSAGE_INTERVAL asks, requests above 40 Hz
denied; LOCAL_POSITION_NED + ATTITUDE (no ODOMETRY); SET_POSITION_TARGET_LOCAL_NED
obeyed only in GUIDED and armed, only in MAV_FRAME_BODY_NED with the acceleration
bits ignored; the last command held for 3 s. Faults for the safety tests:
freeze telemetry, repeat the last sample (`stuck`, time stamp and all, as a hung
estimator behind a live link), send NaN, go silent, change mode, disarm; attacks: any yaw value
(`yaw_value`, e.g. inf) and raw frames routed to the companion (`inject`). With
`params` (e.g. `ARDUPILOT_DEFAULTS`) it answers parameter reads and sets and runs
ArduPilot Rover's GCS failsafe on the companion's heartbeat as the firmware does: a 10 Hz
check finds the GCS lost once its last heartbeat is older than 2 s (Rover 4.x, `>`) or
FS_GCS_TIMEOUT when the parameters have it (`>=`), and acts once the loss has lasted
more than FS_TIMEOUT, unless already in HOLD.

The vehicle is a unicycle in the autopilot's local NED frame (speed and yaw rate
follow the command at once). `step()` runs one iteration; `start()` runs it on a
thread at `rate_hz`.

Two clocks. Real time (default): the thread steps on the wall clock, like a real
autopilot, and every time here is `time.monotonic()`. Lockstep (`lockstep_hz`, the
daemon's control rate, with `vcrl run --clock vehicle`): the peer's time is simulated,
0 at the start, and moves one control period per answered time beacon, as the SIL
vehicle's does (sil/vehicle.py): at each period it sends a TIMESYNC request (tc1 = 0,
ts1 = its time in ns) and steps no further until the daemon answers: with the tick's
command, stamped with the beacon's time (`runtime.telemetry.lockstep_boot_ms`), or with a
TIMESYNC (ts1 echoed) once a tick that commanded nothing is done. An unanswered beacon
is sent again every `LOCKSTEP_RETRY` wall seconds; until the first answer the peer
waits up to `peer_timeout` wall seconds (the daemon may still be starting), then up to
`lockstep_timeout` per beacon, and after that runs on at wall speed (a dead daemon
cannot hang a test) until an answer locks it again. Command hold, stream intervals,
heartbeats, `Received.time` and the times `set()` and `inject()` return are all on
that clock, and `when()`/`at()` run a test's action at a period boundary of it, so a
fault lands at the same simulated moment however loaded the machine is.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

import vcrl.runtime.link  # noqa: F401  (makes sure pymavlink is on MAVLink 2 whatever imported it first)
from vcrl.runtime.telemetry import lockstep_boot_ms

mavlink: Any = mavutil.mavlink

GUIDED = 15
MANUAL = 0
HOLD = 4
COMMAND_HOLD = 3.0  # ArduPilot's guided timeout
GCS_LOSS = 2.0
"""Rover 4.x: the GCS is lost when its last heartbeat is older than this (s, hard-coded)."""
GCS_CHECK_PERIOD = 0.1
"""Rover's gcs_failsafe_check runs at 10 Hz."""
ARDUPILOT_DEFAULTS = {"FS_GCS_ENABLE": 0.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "SYSID_MYGCS": 255.0}
"""ArduPilot Rover's failsafe parameters at their defaults (GCS failsafe off, Hold, 1.5 s, GCS id 255);
no FS_GCS_TIMEOUT, as in Rover 4.x."""
LOCKSTEP_RETRY = 0.1
"""Wall seconds before an unanswered time beacon is sent again (as the SIL vehicle)."""
LOCKSTEP_TIMEOUT = 5.0
"""Wall seconds a lockstep peer waits for one beacon's answer before it runs on without."""
PEER_TIMEOUT = 60.0
"""Wall seconds a lockstep peer holds its time at 0 for the first answer (the daemon starting up)."""
EPSILON = 1e-6
"""Seconds by which a due time may be missed and still count (float sums of whole periods)."""


@dataclass
class Received:
    """One SET_POSITION_TARGET_LOCAL_NED as it arrived."""

    time: float
    frame: int
    type_mask: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    applied: bool
    signed: bool


@dataclass
class LockstepStats:
    """How the lockstep handshake went (the SIL vehicle's counters)."""

    beacons: int = 0
    answered: int = 0
    retries: int = 0
    """Beacons sent again (unanswered for LOCKSTEP_RETRY wall seconds)."""
    timeouts: int = 0
    """Beacons given up on: the peer ran on without the daemon."""


@dataclass
class _Scheduled:
    """An action a test scheduled on the peer's clock."""

    condition: Callable[[], bool]
    after: float
    action: Callable[[], object]
    since: float | None = None


class AutopilotPeer:
    def __init__(
        self,
        *,
        north: float = 0.0,
        east: float = 0.0,
        yaw_ned: float = 0.0,
        mode: int = GUIDED,
        armed: bool = True,
        system_id: int = 1,
        component_id: int = 1,
        signing_key: bytes | None = None,
        rate_hz: float = 200.0,
        origin: tuple[float, float] | None = None,
        daemon_port: int | None = None,
        params: dict[str, float] | None = None,
        lockstep_hz: float | None = None,
        lockstep_timeout: float = LOCKSTEP_TIMEOUT,
        peer_timeout: float = PEER_TIMEOUT,
        speedup: float | None = None,
    ) -> None:
        """`daemon_port`: the companion listens (udpin) on this port and the peer sends to it; by
        default the peer listens and the companion connects (udpout). `lockstep_hz`: lockstep with
        a daemon ticking at this rate (`--clock vehicle`); None: real time. `speedup` (lockstep):
        simulated time runs at most this many times as fast as the wall clock; None: as fast as
        the daemon answers."""
        if lockstep_hz is not None and not (math.isfinite(lockstep_hz) and lockstep_hz > 0.0):
            msg = f"AutopilotPeer.lockstep_hz: expected a finite rate > 0, got {lockstep_hz!r}"
            raise ValueError(msg)
        self.daemon_port = daemon_port
        if daemon_port is None:
            self.conn: Any = mavutil.mavlink_connection(
                "udpin:127.0.0.1:0", source_system=system_id, source_component=component_id
            )
            self.port = self.conn.port.getsockname()[1]
        else:
            self.conn = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{daemon_port}", source_system=system_id, source_component=component_id
            )
            self.port = daemon_port
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.north, self.east, self.yaw = north, east, yaw_ned
        self.mode, self.armed = mode, armed
        self.origin = origin
        self.rate_hz = rate_hz
        self.intervals = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0, mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0}
        self.commands: list[Received] = []
        self.heartbeats_from_companion: list[Any] = []
        self.companion_heartbeat_times: list[float] = []
        self.requests: list[tuple[int, list[float]]] = []
        self.freeze = False
        self.stuck = False
        self.nan = False
        self.silent = False
        self.no_heartbeat = False
        self.params = dict(params) if params is not None else None
        """Parameters answered to PARAM_REQUEST_READ and changed by PARAM_SET (None: answers none).
        With FS_GCS_ENABLE set and SYSID_MYGCS = the companion's system id, heartbeats from it that stop
        trigger the GCS failsafe (module docstring): HOLD and a stop at once (`failsafe_at`)."""
        self.failsafe_at: float | None = None
        self._last_companion_heartbeat: float | None = None
        self._gcs_check_due = 0.0
        self._gcs_lost_since: float | None = None
        self.request_times: list[float] = []
        """When each of `requests` arrived (peer time)."""
        self.yaw_value: float | None = None
        """Attack: the yaw every ATTITUDE reports instead of the true one (e.g. inf)."""
        self.last_telemetry_sent = -math.inf
        self.last_heartbeat_sent = -math.inf
        self.lock = threading.Lock()
        self._vx = 0.0
        self._yaw_rate = 0.0
        self._last_command = -math.inf
        self._next_send = {k: 0.0 for k in self.intervals}
        self._next_heartbeat = 0.0
        self._reported: dict[int, tuple[int, float, float, float, float, float]] = {}
        """Per stream, its last sample: (time_boot_ms, north, east, yaw, speed, yaw rate), repeated while stuck."""
        self.lockstep_hz = lockstep_hz
        self.lockstep_timeout = lockstep_timeout
        self.peer_timeout = peer_timeout
        self.speedup = speedup
        self.lockstep = LockstepStats()
        self._sim = 0.0
        """Simulated time (s), lockstep only."""
        self._answered_ns = -1
        self._beacon_ns = -1
        """The newest beacon sent (ns)."""
        self._locked = True
        self._scheduled: list[_Scheduled] = []
        self._last = self.now()
        self._start = self._last
        self._thread: threading.Thread | None = None
        self._running = False

    def now(self) -> float:
        """The peer's time: simulated in lockstep, else the monotonic clock."""
        return self._sim if self.lockstep_hz is not None else time.monotonic()

    @property
    def url(self) -> str:
        """Where the runtime connects to this peer (or listens for it)."""
        return f"udpout:127.0.0.1:{self.port}" if self.daemon_port is None else f"udpin:127.0.0.1:{self.port}"

    # -- one iteration ----------------------------------------------------------------------

    def step(self) -> None:
        """One iteration on the wall clock (real time), then the scheduled actions due."""
        now = time.monotonic()
        self._step_at(now)
        self._fire(now)

    def _step_at(self, now: float) -> None:
        """Move to `now` under the command held so far, take what arrived, send what is due."""
        with self.lock:
            self._integrate(now)
            self._receive(now)
            self._gcs_failsafe(now)
            self._send_due(now)

    def _integrate(self, now: float) -> None:
        dt, self._last = now - self._last, now
        if now - self._last_command > COMMAND_HOLD:
            self._vx = self._yaw_rate = 0.0
        self.yaw = math.remainder(self.yaw + self._yaw_rate * dt, 2 * math.pi)
        self.north += self._vx * math.cos(self.yaw) * dt
        self.east += self._vx * math.sin(self.yaw) * dt

    def _receive(self, now: float) -> None:
        while (msg := self.conn.recv_msg()) is not None:
            self._on(msg, now)

    def _send_due(self, now: float) -> None:
        if self.silent:
            return
        if now >= self._next_heartbeat - EPSILON and not self.no_heartbeat:
            self._next_heartbeat = now + 1.0
            self.last_heartbeat_sent = now
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, mavlink.MAV_STATE_ACTIVE
            )
        if self.freeze:
            return
        boot_ms = round((now - self._start) * 1e3)
        for message_id, interval in self.intervals.items():
            if now < self._next_send[message_id] - EPSILON:
                continue
            self._next_send[message_id] = now + interval
            self._send_telemetry(message_id, boot_ms)
            self.last_telemetry_sent = now

    def _gcs_failsafe(self, now: float) -> None:
        params, last = self.params, self._last_companion_heartbeat
        if params is None or last is None or self.failsafe_at is not None or now < self._gcs_check_due - EPSILON:
            return
        self._gcs_check_due = now + GCS_CHECK_PERIOD
        if params.get("FS_GCS_ENABLE", 0.0) == 0.0:
            return
        if "FS_GCS_TIMEOUT" in params:
            lost = now - last >= params["FS_GCS_TIMEOUT"] - EPSILON
        else:
            lost = now - last > GCS_LOSS + EPSILON
        if not lost:
            self._gcs_lost_since = None
            return
        if self._gcs_lost_since is None:
            self._gcs_lost_since = now
        acts = params.get("FS_ACTION", 0.0) != 0.0 and self.mode != HOLD
        if acts and now - self._gcs_lost_since > params.get("FS_TIMEOUT", 1.5) + EPSILON:
            self.failsafe_at = now
            self.mode = HOLD
            self._vx = self._yaw_rate = 0.0
            self._next_heartbeat = 0.0

    def _send_telemetry(self, message_id: int, boot_ms: int) -> None:
        if not self.stuck or message_id not in self._reported:
            self._reported[message_id] = (boot_ms, self.north, self.east, self.yaw, self._vx, self._yaw_rate)
        boot_ms, north, east, yaw, speed, yaw_rate = self._reported[message_id]
        vn, ve = speed * math.cos(yaw), speed * math.sin(yaw)
        if message_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self.conn.mav.local_position_ned_send(boot_ms, math.nan if self.nan else north, east, 0.0, vn, ve, 0.0)
        else:
            yaw = yaw if self.yaw_value is None else self.yaw_value
            self.conn.mav.attitude_send(boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)

    def _on(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeats_from_companion.append(msg)
            self.companion_heartbeat_times.append(now)
            if self.params is not None and msg.get_srcSystem() == int(self.params.get("SYSID_MYGCS", 255)):
                self._last_companion_heartbeat = now
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET") and self.params is not None:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.rstrip("\x00")
            if name in self.params:
                if kind == "PARAM_SET":
                    self.params[name] = float(msg.param_value)
                self.conn.mav.param_value_send(name.encode(), self.params[name], 9, len(self.params),
                                               sorted(self.params).index(name))
        elif kind == "TIMESYNC" and msg.tc1 != 0 and self.lockstep_hz is not None:
            # The daemon's answer to a beacon (tc1 = 0 would be a request): any answer locks again.
            self._answered_ns = max(self._answered_ns, int(msg.ts1))
            self._locked = True
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if (self.lockstep_hz is not None and self._beacon_ns >= 0
                    and msg.time_boot_ms == lockstep_boot_ms(self._beacon_ns)):
                self._answered_ns = max(self._answered_ns, self._beacon_ns)  # the tick's command answers its beacon
                self._locked = True
            accel_ignored = msg.type_mask & 0b111000000 == 0b111000000
            applied = (
                self.mode == GUIDED and self.armed and msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED and accel_ignored
            )
            self.commands.append(
                Received(now, msg.coordinate_frame, msg.type_mask, msg.vx, msg.vy, msg.vz, msg.yaw_rate, applied, msg.get_signed())
            )
            if not accel_ignored:
                self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, b"set ACC_IGNORE in mask")
            if applied:
                # Speed is |(vx, vy)| with the sign of vx, as ArduPilot Rover does.
                self._vx = math.copysign(math.hypot(msg.vx, msg.vy), msg.vx)
                self._yaw_rate = msg.yaw_rate
                self._last_command = now
        elif kind == "COMMAND_LONG":
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            self.requests.append((msg.command, params))
            self.request_times.append(now)
            result = mavlink.MAV_RESULT_ACCEPTED
            if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                message_id, interval_us = int(params[0]), params[1]
                if interval_us < 25000 or message_id not in self.intervals:
                    result = mavlink.MAV_RESULT_DENIED
                else:
                    self.intervals[message_id] = interval_us * 1e-6
                    self._next_send[message_id] = now
            elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.mode = int(params[1])
            elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = params[0] == 1.0
            elif msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(params[0]) == 49:
                if self.origin is None:
                    result = mavlink.MAV_RESULT_FAILED
                else:
                    lat, lon = self.origin
                    self.conn.mav.gps_global_origin_send(round(lat * 1e7), round(lon * 1e7), 0)
            self.conn.mav.command_ack_send(msg.command, result)

    # -- thread -----------------------------------------------------------------------------

    def start(self) -> AutopilotPeer:
        self._running = True
        self._thread = threading.Thread(target=self._run, name="autopilot-peer", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        if self.lockstep_hz is not None:
            self._run_lockstep(self.lockstep_hz)
            return
        period = 1.0 / self.rate_hz
        next_time = time.monotonic()
        while self._running:
            self.step()
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))

    def _run_lockstep(self, lockstep_hz: float) -> None:
        """One control period per answered beacon, in `rate_hz`-or-finer steps within it."""
        period_ns = round(1e9 / lockstep_hz)
        substeps = max(1, math.ceil(self.rate_hz / lockstep_hz))
        paced = time.monotonic()
        k = 0
        while self._running:
            ns = k * period_ns
            t = ns * 1e-9
            with self.lock:
                self._integrate(t)
                self._sim = t
            self._await_answer(ns, t, first=k == 0)
            self._fire(t)
            for j in range(substeps):
                # Whole-nanosecond times from the period count: no drift, no float sums.
                self._sim = (ns + j * period_ns // substeps) * 1e-9
                self._step_at(self._sim)
            k += 1
            # Unlocked (the daemon is gone) the peer runs at wall speed, like a real autopilot.
            speedup = self.speedup if self._locked else 1.0
            wall = time.monotonic()
            if speedup is not None and (target := paced + period_ns * 1e-9 / speedup) > wall:
                time.sleep(target - wall)
                paced = target
            else:
                paced = wall  # behind (the daemon set the pace): no catching up

    def _await_answer(self, ns: int, t: float, *, first: bool) -> None:
        """Send the beacon of the period at `ns` and wait for its answer: re-sent every
        LOCKSTEP_RETRY wall seconds, given up after the timeout (the peer then runs on)."""
        self.lockstep.beacons += 1
        self._send_beacon(ns)
        if not self._locked:
            with self.lock:
                self._receive(t)
            return
        began = time.monotonic()
        resend = began + LOCKSTEP_RETRY
        give_up = began + (self.peer_timeout if first else self.lockstep_timeout)
        while self._running:
            with self.lock:
                self._receive(t)
            if self._answered_ns >= ns:
                self.lockstep.answered += 1
                return
            now = time.monotonic()
            if now >= give_up:
                self.lockstep.timeouts += 1
                self._locked = False
                return
            if now >= resend:
                self.lockstep.retries += 1
                self._send_beacon(ns)
                resend = now + LOCKSTEP_RETRY
            select.select([self.conn.port], [], [], max(0.0, min(resend, give_up) - now))

    def _send_beacon(self, ns: int) -> None:
        # Listening and not yet contacted, pymavlink has nowhere to send it: the resend will reach it.
        with self.lock:
            self._beacon_ns = ns
            self.conn.mav.timesync_send(0, ns)

    def when(self, condition: Callable[[], bool], action: Callable[[], object], *, after: float = 0.0) -> None:
        """Run `action` in the peer's thread `after` s (peer time) after `condition()` first holds.

        Both are checked at period boundaries in lockstep, once the daemon has sent the command of
        the ticks due by then, so `condition` may read the daemon's mission state (stepped before the
        command is sent)."""
        with self.lock:
            self._scheduled.append(_Scheduled(condition, after, action))

    def at(self, t: float, action: Callable[[], object]) -> None:
        """Run `action` in the peer's thread at the first boundary at or after peer time `t`."""
        with self.lock:
            self._scheduled.append(_Scheduled(lambda: True, 0.0, action, since=t))

    def _fire(self, now: float) -> None:
        with self.lock:
            scheduled = list(self._scheduled)
        for item in scheduled:
            if item.since is None and item.condition():
                item.since = now
            if item.since is not None and now >= item.since + item.after - EPSILON:
                with self.lock:
                    self._scheduled.remove(item)
                item.action()  # outside the lock: actions call set() and inject()

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.conn.close()

    def __enter__(self) -> AutopilotPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def inject(self, frame: bytes) -> float:
        """Attack: send raw bytes to the companion now (as if routed through this autopilot); returns when."""
        with self.lock:
            self.conn.write(frame)
            return self.now()

    def commands_since(self, t: float) -> list[Received]:
        with self.lock:
            return [c for c in self.commands if c.time >= t]

    def set(self, **changes: Any) -> float:
        """Change the peer's state (mode, armed, freeze, stuck, nan, silent, no_heartbeat) atomically; returns when.

        A mode or arming change is announced by a heartbeat at once (ArduPilot waits for its next one).
        """
        with self.lock:
            for name, value in changes.items():
                setattr(self, name, value)
            if changes.get("freeze") is False or changes.get("silent") is False:
                self._next_send = {k: 0.0 for k in self.intervals}
            if "mode" in changes or "armed" in changes:
                self._next_heartbeat = 0.0
            return self.now()

    def zero_commands_after(self, t: float) -> list[Received]:
        """The commands received after `t`, from the first zero one on (fails if there is none)."""
        later = self.commands_since(t)
        for i, command in enumerate(later):
            if command.vx == 0.0 and command.yaw_rate == 0.0:
                return later[i:]
        raise AssertionError(f"no zero command after t={t} among {len(later)}")
