"""The SIL vehicle: a pybullet Husky behind an autopilot that speaks MAVLink over UDP.

`Vehicle` runs one physics step at a time: link I/O through the impairment delay
lines, the autopilot (ArduPilot Rover or PX4 on the wire, see `sil.autopilot`), the
state estimator, the skid-steer drive controller, the physics, the truth log and
the fault board. `Vehicle.run()` paces the steps to the wall clock.

Time: the vehicle's clock is simulated time, `steps / physics_hz`; the autopilot's
time_boot_ms, stream intervals, timeouts, link delays and fault times all run on it.
`run()` keeps it in step with the wall clock (x `speedup`, `inf` for as fast as it
goes): when a step's work ends early the loop sleeps; when it falls behind it runs the
next steps without sleeping, and past `MAX_LAG` it gives up catching up (a "slip", counted).

Real time (no `lockstep_hz`): a peer that runs on the wall clock, like the onboard
daemon at 80 Hz, sees its own rates divided by the speedup on the vehicle's clock, so
closed-loop runs with the daemon use speedup 1, and a starved process is a real delay.

Lockstep (`lockstep_hz`, the daemon's control rate, with `vcrl run --clock vehicle`):
the vehicle's time reaches the daemon over the same UDP socket as a MAVLink TIMESYNC
request (tc1 = 0, ts1 = vehicle time in ns) at every control period, and the vehicle
steps no further until the daemon's answer: the tick's command, stamped with the beacon's
time (`runtime.telemetry.lockstep_boot_ms`), or a TIMESYNC echoing ts1, which the daemon
sends once a tick that commanded nothing is done. The datagrams that come after the answer
(the rest of that tick's output) are held and handled with the next period's, so the same
datagrams land in the same period run after run, however the two processes are scheduled.
A beacon's step without an autopilot loop pass (the wheels keep the last pass's targets, so
the tick cannot change its physics) runs its physics while the daemon computes the tick,
after reading what the step reads of the world; the step's input is handled once the answer
is in, as ever. Locked, a period's telemetry goes out just before the next beacon (each frame
its own datagram, stamped by the daemon as on the way: its clock waits for that beacon). It
does not step before the peer is heard at all. A beacon unanswered for `LOCKSTEP_RETRY` wall
seconds is sent again (the daemon answers a repeat at once); after `lockstep_timeout` s the
vehicle treats the daemon as gone and runs on without waiting (counted, and it locks again
at the next answer). The clock messages are exempt from the link impairments,
which model the radio: a cut or a lossy link does not stop time. The daemon stops
the world, not the other way round: whatever the load, the same inputs give the same run.

The control socket (JSON over UDP on 127.0.0.1, one request per datagram, one
reply to its sender): `{"op": "status"}`, `{"op": "fault", "kind": ..., "at": ...,
"duration": ..., "value": ...}` (see `sil.faults`), `{"op": "stop"}`.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import random
import select
import socket
import time
from array import array
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from vcrl.core.jsonio import json_safe
from vcrl.core.mission import MissionFile, Pose
from vcrl.runtime import wire
from vcrl.runtime.telemetry import lockstep_boot_ms
from vcrl.sil.autopilot import PERSONALITIES, Autopilot, MotionCommand, geodesy_for
from vcrl.sil.drive import DriveLimits, SkidSteerDrive
from vcrl.sil.errors import SilError
from vcrl.sil.estimator import Estimate, Estimator, NoiseSpec
from vcrl.sil.faults import ANCHORS, ZERO_SPEED, FaultBoard, FaultRecord, FaultSpec, make_fault
from vcrl.sil.netem import DelayLine, Impairment
from vcrl.sil.truth import TruthLog
from vcrl.sil.world import PHYSICS_HZ, TrueState, World

MAX_LAG = 0.25
"""How far (s of wall clock) the loop may fall behind before it stops catching up."""
MAX_DATAGRAM = 65535
LOCKSTEP_RETRY = 0.1
"""Wall seconds before an unanswered time beacon is sent again."""
LOCKSTEP_TIMEOUT = 5.0
"""Wall seconds without an answer after which the daemon counts as gone (it may be starved that long)."""
PEER_TIMEOUT = 120.0
"""Wall seconds a lockstep vehicle waits for its peer's first datagram before it runs without."""
TIMESYNC_ID = 111
TARGET_ID = 84
"""SET_POSITION_TARGET_LOCAL_NED: the daemon's command, whose time_boot_ms answers a lockstep beacon."""


