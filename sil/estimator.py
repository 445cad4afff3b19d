"""The vehicle's state estimator: what its EKF would report, not the simulator's truth.

At each of the autopilot's loop passes (every physics step for PX4, 50 Hz for ArduPilot)
the estimate is the true state plus a drifting bias plus white noise:
- position (x, y): bias + N(0, position_sigma^2) per axis; the bias is a random walk
  with `position_drift` m/sqrt(s) per axis (GPS-like slow wander);
- heading: bias + N(0, heading_sigma^2); bias random walk `heading_drift` rad/sqrt(s);
- body velocity (forward, lateral): N(0, velocity_sigma^2) each, the world velocity
  is that body velocity rotated by the estimated heading;
- yaw rate: N(0, yaw_rate_sigma^2) (a gyro, no bias).
The random walk is unbounded, as the issue asks (real EKFs with GPS bound it); over
a mission of a few minutes the defaults drift a few centimetres.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields
from typing import NamedTuple

from vcrl.core.regions import wrap_angle
from vcrl.sil.errors import SilError
from vcrl.sil.world import TrueState


@dataclass(frozen=True)
class NoiseSpec:
    position_sigma: float = 0.03
    """White noise of x and y (m)."""
    heading_sigma: float = 0.01
    """White noise of the heading (rad)."""
    velocity_sigma: float = 0.03
    """White noise of the forward and lateral speeds (m/s)."""
    yaw_rate_sigma: float = 0.01
    """White noise of the yaw rate (rad/s)."""
    position_drift: float = 0.005
    """Random-walk intensity of the position bias (m/sqrt(s))."""
    heading_drift: float = 0.001
    """Random-walk intensity of the heading bias (rad/sqrt(s))."""


NOISE_KEYS = {
    "pos": "position_sigma",
    "heading": "heading_sigma",
    "vel": "velocity_sigma",
    "yaw_rate": "yaw_rate_sigma",
    "pos_drift": "position_drift",
    "heading_drift": "heading_drift",
}
NO_NOISE = NoiseSpec(*(0.0 for _ in fields(NoiseSpec)))


def parse_noise(text: str) -> NoiseSpec:
    """`default`, `none`, or comma-separated `key=value` over the defaults, keys: pos, heading,
    vel, yaw_rate, pos_drift, heading_drift (e.g. `pos=0.1,heading_drift=0`)."""
    text = text.strip()
    if text == "none":
        return NO_NOISE
    values: dict[str, float] = {}
    if text != "default":
        for item in text.split(","):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or key not in NOISE_KEYS:
                msg = f"--noise: expected none, default or key=value with keys {', '.join(NOISE_KEYS)}, got {item!r}"
                raise SilError(msg)
            try:
                number = float(value)
            except ValueError:
                number = -1.0
            if not (math.isfinite(number) and number >= 0.0):
                msg = f"--noise: {key}: expected a finite number >= 0, got {value!r}"
                raise SilError(msg)
            values[NOISE_KEYS[key]] = number
    return NoiseSpec(**values)


class Estimate(NamedTuple):
    """One state estimate in the site frame (ENU), at vehicle time t."""

    t: float
    x: float
    y: float
    z: float
    roll: float
    pitch: float
    psi: float
    vx: float
    """Velocity east (m/s)."""
    vy: float
    """Velocity north (m/s)."""
    v: float
    """Forward speed (m/s)."""
    v_lateral: float
    """Speed to the left (m/s)."""
    omega: float
    """Yaw rate, positive left (rad/s)."""
    roll_rate: float
    pitch_rate: float


class Estimator:
    def __init__(self, noise: NoiseSpec, seed: int = 0) -> None:
        self.noise = noise
        self._rng = random.Random(seed)
        self.bias_x = 0.0
        self.bias_y = 0.0
        self.bias_psi = 0.0
        self._last_t: float | None = None

    def update(self, t: float, truth: TrueState) -> Estimate:
        n, g = self.noise, self._rng.gauss
        if self._last_t is not None and t > self._last_t:
            root_dt = math.sqrt(t - self._last_t)
            self.bias_x += g(0.0, n.position_drift * root_dt)
            self.bias_y += g(0.0, n.position_drift * root_dt)
            self.bias_psi += g(0.0, n.heading_drift * root_dt)
        self._last_t = t
        psi = wrap_angle(truth.psi + self.bias_psi + g(0.0, n.heading_sigma))
        v = truth.v + g(0.0, n.velocity_sigma)
        v_lateral = truth.v_lateral + g(0.0, n.velocity_sigma)
        c, s = math.cos(psi), math.sin(psi)
        return Estimate(
            t=t,
            x=truth.x + self.bias_x + g(0.0, n.position_sigma),
            y=truth.y + self.bias_y + g(0.0, n.position_sigma),
            z=truth.z,
            roll=truth.roll,
            pitch=truth.pitch,
            psi=psi,
            vx=v * c - v_lateral * s,
            vy=v * s + v_lateral * c,
            v=v,
            v_lateral=v_lateral,
            omega=truth.omega + g(0.0, n.yaw_rate_sigma),
            roll_rate=truth.roll_rate,
            pitch_rate=truth.pitch_rate,
        )
