"""The SIL vehicle's parts in-process: geometry, link, faults, estimator, drive, world, frames.

Real pybullet, no mocks; everything here runs in a few seconds.
"""

from __future__ import annotations

import itertools
import math
import random
import statistics
from pathlib import Path

import pytest

from vcrl.core.mission import load_mission, parse_mission, pose
from vcrl.sil import polygon
from vcrl.sil.autopilot import geodesy_for, ned_state, px4_custom_mode
from vcrl.sil.drive import DriveLimits, SkidSteerDrive
from vcrl.sil.errors import SilError
from vcrl.sil.estimator import NO_NOISE, Estimate, Estimator, NoiseSpec, parse_noise
from vcrl.sil.faults import FaultBoard, TelemetryState, parse_fault
from vcrl.sil.netem import DelayLine, Impairment, parse_pair
from vcrl.sil.world import (
    GROUND_FRICTION,
    HUSKY_URDF,
    WHEEL_TORQUE_MAX,
    TrueState,
    World,
    check_spawn,
    rigid_husky_urdf,
)

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(60)


def _mission(**site: object) -> object:
    """warthog.yaml with its site replaced (a real mission tree through the real parser)."""
    import yaml

    path = ROOT / "missions" / "warthog.yaml"
    tree = yaml.safe_load(path.read_text())
    tree["site"].update(site)
    return parse_mission(tree, path)


# -- polygons ----------------------------------------------------------------------------
L_SHAPE = ((0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (1.0, 1.0), (1.0, 3.0), (0.0, 3.0))


def _area(vertices: tuple[tuple[float, float], ...]) -> float:
    return 0.5 * sum(
        x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(vertices, vertices[1:] + vertices[:1], strict=True)
    )


def test_polygon_containment_and_distance() -> None:
    assert polygon.contains(L_SHAPE, 0.5, 2.5)
    assert polygon.contains(L_SHAPE, 3.5, 0.5)
    assert not polygon.contains(L_SHAPE, 2.0, 2.0)  # in the notch
    assert polygon.distance(L_SHAPE, 2.0, 2.0) == pytest.approx(1.0)
    assert polygon.distance(L_SHAPE, 5.0, 2.0) == pytest.approx(
        math.hypot(1.0, 1.0)
    )  # nearest is the corner (4, 1)


def test_concave_polygon_triangulates_into_its_area() -> None:
    assert not polygon.is_convex(L_SHAPE)
    triangles = polygon.triangulate(L_SHAPE)
    assert len(triangles) == len(L_SHAPE) - 2
    assert all(_area(t) > 0.0 for t in triangles)
    assert sum(_area(t) for t in triangles) == pytest.approx(_area(L_SHAPE))
    assert polygon.axis_aligned_box(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0))) == (0.0, 2.0, 0.0, 1.0)
    assert polygon.axis_aligned_box(((0.0, 0.0), (2.0, 0.0), (2.5, 1.0), (0.0, 1.0))) is None


# -- link impairments ----------------------------------------------------------------------
def _arrivals(line: DelayLine, count: int, spacing: float) -> list[tuple[float, int]]:
    for i in range(count):
        line.push(i.to_bytes(2, "big"), i * spacing)
    arrivals: list[tuple[float, int]] = []
    t = 0.0
    while len(arrivals) < count:
        arrivals += [(t, int.from_bytes(d, "big")) for d in line.due(t)]
        t += 0.0005
    return arrivals


def test_delay_line_latency_and_jitter() -> None:
    # Telemetry-like spacing (25 ms) against 10 ms jitter: delays are the configured distribution.
    arrivals = _arrivals(DelayLine(Impairment(latency=0.05, jitter=0.01), random.Random(1)), 2000, 0.025)
    delays = [arrived - i * 0.025 for arrived, i in arrivals]
    assert statistics.mean(delays) == pytest.approx(0.05, abs=0.002)
    assert statistics.pstdev(delays) == pytest.approx(0.01, rel=0.2)


