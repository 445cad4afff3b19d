"""What the control loop reads and writes, and the clock it runs on.

The loop sees the robot through a `TelemetrySource` and acts through a
`CommandSink`. The MAVLink link implements both; the bag replay implements the
source and recorders implement the sink, so the same loop and state machine run
live, in SIL and in replay. All times are seconds on the loop's `Clock`:
monotonic live, bag time in replay (so a replay is deterministic), the vehicle's
simulated time in lockstep SIL.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple, Protocol


class Telemetry(NamedTuple):
    """One state estimate of the robot in the site frame (ENU, REP 103)."""

    stamp: float
    """Sample time as the source reports it (autopilot boot time for MAVLink, bag time in replay), s."""
    received: float
    """Arrival time on the loop's clock (s); its age is what the safety limit applies to."""
    x: float
    """East (m)."""
    y: float
    """North (m)."""
    psi: float
    """Heading counter-clockwise from east (rad)."""
    v: float
    """Forward speed along the body x axis (m/s)."""
    omega: float
    """Yaw rate, positive turning left (rad/s)."""


class VehicleStatus(NamedTuple):
    """The autopilot's last HEARTBEAT."""

    received: float
    """Arrival time of the heartbeat on the loop's clock (s); now - received is the heartbeat age."""
    mode: str
    """Flight mode name, e.g. GUIDED (ArduPilot Rover custom_mode 15) or OFFBOARD (PX4)."""
    armed: bool
    system_id: int
    component_id: int
    custom_mode: int
    """Raw custom_mode of the heartbeat (autopilot specific)."""


class TelemetrySource(Protocol):
    """Where the loop gets the robot's state and the vehicle's status."""

    def latest(self) -> Telemetry | None:
        """The newest state estimate, or None before the first one."""
        ...

    def vehicle(self) -> VehicleStatus | None:
        """The newest vehicle status (heartbeat), or None before the first one."""
        ...


class CommandSink(Protocol):
    """Where the loop's velocity commands go (site-frame semantics: v forward, omega left)."""

    def send(self, stamp: float, v: float, omega: float) -> None:
        """Command forward speed v (m/s) and yaw rate omega (rad/s, positive left)."""
        ...

    def stop(self, stamp: float) -> None:
        """Command zero velocity."""
        ...


class Clock(Protocol):
    def now(self) -> float:
        """Current time (s)."""
        ...


class MonotonicClock:
    """Monotonic time shifted once to read like Unix time.

    Never jumps (NTP steps do not affect it), yet its stamps in a flight record
    land near the wall-clock time of the flight.
    """

    def __init__(self) -> None:
        self._offset = time.time() - time.monotonic()

    def now(self) -> float:
        return time.monotonic() + self._offset


def lockstep_boot_ms(beacon_ns: int) -> int:
    """The time_boot_ms a lockstep daemon's command carries in the tick of the beacon at `beacon_ns`.

    The daemon's MAVLink boot time is its clock since the link opened, and in lockstep that clock is
    the beacon's time and started at 0, so the command is stamped `int(ns * 1e-9 * 1e3)` (the same
    float steps as `MavlinkLink`'s own stamp, hence not simply ns // 10**6). A command so stamped
    is that tick's "done" (`MavlinkLink.tick_done`, `sil.vehicle`); beacons must be more than 2 ms
    apart (a control rate under 500 Hz) for the stamps of two ticks to differ.
    """
    return int(beacon_ns * 1e-9 * 1e3) & 0xFFFFFFFF


class VehicleClock:
    """Simulated time as the vehicle reports it over the link (lockstep SIL, `vcrl run --clock vehicle`).

    It stands still between the vehicle's time beacons, so a starved process cannot make
    telemetry look stale: both sides stop together. Only `run_free()` (the lockstep loop's
    answer to a vehicle that stopped talking) lets it advance on its own, with the wall
    clock, so the staleness and link-loss checks still fire when the vehicle is gone.
    It never runs backwards: a beacon older than the free-running time is waited out.
    """

    def __init__(self, wall: Callable[[], float] = time.monotonic) -> None:
        self._wall = wall
        self._base = 0.0
        self._free_since: float | None = None
        self.beacons = 0
        """Time beacons heard."""

    def observe(self, t: float) -> None:
        """The vehicle says its time is `t` (s)."""
        self.beacons += 1
        self._base = max(self.now(), t)
        self._free_since = None

    def run_free(self) -> None:
        """Advance with the wall clock from now on, until the next beacon."""
        if self._free_since is None:
            self._free_since = self._wall()

    @property
    def free_running(self) -> bool:
        return self._free_since is not None

    def now(self) -> float:
        if self._free_since is None:
            return self._base
        return self._base + (self._wall() - self._free_since)
