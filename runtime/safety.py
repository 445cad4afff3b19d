"""Safety checks: may the loop compute a motion command from what it sees right now?

`SafetyMonitor.check` looks at the newest telemetry and heartbeat and returns a
`Verdict`: either no hazard, or the first hazard found with a one-line detail.
The state machine turns a hazard into zero velocity and a transition (FAULT,
PAUSED or waiting, see `runtime.mission`); a command is computed only on a
verdict without hazard, so never from stale or non-finite data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

from vcrl.runtime.telemetry import Telemetry, VehicleStatus


class Hazard(Enum):
    """Why no motion command may be computed this tick."""

    NO_LINK = "no_link"
    """No heartbeat from the autopilot yet."""
    LINK_LOST = "link_lost"
    """The autopilot's heartbeat is older than the limit."""
    NO_TELEMETRY = "no_telemetry"
    """No state estimate yet."""
    NONFINITE_TELEMETRY = "nonfinite_telemetry"
    """The newest state estimate holds NaN or infinity."""
    IMPLAUSIBLE_TELEMETRY = "implausible_telemetry"
    """The newest state estimate is finite but beyond what the robot can do (speed or yaw rate)."""
    STALE_TELEMETRY = "stale_telemetry"
    """The newest state estimate is older than the limit."""
    PREFLIGHT = "preflight"
    """A pre-flight check (the failsafe audit) has not passed yet; the mission does not start."""
    VEHICLE_NOT_READY = "vehicle_not_ready"
    """The vehicle is not in the expected mode, or not armed."""


class StalePolicy(Enum):
    """What a telemetry or link hazard does to a running mission (applied by `runtime.mission`)."""

    FAULT = "fault"
    """Stop and end the mission in FAULT (exit code 3)."""
    PAUSE = "pause"
    """Stop and pause; resume once telemetry is fresh and the robot is inside the active subtask's entry set."""


class Verdict(NamedTuple):
    hazard: Hazard | None
    detail: str
    """One line for logs and events ('' when there is no hazard)."""

    @property
    def ok(self) -> bool:
        return self.hazard is None


CLEAR = Verdict(None, "")


@dataclass(frozen=True)
class SafetyConfig:
    expected_mode: str
    """Mode the vehicle must report for motion, e.g. GUIDED or OFFBOARD."""
    stale_after: float = 0.1
    """Largest telemetry age accepted for a command (s)."""
    heartbeat_timeout: float = 1.5
    """Largest heartbeat age before the link counts as lost (s)."""
    max_speed: float = 20.0
    """Largest believable |forward speed| (m/s); a ground robot's estimate beyond it is broken."""
    max_yaw_rate: float = 10.0
    """Largest believable |yaw rate| (rad/s)."""

    def __post_init__(self) -> None:
        for name in ("stale_after", "heartbeat_timeout", "max_speed", "max_yaw_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                msg = f"SafetyConfig.{name}: expected a finite number > 0, got {value!r}"
                raise ValueError(msg)


class SafetyMonitor:
    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.gate: str | None = None
        """While set, a pre-flight check is pending (the text says which): no motion command."""

    def check(self, now: float, telemetry: Telemetry | None, vehicle: VehicleStatus | None) -> Verdict:
        """The first hazard, checked link first, then data, then the vehicle's mode."""
        if vehicle is None:
            return Verdict(Hazard.NO_LINK, "no heartbeat from the autopilot yet")
        heartbeat_age = now - vehicle.received
        if heartbeat_age > self.config.heartbeat_timeout:
            return Verdict(
                Hazard.LINK_LOST,
                f"heartbeat {heartbeat_age:.2f} s old (limit {self.config.heartbeat_timeout:g} s)",
            )
        if self.gate is not None:
            return Verdict(Hazard.PREFLIGHT, self.gate)
        if telemetry is None:
            return Verdict(Hazard.NO_TELEMETRY, "no telemetry yet")
        # A sum of floats is finite only when every term is (the fast path of every tick); a sum that
        # overflowed from finite values is told apart by the exact test.
        if not math.isfinite(sum(telemetry)) and not all(math.isfinite(value) for value in telemetry):
            return Verdict(Hazard.NONFINITE_TELEMETRY, f"non-finite telemetry {_fields(telemetry)}")
        if abs(telemetry.v) > self.config.max_speed or abs(telemetry.omega) > self.config.max_yaw_rate:
            return Verdict(
                Hazard.IMPLAUSIBLE_TELEMETRY,
                f"implausible telemetry v={telemetry.v:g} m/s, omega={telemetry.omega:g} rad/s "
                f"(limits {self.config.max_speed:g} m/s, {self.config.max_yaw_rate:g} rad/s)",
            )
        age = now - telemetry.received
        if age > self.config.stale_after:
            return Verdict(
                Hazard.STALE_TELEMETRY,
                f"telemetry {age * 1e3:.0f} ms old (limit {self.config.stale_after * 1e3:.0f} ms)",
            )
        if vehicle.mode != self.config.expected_mode or not vehicle.armed:
            state = "armed" if vehicle.armed else "disarmed"
            return Verdict(
                Hazard.VEHICLE_NOT_READY,
                f"vehicle {vehicle.mode} {state} (need {self.config.expected_mode} armed)",
            )
        return CLEAR


def _fields(telemetry: Telemetry) -> str:
    return ", ".join(f"{name}={value:g}" for name, value in telemetry._asdict().items() if not math.isfinite(value))
