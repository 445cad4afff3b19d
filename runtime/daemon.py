"""The onboard daemon: bundle + MAVLink link + safety + state machine on the 80 Hz loop.

`Daemon(config)` configures: it loads and verifies the bundle (every check before
a single command), builds the mission, the safety monitor and the link, and
refuses bad input with `ConfigError` (exit 2). `setup()` connects the link, opens
the flight record and takes over SIGINT/SIGTERM. `run()` ticks until the mission
ends, then commands zero velocity for `stop_burst` seconds, closes the record and
returns the exit code: 0 goal reached, 1 mission failed, 3 fault, 128 + signal
number when stopped by SIGINT/SIGTERM.

Output: with a terminal on stdout, one live status line (state, subtask,
distance and heading error, rate) and one line per event; otherwise (or with
`json_log`) one JSON object per line: `event`, `notice`, a periodic `status` and
a final `summary` (tick statistics included) that the SIL harness parses.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import resource
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import FrameType
from typing import IO, Any

from vcrl.core.errors import EXIT_FAULT, EXIT_JOB_FAILED, EXIT_OK, ConfigError
from vcrl.core.frames import IDENTITY, FrameTransform
from vcrl.core.jsonio import json_safe
from vcrl.runtime.audit import audit, wanted
from vcrl.runtime.bundle import Bundle, load_bundle
from vcrl.runtime.guardian import Guardian, GuardianConfig
from vcrl.runtime.link import LinkConfig, MavlinkLink, Profile, SiteAnchor, StartPose, load_signing_key
from vcrl.runtime.loop import (
    ControlTick,
    FixedRateLoop,
    LockstepLoop,
    TickRecorder,
    TickTimings,
    realtime,
    timed_policies,
)
from vcrl.runtime.mission import (
    Event,
    MissionConfig,
    MissionState,
    MissionStateMachine,
    SiteCheck,
    TickOutput,
)
from vcrl.runtime.notify import Notifier
from vcrl.runtime.safety import SafetyConfig, SafetyMonitor, StalePolicy
from vcrl.runtime.telemetry import Clock, MonotonicClock, VehicleClock

EXIT_OF_STATE = {MissionState.SUCCEEDED: EXIT_OK, MissionState.FAILED: EXIT_JOB_FAILED, MissionState.FAULT: EXIT_FAULT}
STATUS_PERIOD_JSON = 1.0
STATUS_PERIOD_TTY = 0.2
# Before asking for a mode or arming, let the vehicle see our heartbeat and (PX4) setpoints
# stream for a while: PX4 refuses OFFBOARD unless setpoints already flow.
REQUEST_DELAY = 1.0
REQUEST_PERIOD = 1.0
AUDIT_RETRY = 0.5
AUDIT_OPTIONAL_GRACE = 1.0
"""Seconds after the first request to wait for parameters a firmware may lack."""
AUDIT_TIMEOUT = 3.0
DIAGNOSIS_PERIOD = 5.0
"""Seconds between two link diagnoses while the mission waits (a wrong key is said, not flooded)."""


@dataclass
class _AuditState:
    done: bool
    started: float | None = None
    last_request: float = -math.inf
    fixed: bool = False
    fixing: dict[str, float] | None = None


class OnFinish(Enum):
    """What the daemon asks of the vehicle once the mission has ended (after the zero command)."""

    HOLD = "hold"
    """Switch to HOLD (ArduPilot) / AUTO.LOITER (PX4): the vehicle stops and stays in a safe mode."""
    DISARM = "disarm"
    """Disarm the vehicle."""
    NONE = "none"
    """Ask nothing: the vehicle stays armed in GUIDED / OFFBOARD (its own timeout applies)."""


class ClockSource(Enum):
    """What the daemon's clock and loop run on."""

    MONOTONIC = "monotonic"
    """The computer's monotonic clock, ticks paced by the wall clock (the robot, real-time SIL)."""
    VEHICLE = "vehicle"
    """The vehicle's time beacons over MAVLink, ticks paced by the vehicle (lockstep SIL)."""


