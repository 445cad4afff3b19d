"""The MAVLink link against a pymavlink peer over real UDP sockets on 127.0.0.1."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.runtime.mavlink_peer import AutopilotPeer, mavlink
from vcrl.core.errors import ConfigError
from vcrl.core.frames import FrameTransform, local_offset, yaw_ned_from_enu
from vcrl.runtime.link import (
    ARDUPILOT_VELOCITY_MASK,
    COMPANION_COMPONENT,
    PX4_VELOCITY_MASK,
    LinkConfig,
    MavlinkLink,
    Profile,
    SiteAnchor,
    load_signing_key,
)
from vcrl.runtime.signing import SignatureCheck
from vcrl.runtime.telemetry import MonotonicClock, VehicleClock, lockstep_boot_ms
from vcrl.runtime.transport import Endpoint, parse_url

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def wait_until(predicate: Callable[[], bool], link: MavlinkLink | None = None, timeout: float = 10.0) -> None:
    """Until `predicate()`; the bound is generous for a loaded machine (only a failure waits it out)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if link is not None:
            link.wait(0.005)
        else:
            time.sleep(0.002)
        if predicate():
            return
    raise AssertionError("condition not met in time")


def recv(peer: AutopilotPeer, kind: str, timeout: float = 10.0) -> Any:
    msg = peer.conn.recv_match(type=kind, blocking=True, timeout=timeout)
    assert msg is not None, f"no {kind} from the link"
    return msg


@pytest.fixture
def peer() -> Iterator[AutopilotPeer]:
    with AutopilotPeer() as p:
        yield p


def connect(peer: AutopilotPeer, **config: Any) -> MavlinkLink:
    link = MavlinkLink(LinkConfig(url=peer.url, **config), MonotonicClock())
    link.open()
    recv(peer, "HEARTBEAT")  # the peer now knows where the link is
    return link


def send_pose(peer: AutopilotPeer, boot_ms: int, north: float, east: float, yaw: float, *, vn: float = 0.0,
              ve: float = 0.0, yaw_rate: float = 0.0, mav: Any = None) -> None:
    mav = mav or peer.conn.mav
    mav.local_position_ned_send(boot_ms, north, east, 0.0, vn, ve, 0.0)
    mav.attitude_send(boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)


def test_heartbeat_identifies_a_companion_computer_on_mavlink2_at_1hz(peer: AutopilotPeer) -> None:
    link = MavlinkLink(LinkConfig(url=peer.url, system_id=7), MonotonicClock())
    link.open()
    hb = recv(peer, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (7, COMPANION_COMPONENT)
    assert hb.get_msgbuf()[0] == 253  # MAVLink 2 magic
    opened = link.clock.now()
    link.service(opened + 0.5)
    assert peer.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1) is None
    link.service(opened + 1.0)
    assert recv(peer, "HEARTBEAT").get_srcSystem() == 7
    link.close()


def test_ardupilot_command_roundtrip_frame_mask_and_sign(peer: AutopilotPeer) -> None:
    link = connect(peer)
    for v, omega in ((1.25, 0.4), (0.0, -0.75), (2.0, 0.0)):
        link.send(0.0, v, omega)
        msg = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
        assert msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED == 8
        assert msg.type_mask == ARDUPILOT_VELOCITY_MASK == 1511
        assert (msg.target_system, msg.target_component) == (1, 1)
        assert (msg.vy, msg.vz) == (0.0, 0.0)
        # Decoded back into the runtime's convention it is the same command (float32 on the wire).
        assert msg.vx == np.float32(v)
        assert -msg.yaw_rate == np.float32(omega)
        assert math.copysign(1.0, msg.yaw_rate) == -math.copysign(1.0, omega) or omega == 0.0
    link.stop(0.0)
    msg = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
    assert (msg.vx, msg.yaw_rate, msg.type_mask) == (0.0, 0.0, 1511)
    link.close()