def test_delay_line_never_reorders() -> None:
    # Datagrams 1 ms apart with 10 ms jitter: a late one holds back those behind it.
    arrivals = _arrivals(DelayLine(Impairment(latency=0.05, jitter=0.01), random.Random(1)), 2000, 0.001)
    order = [i for _, i in arrivals]
    assert order == sorted(order)
    assert min(arrived - i * 0.001 for arrived, i in arrivals) >= 0.0


def test_delay_line_loss_rate_and_cut() -> None:
    line = DelayLine(Impairment(loss=0.3), random.Random(2))
    for _ in range(4000):
        line.push(b"x", 0.0)
    assert line.lost / line.sent == pytest.approx(0.3, abs=0.03)
    assert len(line.due(0.0)) == line.sent - line.lost
    clean = DelayLine(Impairment(latency=0.1), random.Random(3))
    clean.push(b"y", 1.0, extra_loss=1.0)
    assert clean.due(2.0) == []
    clean.push(b"z", 3.0)
    assert clean.drop_all() == 1
    assert clean.due(4.0) == []


def test_pair_options_parse() -> None:
    assert parse_pair("20", "--latency-ms") == (20.0, 20.0)
    assert parse_pair("20,5", "--latency-ms") == (20.0, 5.0)
    with pytest.raises(SilError, match="--loss"):
        parse_pair("1.5", "--loss", high=1.0)
    with pytest.raises(SilError, match="--latency-ms"):
        parse_pair("a,b,c", "--latency-ms")


# -- faults --------------------------------------------------------------------------------
def test_fault_specs_parse_and_reject() -> None:
    freeze = parse_fault("freeze@10+2")
    assert (freeze.kind, freeze.at, freeze.duration, freeze.value) == ("freeze", 10.0, 2.0, None)
    loss = parse_fault("loss@0+30=0.5")
    assert (loss.duration, loss.value) == (30.0, "0.5")
    assert parse_fault("mode@8=HOLD").value == "HOLD"
    for bad in ("freeze@10", "warp@1+1", "loss@0+1=2", "mode@3", "nan@x+1"):
        with pytest.raises(SilError):
            parse_fault(bad)


def test_fault_board_measures_the_first_stop_after_a_fault() -> None:
    board = FaultBoard()
    record = board.schedule(parse_fault("nan@1+2"), 0.0)
    assert board.starting(0.5, 0.0) == []
    assert board.telemetry(0.5) is TelemetryState.NORMAL
    assert board.starting(1.0, 100.0) == [record]
    assert board.telemetry(1.5) is TelemetryState.NAN
    assert (
        board.note_command(1.02, 1.0, 0.0) == []
    )  # still moving: computed before the fault reached the runtime
    assert board.note_command(1.07, 0.0, 0.0) == [record]
    board.note_command(1.5, 0.5, 0.1)  # motion after the stop, inside the fault: counted
    board.note_command(3.5, 0.5, 0.1)  # after the fault: not counted
    assert record.stop_latency == pytest.approx(0.07)
    assert record.motion_after_stop == 1
    assert record.commands_during == 3
    assert board.telemetry(3.0) is TelemetryState.NORMAL


# -- estimator -----------------------------------------------------------------------------
def _truth(
    x: float = 3.0, y: float = -2.0, psi: float = 0.7, v: float = 1.0, omega: float = 0.2
) -> TrueState:
    return TrueState(x, y, 0.0, 0.0, 0.0, psi, v * math.cos(psi), v * math.sin(psi), v, 0.0, omega, 0.0, 0.0)


