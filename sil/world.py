"""The pybullet world of a SIL run: the mission's site with the Husky in it.

Headless (DIRECT) physics at a fixed step (240 Hz by default). The ground is
`plane.urdf`; the mission's buildings and barricades are static bodies
(axis-aligned rectangles as boxes, other polygons as extruded convex hulls, a
concave polygon as one hull per triangle of its ear-clipping); the robot is
`pybullet_data`'s `husky/husky.urdf` (four wheels, skid steer), driven by wheel
velocity motors with a torque limit.

Choices made for physical meaning (see docs/sil-vehicle.md):
- Friction uses Bullet's pyramid approximation (`enableConeFriction=0`). With the
  implicit cone on multibody contacts the Husky's skid-steer yaw response varies
  about 6x with its heading in the world (fastest at 45 degrees to the axes); the
  pyramid keeps that to about 1.7x, and the drive controller's yaw-rate loop takes
  out the rest.
- Ground patches change the friction under each wheel: every step, each wheel gets
  the lateral friction of the patch its contact point (straight below its centre
  on flat ground) lies in, as a ratio to the plain ground's. Bullet multiplies the
  two bodies' coefficients at a contact, so the wheel-ground contact gets the
  patch's coefficient exactly, wheel by wheel, with exact (also concave) patch
  boundaries and no step in the ground for a wheel to bump over.
- Links of the URDF without inertial data (base_footprint, imu, plates, bumpers)
  get 1 kg and 1 kg m^2 from the importer, which would triple the robot's yaw
  inertia; they are made negligible so the chassis and wheels carry the mass.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

from vcrl.core.mission import MissionFile, Obstacle, Pose
from vcrl.sil import polygon
from vcrl.sil.errors import SilError

PHYSICS_HZ = 240.0
GROUND_FRICTION = 1.0
"""Lateral friction of plain ground (plane.urdf's) and of the Husky's wheels (the URDF's)."""
WHEEL_TORQUE_MAX = 50.0
"""Torque limit of each wheel motor (N m). The real Husky tops out near 1 m/s; the
missions ask up to 2 m/s and tight skid-steer turns, which need about this much."""
_MASSLESS_LINKS = (
    "base_footprint",
    "imu_link",
    "top_plate_link",
    "user_rail_link",
    "front_bumper_link",
    "rear_bumper_link",
)
CONTACT_REACH = 2.0
"""How far (m) from the robot's base origin any part of the Husky (about 1 x 0.7 m) could touch an
obstacle: farther from every obstacle's bounding box, the contact query is skipped."""
_LEFT_WHEELS = ("front_left_wheel_link", "rear_left_wheel_link")
_RIGHT_WHEELS = ("front_right_wheel_link", "rear_right_wheel_link")


class TrueState(NamedTuple):
    """The simulator's true state of the robot in the site frame (ENU, REP 103)."""

    x: float
    y: float
    z: float
    roll: float
    pitch: float
    psi: float
    """Yaw, counter-clockwise from east (rad)."""
    vx: float
    """Velocity east (m/s)."""
    vy: float
    """Velocity north (m/s)."""
    v: float
    """Forward speed along the body x axis (m/s)."""
    v_lateral: float
    """Speed along the body y axis, positive left (m/s): the skid."""
    omega: float
    """Yaw rate about z up, positive turning left (rad/s)."""
    roll_rate: float
    pitch_rate: float


@contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send what the C library prints to stdout (pybullet's banners and URDF warnings) to /dev/null.

    The vehicle's stdout carries the machine-readable ready line; a stray C printf
    without a newline would glue itself onto it.
    """
    import ctypes

    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


def _yaw_of(q: tuple[float, float, float, float]) -> float:
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class World:
    """Site + Husky in a pybullet DIRECT client. Not thread-safe; one per process or test."""

    def __init__(
        self,
        mission: MissionFile,
        spawn: Pose,
        *,
        physics_hz: float = PHYSICS_HZ,
        wheel_torque_max: float = WHEEL_TORQUE_MAX,
    ) -> None:
        check_spawn(mission, spawn)
        with quiet_stdout():
            import pybullet
            import pybullet_data
            from pybullet_utils.bullet_client import BulletClient

            self._pb = pybullet
            self._client = BulletClient(connection_mode=pybullet.DIRECT)
            c = self._client
            # The per-step calls go to pybullet directly with the client id: BulletClient wraps every
            # attribute access in a new partial.
            self._cid: int = c._client
            c.setAdditionalSearchPath(pybullet_data.getDataPath())
            c.setGravity(0.0, 0.0, -9.81)
            c.setTimeStep(1.0 / physics_hz)
            c.setPhysicsEngineParameter(enableConeFriction=0)
            self.ground = c.loadURDF("plane.urdf")
            c.changeDynamics(self.ground, -1, lateralFriction=GROUND_FRICTION)
            self.obstacle_names: dict[int, str] = {}
            self._near_boxes = tuple(
                (min(xs) - CONTACT_REACH, max(xs) + CONTACT_REACH, min(ys) - CONTACT_REACH, max(ys) + CONTACT_REACH)
                for xs, ys in (tuple(zip(*o.vertices, strict=True)) for o in mission.site.obstacles)
            )
            for obstacle in mission.site.obstacles:
                for body in self._add_obstacle(obstacle):
                    self.obstacle_names[body] = obstacle.name
            orientation = c.getQuaternionFromEuler((0.0, 0.0, spawn.psi))
            self.robot = c.loadURDF(
                "husky/husky.urdf",
                (spawn.x, spawn.y, 0.0),
                orientation,
                flags=pybullet.URDF_USE_IMPLICIT_CYLINDER,
            )
        self.dt = 1.0 / physics_hz
        self.physics_hz = physics_hz
        self.wheel_torque_max = wheel_torque_max
        links = {c.getJointInfo(self.robot, j)[12].decode(): j for j in range(c.getNumJoints(self.robot))}
        links[c.getBodyInfo(self.robot)[0].decode()] = -1
        for name in _MASSLESS_LINKS:
            c.changeDynamics(self.robot, links[name], mass=1e-3, localInertiaDiagonal=(1e-6, 1e-6, 1e-6))
        self._left = [links[n] for n in _LEFT_WHEELS]
        self._right = [links[n] for n in _RIGHT_WHEELS]
        self._wheels = self._left + self._right
        shape = c.getCollisionShapeData(self.robot, self._left[0])[0]
        self.wheel_radius = float(shape[3][1])
        """Wheel radius from the URDF's collision cylinder (m)."""
        y_of = {j: c.getJointInfo(self.robot, j)[14][1] for j in self._wheels}
        self.track_width = float(y_of[self._left[0]] - y_of[self._right[0]])
        """Distance between the left and right wheel centres, from the URDF's joints (m)."""
        self._patches = tuple((p.vertices, p.friction) for p in mission.site.ground_patches)
        self._wheel_friction = {j: GROUND_FRICTION for j in self._wheels}
        self.steps = 0
        self.set_wheel_speeds(0.0, 0.0)
        self._update_ground_friction()

    def _add_obstacle(self, obstacle: Obstacle) -> list[int]:
        c = self._client
        box = polygon.axis_aligned_box(obstacle.vertices)
        h = obstacle.height
        if box is not None:
            xmin, xmax, ymin, ymax = box
            shape = c.createCollisionShape(
                self._pb.GEOM_BOX, halfExtents=((xmax - xmin) / 2.0, (ymax - ymin) / 2.0, h / 2.0)
            )
            centre = ((xmin + xmax) / 2.0, (ymin + ymax) / 2.0, h / 2.0)
            return [c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, basePosition=centre)]
        pieces = (
            [obstacle.vertices]
            if polygon.is_convex(obstacle.vertices)
            else polygon.triangulate(obstacle.vertices)
        )
        bodies = []
        for piece in pieces:
            # Vertices relative to the piece's centroid: a hull far from its body origin loses precision.
            cx = sum(x for x, _ in piece) / len(piece)
            cy = sum(y for _, y in piece) / len(piece)
            points = [(x - cx, y - cy, z) for x, y in piece for z in (0.0, h)]
            shape = c.createCollisionShape(self._pb.GEOM_MESH, vertices=points)
            bodies.append(
                c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, basePosition=(cx, cy, 0.0))
            )
        return bodies

    def set_wheel_speeds(self, left: float, right: float) -> None:
        """Target angular velocities of the left and right wheels (rad/s, positive rolls forward)."""
        self._client.setJointMotorControlArray(
            self.robot,
            self._wheels,
            self._pb.VELOCITY_CONTROL,
            targetVelocities=(left, left, right, right),
            forces=(self.wheel_torque_max,) * 4,
        )

    def step(self) -> None:
        """Advance the physics by one step."""
        if self._patches:
            self._update_ground_friction()
        self._pb.stepSimulation(physicsClientId=self._cid)
        self.steps += 1

    @property
    def time(self) -> float:
        """Simulated time since the world was built (s)."""
        return self.steps * self.dt

    def _update_ground_friction(self) -> None:
        if not self._patches:
            return
        states = self._client.getLinkStates(self.robot, self._wheels)
        for joint, state in zip(self._wheels, states, strict=True):
            x, y, _ = state[0]
            friction = GROUND_FRICTION
            for vertices, patch_friction in self._patches:
                if polygon.contains(vertices, x, y):
                    friction = patch_friction  # later patches lie on top of earlier ones
            if friction != self._wheel_friction[joint]:
                self._client.changeDynamics(self.robot, joint, lateralFriction=friction / GROUND_FRICTION)
                self._wheel_friction[joint] = friction

    def wheel_friction(self) -> tuple[float, ...]:
        """Effective wheel-ground friction of each wheel (front-left, rear-left, front-right, rear-right)."""
        return tuple(self._wheel_friction[j] for j in self._wheels)

    def state(self) -> TrueState:
        pb, cid = self._pb, self._cid
        (x, y, z), q = pb.getBasePositionAndOrientation(self.robot, physicsClientId=cid)
        (vx, vy, _), (wx, wy, wz) = pb.getBaseVelocity(self.robot, physicsClientId=cid)
        roll, pitch, _ = pb.getEulerFromQuaternion(q)
        psi = _yaw_of(q)
        cos_psi, sin_psi = math.cos(psi), math.sin(psi)
        # Body rates of a yaw-dominated attitude: world rates rotated by the heading.
        return TrueState(
            x=x,
            y=y,
            z=z,
            roll=roll,
            pitch=pitch,
            psi=psi,
            vx=vx,
            vy=vy,
            v=vx * cos_psi + vy * sin_psi,
            v_lateral=-vx * sin_psi + vy * cos_psi,
            omega=wz,
            roll_rate=wx * cos_psi + wy * sin_psi,
            pitch_rate=-wx * sin_psi + wy * cos_psi,
        )

    def position(self) -> tuple[float, float]:
        """The robot's (x, y) in the site frame (m): the one per-step read besides the contacts."""
        (x, y, _), _ = self._pb.getBasePositionAndOrientation(self.robot, physicsClientId=self._cid)
        return x, y

    def contacts(self, x: float | None = None, y: float | None = None) -> tuple[str, ...]:
        """Names of the obstacles the robot touches now (sorted, unique); given the robot's (x, y), none
        when it is out of reach of every obstacle (the per-step case: cheaper than asking pybullet)."""
        if x is not None and y is not None:
            for xmin, xmax, ymin, ymax in self._near_boxes:
                if xmin <= x <= xmax and ymin <= y <= ymax:
                    break
            else:
                return ()
        touching = {
            self.obstacle_names[point[2]]
            for point in self._pb.getContactPoints(bodyA=self.robot, physicsClientId=self._cid)
            if point[2] in self.obstacle_names and point[8] <= 0.0
        }
        return tuple(sorted(touching))

    def ray_hit(
        self, start: tuple[float, float, float], end: tuple[float, float, float]
    ) -> tuple[str, tuple[float, float, float]] | None:
        """The first static obstacle a ray meets: (its name, the hit point), or None."""
        body, _, _, point, _ = self._client.rayTest(start, end)[0]
        if body not in self.obstacle_names:
            return None
        return self.obstacle_names[body], tuple(point)

    def close(self) -> None:
        self._client.disconnect()


def check_spawn(mission: MissionFile, spawn: Pose) -> None:
    """Refuse a spawn pose whose footprint leaves the site or overlaps an obstacle."""
    radius = mission.robot.footprint_radius
    b = mission.site.bounds
    if not (b.xmin + radius <= spawn.x <= b.xmax - radius and b.ymin + radius <= spawn.y <= b.ymax - radius):
        msg = (
            f"{mission.path}: --spawn: expected the footprint (radius {radius:g} m) inside site.bounds, "
            f"got ({spawn.x:g}, {spawn.y:g})"
        )
        raise SilError(msg)
    for obstacle in mission.site.obstacles:
        if (
            polygon.contains(obstacle.vertices, spawn.x, spawn.y)
            or polygon.distance(obstacle.vertices, spawn.x, spawn.y) < radius
        ):
            msg = (
                f"{mission.path}: --spawn: expected the footprint (radius {radius:g} m) clear of obstacles, "
                f"got ({spawn.x:g}, {spawn.y:g}) overlapping {obstacle.name!r}"
            )
            raise SilError(msg)