def test_telemetry_is_converted_to_the_site_frame_with_arrival_stamps(peer: AutopilotPeer) -> None:
    offset = FrameTransform(100.0, -50.0, 0.5)
    link = connect(peer, placement=offset)
    before = link.clock.now()
    # Facing north-east (NED yaw pi/4), moving forward at 2 m/s, turning left at 0.3 rad/s.
    speed, yaw = 2.0, math.pi / 4
    send_pose(peer, 1500, 3.0, 4.0, yaw, vn=speed * math.cos(yaw), ve=speed * math.sin(yaw), yaw_rate=-0.3)
    wait_until(lambda: link.latest() is not None, link)
    t = link.latest()
    assert t is not None
    x, y, psi = offset.local_to_site(4.0, 3.0, math.pi / 4)  # local ENU: east 4, north 3, heading pi/4
    assert (t.x, t.y) == pytest.approx((x, y), abs=1e-6)
    assert t.psi == pytest.approx(psi, abs=1e-6)
    assert t.v == pytest.approx(speed, abs=1e-6)
    assert t.omega == pytest.approx(0.3, abs=1e-6)
    assert t.stamp == 1.5
    assert before <= t.received <= link.clock.now()
    link.close()


def test_repeated_and_reordered_samples_are_dropped(peer: AutopilotPeer) -> None:
    link = connect(peer)
    send_pose(peer, 2000, 1.0, 0.0, 0.0)
    wait_until(lambda: link.latest() is not None, link)
    first = link.latest()
    send_pose(peer, 2000, 9.0, 9.0, 0.0)  # same autopilot time: a repeat
    send_pose(peer, 1990, 9.0, 9.0, 0.0)  # older: reordered
    wait_until(lambda: link.counters.dropped_samples >= 4, link)
    assert link.latest() is first
    send_pose(peer, 2010, 2.0, 0.0, 0.0)
    wait_until(lambda: link.latest() is not first, link)
    latest = link.latest()
    assert latest is not None and latest.y == 2.0
    link.close()


def test_input_from_another_system_or_component_is_ignored(peer: AutopilotPeer) -> None:
    link = connect(peer)
    for system_id, component_id in ((2, 1), (1, 2)):
        # Through the autopilot's own socket, as a router forwarding other systems' traffic would.
        intruder = mavlink.MAVLink(peer.conn, srcSystem=system_id, srcComponent=component_id)
        intruder.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 15, 0)
        send_pose(peer, 0, 0.0, 0.0, 0.0, mav=intruder)
        wait_until(lambda: link.counters.foreign >= 3, link)
        link.counters.foreign = 0
    assert link.latest() is None and link.vehicle() is None
    link.close()


def test_vehicle_status_and_stream_requests(peer: AutopilotPeer) -> None:
    link = connect(peer, telemetry_hz=50.0)  # ArduPilot denies 50 Hz: the link asks for 40
    peer.step()  # heartbeat out
    wait_until(lambda: link.vehicle() is not None, link)
    vehicle = link.vehicle()
    assert vehicle is not None and (vehicle.mode, vehicle.armed, vehicle.custom_mode) == ("GUIDED", True, 15)
    requests = [recv(peer, "COMMAND_LONG") for _ in range(2)]
    assert {(r.command, int(r.param1), r.param2) for r in requests} == {
        (511, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 25000.0),
        (511, mavlink.MAVLINK_MSG_ID_ATTITUDE, 25000.0),
    }
    # No stream arrives at the asked rate: the link asks again after its check window.
    link.service(link.clock.now() + 2.5)
    again = [recv(peer, "COMMAND_LONG") for _ in range(2)]
    assert {int(r.param1) for r in again} == {32, 30}
    link.close()