def test_estimator_white_noise_matches_its_sigmas() -> None:
    noise = NoiseSpec(
        position_sigma=0.1,
        heading_sigma=0.02,
        velocity_sigma=0.05,
        yaw_rate_sigma=0.03,
        position_drift=0.0,
        heading_drift=0.0,
    )
    estimator = Estimator(noise, seed=3)
    truth = _truth()
    samples = [estimator.update(i / 240.0, truth) for i in range(6000)]
    assert statistics.pstdev(s.x for s in samples) == pytest.approx(0.1, rel=0.05)
    assert statistics.pstdev(s.y for s in samples) == pytest.approx(0.1, rel=0.05)
    assert statistics.pstdev(s.psi for s in samples) == pytest.approx(0.02, rel=0.05)
    assert statistics.pstdev(s.v for s in samples) == pytest.approx(0.05, rel=0.05)
    assert statistics.pstdev(s.omega for s in samples) == pytest.approx(0.03, rel=0.05)
    assert statistics.mean(s.x for s in samples) == pytest.approx(truth.x, abs=0.01)
    # World velocity is the noisy body velocity rotated by the noisy heading.
    s = samples[-1]
    assert math.hypot(s.vx, s.vy) == pytest.approx(math.hypot(s.v, s.v_lateral))


def test_estimator_drift_is_a_random_walk() -> None:
    noise = NoiseSpec(
        position_sigma=0.0,
        heading_sigma=0.0,
        velocity_sigma=0.0,
        yaw_rate_sigma=0.0,
        position_drift=0.02,
        heading_drift=0.01,
    )
    finals = []
    for seed in range(300):
        estimator = Estimator(noise, seed=seed)
        for i in range(101):
            last = estimator.update(i * 0.1, _truth())  # 10 s
        finals.append(last)
    # Variance of a random walk after T seconds: drift^2 * T.
    assert statistics.pstdev(e.x - 3.0 for e in finals) == pytest.approx(0.02 * math.sqrt(10.0), rel=0.15)
    assert statistics.pstdev(e.psi - 0.7 for e in finals) == pytest.approx(0.01 * math.sqrt(10.0), rel=0.15)


def test_no_noise_reports_the_truth_and_noise_specs_parse() -> None:
    truth = _truth()
    est = Estimator(NO_NOISE).update(1.0, truth)
    assert (est.x, est.y, est.psi, est.v, est.omega) == (truth.x, truth.y, truth.psi, truth.v, truth.omega)
    assert parse_noise("pos=0.2,heading_drift=0").position_sigma == 0.2
    assert parse_noise("pos=0.2,heading_drift=0").heading_sigma == NoiseSpec().heading_sigma
    with pytest.raises(SilError, match="--noise"):
        parse_noise("position=1")
    with pytest.raises(SilError, match="--noise"):
        parse_noise("pos=-1")


# -- frames on the wire ----------------------------------------------------------------------
def test_ned_state_converts_enu_to_ned_frd() -> None:
    est = Estimate(
        t=2.5,
        x=3.0,
        y=4.0,
        z=0.0,
        roll=0.0,
        pitch=0.1,
        psi=0.0,
        vx=1.0,
        vy=0.0,
        v=1.0,
        v_lateral=0.0,
        omega=0.5,
        roll_rate=0.0,
        pitch_rate=0.0,
    )
    s = ned_state(est, geodesy_for(None, None))
    assert (s.x, s.y) == (4.0, 3.0)
    assert (s.vx, s.vy) == (0.0, 1.0)
    assert s.yaw == pytest.approx(math.pi / 2.0)  # facing east
    assert s.yawspeed == -0.5  # a left turn is negative about z down
    assert s.pitch == -0.1  # nose up in FLU is negative about FRD's y... and back
    assert s.time_boot_ms == 2500
    north_facing = ned_state(est._replace(psi=math.pi / 2.0), geodesy_for(None, None))
    assert north_facing.yaw == pytest.approx(0.0)
    # EKF origin at the spawn point: positions relative to it.
    spawned = ned_state(est, geodesy_for(None, (1.0, 1.0)))
    assert (spawned.x, spawned.y) == pytest.approx((3.0, 2.0))
    assert px4_custom_mode(6) == 6 << 16


def test_geodesy_round_trips_through_the_runtimes_frames() -> None:
    from vcrl.core.frames import local_offset

    geo = geodesy_for((47.0, 8.0, 400.0, 0.0), (10.0, -5.0))
    lat, lon = geo.latlon(120.0, -80.0)
    east, north = local_offset(lat, lon, geo.origin[0], geo.origin[1])
    assert (east, north) == pytest.approx((120.0, -80.0), abs=1e-3)