@dataclass(frozen=True)
class DaemonConfig:
    bundle: Path
    connect: str
    profile: Profile = Profile.ARDUPILOT
    record: Path | None = None
    frame_offset: FrameTransform | None = None
    """Site-to-vehicle-local transform; None uses the bundle's geodetic anchor, or identity without one."""
    place_at_start: bool = False
    """Lay the site frame so the mission's initial pose is where the vehicle stands at start."""
    signing_key: Path | None = None
    trust: Path | None = None
    """An Ed25519 public key (PEM): the bundle must carry a signature by it (runtime.authenticity)."""
    signing_state: Path | None = None
    """Where the signing timestamps persist across runs; None: next to the key, as KEY.timestamps."""
    arm: bool = False
    set_mode: bool = False
    system_id: int = 1
    stale_after: float = 0.1
    heartbeat_timeout: float = 1.5
    on_stale: StalePolicy = StalePolicy.FAULT
    max_wait: float = 60.0
    json_log: bool = False
    stop_burst: float = 0.5
    """Seconds of zero commands after the mission ends."""
    on_finish: OnFinish = OnFinish.HOLD
    audit: bool = True
    """Read the autopilot's failsafe parameters before the mission starts (runtime.audit)."""
    fix_params: bool = False
    """Set the failsafe parameters the audit asks for (and record it) instead of refusing."""
    audit_limit: float = 1.5
    """Longest the daemon's death may leave the robot driving (s)."""
    firmware_limit: float = 3.5
    """Longest the companion's death may leave the robot out of the autopilot's own stop mode (s)."""
    guardian: bool = True
    """Start the dead-man guardian (runtime.guardian), which stops the robot when the daemon dies."""
    realtime_priority: int = 10
    """SCHED_FIFO priority of the loop thread (0: normal scheduling)."""
    clock: ClockSource = ClockSource.MONOTONIC
    """`--clock`: only the clock and the loop's wait change with it; the tick, safety, mission and link do not."""


def build_mission(bundle: Bundle, timings: TickTimings, config: MissionConfig) -> MissionStateMachine:
    """The state machine of a verified bundle, with its policies timed into `timings`."""
    mission = bundle.manifest.mission
    site = SiteCheck(
        mission.site.bounds,
        ((obstacle.name, obstacle.vertices) for obstacle in mission.site.obstacles),
        mission.footprint_radius,
    )
    return MissionStateMachine(
        bundle.manifest.hlm,
        bundle.manifest.subtasks,
        timed_policies(bundle.policies, timings),
        site,
        config,
    )


def signing_store(config: DaemonConfig) -> Path | None:
    """--signing-state, or KEY.timestamps beside the key; None without signing."""
    if config.signing_key is None:
        return None
    if config.signing_state is not None:
        return config.signing_state
    return config.signing_key.with_name(config.signing_key.name + ".timestamps")


def placement(bundle: Bundle, frame_offset: FrameTransform | None,
              place_at_start: bool = False) -> FrameTransform | SiteAnchor | StartPose:
    """--frame-offset when given, --place-at-start, else the bundle's geodetic anchor, else identity."""
    if frame_offset is not None and place_at_start:
        msg = "--place-at-start: expected it or --frame-offset, got both"
        raise ConfigError(msg)
    if frame_offset is not None:
        return frame_offset
    if place_at_start:
        return StartPose(*bundle.manifest.mission.task.initial)
    anchor = bundle.manifest.mission.site.anchor
    if anchor is not None:
        return SiteAnchor(anchor.latitude, anchor.longitude, anchor.rotation)
    return IDENTITY