@pytest.mark.parametrize("listen", [False, True], ids=["udpout", "udpin"])
def test_a_left_turn_stays_a_left_turn_end_to_end(listen: bool) -> None:
    """Closed loop in lockstep: the link ticks at 80 Hz on the peer's simulated clock, as the daemon's
    `--clock vehicle` loop does, so the turn's size is exact however loaded the machine is. Either
    side may listen: with udpin the peer's beacons are the first datagrams the link hears."""
    import socket

    from vcrl.runtime.loop import LockstepLoop
    port = None
    if listen:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
    clock = VehicleClock()
    with AutopilotPeer(lockstep_hz=80.0, daemon_port=port).start() as peer:
        link = MavlinkLink(LinkConfig(url=peer.url), clock)
        link.on_time = clock.observe
        link.open()
        loop = LockstepLoop(80.0, clock, link, idle=link.wait_input)
        loop.start()
        start = turned = None
        turning_since = 0.0
        for _ in range(800):  # 10 s of simulated time at most
            loop.wait()
            link.poll()
            now = clock.now()
            link.service(now)  # heartbeat, stream requests (40 Hz once asked)
            if start is None:
                sample = link.latest()
                if sample is None or link.vehicle() is None:
                    link.send(now, 0.0, 0.0)
                    continue
                start, turning_since = sample, now
            if now - turning_since >= 0.5:
                turned = link.latest()
                break
            link.send(now, 0.5, 0.6)  # forward and left
        link.close()
    assert start is not None and turned is not None, "no telemetry in 10 s of simulated time"
    # The autopilot turned from the first command's tick to the sample's own time (time_boot_ms).
    assert turned.psi - start.psi == pytest.approx(0.6 * (turned.stamp - turning_since), abs=2e-3)
    assert turned.psi - start.psi == pytest.approx(0.6 * 0.5, abs=0.03)  # counter-clockwise in the site frame
    assert turned.omega == pytest.approx(0.6, abs=1e-6)
    # Facing east (psi 0) and turning left, the robot drifts north (+y).
    assert turned.y > start.y
    assert loop.free_runs == 0 and peer.lockstep.timeouts == 0


def test_signing_accepts_the_key_and_rejects_unsigned_or_wrongly_signed_input() -> None:
    with AutopilotPeer(signing_key=KEY) as good, AutopilotPeer() as unsigned, AutopilotPeer(signing_key=OTHER_KEY) as wrong:
        for peer, accepted in ((good, True), (unsigned, False), (wrong, False)):
            link = MavlinkLink(LinkConfig(url=peer.url, signing_key=KEY), MonotonicClock())
            link.open()
            hb = recv(peer, "HEARTBEAT") if peer is not wrong else None
            if peer is good:
                assert hb is not None and hb.get_signed()  # our output is signed
            if peer is wrong:
                time.sleep(0.05)
                peer.conn.recv_msg()  # learn the link's address (its signature fails here, that is fine)
            for i in range(3):
                send_pose(peer, 1000 + 10 * i, 1.0, 2.0, 0.0)
            if accepted:
                wait_until(lambda link=link: link.latest() is not None, link)  # type: ignore[misc]
            else:
                wait_until(lambda link=link: link.counters.bad >= 6, link)  # type: ignore[misc]
                assert link.latest() is None and link.counters.received == 0
                assert link.signing is not None
                rejected = SignatureCheck.UNSIGNED if peer is unsigned else SignatureCheck.BAD_SIGNATURE
                assert link.signing.counts[rejected] >= 6
            link.close()


def test_px4_odometry_and_velocity_vector_along_the_commanded_heading(peer: AutopilotPeer) -> None:
    link = connect(peer, profile=Profile.PX4)
    yaw_ned = 0.3
    q = (math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2))
    peer.conn.mav.odometry_send(
        2_000_000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 5.0, 6.0, 0.0, q, 1.5, 0.0, 0.0,
        0.0, 0.0, -0.2, [math.nan] * 21, [math.nan] * 21,
    )  # fmt: skip
    wait_until(lambda: link.latest() is not None, link)
    t = link.latest()
    assert t is not None
    assert (t.x, t.y, t.psi) == pytest.approx((6.0, 5.0, yaw_ned_from_enu(yaw_ned)))
    assert (t.v, t.omega, t.stamp) == pytest.approx((1.5, 0.2, 2.0))
    link.send(0.0, 1.0, 0.5)  # left at 0.5 rad/s: aim 0.5 rad counter-clockwise of the heading
    msg = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
    assert (msg.coordinate_frame, msg.type_mask) == (mavlink.MAV_FRAME_LOCAL_NED, PX4_VELOCITY_MASK)
    heading_ned = math.atan2(msg.vy, msg.vx)
    assert heading_ned == pytest.approx(yaw_ned - 0.5, abs=1e-6)
    assert math.hypot(msg.vx, msg.vy) == pytest.approx(1.0, abs=1e-6)
    link.close()