# -- drive -----------------------------------------------------------------------------------
def test_drive_slews_speed_within_its_limits() -> None:
    drive = SkidSteerDrive(
        0.2, 0.6, DriveLimits(accel_max=1.0, decel_max=2.0, yaw_rate_max=1.0, yaw_accel_max=4.0)
    )
    dt = 0.02
    speeds = []
    for _ in range(100):
        drive.update(2.0, 3.0, drive.speed, drive.yaw_rate, dt)
        speeds.append(drive.speed)
    assert speeds[0] == pytest.approx(1.0 * dt)
    assert speeds[-1] == pytest.approx(2.0)
    assert max(b - a for a, b in itertools.pairwise(speeds)) <= 1.0 * dt + 1e-12
    assert drive.yaw_rate == 1.0  # capped at yaw_rate_max
    drive.update(-1.0, 0.0, drive.speed, drive.yaw_rate, dt)
    assert drive.speed == pytest.approx(2.0 - 2.0 * dt)  # decelerates first, at decel_max
    drive.update(0.0, 0.0, 0.0, 0.0, dt)
    assert drive.speed == pytest.approx(2.0 - 4.0 * dt)


# -- world -----------------------------------------------------------------------------------
def test_world_reads_the_husky_and_spawns_where_told() -> None:
    mission = load_mission(ROOT / "missions" / "warthog.yaml")
    world = World(mission, pose(-20.0, 5.0, 0.6))
    try:
        assert world.wheel_radius == pytest.approx(0.17775)
        assert world.track_width == pytest.approx(0.5708)
        for _ in range(60):
            world.step()
        s = world.state()
        assert (s.x, s.y, s.psi) == pytest.approx((-20.0, 5.0, 0.6), abs=0.01)
        assert abs(s.v) < 0.01 and world.contacts() == ()
    finally:
        world.close()


FRAME_ONLY_LINKS = ("base_footprint", "imu_link", "top_plate_link", "user_rail_link", "front_bumper_link",
                    "rear_bumper_link")
SKID_PATTERN = ((8.0, 6.0, 4.0), (5.0, 9.0, 4.0), (-4.0, 4.0, 2.0))
"""(left, right wheel speed in rad/s, seconds): an arc each way, then a turn on the spot."""


def _drive_full_husky(start: tuple[float, float, float], frame_links_kg: float) -> list[tuple[float, ...]]:
    """The importer's whole Husky, every URDF link kept, each frame-only link (base_footprint, the base,
    included) given `frame_links_kg` and as many kg m^2, driven through SKID_PATTERN: the footprint's
    (x, y, psi, vx, vy, omega) at the end of each part."""
    import pybullet
    import pybullet_data

    c = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(1.0 / 240.0, physicsClientId=c)
        pybullet.setPhysicsEngineParameter(enableConeFriction=0, physicsClientId=c)
        ground = pybullet.loadURDF("plane.urdf", physicsClientId=c)
        pybullet.changeDynamics(ground, -1, lateralFriction=GROUND_FRICTION, physicsClientId=c)
        x, y, psi = start
        body = pybullet.loadURDF(HUSKY_URDF, (x, y, 0.0), pybullet.getQuaternionFromEuler((0.0, 0.0, psi)),
                                 flags=pybullet.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=c)
        links = {pybullet.getJointInfo(body, j, physicsClientId=c)[12].decode(): j
                 for j in range(pybullet.getNumJoints(body, physicsClientId=c))}
        links["base_footprint"] = -1
        for name in FRAME_ONLY_LINKS:
            pybullet.changeDynamics(body, links[name], mass=frame_links_kg, localInertiaDiagonal=(frame_links_kg,) * 3,
                                    physicsClientId=c)
        wheels = [links[n] for n in ("front_left_wheel_link", "rear_left_wheel_link", "front_right_wheel_link",
                                     "rear_right_wheel_link")]
        out = []
        for left, right, seconds in SKID_PATTERN:
            pybullet.setJointMotorControlArray(body, wheels, pybullet.VELOCITY_CONTROL,
                                               targetVelocities=(left, left, right, right),
                                               forces=(WHEEL_TORQUE_MAX,) * 4, physicsClientId=c)
            for _ in range(round(seconds * 240)):
                pybullet.stepSimulation(physicsClientId=c)
            # base_footprint is the base, its inertial frame its own: the base's pose is the footprint's.
            (x, y, _), q = pybullet.getBasePositionAndOrientation(body, physicsClientId=c)
            (vx, vy, _), (_, _, wz) = pybullet.getBaseVelocity(body, physicsClientId=c)
            out.append((x, y, pybullet.getEulerFromQuaternion(q)[2], vx, vy, wz))
        return out
    finally:
        pybullet.disconnect(c)