@dataclass(frozen=True)
class Endpoint:
    """A UDP endpoint: the vehicle listens on it (replying to whoever sent last) or sends to it."""

    host: str
    port: int
    listen: bool

    def __str__(self) -> str:
        return f"udp:{self.host}:{self.port}"


def parse_endpoint(text: str, listen: bool, option: str) -> Endpoint:
    """`udp:HOST:PORT` (port 0 to listen on any free port)."""
    scheme, _, rest = text.partition(":")
    host, _, port_text = rest.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if scheme != "udp" or not host or not 0 <= port <= 65535 or (port == 0 and not listen):
        msg = f"{option}: expected udp:HOST:PORT, got {text!r}"
        raise SilError(msg)
    return Endpoint(host, port, listen)


@dataclass(frozen=True)
class VehicleConfig:
    mission: MissionFile
    endpoint: Endpoint
    personality: str = "ardupilot"
    spawn: Pose | None = None
    """Start pose in the site frame; None for the mission's task.initial."""
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    to_runtime: Impairment = field(default_factory=Impairment)
    to_vehicle: Impairment = field(default_factory=Impairment)
    faults: tuple[FaultSpec, ...] = ()
    truth_log: Path | None = None
    truth_hz: float = 50.0
    control_port: int | None = None
    """Port of the JSON control socket on 127.0.0.1 (0: any free one; None: no socket)."""
    duration: float | None = None
    """Stop after this much vehicle time (s); None runs until stopped."""
    speedup: float = 1.0
    physics_hz: float = PHYSICS_HZ
    ekf_delay: float = 1.0
    """Vehicle time until the EKF has an origin (s): no position, GUIDED or arming before."""
    ekf_origin: str = "site"
    """`site`: the EKF origin is the site origin (as if set from the mission's anchor);
    `spawn`: it is where the vehicle booted, as on a real autopilot."""
    params: Mapping[str, float] = field(default_factory=dict)
    seed: int = 0
    system_id: int = 1
    component_id: int = 1
    lockstep_hz: float | None = None
    """Lockstep with a daemon ticking at this rate (its bundle's control rate); None: real time."""
    lockstep_timeout: float = LOCKSTEP_TIMEOUT


class _Seen(NamedTuple):
    """What a step read of the world before its physics (`Vehicle._look`)."""

    truth: TrueState | None
    x: float
    y: float
    contacts: tuple[str, ...]


class LockstepStats:
    """How the lockstep handshake went."""

    def __init__(self) -> None:
        self.beacons = 0
        self.answered = 0
        self.retries = 0
        self.timeouts = 0
        """Beacons given up on (the daemon counted as gone)."""
        self.wait = 0.0
        """Wall seconds spent waiting for answers."""
        self.released = False

    def as_dict(self) -> dict[str, Any]:
        return {"beacons": self.beacons, "answered": self.answered, "retries": self.retries,
                "timeouts": self.timeouts, "wait_s": self.wait, "released": self.released}


