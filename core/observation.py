"""The observation contract: the one function training, replay and the daemon all call.

From the robot state (x, y, psi, v, omega) in the site frame and the active
subtask's exit pose (gx, gy, gpsi) it builds, in this order:
goal position in the body frame (2), goal heading relative to the robot heading
as sin/cos (2), bearing to the goal location relative to the heading as sin/cos
(2), forward speed and yaw rate (2). Bundles record `OBS_VERSION`, the names and
units, and the runtime refuses a bundle built against another contract.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

OBS_VERSION = "vcrl.obs/1"
OBS_NAMES = (
    "goal_x_body",
    "goal_y_body",
    "goal_heading_sin",
    "goal_heading_cos",
    "goal_bearing_sin",
    "goal_bearing_cos",
    "v",
    "omega",
)
OBS_UNITS = ("m", "m", "1", "1", "1", "1", "m/s", "rad/s")
OBS_DIM = len(OBS_NAMES)

ACTION_NAMES = ("v", "omega")
ACTION_UNITS = ("m/s", "rad/s")
ACTION_DIM = len(ACTION_NAMES)


def observe(
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    psi: npt.ArrayLike,
    v: npt.ArrayLike,
    omega: npt.ArrayLike,
    gx: npt.ArrayLike,
    gy: npt.ArrayLike,
    gpsi: npt.ArrayLike,
) -> npt.NDArray[np.float32]:
    """Observation(s) of shape broadcast(inputs).shape + (8,), float32.

    Computed in float64 and rounded once at the end, so every caller (batched
    simulator, single-robot daemon, bag replay) gets bit-identical values for
    the same inputs. At the goal location itself the bearing is taken as dead
    ahead (sin 0, cos 1). Plain floats (one robot: the daemon and the replay) take
    a scalar path that skips numpy's per-call overhead; it agrees with the array
    path to within one float32 rounding (tested).
    """
    if (  # spelled out, not all(...) over a generator: this test runs every control tick
        isinstance(x, float) and isinstance(y, float) and isinstance(psi, float) and isinstance(v, float)
        and isinstance(omega, float) and isinstance(gx, float) and isinstance(gy, float) and isinstance(gpsi, float)
    ):
        return _observe_floats(x, y, psi, v, omega, gx, gy, gpsi)
    x, y, psi, v, omega, gx, gy, gpsi = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (x, y, psi, v, omega, gx, gy, gpsi))
    )
    dx = gx - x
    dy = gy - y
    cos_psi = np.cos(psi)
    sin_psi = np.sin(psi)
    goal_x_body = cos_psi * dx + sin_psi * dy
    goal_y_body = -sin_psi * dx + cos_psi * dy
    distance = np.hypot(dx, dy)
    at_goal = distance == 0.0
    safe = np.where(at_goal, 1.0, distance)
    bearing_sin = np.where(at_goal, 0.0, goal_y_body / safe)
    bearing_cos = np.where(at_goal, 1.0, goal_x_body / safe)
    relative_heading = gpsi - psi
    out = np.stack(
        (
            goal_x_body,
            goal_y_body,
            np.sin(relative_heading),
            np.cos(relative_heading),
            bearing_sin,
            bearing_cos,
            v,
            omega,
        ),
        axis=-1,
    )
    return out.astype(np.float32)


def _observe_floats(
    x: float, y: float, psi: float, v: float, omega: float, gx: float, gy: float, gpsi: float
) -> npt.NDArray[np.float32]:
    dx = gx - x
    dy = gy - y
    cos_psi = math.cos(psi)
    sin_psi = math.sin(psi)
    goal_x_body = cos_psi * dx + sin_psi * dy
    goal_y_body = -sin_psi * dx + cos_psi * dy
    distance = math.hypot(dx, dy)
    if distance == 0.0:
        bearing_sin, bearing_cos = 0.0, 1.0
    else:
        bearing_sin, bearing_cos = goal_y_body / distance, goal_x_body / distance
    relative_heading = gpsi - psi
    return np.array(
        (
            goal_x_body,
            goal_y_body,
            math.sin(relative_heading),
            math.cos(relative_heading),
            bearing_sin,
            bearing_cos,
            v,
            omega,
        ),
        dtype=np.float32,
    )