@pytest.mark.parametrize("start", [(1.0, -2.0, 0.3), (-3.0, 4.0, 2.0)])
def test_the_rigid_husky_drives_the_path_of_the_full_one(start: tuple[float, float, float]) -> None:
    """World drops the URDF's frame-only links (no mass, no collision, fixed joints), which changes no physics:
    it drives the pattern where the importer's whole Husky does (frame-only links at 1 g: negligible, as they
    are), to within what a 1 g change to one of those links moves the whole one (measured from three starts:
    up to 20 mm and 56 mrad over these 10 s; Bullet's 50 solver iterations leave four-wheel contact forces that
    sensitive). The
    importer's own 1 kg defaults, kept, land 0.1 to 0.4 m and 0.06 to 0.2 rad away: the tolerance tells them apart.
    Also: World's pose and velocity are the footprint's, not the centre of mass's (8.7 cm behind it)."""
    world = World(_mission(buildings=[], barricades=[], ground_patches=[]), pose(*start))
    rigid = []
    try:
        for left, right, seconds in SKID_PATTERN:
            world.set_wheel_speeds(left, right)
            for _ in range(round(seconds * 240)):
                world.step()
            s = world.state()
            assert world.position() == pytest.approx((s.x, s.y), abs=1e-12)
            rigid.append((s.x, s.y, s.psi, s.vx, s.vy, s.omega))
    finally:
        world.close()

    def within(model: list[tuple[float, ...]]) -> bool:
        return all(
            math.hypot(a[0] - b[0], a[1] - b[1]) <= 0.05 and abs(a[2] - b[2]) <= 0.06
            and math.hypot(a[3] - b[3], a[4] - b[4]) <= 0.1 and abs(a[5] - b[5]) <= 0.1
            for a, b in zip(model, rigid, strict=True)
        )

    full = _drive_full_husky(start, 1e-3)
    assert math.hypot(full[1][0] - start[0], full[1][1] - start[1]) > 5.0, "the pattern drove somewhere"
    assert within(full), f"rigid {rigid} against the whole Husky's {full}"
    assert not within(_drive_full_husky(start, 1.0)), "the importer's 1 kg frame links are told apart"


def test_rigid_husky_urdf_keeps_the_chassis_and_wheels_only(tmp_path: Path) -> None:
    import xml.etree.ElementTree as ET

    import pybullet_data

    husky = rigid_husky_urdf(Path(pybullet_data.getDataPath()) / HUSKY_URDF)
    robot = ET.fromstring(husky.urdf)
    assert sorted(link.get("name") for link in robot.findall("link")) == [
        "base_link", "front_left_wheel_link", "front_right_wheel_link", "rear_left_wheel_link", "rear_right_wheel_link"]
    assert {joint.get("type") for joint in robot.findall("joint")} == {"continuous"}
    assert not robot.findall(".//visual") and husky.chassis_height == pytest.approx(0.14493)
    broken = tmp_path / "husky.urdf"
    broken.write_text((Path(pybullet_data.getDataPath()) / HUSKY_URDF).read_text().replace(
        '<joint name="chassis_joint" type="fixed">', '<joint name="chassis_joint" type="revolute">'))
    with pytest.raises(SilError, match=r"husky\.urdf: joint 'chassis_joint': expected a fixed joint .* found 'revolute'"):
        rigid_husky_urdf(broken)
    with pytest.raises(SilError, match=r"nowhere\.urdf: cannot read the Husky URDF"):
        rigid_husky_urdf(tmp_path / "nowhere.urdf")