def test_geodetic_anchor_places_the_site_once_the_ekf_origin_is_known() -> None:
    origin = (47.3970, 8.5440)
    anchor = SiteAnchor(47.3977, 8.5456, 0.0)
    with AutopilotPeer(origin=origin) as peer:
        link = connect(peer, placement=anchor)
        peer.step()
        wait_until(lambda: link.vehicle() is not None, link)
        send_pose(peer, 1000, 10.0, 20.0, 0.0)
        wait_until(lambda: link.counters.per_type.get("ATTITUDE", 0) >= 1, link)
        assert link.latest() is None  # no origin yet: no telemetry rather than a misplaced one
        link.service(link.clock.now() + 1.0)  # asks for GPS_GLOBAL_ORIGIN
        wait_until(lambda: (peer.step() or True) and any(r[0] == 512 for r in peer.requests), link)
        wait_until(lambda: link.counters.per_type.get("GPS_GLOBAL_ORIGIN", 0) >= 1, link)
        send_pose(peer, 1010, 10.0, 20.0, 0.0)
        wait_until(lambda: link.latest() is not None, link)
        t = link.latest()
        assert t is not None
        east, north = local_offset(*anchor[:2], *origin)
        assert (t.x, t.y) == pytest.approx((20.0 - east, 10.0 - north), abs=0.02)  # origin rounded to 1e-7 deg
        link.close()


def test_statustext_becomes_a_notice(peer: AutopilotPeer) -> None:
    link = connect(peer)
    peer.conn.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, b"set ACC_IGNORE in mask")
    wait_until(lambda: any(n.kind == "statustext" for n in link.notices), link)
    assert any(n.text == "set ACC_IGNORE in mask" for n in link.notices)
    link.close()


def test_connection_urls() -> None:
    assert parse_url("udpin:0.0.0.0:14550") == Endpoint("udpin", "0.0.0.0", 14550)
    assert parse_url("serial:/dev/ttyACM0:921600") == Endpoint("serial", "/dev/ttyACM0", 921600)
    assert parse_url("serial:/dev/ttyACM0") == Endpoint("serial", "/dev/ttyACM0", 115200)
    for bad in ("udp:1.2.3.4", "14550", "tcp:host", "serial:", "udpout:127.0.0.1:99999", "udpout:127.0.0.1:0",
                "serial:/dev/ttyS0:fast"):
        with pytest.raises(ConfigError, match="--connect"):
            parse_url(bad)


def test_signing_key_files(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex() + "\n")
    assert load_signing_key(raw) == KEY == load_signing_key(hexed)
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    with pytest.raises(ConfigError, match=r"short\.key"):
        load_signing_key(short)
    with pytest.raises(ConfigError, match=r"missing\.key"):
        load_signing_key(tmp_path / "missing.key")


def test_a_denied_rate_is_asked_again_at_half(peer: AutopilotPeer) -> None:
    link = connect(peer, telemetry_hz=40.0)
    peer.intervals = {}  # this autopilot denies every stream request
    peer.step()
    wait_until(lambda: link.vehicle() is not None, link)
    peer.step()  # answers both requests with DENIED
    wait_until(lambda: link.counters.acks >= 2, link)
    link.service(link.clock.now())
    asked = [n.text for n in link.notices if n.kind == "stream_request"]
    assert asked == ["LOCAL_POSITION_NED at 40 Hz", "ATTITUDE at 40 Hz", "LOCAL_POSITION_NED at 20 Hz", "ATTITUDE at 20 Hz"]
    denials = [n.text for n in link.notices if n.kind == "command_ack"]
    assert len(denials) == 1 and "refuses a telemetry rate" in denials[0]  # two DENIED acks, said once