class LogWriter:
    """Lines to a stream from a background thread, so a slow or stalled reader of stdout (a full
    pipe) never blocks the control loop; lines beyond `capacity` waiting are dropped and counted."""

    def __init__(self, stream: IO[str], capacity: int = 1024) -> None:
        self.stream = stream
        self.dropped = 0
        self._lines: queue.Queue[str | None] = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._run, name="daemon-log", daemon=True)
        self._thread.start()

    def write(self, text: str) -> None:
        try:
            self._lines.put_nowait(text)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while (text := self._lines.get()) is not None:
            self.stream.write(text)
            if self._lines.empty():
                self.stream.flush()
        self.stream.flush()

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued (waiting at most `timeout` s for the reader), then stop."""
        with contextlib.suppress(queue.Full):
            self._lines.put(None, timeout=timeout)
        self._thread.join(timeout)


class Daemon:
    def __init__(self, config: DaemonConfig, out: IO[str] | None = None, clock: Clock | None = None) -> None:
        self.config = config
        if clock is None:
            clock = VehicleClock() if config.clock is ClockSource.VEHICLE else MonotonicClock()
        self.clock = clock
        self.started = self.clock.now()
        self.out = out or sys.stdout
        self.tty = self.out.isatty() and not config.json_log
        if not 0 <= config.realtime_priority <= 99:
            msg = f"--rt-priority: expected 0..99, got {config.realtime_priority}"
            raise ConfigError(msg)
        for name in ("stale_after", "heartbeat_timeout", "max_wait", "stop_burst"):
            value = getattr(config, name)
            if not (math.isfinite(value) and value > 0.0):
                msg = f"DaemonConfig.{name}: expected a finite number > 0, got {value!r}"
                raise ConfigError(msg)
        key = load_signing_key(config.signing_key) if config.signing_key is not None else None
        trust = None
        if config.trust is not None:
            from vcrl.runtime.authenticity import TrustedKey  # OpenSSL only when trust is asked for

            trust = TrustedKey.load(config.trust)
        self.bundle = load_bundle(config.bundle, trust=trust)
        self.timings = TickTimings()
        self.mission = build_mission(
            self.bundle, self.timings, MissionConfig(on_stale=config.on_stale, max_wait=config.max_wait)
        )
        self.safety = SafetyMonitor(
            SafetyConfig(
                expected_mode=config.profile.expected_mode,
                stale_after=config.stale_after,
                heartbeat_timeout=config.heartbeat_timeout,
            )
        )
        self.link = MavlinkLink(
            LinkConfig(
                url=config.connect,
                profile=config.profile,
                system_id=config.system_id,
                signing_key=key,
                signing_store=signing_store(config),
                placement=placement(self.bundle, config.frame_offset, config.place_at_start),
                telemetry_hz=min(self.bundle.control_hz, 40.0),
            ),
            self.clock,
        )
        self.loop: FixedRateLoop
        if isinstance(self.clock, VehicleClock):
            self.link.on_time = self.clock.observe
            self.loop = LockstepLoop(self.bundle.control_hz, self.clock, self.link, idle=self.link.wait_input)
        else:
            self.loop = FixedRateLoop(self.bundle.control_hz, self.clock, idle=self.link.wait)
        self.recorder: Any = None
        self.control: ControlTick | None = None
        self._signal: int | None = None
        self._connected = False
        self._record: dict[str, object] | None = None
        self._error: str | None = None
        self._previous_handlers: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}
        self._last_status = -math.inf
        self._last_request = -math.inf
        self._vehicle_seen: float | None = None
        self._last_event: Event | None = None
        self._status_width = 0
        self._rate_mark = (0, self.started)
        self._record_failure_told = False
        self._audit = _AuditState(done=not config.audit)
        self.notifier = Notifier()
        self.guardian: Guardian | None = None
        self._last_diagnosis = -math.inf
        self.log = LogWriter(self.out)

    # -- lifecycle --------------------------------------------------------------------------

    def setup(self) -> None:
        """Connect, open the record, take over SIGINT/SIGTERM."""
        recorder: TickRecorder | None = None
        try:
            if self.config.record is not None:
                from vcrl.runtime.record import FlightRecorder

                # Kept only once open: a record that never opened has nothing to close.
                self.recorder = FlightRecorder(self.config.record).open()
                recorder = self.recorder
            self.link.open()
            if self.config.guardian:
                self.guardian = Guardian(GuardianConfig(
                    profile=self.config.profile.value, system_id=self.config.system_id,
                    autopilot_component=self.link.config.autopilot_component,
                    expected_mode=self.config.profile.expected_mode, signing_key=self.link.config.signing_key,
                    link_id=0 if self.link.signing is None else self.link.signing.link_id,
                    signing_store=self.link.config.signing_store,
                ))
                self.guardian.start()
        except BaseException:
            self.close()
            raise
        self._connected = True
        self.notifier.notify(f"READY=1\nSTATUS=bundle {self.config.bundle} verified, link {self.config.connect} open")
        self.control = ControlTick(self.mission, self.safety, self.link, self.link, self.timings, recorder)
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.signal(signum, self._on_signal)
        where = self.link.config.placement
        self._emit_notice(self.clock.now(), "placement", _describe_placement(where, self.config.frame_offset is not None))
        if self.guardian is not None and self.guardian.process is not None:
            self._emit_notice(self.clock.now(), "guardian_watch", f"guardian pid {self.guardian.process.pid}: should "
                              "this daemon die without a word, it sends zero velocity and HOLD at once")

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        del frame
        self._signal = signum

    def run(self) -> int:
        """Tick until the mission ends and the zero-command burst is over; return the exit code."""
        control = self.control
        if control is None:
            msg = "Daemon.run: call setup() first"
            raise RuntimeError(msg)
        try:
            with realtime(self.config.realtime_priority) as scheduling:
                self._emit_notice(self.clock.now(), "scheduling", scheduling)
                self._tick_until_done(control)
        except Exception as exc:
            self._error = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            self.close()
            self._summary(self.clock.now())
            self.log.close()
        return self.exit_code()

    def _tick_until_done(self, control: ControlTick) -> None:
        stop_at: float | None = None
        self.loop.start()
        while True:
            tick = self.loop.wait()
            self.link.poll()
            now = self.clock.now()
            self.link.service(now)
            if self.guardian is not None:
                self.guardian.update(self.link, now)
            self.notifier.watchdog(now)  # from the loop itself: a stalled loop stops the pings
            self._check_record(now)
            self._audit_step(now)
            if self._signal is not None and not self.mission.state.terminal:
                out = control.abort(now, f"{signal.Signals(self._signal).name} received: stopping", tick)
            elif self.link.identity_error is not None:
                raise ConfigError(self.link.identity_error)  # run() stops the robot and closes the record
            elif self.link.conflict is not None and not self.mission.state.terminal:
                out = control.fault(now, "vehicle_conflict", self.link.conflict, tick)
            elif self.guardian is not None and self.guardian.error is not None and not self.mission.state.terminal:
                out = control.fault(now, "guardian_lost", self.guardian.error, tick)
            else:
                out = control(now, tick)
            self._requests(now, out)
            self._diagnose_link(now, out)
            self._report(now, out)
            if out.state.terminal:
                if stop_at is None:
                    stop_at = now + self.config.stop_burst
                    self._on_finish(now)
                elif now >= stop_at - 0.5 * self.loop.period:  # the nearest tick: clock sums are not exact
                    return

    def _audit_step(self, now: float) -> None:
        """The pre-flight audit, a step per tick: ask, wait for the answers, judge, fix or refuse.

        The mission waits (`SafetyMonitor.gate`) until it is done. An autopilot
        that answers none of the parameters within `AUDIT_OPTIONAL_GRACE` is
        noticed as unaudited and the mission goes on: the audit refuses on
        evidence only.
        """
        state = self._audit
        if state.done or self.link.vehicle() is None:
            return
        names, optional = wanted(self.config.profile)
        params = self.link.params
        if state.started is None:
            state.started = now
            self.safety.gate = "pre-flight audit: reading the autopilot's failsafe parameters"
        missing = [n for n in names if n not in params]
        required_missing = [n for n in missing if n not in optional]
        waited = now - state.started
        if missing and now - state.last_request >= AUDIT_RETRY and waited < AUDIT_TIMEOUT:
            state.last_request = now
            for name in missing:
                self.link.request_param(name)
        if state.fixing:
            if all(abs(params.get(n, math.nan) - v) < 1e-3 for n, v in state.fixing.items()):
                state.fixing = {}
            elif waited < AUDIT_TIMEOUT:
                return
        if len(missing) == len(names) and waited >= AUDIT_OPTIONAL_GRACE:
            # Autopilots that answer parameter reads at all answer within a round trip.
            self._finish_audit(now, f"unaudited: the autopilot answered none of {', '.join(names)}")
            return
        complete = not required_missing and (not missing or waited >= AUDIT_OPTIONAL_GRACE)
        if not complete and waited < AUDIT_TIMEOUT:
            return
        if len(missing) == len(names):
            self._finish_audit(now, f"unaudited: the autopilot answered none of {', '.join(names)}")
            return
        result = audit(self.config.profile, {n: params[n] for n in names if n in params}, self.config.system_id,
                       self.config.audit_limit, firmware_limit=self.config.firmware_limit,
                       guardian=self.guardian is not None, heartbeat_period=self.link.config.heartbeat_period)
        if result.ok:
            self._finish_audit(now, result.describe())
        elif self.config.fix_params and not state.fixed:
            state.fixed, state.fixing, state.started = True, dict(result.fix), now
            for name, value in result.fix.items():
                self.link.set_param(name, value)
            self._emit_notice(now, "audit", "--fix-params: setting " + ", ".join(
                f"{n}={v:g} (was {params.get(n, math.nan):g})" for n, v in result.fix.items()))
        else:
            raise ConfigError(f"pre-flight audit: {result.describe()}")

    def _finish_audit(self, now: float, text: str) -> None:
        self._audit.done = True
        self.safety.gate = None
        self._emit_notice(now, "audit", text)

    def _on_finish(self, now: float) -> None:
        """--on-finish, once the mission ended and its zero command went out; the autopilot's COMMAND_ACK
        arrives during the stop burst and is logged and recorded like every notice."""
        vehicle = self.link.vehicle()
        if self.config.on_finish is OnFinish.NONE or vehicle is None or not vehicle.armed:
            return
        if self.config.on_finish is OnFinish.HOLD:
            self.link.request_hold()
            self._emit_notice(now, "on_finish", f"asking for HOLD (vehicle in {vehicle.mode})")
        else:
            self.link.request_disarm()
            self._emit_notice(now, "on_finish", f"asking to disarm (vehicle in {vehicle.mode})")

    def _diagnose_link(self, now: float, out: TickOutput) -> None:
        """While waiting on the link or the vehicle, say what the link sees (bad signatures, no answers)."""
        if out.state not in (MissionState.WAITING_FOR_LINK, MissionState.WAITING_FOR_VEHICLE):
            return
        if now - self._last_diagnosis < DIAGNOSIS_PERIOD:
            return
        text = self.link.diagnosis(now)
        if text is not None:
            self._last_diagnosis = now
            self._emit_notice(now, "link_diagnosis", text)

    def _check_record(self, now: float) -> None:
        """A record that stopped writing is said at once (the flight goes on; the record is recoverable)."""
        recorder = self.recorder
        if recorder is None or recorder.error is None or self._record_failure_told:
            return
        self._record_failure_told = True
        detail = f"{recorder.path}: the flight record stopped: {recorder.error}; control goes on"
        self._emit_notice(now, "record_failed", detail)
        self._emit({"type": "event", "stamp": now, "from": None, "to": None, "subtask": self.mission.subtask,
                    "reason": "record_failed", "detail": detail}, f"[event] record_failed: {detail}")

    def close(self) -> None:
        """Zero command (best effort), restore signal handlers, close the record and the link."""
        self.notifier.notify(f"STOPPING=1\nSTATUS={self.mission.state.value}")
        if self._connected:
            # A TCP or serial link may already be gone; the autopilot's own timeout then applies.
            with contextlib.suppress(OSError):
                self.link.stop(self.clock.now())
            self._connected = False
        if self.guardian is not None:
            self.guardian.close()  # after our own stop: the guardian leaves without a word
            self.guardian = None
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()
        if self.recorder is not None:
            closed = self.recorder.close()
            self._record = {"path": str(closed.path), "written": dict(closed.written), "dropped": closed.dropped,
                            "error": closed.error}
            self.recorder = None
        self.link.close()
        self.notifier.close()

    def exit_code(self) -> int:
        state = self.mission.state
        if state is MissionState.ABORTED:
            return 128 + (self._signal or signal.SIGTERM)
        return EXIT_OF_STATE.get(state, EXIT_FAULT)

    # -- vehicle requests (only when told) --------------------------------------------------

    def _requests(self, now: float, out: TickOutput) -> None:
        """--set-mode / --arm before the mission started; never once it has (the operator may take over)."""
        if not (self.config.set_mode or self.config.arm) or self.mission.subtask is not None:
            return
        vehicle = self.link.vehicle()
        if vehicle is None or out.state is not MissionState.WAITING_FOR_VEHICLE:
            return
        if self._vehicle_seen is None:
            self._vehicle_seen = now
        if now - self._vehicle_seen < REQUEST_DELAY or now - self._last_request < REQUEST_PERIOD:
            return
        self._last_request = now
        if self.config.set_mode and vehicle.mode != self.config.profile.expected_mode:
            self.link.request_mode()
            self._emit_notice(now, "request", f"mode {self.config.profile.expected_mode} (vehicle in {vehicle.mode})")
        if self.config.arm and not vehicle.armed:
            self.link.request_arm()
            self._emit_notice(now, "request", "arm")

    # -- output -----------------------------------------------------------------------------

    def _report(self, now: float, out: TickOutput) -> None:
        while self.link.notices:
            notice = self.link.notices.popleft()
            self._emit_notice(notice.stamp, notice.kind, notice.text)
        for event in out.events:
            self._last_event = event
            self._emit({"type": "event", **event.as_dict()}, _event_line(event))
        period = STATUS_PERIOD_TTY if self.tty else STATUS_PERIOD_JSON
        if now - self._last_status >= period:
            self._last_status = now
            self._status(now, out)

    def _status(self, now: float, out: TickOutput) -> None:
        if self.tty:
            distance = "-" if out.distance is None else f"{out.distance:6.2f} m"
            heading = "-" if out.heading_error is None else f"{out.heading_error:+5.2f} rad"
            line = (
                f"{out.state.value:<19} {out.subtask or '-':<8} {distance} {heading} "
                f"| {self._rate(now):5.1f} Hz late {self.loop.late} missed {self.loop.missed}"
            )
            self._status_width = max(self._status_width, len(line))
            self.log.write("\r" + line.ljust(self._status_width))
            return
        self._write_json(
            {
                "type": "status",
                "stamp": now,
                "state": out.state.value,
                "subtask": out.subtask,
                "distance": out.distance,
                "heading_error": out.heading_error,
                "rate_hz": self._rate(now),
                "ticks": self.loop.ticks,
                "late": self.loop.late,
                "missed": self.loop.missed,
            }
        )

    def _rate(self, now: float) -> float:
        """Tick rate since the previous status."""
        ticks, then = self._rate_mark
        self._rate_mark = (self.loop.ticks, now)
        return (self.loop.ticks - ticks) / (now - then) if now > then else 0.0

    def _emit_notice(self, stamp: float, kind: str, text: str) -> None:
        if self.recorder is not None:
            # In the record's event shape: no state change, the kind as the reason.
            self.recorder.event(stamp, {"from": None, "to": None, "subtask": self.mission.subtask, "reason": kind, "detail": text})
        self._emit({"type": "notice", "stamp": stamp, "kind": kind, "text": text}, f"[{kind}] {text}")

    def _emit(self, record: dict[str, object], line: str) -> None:
        if self.tty:
            self.log.write("\r" + line.ljust(self._status_width) + "\n")
        else:
            self._write_json(record)

    def _write_json(self, record: dict[str, object]) -> None:
        self.log.write(json.dumps(json_safe(record), default=str, allow_nan=False) + "\n")

    def summary(self, now: float) -> dict[str, object]:
        control = self.control
        first = None if control is None or control.first_command is None else control.first_command - self.started
        last = self._last_event
        return {
            "type": "summary",
            "state": self.mission.state.value,
            "exit_code": self.exit_code(),
            "reason": self.mission.result_reason,
            "detail": "" if last is None else last.detail,
            "subtask": self.mission.subtask,
            "outcomes": [outcome._asdict() for outcome in self.mission.outcomes],
            "duration_s": now - self.started,
            "first_motion_command_s": first,
            "loop": self.loop.stats(),
            "timings": self.timings.as_dict(),
            "link": self.link.stats(),
            "record": self._record,
            "error": self._error,
            "log_dropped": self.log.dropped,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }

    def _summary(self, now: float) -> None:
        summary = self.summary(now)
        if self.tty:
            loop = self.loop.stats()
            wake = loop["wake_error_us"]
            assert isinstance(wake, dict)
            self.log.write(
                f"\r{'':<{self._status_width}}\r{summary['state']} ({summary['reason']}): {summary['detail']}\n"
                f"ticks {loop['ticks']} late {loop['late']} missed {loop['missed']} overruns {loop['overruns']}, "
                f"wake error p99 {wake['p99']:.0f} us\n"
            )
        else:
            self._write_json(summary)


def _event_line(event: Event) -> str:
    subtask = f" [{event.subtask}]" if event.subtask else ""
    return f"{event.source_state.value} -> {event.target_state.value}{subtask}: {event.reason}: {event.detail}"


def _describe_placement(where: FrameTransform | SiteAnchor | StartPose, offset_given: bool) -> str:
    if isinstance(where, StartPose):
        return f"site frame laid at the first pose of the vehicle: the mission's initial pose {tuple(where)}"
    if isinstance(where, SiteAnchor):
        return (
            f"site anchored at {where.latitude:.7f}, {where.longitude:.7f}, rotation {where.rotation:.4f} rad "
            "(waiting for GPS_GLOBAL_ORIGIN)"
        )
    if where == IDENTITY:
        why = "--frame-offset=0,0,0" if offset_given else "no --frame-offset, no anchor in the bundle"
        return f"site frame = the autopilot's local frame ({why})"
    return f"site origin at E {where.x:g} m, N {where.y:g} m of the local origin, rotated {where.yaw:g} rad"