def test_world_builds_boxes_convex_and_concave_obstacles() -> None:
    mission = _mission(
        buildings=[
            {"name": "box", "rect": {"xmin": 10.0, "xmax": 12.0, "ymin": -1.0, "ymax": 1.0}},
            {"name": "wedge", "polygon": [[-10.0, 10.0], [-6.0, 10.0], [-8.0, 14.0]], "height": 2.0},
            {"name": "ell", "polygon": [[x - 20.0, y - 15.0] for x, y in L_SHAPE]},
        ],
    )
    world = World(mission, pose(0.0, 0.0, 0.0))
    try:
        hit = world.ray_hit((0.0, 0.0, 0.5), (20.0, 0.0, 0.5))
        assert hit is not None and hit[0] == "box" and hit[1][0] == pytest.approx(10.0, abs=0.05)
        hit = world.ray_hit((-8.0, 0.0, 0.5), (-8.0, 20.0, 0.5))
        assert hit is not None and hit[0] == "wedge" and hit[1][1] == pytest.approx(10.0, abs=0.05)
        assert world.ray_hit((-8.0, 0.0, 2.5), (-8.0, 20.0, 2.5)) is None  # above the 2 m wedge
        # The L's notch is free, its arms are solid.
        assert world.ray_hit((-18.0, -13.0, 0.5), (-18.0, -20.0, 0.5)) is not None
        notch = world.ray_hit((-17.5, -10.0, 0.5), (-17.5, -13.5, 0.5))
        assert notch is None
    finally:
        world.close()


def test_contacts_skipped_out_of_reach_are_the_contacts_pybullet_reports() -> None:
    mission = _mission(buildings=[{"name": "box", "rect": {"xmin": 3.0, "xmax": 5.0, "ymin": -1.0, "ymax": 1.0}}])
    world = World(mission, pose(0.0, 0.0, 0.0))
    try:
        seen = []
        world.set_wheel_speeds(8.0, 8.0)  # straight into the box's west face
        for _ in range(int(3.0 * world.physics_hz)):
            world.step()
            x, y = world.position()
            assert world.contacts(x, y) == world.contacts()
            seen.append(world.contacts(x, y))
        assert seen[0] == () and ("box",) in seen, "free at the start, then against the box"
    finally:
        world.close()


def test_spawn_inside_or_against_an_obstacle_is_refused() -> None:
    mission = load_mission(ROOT / "missions" / "warthog.yaml")
    with pytest.raises(SilError, match="central-building"):
        check_spawn(mission, pose(0.0, 0.0, 0.0))
    with pytest.raises(SilError, match="central-building"):
        check_spawn(mission, pose(-8.3, 0.0, 0.0))
    with pytest.raises(SilError, match=r"site\.bounds"):
        check_spawn(mission, pose(31.8, 0.0, 0.0))


def _locked_wheel_stop(world: World) -> float:
    """Distance (m) the robot slides after its wheels lock at 1.5 m/s."""
    speed = 1.5 / world.wheel_radius
    world.set_wheel_speeds(speed, speed)
    for _ in range(480):
        world.step()
    start = world.state().x
    world.set_wheel_speeds(0.0, 0.0)
    for _ in range(480):
        world.step()
    return world.state().x - start