def test_stream_requests_are_bounded_when_the_autopilot_denies_them_all(peer: AutopilotPeer) -> None:
    from vcrl.runtime.link import MAX_STREAM_REQUESTS

    link = connect(peer, telemetry_hz=40.0)
    peer.intervals = {}  # denies every request, as ArduPilot does for --profile px4's ODOMETRY
    peer.step()
    wait_until(lambda: link.vehicle() is not None, link)
    now = link.clock.now()
    for k in range(40):  # 80 s of the link's periodic duties, with the denials coming back
        peer.step()
        link.wait(0.002)
        link.service(now + 2.0 * (k + 1))
    assert link.counters.stream_requests == 2 * MAX_STREAM_REQUESTS
    assert sum("asking no more" in n.text for n in link.notices) == 2
    link.close()


@pytest.mark.parametrize("transport", ["udpin", "tcp"])
def test_udpin_and_tcp_transports_carry_telemetry_and_commands(transport: str) -> None:
    import socket

    from pymavlink import mavutil

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if transport == "udpin" else socket.SOCK_STREAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    if transport == "udpin":  # the runtime listens, the autopilot sends first
        link = MavlinkLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), MonotonicClock())
        link.open()
        autopilot = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    else:  # the autopilot (e.g. SITL) listens on TCP
        autopilot = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1)
        link = MavlinkLink(LinkConfig(url=f"tcp:127.0.0.1:{port}"), MonotonicClock())
        link.open()
        wait_until(lambda: (autopilot.recv_msg() or True) and autopilot.port is not None)  # accepted
    autopilot.mav.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1 | 128, 15, 4)
    autopilot.mav.local_position_ned_send(100, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)
    autopilot.mav.attitude_send(100, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    wait_until(lambda: link.latest() is not None and link.vehicle() is not None, link)
    link.send(0.0, 0.7, -0.2)
    msg = autopilot.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=10.0)
    assert msg is not None and msg.vx == np.float32(0.7) and msg.yaw_rate == np.float32(0.2)
    link.close()
    autopilot.close()



def _lockstep_link(peer: AutopilotPeer) -> tuple[VehicleClock, MavlinkLink]:
    """A link on the vehicle's clock (its TIMESYNC requests are the beacons), open and heard by `peer`."""
    clock = VehicleClock()
    link = MavlinkLink(LinkConfig(url=peer.url), clock)
    link.on_time = clock.observe
    link.open()
    recv(peer, "HEARTBEAT")
    return clock, link

def test_timesync_requests_are_the_lockstep_clock_and_each_is_answered_after_its_tick(peer: AutopilotPeer) -> None:
    clock, link = _lockstep_link(peer)
    peer.conn.mav.timesync_send(0, 1_250_000_000)  # a request: tc1 = 0, ts1 = the vehicle's time in ns
    wait_until(lambda: link.beacon() is not None, link)
    assert link.beacon() == pytest.approx(1.25) and clock.now() == pytest.approx(1.25)
    assert peer.conn.recv_match(type="TIMESYNC", blocking=True, timeout=0.2) is None, "no answer before the tick"
    link.tick_done()
    link.tick_done()  # once per beacon
    answer = recv(peer, "TIMESYNC")
    assert (answer.tc1, answer.ts1) == (1_250_000_000, 1_250_000_000)
    assert peer.conn.recv_match(type="TIMESYNC", blocking=True, timeout=0.2) is None
    peer.conn.mav.timesync_send(0, 1_250_000_000)  # the vehicle lost the answer and asks again
    wait_until(lambda: link.counters.per_type.get("TIMESYNC") == 2, link)
    assert recv(peer, "TIMESYNC").ts1 == 1_250_000_000, "a repeated request is answered at once"
    peer.conn.mav.timesync_send(7, 5)  # someone's answer, not a request: no time in it
    peer.conn.mav.timesync_send(0, 2_500_000_000)
    wait_until(lambda: link.beacon() == pytest.approx(2.5), link)
    assert clock.now() == pytest.approx(2.5) and clock.beacons == 2
    link.close()


