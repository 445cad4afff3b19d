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
- The Husky is loaded as one rigid chassis and its four wheels (`rigid_husky_urdf`).
  The URDF's other links (base_footprint, imu, top plate, user rail, bumpers) have
  no mass, no collision shape and fixed joints: they are frames and visuals only.
  Kept, Bullet would give each 1 kg and 1 kg m^2 (tripling the yaw inertia) and
  carry them through every step. Dropped, a step costs about 12% less and the
  robot drives where the whole model does, to within what a 1 g change to one of
  those links moves the whole model (a few cm and mrad over 10 s of skid-steer: the
  four-wheel contact forces are that sensitive at Bullet's 50 solver iterations;
  tested beside the whole model).
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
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
HUSKY_URDF = "husky/husky.urdf"
"""pybullet_data's Husky, the source of `rigid_husky_urdf`."""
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


class RigidHusky(NamedTuple):
    """The Husky as one rigid chassis with four wheels (`rigid_husky_urdf`)."""

    urdf: str
    """The URDF text: the chassis link as the root, the wheels and their joints, no visuals."""
    chassis_height: float
    """Height of the chassis link's origin over base_footprint's (m): the robot's pose is the footprint's."""


def rigid_husky_urdf(source: Path) -> RigidHusky:
    """The Husky URDF `source` less its frame-only links: those with neither an inertial nor a collision
    element, each on a fixed joint (base_footprint, the root, under the chassis; imu, plates and bumpers
    on it). The chassis becomes the root. Visuals go too: a DIRECT client renders nothing."""
    try:
        robot = ET.parse(source).getroot()
    except (OSError, ET.ParseError) as exc:
        msg = f"{source}: cannot read the Husky URDF: {exc}"
        raise SilError(msg) from exc
    links = {link.get("name"): link for link in robot.findall("link")}
    frame_only = {name for name, link in links.items() if link.find("inertial") is None and link.find("collision") is None}
    chassis_height = None
    for joint in robot.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        ends = (None if parent is None else parent.get("link"), None if child is None else child.get("link"))
        if not frame_only.intersection(ends):
            continue
        if joint.get("type") != "fixed":
            msg = f"{source}: joint {joint.get('name')!r}: expected a fixed joint to the frame-only link, found {joint.get('type')!r}"
            raise SilError(msg)
        if ends[0] in frame_only:  # the root's joint to the chassis
            origin = joint.find("origin")
            xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
            rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
            if xyz[:2] != [0.0, 0.0] or any(rpy):
                msg = f"{source}: joint {joint.get('name')!r}: expected the chassis straight above the footprint, found xyz {xyz} rpy {rpy}"
                raise SilError(msg)
            chassis_height = xyz[2]
        robot.remove(joint)
    if chassis_height is None:
        msg = f"{source}: expected a frame-only root link (base_footprint) on a fixed joint to the chassis, found none"
        raise SilError(msg)
    for name in frame_only:
        robot.remove(links[name])
    for element in list(robot):
        if element.tag not in ("link", "joint"):
            robot.remove(element)  # gazebo, transmission, materials
    for link in robot.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    return RigidHusky(ET.tostring(robot, encoding="unicode"), chassis_height)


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
            husky = rigid_husky_urdf(Path(pybullet_data.getDataPath()) / HUSKY_URDF)
            with tempfile.TemporaryDirectory(prefix="vcrl-husky-") as scratch:
                urdf = Path(scratch) / "husky.urdf"
                urdf.write_text(husky.urdf)
                # The position is the root link's, the chassis: the footprint's plus the chassis height.
                self.robot = c.loadURDF(
                    str(urdf),
                    (spawn.x, spawn.y, husky.chassis_height),
                    orientation,
                    flags=pybullet.URDF_USE_IMPLICIT_CYLINDER,
                )
        self.dt = 1.0 / physics_hz
        self.physics_hz = physics_hz
        self.wheel_torque_max = wheel_torque_max
        # pybullet reports the base's pose and velocity at its centre of mass; the robot's are its footprint's.
        com, com_orientation = c.getDynamicsInfo(self.robot, -1)[3:5]
        if tuple(com_orientation) != (0.0, 0.0, 0.0, 1.0):
            msg = f"{HUSKY_URDF}: expected the chassis's inertial frame unrotated, found quaternion {com_orientation}"
            raise SilError(msg)
        self._footprint_to_com = (com[0], com[1], com[2] + husky.chassis_height)
        """The centre of mass from the footprint, in the chassis frame (m)."""
        links = {c.getJointInfo(self.robot, j)[12].decode(): j for j in range(c.getNumJoints(self.robot))}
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

    def _com_offset(self, q: tuple[float, float, float, float]) -> tuple[float, float, float]:
        """The centre of mass from the footprint in the site frame, at attitude q (m)."""
        r = self._pb.getMatrixFromQuaternion(q)
        ox, oy, oz = self._footprint_to_com
        return (r[0] * ox + r[1] * oy + r[2] * oz, r[3] * ox + r[4] * oy + r[5] * oz, r[6] * ox + r[7] * oy + r[8] * oz)

    def state(self) -> TrueState:
        pb, cid = self._pb, self._cid
        (cx, cy, cz), q = pb.getBasePositionAndOrientation(self.robot, physicsClientId=cid)
        (cvx, cvy, _), (wx, wy, wz) = pb.getBaseVelocity(self.robot, physicsClientId=cid)
        ox, oy, oz = self._com_offset(q)
        x, y, z = cx - ox, cy - oy, cz - oz
        # The footprint's velocity: the centre of mass's less the rotation's share, w x offset.
        vx, vy = cvx - (wy * oz - wz * oy), cvy - (wz * ox - wx * oz)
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
        (cx, cy, _), q = self._pb.getBasePositionAndOrientation(self.robot, physicsClientId=self._cid)
        ox, oy, _ = self._com_offset(q)
        return cx - ox, cy - oy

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