def test_gravel_patch_lowers_the_friction_under_each_wheel() -> None:
    gravel = [
        {"name": "gravel", "rect": {"xmin": -5.0, "xmax": 5.0, "ymin": -5.0, "ymax": 5.0}, "friction": 0.3}
    ]
    on_gravel = World(_mission(buildings=[], ground_patches=gravel), pose(0.0, -15.0, 0.0))
    strip = {**gravel[0], "rect": {"xmin": -5.0, "xmax": 5.0, "ymin": -14.9, "ymax": -10.0}}
    half = World(_mission(buildings=[], ground_patches=[strip]), pose(0.0, -15.0, 0.0))
    plain = World(load_mission(ROOT / "missions" / "warthog.yaml"), pose(0.0, -15.0, 0.0))
    try:
        assert plain.wheel_friction() == (1.0, 1.0, 1.0, 1.0)
        assert on_gravel.wheel_friction() == (1.0, 1.0, 1.0, 1.0)  # the patch is elsewhere
        gravel_world = World(_mission(buildings=[], ground_patches=gravel), pose(0.0, 0.0, 0.0))
        try:
            assert gravel_world.wheel_friction() == (0.3, 0.3, 0.3, 0.3)
            # Wheel by wheel: facing east at y=-15, only the left wheels (y=-14.71) are on a patch from y=-14.9.
            assert half.wheel_friction() == (0.3, 0.3, 1.0, 1.0)
            # Braking is friction-limited: about mu g, so 0.3 slides more than three times as far as 1.0.
            assert _locked_wheel_stop(gravel_world) > 2.5 * _locked_wheel_stop(plain)
        finally:
            gravel_world.close()
    finally:
        for world in (on_gravel, half, plain):
            world.close()


def test_drive_tracks_a_commanded_turn_on_the_husky() -> None:
    mission = load_mission(ROOT / "missions" / "warthog.yaml")
    world = World(mission, pose(0.0, -15.0, 0.0))
    drive = SkidSteerDrive(
        world.wheel_radius, world.track_width, DriveLimits(1.0, 1.1, math.radians(120), math.radians(120))
    )
    try:
        v, omega = [], []
        for i in range(240 * 6):
            if i % 5 == 0:  # a 48 Hz controller on a 240 Hz world
                s = world.state()
                wheels = drive.update(1.0, 0.5, s.v, s.omega, 5 * world.dt)
                world.set_wheel_speeds(*wheels)
            world.step()
            if i >= 240 * 3:
                s = world.state()
                v.append(s.v)
                omega.append(s.omega)
        assert statistics.mean(v) == pytest.approx(1.0, abs=0.05)
        assert statistics.mean(omega) == pytest.approx(0.5, abs=0.05)
    finally:
        world.close()


