"""The control loop: fixed-rate ticks and what one tick does, with timing statistics.

`FixedRateLoop` wakes at deadline_k = t0 + k * period against the monotonic clock:
it idles (sleeps, or waits on the link's socket) until about 1 ms before the
deadline, then spins, so the wake error is the spin's resolution rather than the
scheduler's. Deadlines never drift; after a stall longer than a period the
loop skips the deadlines it missed (counted) instead of bursting to catch up.

`LockstepLoop` keeps the same deadlines on the vehicle's simulated clock (lockstep
SIL): it waits for the vehicle's time beacons instead of sleeping, and answers each
beacon once every tick due by it is done, so the vehicle steps on only then.

`ControlTick` is one tick: read the source, check safety, step the mission,
send the command, record. The daemon runs it on the live loop; the bag replay
calls it with bag time.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from vcrl.runtime.mission import MissionStateMachine, Policy, TickOutput
from vcrl.runtime.safety import SafetyMonitor
from vcrl.runtime.telemetry import Clock, CommandSink, Telemetry, TelemetrySource, VehicleClock

LOCKSTEP_EPSILON = 1e-6
"""Seconds by which a beacon may fall short of a deadline and still reach it (float rounding)."""
LOCKSTEP_SILENCE = 5.0
"""Wall seconds without a time beacon after which the lockstep clock runs free on the wall clock
(the vehicle is gone or hung: the stale and link-loss checks must still fire)."""
LOCKSTEP_IDLE = 0.1
"""Longest wall wait for a beacon before the silence is checked again: a vehicle slower than the
control period (a loaded machine) then costs no extra wake-ups, and the silence is still timed to 0.1 s."""


class Summary(NamedTuple):
    """Statistics of one timing series (seconds, except `samples`)."""

    samples: int
    p50: float
    p99: float
    max: float
    mean: float

    def scaled(self, factor: float) -> dict[str, float | int]:
        """JSON-able, with the times multiplied by `factor` (e.g. 1e6 for microseconds)."""
        return {
            "samples": self.samples,
            "p50": self.p50 * factor,
            "p99": self.p99 * factor,
            "max": self.max * factor,
            "mean": self.mean * factor,
        }


class TimingStats:
    """A series of durations: percentiles over the newest `capacity` samples (the default is about
    7 minutes at 80 Hz, 256 kB), max and mean over all."""

    def __init__(self, capacity: int = 1 << 15) -> None:
        self._samples = np.zeros(capacity, dtype=np.float64)
        self._count = 0
        self._max = -math.inf
        self._total = 0.0
        self.last = math.nan
        """The newest sample."""

    def add(self, value: float) -> None:
        self.last = value
        self._samples[self._count % self._samples.shape[0]] = value
        self._count += 1
        self._total += value
        if value > self._max:
            self._max = value

    def window(self) -> npt.NDArray[np.float64]:
        """The newest samples (at most `capacity`), in no particular order."""
        return self._samples[: min(self._count, self._samples.shape[0])]

    def summary(self) -> Summary:
        if self._count == 0:
            return Summary(0, math.nan, math.nan, math.nan, math.nan)
        window = self.window()
        p50, p99 = np.percentile(window, [50.0, 99.0])
        return Summary(self._count, float(p50), float(p99), self._max, self._total / self._count)


class TickTime(NamedTuple):
    number: int
    """Deadline number k since the start (skipped deadlines count)."""
    deadline: float
    woke: float
    missed: int
    """Deadlines skipped right before this tick."""


class FixedRateLoop:
    """Fixed-rate deadlines on a monotonic clock.

    `idle(timeout)` waits at most `timeout` seconds and may return early (the
    daemon passes the link's socket wait, so telemetry is parsed the moment it
    arrives); the default sleeps. A tick is late when it wakes more than
    `late_after` (default a tenth of the period) after its deadline; an
    overrun is a tick whose work ran past the next deadline.
    """

    def __init__(
        self,
        rate_hz: float,
        clock: Clock,
        *,
        spin: float = 0.001,
        late_after: float | None = None,
        idle: Callable[[float], object] = time.sleep,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            msg = f"FixedRateLoop.rate_hz: expected a finite number > 0, got {rate_hz!r}"
            raise ValueError(msg)
        self.period = 1.0 / rate_hz
        self.clock = clock
        self.spin = spin
        self.late_after = self.period / 10.0 if late_after is None else late_after
        self._idle = idle
        self._t0 = 0.0
        self._k = -1
        self.ticks = 0
        self.late = 0
        self.missed = 0
        self.overruns = 0
        self.wake_error = TimingStats()

    def start(self) -> None:
        """Put deadline 0 at now; the first `wait` returns at once."""
        self._t0 = self.clock.now()
        self._k = -1

    def wait(self) -> TickTime:
        """Block until the next deadline; return its timing."""
        self._k += 1
        deadline = self._t0 + self._k * self.period
        now = self.clock.now()
        if now > deadline and self._k > 0:
            self.overruns += 1
        else:
            while (remaining := deadline - self.spin - now) > 0.0:
                self._idle(remaining)
                now = self.clock.now()
            while now < deadline:
                now = self.clock.now()
        return self._woke(now, deadline, deadline)

    def _woke(self, now: float, due: float, deadline: float) -> TickTime:
        """Account for a wake-up at `now` for `deadline` (reached from `due` on): skipped periods, lateness."""
        skipped = int((now - due) // self.period)
        if skipped > 0:
            self._k += skipped
            self.missed += skipped
            deadline = self._t0 + self._k * self.period
        error = now - deadline
        self.wake_error.add(error)
        if error > self.late_after:
            self.late += 1
        self.ticks += 1
        return TickTime(self._k, deadline, now, skipped)

    def stats(self) -> dict[str, object]:
        return {
            "rate_hz": 1.0 / self.period,
            "ticks": self.ticks,
            "late": self.late,
            "missed": self.missed,
            "overruns": self.overruns,
            "wake_error_us": self.wake_error.summary().scaled(1e6),
        }


class LockstepPeer(Protocol):
    """The vehicle's end of a lockstep link (`runtime.link.MavlinkLink` satisfies it)."""

    def beacon(self) -> float | None:
        """The newest time beacon heard (s of vehicle time), None before the first."""
        ...

    def tick_done(self) -> None:
        """Tell the vehicle that every tick due by its newest beacon is done (once per beacon; a link
        whose tick command already answered the beacon sends nothing more)."""
        ...