def test_a_lockstep_command_stamped_with_its_beacon_is_the_answer_and_a_tick_without_one_is_answered(
        peer: AutopilotPeer) -> None:
    clock, link = _lockstep_link(peer)
    peer.conn.mav.timesync_send(0, 1_262_500_000)
    wait_until(lambda: link.beacon() is not None, link)
    link.send(clock.now(), 0.5, 0.0)
    command = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
    assert command.time_boot_ms == lockstep_boot_ms(1_262_500_000) == 1262
    link.tick_done()
    assert peer.conn.recv_match(type="TIMESYNC", blocking=True, timeout=0.2) is None, "the command was the answer"
    peer.conn.mav.timesync_send(0, 1_262_500_000)  # the vehicle lost it and asks again
    wait_until(lambda: link.counters.per_type.get("TIMESYNC") == 2, link)
    assert recv(peer, "TIMESYNC").ts1 == 1_262_500_000, "a repeat is answered at once"
    peer.conn.mav.timesync_send(0, 1_275_000_000)
    wait_until(lambda: link.beacon() == pytest.approx(1.275), link)
    link.tick_done()  # a tick that commanded nothing
    assert recv(peer, "TIMESYNC").ts1 == 1_275_000_000
    link.close()


def test_lockstep_boot_ms_is_the_stamp_of_a_command_sent_at_the_beacons_time() -> None:
    """The vehicle reads the tick's answer from the command's time_boot_ms: the helper must give the
    link's own stamp (its clock since open, at the beacon's time) for every control rate's beacons."""
    for hz in (80, 50, 60, 100, 240):
        clock = VehicleClock()
        link = MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9"), clock)
        for k in range(0, 200_000, 37):
            ns = k * 1_000_000_000 // hz
            clock.observe(ns * 1e-9)
            assert link._boot_ms() == lockstep_boot_ms(ns), (hz, k)
    assert lockstep_boot_ms(2**32 * 1_000_000 + 5_000_000) == 5, "wraps like time_boot_ms"


def test_an_answer_at_time_zero_is_not_mistaken_for_a_request(peer: AutopilotPeer) -> None:
    _, link = _lockstep_link(peer)
    peer.conn.mav.timesync_send(0, 0)
    wait_until(lambda: link.beacon() is not None, link)
    link.tick_done()
    answer = recv(peer, "TIMESYNC")
    assert answer.tc1 != 0 and answer.ts1 == 0
    link.close()


def test_mode_names_are_pymavlinks_for_both_profiles() -> None:
    """`mode_name` stands in for mavutil.mode_string_v10 (the daemon does not import mavutil): same names."""
    import itertools

    from pymavlink import mavutil

    from vcrl.runtime.link import mode_name
    from vcrl.runtime.wire import Heartbeat

    types = (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_TYPE_SURFACE_BOAT)
    ardupilot = itertools.product(types, [mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA], [0, 1, 129, 128 | 1], range(20))
    px4_modes = [(sub << 24) | (main << 16) for main in range(10) for sub in range(10)]
    px4 = itertools.product(types, [mavlink.MAV_AUTOPILOT_PX4], [0, 1, 129], px4_modes)
    checked = 0
    for kind, autopilot, base_mode, custom_mode in itertools.chain(ardupilot, px4):
        msg = Heartbeat(kind, autopilot, base_mode, custom_mode, 4)
        assert mode_name(msg) == mavutil.mode_string_v10(msg), msg
        checked += 1
    assert checked > 300
    assert mode_name(Heartbeat(10, 3, 129, 15, 4)) == "GUIDED" and mode_name(Heartbeat(10, 12, 1, 6 << 16, 4)) == "OFFBOARD"
