"""The skid-steer drive controller: desired speed and yaw rate in, wheel speeds out.

The stand-in for ArduPilot's speed and steering-rate controllers (AR_AttitudeControl)
or PX4's differential-rover rate control: the targets are slew-limited (acceleration
and yaw-acceleration limits), then a feed-forward plus PI loop on the measured speed
and yaw rate gives a body (v, omega) for the skid-steer kinematics
`w_left = (v - omega * B / 2) / r`, `w_right = (v + omega * B / 2) / r` with the
wheel radius r and track width B of the URDF.

Why the feed-forward on yaw rate is 1.5, not 1: a skid-steer robot's wheels slip
sideways to turn, so the yaw rate it achieves is well below the kinematic
`(w_right - w_left) r / B`. Measured on the pybullet Husky (pyramid friction,
50 N m wheels): 0.4 to 0.7 of it depending on speed and heading; the PI loop
removes the remaining error (tracking figures in benchmarks/bench_sil_vehicle.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


class WheelSpeeds(NamedTuple):
    left: float
    """Left wheels' angular velocity (rad/s, positive rolls forward)."""
    right: float


@dataclass(frozen=True)
class DriveLimits:
    """Limits the autopilot applies to its targets (its parameters, e.g. ATC_ACCEL_MAX)."""

    accel_max: float
    """Largest increase of the speed magnitude (m/s^2)."""
    decel_max: float
    """Largest decrease of the speed magnitude (m/s^2)."""
    yaw_rate_max: float
    """Largest yaw rate (rad/s)."""
    yaw_accel_max: float
    """Largest change of the yaw-rate target (rad/s^2)."""
    wheel_speed_max: float = 3.0
    """Largest wheel rim speed (m/s): the motors' limit."""


@dataclass(frozen=True)
class DriveGains:
    speed_p: float = 0.5
    speed_i: float = 1.0
    speed_imax: float = 1.0
    """Largest integral correction of the speed (m/s)."""
    rate_ff: float = 1.5
    rate_p: float = 1.5
    rate_i: float = 6.0
    rate_imax: float = 3.0
    """Largest integral correction of the yaw rate (rad/s)."""
    stop_speed: float = 0.1
    """Below this speed (and yaw rate) with zero targets the robot counts as stopped
    and the wheels are held at zero (ArduPilot's ATC_STOP_SPEED)."""


def _slew(current: float, target: float, up: float, down: float, dt: float) -> float:
    """Move current toward target, growing |current| at most `up`/s and shrinking it at most `down`/s."""
    if current == target:
        return target
    if current != 0.0 and (target == 0.0 or math.copysign(1.0, target) != math.copysign(1.0, current)):
        # Toward (or across) zero: first slow down to zero.
        step = down * dt
        return 0.0 if abs(current) <= step else current - math.copysign(step, current)
    if abs(target) > abs(current):
        return current + math.copysign(min(up * dt, abs(target) - abs(current)), target)
    return current - math.copysign(min(down * dt, abs(current) - abs(target)), current)


class SkidSteerDrive:
    def __init__(
        self, wheel_radius: float, track_width: float, limits: DriveLimits, gains: DriveGains | None = None
    ) -> None:
        self.wheel_radius = wheel_radius
        self.track_width = track_width
        self.limits = limits
        self.gains = gains or DriveGains()
        self.speed = 0.0
        """The slew-limited speed target (m/s)."""
        self.yaw_rate = 0.0
        """The slew-limited yaw-rate target (rad/s)."""
        self._speed_integral = 0.0
        self._rate_integral = 0.0

    def update(
        self, speed: float, yaw_rate: float, measured_speed: float, measured_yaw_rate: float, dt: float
    ) -> WheelSpeeds:
        """Wheel speeds for the targets (m/s, rad/s positive left) given what the robot does now."""
        lim, g = self.limits, self.gains
        yaw_rate = max(-lim.yaw_rate_max, min(lim.yaw_rate_max, yaw_rate))
        self.speed = _slew(self.speed, speed, lim.accel_max, lim.decel_max, dt)
        step = lim.yaw_accel_max * dt
        self.yaw_rate += max(-step, min(step, yaw_rate - self.yaw_rate))
        if (
            self.speed == 0.0
            and self.yaw_rate == 0.0
            and abs(measured_speed) < g.stop_speed
            and abs(measured_yaw_rate) < g.stop_speed
        ):
            return self.hold()
        speed_error = self.speed - measured_speed
        rate_error = self.yaw_rate - measured_yaw_rate
        self._speed_integral = max(
            -g.speed_imax, min(g.speed_imax, self._speed_integral + g.speed_i * speed_error * dt)
        )
        self._rate_integral = max(
            -g.rate_imax, min(g.rate_imax, self._rate_integral + g.rate_i * rate_error * dt)
        )
        v = self.speed + g.speed_p * speed_error + self._speed_integral
        omega = g.rate_ff * self.yaw_rate + g.rate_p * rate_error + self._rate_integral
        return self._wheels(v, omega)

    def _wheels(self, v: float, omega: float) -> WheelSpeeds:
        half = omega * self.track_width / 2.0
        left, right = v - half, v + half
        # Scale both sides down together so a saturated wheel keeps the turn's curvature.
        peak = max(abs(left), abs(right))
        if peak > self.limits.wheel_speed_max:
            scale = self.limits.wheel_speed_max / peak
            left, right = left * scale, right * scale
        return WheelSpeeds(left / self.wheel_radius, right / self.wheel_radius)

    def hold(self) -> WheelSpeeds:
        """Stop at once and forget the integrators (disarmed, or stopped with zero targets)."""
        self.speed = 0.0
        self.yaw_rate = 0.0
        self._speed_integral = 0.0
        self._rate_integral = 0.0
        return WheelSpeeds(0.0, 0.0)