def test_ardupilot_streams_asked_for_at_once_keep_their_own_schedules() -> None:
    from vcrl.sil.autopilot import MAV, ArduPilotRover

    autopilot = ArduPilotRover(geodesy=geodesy_for(None, None), noise=NO_NOISE, ekf_delay=0.0, seed=3)
    est = Estimate(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sent: dict[str, set[int]] = {"LOCAL_POSITION_NED": set(), "ATTITUDE": set()}
    autopilot.tick(0.0, est, TelemetryState.NORMAL)
    autopilot.drain()
    for msg_id in (MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAV.MAVLINK_MSG_ID_ATTITUDE):
        assert autopilot.handle_message_interval(msg_id, 25_000) == MAV.MAV_RESULT_ACCEPTED  # both at 40 Hz, at once
    parser = MAV.MAVLink(None)
    for k in range(1, 101):  # two seconds of the 50 Hz main loop
        t = k * 0.02
        autopilot.tick(t, est._replace(t=t), TelemetryState.NORMAL)
        for frame in autopilot.drain():
            (msg,) = parser.parse_buffer(frame)  # one message per frame
            if msg.get_type() in sent:
                sent[msg.get_type()].add(msg.time_boot_ms)
    position, attitude = sent["LOCAL_POSITION_NED"], sent["ATTITUDE"]
    assert len(position) == pytest.approx(80, abs=2) and len(attitude) == pytest.approx(80, abs=2)
    assert position - attitude and attitude - position, "some loop passes send only one of the two"


def test_stream_frames_are_the_bytes_pymavlink_packs_also_stuck_and_nan() -> None:
    from vcrl.sil.autopilot import MAV, ArduPilotRover

    autopilot = ArduPilotRover(geodesy=geodesy_for(None, None), noise=NO_NOISE, ekf_delay=0.0, seed=1)
    reference = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = random.Random(5)
    for k in range(200):
        t = k * 0.025
        est = Estimate(t, *(rng.uniform(-50.0, 50.0) for _ in range(13)))
        s = ned_state(est, autopilot.geodesy, nan=k % 7 == 0)
        frames = [
            (autopilot._frame(autopilot._attitude(s, est)),
             reference.attitude_encode(s.time_boot_ms, s.roll, s.pitch, s.yaw, s.rollspeed, s.pitchspeed, s.yawspeed)),
            (autopilot._frame(autopilot._local_position(s, est)),
             reference.local_position_ned_encode(s.time_boot_ms, s.x, s.y, s.z, s.vx, s.vy, 0.0)),
            (autopilot.timesync_request(k * 12_500_000), reference.timesync_encode(0, k * 12_500_000)),
        ]  # fmt: skip
        for ours, theirs in frames:
            assert ours == bytes(theirs.pack(reference)), theirs.get_type()
    # A stuck stream repeats the last good message: the same bytes again.
    autopilot.intervals = {MAV.MAVLINK_MSG_ID_ATTITUDE: 0.02}
    autopilot._next_due = {MAV.MAVLINK_MSG_ID_ATTITUDE: 0.0}
    est = Estimate(0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    autopilot.tick(0.0, est, TelemetryState.NORMAL)
    autopilot.tick(0.02, est._replace(t=0.02, psi=1.0), TelemetryState.STUCK)
    autopilot.tick(0.04, est._replace(t=0.04, psi=1.0), TelemetryState.NORMAL)
    sent = [f for f in autopilot.drain() if reference.parse_buffer(f)[0].get_type() == "ATTITUDE"]
    assert len(sent) == 3 and sent[0] == sent[1] != sent[2]


def test_setpoints_decode_as_pymavlink_decodes_them_and_hostile_bytes_still_go_through_pymavlink() -> None:
    from vcrl.runtime import wire
    from vcrl.sil.autopilot import MAV, ArduPilotRover, fast_message

    sender = MAV.MAVLink(None, srcSystem=1, srcComponent=191)
    fields = (1234, 1, 1, MAV.MAV_FRAME_BODY_NED, 0b0000_0101_1100_0111, 0.0, 0.0, 0.0, 1.5, -0.25, 0.0,
              0.0, 0.0, 0.0, 0.0, 0.5)  # fmt: skip
    for values in (fields, fields[:8] + (0.0,) * 8):  # the second truncated to its first bytes on the wire
        raw = bytes(sender.set_position_target_local_ned_encode(*values).pack(sender))
        (frame,) = wire.parse(raw).frames
        ours, theirs = fast_message(frame), MAV.MAVLink(None).parse_buffer(raw)[0]
        assert ours is not None and ours.to_dict() == theirs.to_dict()
        assert (ours.get_srcSystem(), ours.get_srcComponent(), ours.get_seq()) == (1, 191, theirs.get_seq())
    heartbeat = bytes(sender.heartbeat_encode(18, 8, 0, 0, 4).pack(sender))
    assert fast_message(wire.parse(heartbeat).frames[0]) is None, "only the control-rate setpoints take the fast path"

    autopilot = ArduPilotRover(geodesy=geodesy_for(None, None), noise=NO_NOISE, ekf_delay=0.0)
    autopilot.mode = "GUIDED"
    raw = bytes(sender.set_position_target_local_ned_encode(*fields).pack(sender))
    assert [c.accepted for c in autopilot.receive(raw, 1.0)] == [True]
    # Half a frame waits in pymavlink's stream buffer: the fast path must not jump the queue; per datagram,
    # the commands are what pymavlink alone makes of the same bytes.
    plain = MAV.MAVLink(None)
    plain.robust_parsing = True
    for datagram in (raw[:20], raw, raw[20:], raw, b"\xfd" + bytes(40), raw, raw[:-1], raw):
        expected = [m for m in plain.parse_buffer(datagram) or [] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert len(autopilot.receive(datagram, 1.1)) == len(expected)