class LockstepLoop(FixedRateLoop):
    """`FixedRateLoop`'s deadlines on the vehicle's clock, paced by the vehicle.

    `wait()` first answers the newest beacon (the previous tick, and everything the daemon
    sent in it, is complete; over MAVLink the tick's command, stamped with the beacon's time,
    was that answer already, and `tick_done` covers a tick that commanded nothing), then idles
    on the link until a beacon reaches the next
    deadline; a beacon that brings no deadline is answered at once, so the vehicle may run
    at any control rate. Beacons are whole nanoseconds and deadlines floats: a deadline
    counts as reached `LOCKSTEP_EPSILON` early. After `silence` wall seconds without a new
    beacon the clock runs free (counted in `free_runs`). `wakes` counts the returns from `idle`: one
    per tick when the vehicle sends each period's messages with its beacon (`sil.vehicle` does).
    """

    def __init__(
        self,
        rate_hz: float,
        clock: VehicleClock,
        peer: LockstepPeer,
        *,
        idle: Callable[[float], object],
        silence: float = LOCKSTEP_SILENCE,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(rate_hz, clock, spin=0.0, idle=idle)
        self.vehicle_clock = clock
        self.peer = peer
        self.silence = silence
        self._wall = wall
        self.free_runs = 0
        self.wakes = 0

    def wait(self) -> TickTime:
        self.peer.tick_done()
        self._k += 1
        deadline = self._t0 + self._k * self.period
        due = deadline - LOCKSTEP_EPSILON
        heard, heard_at = self.peer.beacon(), self._wall()
        while (now := self.clock.now()) < due:
            self._idle(min(self.silence, LOCKSTEP_IDLE))
            self.wakes += 1
            beacon = self.peer.beacon()
            if beacon != heard:
                heard, heard_at = beacon, self._wall()
                if self.clock.now() < due:
                    self.peer.tick_done()  # no deadline by this beacon: let the vehicle go on
            elif self._wall() - heard_at > self.silence and not self.vehicle_clock.free_running:
                self.vehicle_clock.run_free()
                self.free_runs += 1
        return self._woke(now, due, deadline)

    def stats(self) -> dict[str, object]:
        return {**super().stats(), "clock": "vehicle", "beacons": self.vehicle_clock.beacons,
                "free_runs": self.free_runs, "wakes": self.wakes,
                "wakes_per_tick": self.wakes / self.ticks if self.ticks else None}


@contextlib.contextmanager
def realtime(priority: int) -> Iterator[str]:
    """Run the calling thread under SCHED_FIFO at `priority` (1..99) when the OS allows, and
    restore its scheduling after; yields what happened, for the log.

    Measured on this 2-core VM under a load of 5: 80 Hz wake error p99 3.7 ms with the
    normal scheduler, about 1 us with SCHED_FIFO (benchmarks/bench_loop.py). Only the calling thread changes
    (Linux), so threads started before it, like the flight record's writer, stay
    normal and cannot hold the loop off; the kernel's RT throttling keeps 5% for others.
    """
    if priority <= 0:
        yield "SCHED_OTHER (real-time scheduling off)"
        return
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # no permission, or not Linux
        yield f"SCHED_OTHER (SCHED_FIFO {priority} refused: {exc})"
        return
    try:
        yield f"SCHED_FIFO priority {priority}"
    finally:
        os.sched_setscheduler(0, policy, param)


class TickDiagnostics(NamedTuple):
    """What the runtime did in one tick, as the loop hands it to its recorder (None: does not apply)."""

    tick: int | None
    """The loop's tick number (None when no timed loop ran the tick, as in a replay)."""
    lateness: float | None
    """How long after the tick's deadline the loop woke (s)."""
    obs_age: float | None
    """Age of the telemetry sample the tick used (s); None without a sample."""
    inference_us: float | None
    """Policy inference time (us); None when no policy ran."""
    send_us: float
    """Time to send the command (us)."""
    state: str
    """The mission state (`runtime.mission.MissionState` value)."""
    subtask: str | None
    """The active subtask."""
    obs: npt.NDArray[np.float32] | Sequence[float] | None
    """The observation the policy got (8 floats; the recorder copies an array at the call)."""
    command: tuple[float, float]
    """(v, omega) sent; zero when stopped."""
    odom: int | None
    """Index in /odom of the telemetry sample the tick used; None before the first."""


class TickRecorder(Protocol):
    """What a tick writes to a flight record (`runtime.record.FlightRecorder` satisfies it)."""

    def odom(self, stamp: float, x: float, y: float, psi: float, v: float, omega: float) -> None: ...

    def command(self, stamp: float, v: float, omega: float) -> None: ...

    def event(self, stamp: float, event: dict[str, object]) -> None: ...

    def diagnostics(self, stamp: float, tick: TickDiagnostics) -> None: ...


class TimedPolicy:
    """A policy whose every `act` is timed into `stats` (the mission itself reads no clock)."""

    def __init__(self, policy: Policy, stats: TimingStats) -> None:
        self._act = policy.act
        self._stats = stats

    def act(self, obs: npt.NDArray[np.float32]) -> tuple[float, float]:
        start = time.perf_counter()
        try:
            return self._act(obs)
        finally:
            self._stats.add(time.perf_counter() - start)


class TickTimings:
    """Per-tick timing series of the control path."""

    def __init__(self) -> None:
        self.observation_age = TimingStats()
        """now - arrival of the telemetry the tick used."""
        self.inference = TimingStats()
        """One `Policy.act`."""
        self.send = TimingStats()
        """Encoding and sending the command."""
        self.work = TimingStats()
        """The whole tick, from reading the source to the command sent and recorded."""

    def as_dict(self) -> dict[str, object]:
        return {
            "observation_age_ms": self.observation_age.summary().scaled(1e3),
            "inference_us": self.inference.summary().scaled(1e6),
            "send_us": self.send.summary().scaled(1e6),
            "tick_us": self.work.summary().scaled(1e6),
        }


def timed_policies(policies: Mapping[str, Policy], timings: TickTimings) -> dict[str, Policy]:
    return {subtask: TimedPolicy(policy, timings.inference) for subtask, policy in policies.items()}


class ControlTick:
    """One control tick: source -> safety -> mission -> sink (+ record). Call with the tick's time."""

    def __init__(
        self,
        mission: MissionStateMachine,
        safety: SafetyMonitor,
        source: TelemetrySource,
        sink: CommandSink,
        timings: TickTimings,
        recorder: TickRecorder | None = None,
    ) -> None:
        self.mission = mission
        self.safety = safety
        self.source = source
        self.sink = sink
        self.timings = timings
        self.recorder = recorder
        self.first_command: float | None = None
        """Time of the first motion (policy) command, None until then."""
        self._last_odom: Telemetry | None = None
        self._odom_index = -1
        """Index in the record's /odom of the sample `_last_odom` (written there when first used)."""

    def __call__(self, now: float, tick: TickTime | None = None) -> TickOutput:
        """Run one tick at `now`; `tick` (the loop's timing, if any) goes into the record."""
        start = time.perf_counter()
        telemetry = self.source.latest()
        vehicle = self.source.vehicle()
        verdict = self.safety.check(now, telemetry, vehicle)
        out = self.mission.step(now, telemetry, vehicle, verdict)
        self._send(now, out)
        self._finish(now, tick, telemetry, out, start)
        return out

    def abort(self, now: float, detail: str, tick: TickTime | None = None) -> TickOutput:
        """End the mission on the operator's request; this tick commands zero velocity."""
        start = time.perf_counter()
        out = self.mission.abort(now, detail)
        self._send(now, out)
        self._finish(now, tick, self.source.latest(), out, start)
        return out

    def fault(self, now: float, reason: str, detail: str, tick: TickTime | None = None) -> TickOutput:
        """End the mission in FAULT for a reason the daemon found (not the tick's data); commands zero."""
        start = time.perf_counter()
        out = self.mission.fault(now, reason, detail)
        self._send(now, out)
        self._finish(now, tick, self.source.latest(), out, start)
        return out

    def _send(self, now: float, out: TickOutput) -> None:
        start = time.perf_counter()
        if out.command is None:
            self.sink.stop(now)
        else:
            self.sink.send(now, out.command[0], out.command[1])
            if self.first_command is None:
                self.first_command = now
        self.timings.send.add(time.perf_counter() - start)

    def _finish(
        self, now: float, tick: TickTime | None, telemetry: Telemetry | None, out: TickOutput, start: float
    ) -> None:
        age = None if telemetry is None else now - telemetry.received
        if age is not None and out.command is not None:
            self.timings.observation_age.add(age)
        recorder = self.recorder
        if recorder is not None:
            if telemetry is not None and telemetry is not self._last_odom:
                recorder.odom(telemetry.received, telemetry.x, telemetry.y, telemetry.psi, telemetry.v, telemetry.omega)
                self._last_odom = telemetry
                self._odom_index += 1
            command = out.command if out.command is not None else (0.0, 0.0)
            recorder.command(now, *command)
            for event in out.events:
                recorder.event(event.stamp, event.as_dict())
            recorder.diagnostics(now, TickDiagnostics(
                None if tick is None else tick.number,
                None if tick is None else tick.woke - tick.deadline,
                age,
                None if out.command is None else self.timings.inference.last * 1e6,
                self.timings.send.last * 1e6,
                out.state.value,
                out.subtask,
                out.obs,
                command,
                # Which sample the tick used, so a replay feeds it exactly that one: its receive
                # stamp alone is ambiguous (samples can share one) and earlier than its use.
                None if telemetry is None else self._odom_index,
            ))
        self.timings.work.add(time.perf_counter() - start)