class LoopTiming:
    """Per-step work time against the step budget (the real-time margin)."""

    def __init__(self, budget: float) -> None:
        self.budget = budget
        self.work = array("d")
        self.total = 0.0
        self.overruns = 0
        self.max_lag = 0.0
        self.slips = 0

    def add(self, work: float) -> None:
        self.work.append(work)
        self.total += work
        if work > self.budget:
            self.overruns += 1

    def summary(self, full: bool = True) -> dict[str, Any]:
        n = len(self.work)
        out: dict[str, Any] = {
            "steps": n,
            "budget_ms": self.budget * 1e3,
            "work_mean_ms": self.total / n * 1e3 if n else None,
            "margin": 1.0 - self.total / n / self.budget if n else None,
            "overruns": self.overruns,
            "max_lag_ms": self.max_lag * 1e3,
            "slips": self.slips,
        }
        if full and n:
            ordered = sorted(self.work)
            out["work_p50_ms"] = ordered[n // 2] * 1e3
            out["work_p99_ms"] = ordered[min(n - 1, int(n * 0.99))] * 1e3
            out["work_max_ms"] = ordered[-1] * 1e3
        return out


class Vehicle:
    def __init__(self, config: VehicleConfig) -> None:
        self.config = config
        mission = config.mission
        self.spawn = config.spawn if config.spawn is not None else mission.task.initial
        if config.personality not in PERSONALITIES:
            msg = f"--personality: expected one of {', '.join(PERSONALITIES)}, got {config.personality!r}"
            raise SilError(msg)
        if not (config.speedup > 0.0):
            msg = f"--speedup: expected a number > 0 or max, got {config.speedup!r}"
            raise SilError(msg)
        if config.lockstep_hz is not None:
            ratio = config.physics_hz / config.lockstep_hz if config.lockstep_hz > 0.0 else math.nan
            if not (math.isfinite(ratio) and ratio >= 1.0 and abs(ratio - round(ratio)) < 1e-9):
                msg = (f"--lockstep-hz: expected a rate that divides the physics rate {config.physics_hz:g} Hz, "
                       f"got {config.lockstep_hz!r}")
                raise SilError(msg)
        anchor = mission.site.anchor
        geodesy = geodesy_for(
            None if anchor is None else (anchor.latitude, anchor.longitude, anchor.altitude, anchor.rotation),
            (self.spawn.x, self.spawn.y) if config.ekf_origin == "spawn" else None,
        )
        self.autopilot: Autopilot = PERSONALITIES[config.personality](
            system_id=config.system_id,
            component_id=config.component_id,
            geodesy=geodesy,
            noise=config.noise,
            ekf_delay=config.ekf_delay,
            params=config.params,
            seed=config.seed + 3,
        )
        for spec in config.faults:
            if spec.kind == "mode" and spec.value not in self.autopilot.modes:
                msg = f"--fault: mode: expected one of {', '.join(self.autopilot.modes)}, got {spec.value!r}"
                raise SilError(msg)
        self.world = World(mission, self.spawn, physics_hz=config.physics_hz)
        accel, decel, rate_max, rate_accel = self.autopilot.drive_limits()
        self.drive = SkidSteerDrive(
            self.world.wheel_radius, self.world.track_width, DriveLimits(accel, decel, rate_max, rate_accel)
        )
        self.estimator = Estimator(config.noise, seed=config.seed)
        self.to_runtime = DelayLine(config.to_runtime, random.Random(config.seed + 1))
        self.to_vehicle = DelayLine(config.to_vehicle, random.Random(config.seed + 2))
        self.faults = FaultBoard()
        for spec in config.faults:
            self.faults.schedule(spec, 0.0)
        pace = config.speedup if math.isfinite(config.speedup) else 1.0
        self.timing = LoopTiming(1.0 / config.physics_hz / pace)
        self.lockstep = LockstepStats()
        self._steps_per_tick = (
            None if config.lockstep_hz is None else round(config.physics_hz / config.lockstep_hz)
        )
        self._locked = config.lockstep_hz is not None
        """Waiting for answers (False once the daemon counts as gone, until it answers again)."""
        self._inbox: list[tuple[bytes, tuple[str, int]]] = []
        self._held: list[tuple[bytes, tuple[str, int]]] = []
        self._ahead = False
        """This step's physics already ran (while the daemon computed its tick): the world is a step on."""
        self._seen_ahead: _Seen | None = None
        """What that step read of the world before its physics ran ahead."""
        self._outbox: list[bytes] = []
        """Locked, a period's telemetry goes out just before the next beacon, each frame its own datagram:
        the daemon's clock stands still until that beacon, so it stamps them as it would have on the
        way, and it wakes once a period instead of once a datagram."""
        """Datagrams that came after a beacon's answer: the next period's input."""
        self._pause: tuple[float | None, str | None] | None = None
        self.paused = False
        """Held still by a control `pause` until `resume`."""
        self._should_stop: Callable[[], bool] = lambda: False
        self._closed = False
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        endpoint = config.endpoint
        self._peer: tuple[str, int] | None = None
        try:
            if endpoint.listen:
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._sock.bind((endpoint.host, 0))
                self._peer = (endpoint.host, endpoint.port)
            self._control: socket.socket | None = None
            if config.control_port is not None:
                self._control = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._control.setblocking(False)
                self._control.bind(("127.0.0.1", config.control_port))
        except OSError as exc:
            self.close()
            msg = f"{endpoint}: cannot bind: {exc.strerror or exc}"
            raise SilError(msg) from exc
        self.stop_requested = False
        self._loop_period = None if self.autopilot.loop_hz is None else 1.0 / self.autopilot.loop_hz
        self._next_loop = 0.0
        self._last_loop: float | None = None
        self._next_truth = 0.0
        self._contacts: tuple[str, ...] = ()
        self._out_of_bounds = False
        self.estimate: Estimate | None = None
        self.commands = 0
        self.truth_log = TruthLog(config.truth_log) if config.truth_log is not None else None
        self._log("header", **self._header())

    # -- reporting -----------------------------------------------------------------------
    def _header(self) -> dict[str, Any]:
        c = self.config
        return {
            "mission": str(c.mission.path),
            "personality": c.personality,
            "spawn": list(self.spawn),
            "noise": asdict(c.noise),
            "to_runtime": asdict(c.to_runtime),
            "to_vehicle": asdict(c.to_vehicle),
            "physics_hz": c.physics_hz,
            "speedup": c.speedup,
            "lockstep_hz": c.lockstep_hz,
            "ekf_delay": c.ekf_delay,
            "ekf_origin": c.ekf_origin,
            "params": self.autopilot.params,
            "wheel_radius": self.world.wheel_radius,
            "track_width": self.world.track_width,
            "footprint_radius": c.mission.robot.footprint_radius,
            "wall": time.time(),
        }

    def _log(self, record_type: str, /, **fields: Any) -> None:
        if self.truth_log is not None:
            self.truth_log.write(record_type, **fields)

    def _event(self, **fields: Any) -> None:
        self._log("event", wall=time.time(), **fields)

    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()
        return str(host), int(port)

    def ready_info(self) -> dict[str, Any]:
        """The ready line's content: where to talk to the vehicle."""
        host, port = self.address()
        endpoint = self.config.endpoint
        control = None
        if self._control is not None:
            control = f"udp:127.0.0.1:{self._control.getsockname()[1]}"
        return {
            "ready": True,
            "mavlink": f"udp:{host}:{port}" if endpoint.listen else str(endpoint),
            "mavlink_mode": "listen" if endpoint.listen else "connect",
            "mavlink_port": port,
            "control": control,
            "personality": self.config.personality,
            "system_id": self.config.system_id,
            "component_id": self.config.component_id,
            "spawn": list(self.spawn),
            "physics_hz": self.config.physics_hz,
            "speedup": self.config.speedup,
            "lockstep_hz": self.config.lockstep_hz,
            "truth_log": str(self.config.truth_log) if self.config.truth_log else None,
        }

    def now(self) -> float:
        """Vehicle time of the step being run (the world may be its physics step ahead, `_ahead`)."""
        return (self.world.steps - self._ahead) * self.world.dt

    def stream_rates(self) -> dict[str, float]:
        """Mean rate each message was sent at so far (Hz of vehicle time)."""
        t = self.world.time
        if t <= 0.0:
            return {}
        return {name: count / t for name, count in sorted(self.autopilot.sent_counts.items())}

    def status(self) -> dict[str, Any]:
        truth = self.world.state()
        return {
            "t": self.now(),
            "wall": time.time(),
            "truth": truth._asdict(),
            "estimate": None if self.estimate is None else self.estimate._asdict(),
            "mode": self.autopilot.mode,
            "armed": self.autopilot.armed,
            "paused": self.paused,
            "drive_target": [self.drive.speed, self.drive.yaw_rate],
            "contacts": list(self._contacts),
            "out_of_bounds": self._out_of_bounds,
            "faults": [r.as_dict() for r in self.faults.records],
            "commands": self.commands,
            "timing": self.timing.summary(full=False),
            "streams": self.stream_rates(),
            "link": self._link_stats(),
            "lockstep": self.lockstep.as_dict(),
        }

    def _link_stats(self) -> dict[str, Any]:
        return {
            "to_runtime": {"sent": self.to_runtime.sent, "lost": self.to_runtime.lost},
            "to_vehicle": {"sent": self.to_vehicle.sent, "lost": self.to_vehicle.lost},
            "peer": None if self._peer is None else f"udp:{self._peer[0]}:{self._peer[1]}",
        }

    def summary(self) -> dict[str, Any]:
        return {
            "t": self.world.time,
            "timing": self.timing.summary(),
            "streams": self.stream_rates(),
            "link": self._link_stats(),
            "faults": [r.as_dict() for r in self.faults.records],
            "commands": self.commands,
            "lockstep": self.lockstep.as_dict() if self.config.lockstep_hz is not None else None,
            "cpu_s": time.process_time(),
        }

    # -- one step ------------------------------------------------------------------------
    def _step_ahead(self, logging: bool) -> None:
        """While the daemon computes its tick: this step's physics, which the tick cannot change
        without a loop pass (the wheels keep the last pass's targets), after reading what the step
        reads of the world before it."""
        self._seen_ahead = self._look(logging)
        self.world.step()
        self._ahead = True

    def step(self) -> None:
        """One physics step with everything around it, at vehicle time `world.time`."""
        t = self.world.time
        if self._pause is not None:
            self._hold(t)
        beacon = self._steps_per_tick is not None and self.world.steps % self._steps_per_tick == 0
        looping = self._loop_period is None or t >= self._next_loop - 1e-9
        logging = t >= self._next_truth - 1e-9
        answered = beacon and self._lockstep(t, None if looping else functools.partial(self._step_ahead, logging))
        seen, self._seen_ahead = self._seen_ahead, None
        wall = time.time()
        if self._control is not None and (beacon or not self._locked):
            # Before the fault board: a fault asked for now starts in this very step. Locked, the
            # socket is read while the beacon waits, so once per control period is enough.
            for request, address in self._receive(self._control):
                self._control_request(request, address, t)
        faults = self.faults
        if faults.records:
            for record in faults.starting(t, wall):
                self._start_fault(record, t)
            cut = faults.link_cut(t)
            extra_loss = faults.extra_loss(t)
        else:
            cut, extra_loss = False, 0.0
        inbox, self._inbox = self._inbox, []
        if not self._locked and self._held:
            inbox[:0], self._held = self._held, []
        if not answered and (beacon or not self._locked):
            # Answered, this period's input is what came up to the answer (what follows is the next
            # period's); locked, the daemon sends only in reply to the vehicle: between beacons the
            # socket holds nothing of this period.
            inbox += self._receive_link()
        for datagram, address in inbox:
            if cut:
                self.to_vehicle.sent += 1
                self.to_vehicle.lost += 1
                continue
            if self.config.endpoint.listen:
                self._peer = address
            self.to_vehicle.push(datagram, t, extra_loss)
        for datagram in self.to_vehicle.due(t):
            for command in self.autopilot.receive(datagram, t):
                self._note_command(command)
        # The full true state and the estimate only where they are read: the autopilot's loop
        # passes (which is all the autopilot sees) and the truth log's samples.
        truth = seen.truth if seen is not None else self.world.state() if looping or logging else None
        if looping:
            assert truth is not None
            self.estimate = self.estimator.update(t, truth)
            self._loop(t)
        autopilot = self.autopilot
        if autopilot.events:
            for event in autopilot.events:
                self._event(**event)
            autopilot.events.clear()
        for datagram in autopilot.drain():
            if cut:
                self.to_runtime.sent += 1
                self.to_runtime.lost += 1
            else:
                self.to_runtime.push(datagram, t, extra_loss)
        if self._outbox and not self._locked:
            self._flush()
        for datagram in self.to_runtime.due(t):
            if self._peer is None:
                self.to_runtime.lost += 1  # nobody to send to yet (listening, no peer heard)
            elif self._locked:
                self._outbox.append(datagram)
            else:
                self._send(datagram)
        if seen is None:
            seen = self._look(logging, truth)
        self._watch_world(t, seen)
        if logging:
            assert seen.truth is not None
            self._next_truth += 1.0 / self.config.truth_hz
            self._log_state(t, wall, seen.truth)
        if self._ahead:
            self._ahead = False
        else:
            self.world.step()

    def _loop(self, t: float) -> None:
        """The autopilot's main loop: supervision, streams, then the drive controller."""
        assert self.estimate is not None
        est = self.estimate
        dt = self.world.dt if self._last_loop is None else t - self._last_loop
        self._last_loop = t
        if self._loop_period is not None:
            self._next_loop += self._loop_period
        target = self.autopilot.tick(t, est, self.faults.telemetry(t))
        if target.armed:
            wheels = self.drive.update(target.speed, target.yaw_rate, est.v, est.omega, dt)
        else:
            wheels = self.drive.hold()
        self.world.set_wheel_speeds(wheels.left, wheels.right)

    # -- lockstep ------------------------------------------------------------------------
    def _lockstep(self, t: float, meanwhile: Callable[[], None] | None = None) -> bool:
        """Send the time beacon of this control period and wait for the daemon's answer (bounded),
        running `meanwhile` first when it is to be waited for; True when it came while locked (the
        period's input is then complete in the inbox)."""
        if self._peer is None or self.lockstep.released:
            return False
        ns = self.world.steps * 1_000_000_000 // round(self.config.physics_hz)
        beacon = self.autopilot.timesync_request(ns)
        self.lockstep.beacons += 1
        self._flush()
        self._send_clock(beacon)
        self._inbox.extend(self._held)  # the rest of the last answered tick: sent before this beacon's answer
        self._held = []
        if not self._locked:
            before = self.lockstep.answered
            self._inbox.extend(self._receive_link(ns))
            return self._locked and self.lockstep.answered > before  # locked again by this very answer
        if meanwhile is not None:
            meanwhile()
        answered = False
        began = time.monotonic()
        resend = began + LOCKSTEP_RETRY
        give_up = began + self.config.lockstep_timeout
        watched = [self._sock] if self._control is None else [self._sock, self._control]
        while self._locked and not (self.stop_requested or self._should_stop()):
            now = time.monotonic()
            if now >= give_up:
                self.lockstep.timeouts += 1
                self._locked = False
                self._event(event="lockstep_lost", t=t, waited=now - began)
                break
            if now >= resend:
                self.lockstep.retries += 1
                self._send_clock(beacon)
                resend = now + LOCKSTEP_RETRY
            try:
                ready, _, _ = select.select(watched, [], [], max(0.0, min(resend, give_up) - now))
            except InterruptedError:
                continue
            if self._control is not None and self._control in ready:
                for request, address in self._receive(self._control):
                    self._control_request(request, address, t)
            if self._sock in ready:
                before = self.lockstep.answered
                self._inbox.extend(self._receive_link(ns))
                if self.lockstep.answered > before:
                    answered = self._locked
                    break
        self.lockstep.wait += time.monotonic() - began
        return answered

    def _hold(self, t: float) -> None:
        """Stand still at the pause's moment, answering the control socket, until resumed."""
        assert self._pause is not None
        at = self.faults.when(*self._pause, t)
        if at is None or t < at - 1e-9 or self._control is None:
            return
        self.paused = True
        give_up = time.monotonic() + PEER_TIMEOUT
        while self._pause is not None and not (self.stop_requested or self._should_stop()) and time.monotonic() < give_up:
            try:
                ready, _, _ = select.select([self._control], [], [], 0.1)
            except InterruptedError:
                continue
            if ready:
                for request, address in self._receive(self._control):
                    self._control_request(request, address, t)
        self._pause = None
        self.paused = False

    def _send(self, datagram: bytes) -> None:
        assert self._peer is not None
        try:
            self._sock.sendto(datagram, self._peer)
        except OSError:
            self.to_runtime.lost += 1

    def _flush(self) -> None:
        """Send the telemetry held back while locked, in order."""
        for datagram in self._outbox:
            self._send(datagram)
        self._outbox.clear()

    def _send_clock(self, datagram: bytes) -> None:
        assert self._peer is not None
        with contextlib.suppress(OSError):
            self._sock.sendto(datagram, self._peer)

    def _receive_link(self, beacon_ns: int | None = None) -> list[tuple[bytes, tuple[str, int]]]:
        """The MAVLink socket's datagrams, less the daemon's TIMESYNC answers (clock traffic).

        Waiting on the beacon `beacon_ns`, its answer counts: a TIMESYNC echoing it, or a command
        stamped with its time (kept: it is also the tick's command). Locked, what came after the
        answer is held for the next period. Any answer or command locks a vehicle that had given
        up again (the daemon is there).
        """
        out = []
        received = self._receive(self._sock)
        for index, (datagram, address) in enumerate(received):
            mark = self._clock_mark(datagram)
            if mark is None or not mark[0]:  # not a TIMESYNC answer: input for the autopilot
                if self.config.endpoint.listen and self._peer is None:
                    self._peer = address
                out.append((datagram, address))
            if mark is None:
                continue
            if not self._locked and not self.lockstep.released:
                self._locked = True
                self._event(event="lockstep_regained", t=self.now())
            is_answer, value = mark
            if beacon_ns is not None and value == (beacon_ns if is_answer else lockstep_boot_ms(beacon_ns)):
                self.lockstep.answered += 1
                if self._locked:
                    self._held.extend(received[index + 1:])
                    break
        return out

    def _clock_mark(self, datagram: bytes) -> tuple[bool, int] | None:
        """(True, ts1) for a TIMESYNC answer (tc1 != 0), (False, time_boot_ms) for a command, None for
        any other datagram or outside lockstep (a cheap header check first)."""
        if self.config.lockstep_hz is None or len(datagram) < 10 or datagram[0] != 0xFD:
            return None
        msg_id = datagram[7] | datagram[8] << 8 | datagram[9] << 16
        if msg_id != TIMESYNC_ID and msg_id != TARGET_ID:
            return None
        # The daemon speaks MAVLink 2 (runtime.wire, which parses each datagram on its own, so hostile
        # bytes leave nothing behind for the next).
        for frame in wire.parse(datagram).frames:
            if frame.msg_id == TARGET_ID:
                return False, int.from_bytes(frame.payload[:4], "little")  # time_boot_ms, the first field
            msg = wire.decode(frame)
            if isinstance(msg, wire.Timesync) and msg.tc1 != 0:
                return True, int(msg.ts1)
        return None

    def await_peer(self, should_stop: Callable[[], bool] = lambda: False) -> bool:
        """Lockstep in listen mode: hold time at 0 until the daemon's first datagram (answering the
        control socket meanwhile), at most PEER_TIMEOUT wall seconds; True when it came."""
        give_up = time.monotonic() + PEER_TIMEOUT
        watched = [self._sock] if self._control is None else [self._sock, self._control]
        while self._peer is None and not (self.stop_requested or self.lockstep.released or should_stop()):
            remaining = give_up - time.monotonic()
            if remaining <= 0.0:
                return False
            try:
                ready, _, _ = select.select(watched, [], [], min(remaining, 0.1))
            except InterruptedError:
                continue
            if self._control is not None and self._control in ready:
                for request, address in self._receive(self._control):
                    self._control_request(request, address, self.world.time)
            if self._sock in ready:
                self._inbox.extend(self._receive_link())
        return self._peer is not None

    def _receive(self, sock: socket.socket) -> list[tuple[bytes, tuple[str, int]]]:
        out: list[tuple[bytes, tuple[str, int]]] = []
        while True:
            try:
                datagram, address = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:
                continue  # an ICMP error from an earlier send; the socket stays usable
            except OSError:
                return out
            out.append((datagram, address))

    def _note_command(self, command: MotionCommand) -> None:
        self.commands += 1
        if command.accepted and not (abs(command.speed) < ZERO_SPEED and abs(command.yaw_rate) < ZERO_SPEED):
            self.faults.anchor_motion(command.t)
        self._log("command", **command._asdict())
        for record in self.faults.note_command(command.t, command.speed, command.yaw_rate):
            self._event(
                event="first_zero_command",
                fault=record.id,
                kind=record.spec.kind,
                t=command.t,
                latency=record.stop_latency,
            )

    def _start_fault(self, record: FaultRecord, t: float) -> None:
        spec = record.spec
        self._event(event="fault", fault=record.id, kind=spec.kind, t=t, end=record.end, value=spec.value)
        if spec.kind == "cut":
            self.to_runtime.drop_all()
            self.to_vehicle.drop_all()
        elif spec.kind == "mode" and spec.value is not None:
            self.autopilot.force_mode(spec.value, t)

    def _look(self, logging: bool, truth: TrueState | None = None) -> _Seen:
        """What a step reads of the world before its physics: the robot's place and contacts, and its full
        state where it is logged or a contact changed (`truth`: this step's state if already read)."""
        if truth is None and logging:
            truth = self.world.state()
        x, y = (truth.x, truth.y) if truth is not None else self.world.position()
        contacts = self.world.contacts(x, y)
        if contacts != self._contacts and truth is None:
            truth = self.world.state()
        return _Seen(truth, x, y, contacts)

    def _watch_world(self, t: float, seen: _Seen) -> None:
        """Collisions and leaving the site, every step, from what the step saw before its physics."""
        x, y, contacts = seen.x, seen.y, seen.contacts
        if contacts != self._contacts:
            truth = seen.truth
            assert truth is not None
            # Sorted: the truth log's events come in one order run after run (sets of str do not).
            for name in sorted(set(contacts) - set(self._contacts)):
                self._event(event="collision", t=t, obstacle=name, x=truth.x, y=truth.y, psi=truth.psi, v=truth.v)
            for name in sorted(set(self._contacts) - set(contacts)):
                self._event(event="contact_end", t=t, obstacle=name)
            self._contacts = contacts
        b, r = self.config.mission.site.bounds, self.config.mission.robot.footprint_radius
        outside = not (b.xmin + r <= x <= b.xmax - r and b.ymin + r <= y <= b.ymax - r)
        if outside != self._out_of_bounds:
            self._event(event="out_of_bounds" if outside else "back_in_bounds", t=t, x=x, y=y)
            self._out_of_bounds = outside

    def _log_state(self, t: float, wall: float, truth: TrueState) -> None:
        if self.truth_log is None:
            return
        est = self.estimate
        self._log(
            "state",
            t=t,
            wall=wall,
            x=truth.x,
            y=truth.y,
            psi=truth.psi,
            v=truth.v,
            v_lateral=truth.v_lateral,
            omega=truth.omega,
            est=None if est is None else [est.x, est.y, est.psi, est.v, est.omega],
            mode=self.autopilot.mode,
            armed=self.autopilot.armed,
            drive_target=[self.drive.speed, self.drive.yaw_rate],
            contacts=list(self._contacts),
            out_of_bounds=self._out_of_bounds,
        )

    # -- control socket ------------------------------------------------------------------
    def _control_request(self, request: bytes, address: tuple[str, int], t: float) -> None:
        try:
            reply = self._control_reply(json.loads(request), t)
        except (ValueError, SilError, TypeError, AttributeError) as exc:
            reply = {"ok": False, "error": " ".join(str(exc).split())}
        assert self._control is not None
        with contextlib.suppress(OSError):  # the asker is gone; nothing to tell
            self._control.sendto(json.dumps(json_safe(reply)).encode(), address)

    def _control_reply(self, request: dict[str, Any], t: float) -> dict[str, Any]:
        op = request.get("op")
        if op == "status":
            return {"ok": True, **self.status()}
        if op == "stop":
            self.stop_requested = True
            return {"ok": True, "t": t}
        if op == "pause":
            # Hold time still at that moment until "resume" (the harness kills the daemon in between).
            after = None if request.get("after") is None else str(request["after"])
            if after is not None and after not in ANCHORS:
                msg = f"control: after: expected one of {', '.join(ANCHORS)} or none, got {after!r}"
                raise SilError(msg)
            self._pause = (None if request.get("at") is None else float(request["at"]), after)
            return {"ok": True, "t": t}
        if op == "resume":
            self._pause = None
            self.paused = False
            return {"ok": True, "t": t}
        if op == "release":
            # The harness saw the daemon exit: nobody will answer, run on without waiting.
            self.lockstep.released = True
            self._locked = False
            return {"ok": True, "t": t}
        if op == "fault":
            spec = make_fault(
                str(request.get("kind")),
                None if request.get("at") is None else float(request["at"]),
                None if request.get("duration") is None else float(request["duration"]),
                None if request.get("value") is None else str(request["value"]),
                "control",
                None if request.get("after") is None else str(request["after"]),
            )
            if spec.kind == "mode" and spec.value not in self.autopilot.modes:
                msg = f"control: value: expected one of {', '.join(self.autopilot.modes)}, got {spec.value!r}"
                raise SilError(msg)
            record = self.faults.schedule(spec, t)
            return {"ok": True, "fault": record.as_dict()}
        msg = f"control: op: expected status, fault, pause, resume, release or stop, got {op!r}"
        raise SilError(msg)

    # -- pacing --------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
        """Step in real time (x speedup) until the duration, a stop request or `should_stop()`."""
        period = 1.0 / self.config.physics_hz / self.config.speedup
        lockstep = self.config.lockstep_hz is not None
        duration = self.config.duration
        self._should_stop = should_stop
        if lockstep and self.config.endpoint.listen:
            self.await_peer(should_stop)
        deadline = time.perf_counter()
        while not (self.stop_requested or should_stop()):
            if duration is not None and self.world.time >= duration - 1e-9:
                break
            started = time.perf_counter()
            waited = self.lockstep.wait
            self.step()
            finished = time.perf_counter()
            self.timing.add(finished - started - (self.lockstep.wait - waited))
            deadline += period
            lag = finished - deadline
            if lag < 0.0:
                time.sleep(-lag)
            elif lockstep:
                deadline = finished  # the daemon set the pace: no catching up, no slip
            else:
                self.timing.max_lag = max(self.timing.max_lag, lag)
                if lag > MAX_LAG:
                    self.timing.slips += 1
                    deadline = finished
        self._flush()
        summary = self.summary()
        self._log("summary", **summary)
        return summary

    def close(self) -> None:
        """Release the sockets, the physics client and the log (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        for sock in (self._sock, getattr(self, "_control", None)):
            if sock is not None:
                sock.close()
        self.world.close()
        truth_log: TruthLog | None = getattr(self, "truth_log", None)
        if truth_log is not None:
            truth_log.close()
