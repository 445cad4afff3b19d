"""The SIL vehicle over real UDP as ArduPilot Rover: each behaviour observed on the real autopilot.

Every test starts `vcrl sil-vehicle` as a subprocess and talks to it with a pymavlink
companion on 127.0.0.1; truth comes from the control socket and the truth log. Most
run the vehicle 3x faster than real time and measure on the vehicle's clock (message
time stamps, the truth log), which keeps them short and independent of the machine's
load; the companion's own rates (20 Hz setpoints) stay far above what each behaviour
needs on the vehicle's clock.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sil.conftest import (
    BODY_FRD,
    GUIDED,
    HOLD,
    LOCKSTEP,
    VELOCITY_AND_YAW_RATE,
    guided_and_armed,
    vehicle_sleep,
)

pytestmark = pytest.mark.timeout(60)
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
SPEEDUP = 4.0
FAST = ("--speedup", str(SPEEDUP), "--ekf-delay", "0", *LOCKSTEP)




def _moved(vehicle, start: dict) -> float:
    truth = vehicle.status()["truth"]
    return math.hypot(truth["x"] - start["x"], truth["y"] - start["y"])


def test_heartbeat_is_a_ground_rover_in_manual_at_one_hz(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST)
    peer = companion(vehicle)
    first = peer.wait_for("HEARTBEAT")
    vehicle_sleep(vehicle, 3.3)
    now = vehicle.status()["t"]
    beats = peer.received("HEARTBEAT")
    times = [m.time_boot_ms / 1000.0 for m in peer.received("SYSTEM_TIME")]
    assert first.type == mavlink.MAV_TYPE_GROUND_ROVER
    assert first.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert first.custom_mode == 0  # MANUAL
    assert first.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not first.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    # One heartbeat (and one SYSTEM_TIME) per second of vehicle time.
    assert len(beats) == pytest.approx(now, abs=1.5)
    assert all(g == pytest.approx(1.0, abs=0.025) for g in (b - a for a, b in itertools.pairwise(times)))


def test_streams_are_one_hz_until_asked_then_forty_hz_is_the_cap(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST)
    peer = companion(vehicle)
    peer.wait_for("LOCAL_POSITION_NED")
    vehicle_sleep(vehicle, 3.2)
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert peer.count_stamped(kind, 1.0, 3.0) == 2, f"{kind} is 1 Hz until asked"
    assert peer.set_interval(ATTITUDE, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.set_interval(LOCAL_POSITION_NED, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    asked = vehicle.status()["t"] + 0.1
    vehicle_sleep(vehicle, 2.2)
    assert peer.count_stamped("LOCAL_POSITION_NED", asked, asked + 2.0) == pytest.approx(80, abs=2)
    assert peer.count_stamped("ATTITUDE", asked, asked + 2.0) == pytest.approx(80, abs=2)
    since = time.monotonic()
    assert peer.set_interval(LOCAL_POSITION_NED, 50.0) == mavlink.MAV_RESULT_DENIED
    assert "too fast" in peer.wait_for("STATUSTEXT", since=since).text
    denied = vehicle.status()["t"] + 0.1
    vehicle_sleep(vehicle, 1.2)
    assert peer.count_stamped("LOCAL_POSITION_NED", denied, denied + 1.0) == pytest.approx(40, abs=1), (
        "denied leaves the rate alone"
    )
    assert peer.count_stamped("GLOBAL_POSITION_INT", asked, denied + 1.0) <= 4, (
        "streams not asked for stay at 1 Hz"
    )


def test_position_and_attitude_come_in_separate_datagrams(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST)
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    assert peer.set_interval(LOCAL_POSITION_NED, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.set_interval(ATTITUDE, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    vehicle_sleep(vehicle, 1.0)
    assert len(peer.received("ATTITUDE")) > 30 and len(peer.received("LOCAL_POSITION_NED")) > 30
    assert set(peer.frames_per_datagram) == {1}, "one MAVLink frame per datagram, as ArduPilot sends them"


def test_odometry_is_not_an_ardupilot_message(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST)
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    since = time.monotonic()
    assert peer.set_interval(mavlink.MAVLINK_MSG_ID_ODOMETRY, 20.0) == mavlink.MAV_RESULT_DENIED
    text = peer.wait_for("STATUSTEXT", since=since)
    assert text.text == "No ap_message for mavlink id (331)"
    vehicle_sleep(vehicle, 1.5)
    assert peer.received("ODOMETRY") == []


def test_arming_and_guided_wait_for_the_ekf_then_modes_switch(start_vehicle, companion) -> None:
    # Lockstep at real-time pace: the 6 s without an EKF leave the companion time on any load.
    vehicle = start_vehicle("--speedup", "1", "--ekf-delay", "6", *LOCKSTEP)
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    since = time.monotonic()
    assert peer.arm() == mavlink.MAV_RESULT_FAILED
    assert peer.wait_for("STATUSTEXT", since=since).text.startswith("PreArm")
    assert peer.set_mode(GUIDED) == mavlink.MAV_RESULT_FAILED
    assert vehicle.status()["t"] < 6.0, "the test was too slow to see the EKF not ready"
    guided_and_armed(peer, timeout=20.0)
    beat = peer.wait_for(
        "HEARTBEAT", lambda m: m.custom_mode == GUIDED and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    )
    assert beat.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert peer.wait_for("GPS_GLOBAL_ORIGIN").latitude != 0
    assert min(m.time_boot_ms for m in peer.received("LOCAL_POSITION_NED")) >= 6000, (
        "no position before the EKF has an origin"
    )
    # The SET_MODE message works too, acknowledged with its own message id.
    since = time.monotonic()
    peer.send(peer.mav.set_mode_encode(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD))
    ack = peer.wait_for("COMMAND_ACK", lambda m: m.command == mavlink.MAVLINK_MSG_ID_SET_MODE, since=since)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert vehicle.status()["mode"] == "HOLD"
    assert peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    vehicle.stop()
    assert [e["event"] for e in vehicle.records("event") if e["event"] in ("mode", "armed", "disarmed")] == [
        "mode", "armed", "mode", "disarmed"
    ]  # fmt: skip


def test_no_motion_unless_guided_and_armed(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0")
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT", lambda m: m.system_status != mavlink.MAV_STATE_BOOT)
    start = vehicle.status()["truth"]
    peer.stream(lambda: peer.velocity(1.0), hz=20)
    assert peer.arm() == mavlink.MAV_RESULT_ACCEPTED  # armed in MANUAL
    vehicle_sleep(vehicle, 2.0)
    assert _moved(vehicle, start) < 0.02
    assert peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.set_mode(GUIDED) == mavlink.MAV_RESULT_ACCEPTED  # GUIDED, disarmed
    vehicle_sleep(vehicle, 2.0)
    assert _moved(vehicle, start) < 0.02
    assert peer.arm() == mavlink.MAV_RESULT_ACCEPTED
    vehicle_sleep(vehicle, 2.0)
    assert _moved(vehicle, start) > 0.8
    vehicle.stop()
    commands = vehicle.records("command")
    assert any(not c["accepted"] and "GUIDED" in c["reason"] for c in commands)
    assert any(c["accepted"] for c in commands)


def test_acceleration_bits_are_rejected_with_a_statustext(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0")
    peer = companion(vehicle)
    guided_and_armed(peer)
    start = vehicle.status()["truth"]
    since = time.monotonic()
    with_acceleration = VELOCITY_AND_YAW_RATE & ~0b111000000
    peer.stream(lambda: peer.velocity(1.0, mask=with_acceleration), hz=20)
    text = peer.wait_for("STATUSTEXT", since=since)
    assert text.text == "set ACC_IGNORE in mask"
    assert text.severity == mavlink.MAV_SEVERITY_WARNING
    vehicle_sleep(vehicle, 2.0)
    assert _moved(vehicle, start) < 0.02


def test_body_frd_frame_is_silently_ignored(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0")
    peer = companion(vehicle)
    guided_and_armed(peer)
    start = vehicle.status()["truth"]
    since = time.monotonic()
    peer.stream(lambda: peer.velocity(1.0, frame=BODY_FRD), hz=20)
    vehicle_sleep(vehicle, 2.0)
    assert _moved(vehicle, start) < 0.02
    assert peer.received("STATUSTEXT", since) == []
    vehicle.stop()
    commands = vehicle.records("command")
    assert commands and all(not c["accepted"] and c["reason"] == "frame 12 ignored" for c in commands)


def test_speed_is_the_vector_length_capped_at_wp_speed_with_the_sign_of_vx(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0", "--noise", "none", "--param", "WP_SPEED=1.2")
    peer = companion(vehicle)
    guided_and_armed(peer)

    def settled_speed(vx: float, vy: float) -> float:
        peer.stream(lambda: peer.velocity(vx, vy=vy), hz=20)
        vehicle_sleep(vehicle, 2.5)  # past the 1 m/s^2 ramp (and a reversal's 1.1 m/s^2 stop)
        speeds = []
        for _ in range(5):
            speeds.append(vehicle.status()["truth"]["v"])
            time.sleep(0.02)
        return statistics.mean(speeds)

    assert settled_speed(3.0, 0.0) == pytest.approx(1.2, abs=0.06)
    assert settled_speed(0.6, 0.8) == pytest.approx(1.0, abs=0.06)  # |(vx, vy)|, not vx
    assert settled_speed(-0.5, 0.0) == pytest.approx(-0.5, abs=0.06)


def test_guided_timeout_holds_three_seconds_then_ramps_down(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=-20,-15,0", "--noise", "none")
    peer = companion(vehicle)
    guided_and_armed(peer)
    peer.stream(lambda: peer.velocity(1.0), hz=30)
    vehicle_sleep(vehicle, 3.0)
    peer.stream(None)
    since = time.monotonic()
    text = peer.wait_for("STATUSTEXT", since=since, timeout=3.0)
    assert text.text == "target not received last 3secs, stopping"
    vehicle_sleep(vehicle, 2.0)
    vehicle.stop()
    last_command = max(c["t"] for c in vehicle.records("command"))
    timeout = vehicle.events("guided_timeout")[0]["t"]
    assert 3.0 < timeout - last_command <= 3.03
    states = vehicle.records("state")
    held = [s["v"] for s in states if last_command <= s["t"] <= timeout]
    assert min(held) > 0.97, "the last command is held until the timeout"
    ramp = [(s["t"], s["v"]) for s in states if s["t"] > timeout and 0.2 <= s["v"] <= 0.8]
    slope = (ramp[-1][1] - ramp[0][1]) / (ramp[-1][0] - ramp[0][0])
    assert -slope == pytest.approx(1.1, abs=0.2)
    assert abs(states[-1]["v"]) < 0.05


def test_left_turn_command_turns_counter_clockwise_in_the_site_frame(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0", "--noise", "none")
    peer = companion(vehicle)
    guided_and_armed(peer)
    assert peer.set_interval(ATTITUDE, 20.0) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.set_interval(LOCAL_POSITION_NED, 20.0) == mavlink.MAV_RESULT_ACCEPTED
    since = time.monotonic()
    # A left turn: omega = +0.5 rad/s in the site frame (ENU) is yaw_rate = -0.5 about z down.
    peer.stream(lambda: peer.velocity(1.0, -0.5), hz=20)
    vehicle_sleep(vehicle, 5.0)
    peer.stream(None)
    attitude = peer.received("ATTITUDE", since)
    position = peer.received("LOCAL_POSITION_NED", since)
    vehicle.stop()
    states = [s for s in vehicle.records("state") if s["armed"]]
    assert states[-1]["psi"] - states[0]["psi"] > 1.5, "counter-clockwise: the site heading grows"
    assert states[-1]["y"] - states[0]["y"] > 1.0, "starting east, a left turn goes north"
    assert attitude[-1].yaw < attitude[0].yaw - 1.5, "NED yaw (clockwise from north) shrinks"
    assert statistics.mean(m.yawspeed for m in attitude[-10:]) == pytest.approx(-0.5, abs=0.08)
    assert position[-1].x > position[0].x + 1.0, "north is x in NED"
    # Tracking of the commanded (1 m/s, 0.5 rad/s) once settled.
    settled = [s for s in states if s["t"] > states[0]["t"] + 2.0]
    assert statistics.mean(s["v"] for s in settled) == pytest.approx(1.0, abs=0.05)
    assert statistics.mean(s["omega"] for s in settled) == pytest.approx(0.5, abs=0.05)


def test_set_attitude_target_drives_thrust_times_wp_speed(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=0,-15,0", "--noise", "none")
    peer = companion(vehicle)
    guided_and_armed(peer)
    peer.stream(
        lambda: peer.mav.set_attitude_target_encode(0, 1, 1, 0x83, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, -0.3, 0.4),
        hz=20,
    )
    vehicle_sleep(vehicle, 4.0)
    truth = vehicle.status()["truth"]
    assert truth["v"] == pytest.approx(0.8, abs=0.08)  # 0.4 x WP_SPEED 2.0
    assert truth["omega"] == pytest.approx(0.3, abs=0.1)


def test_collision_with_a_building_stops_the_robot(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--spawn=-10,0,0", "--noise", "none")
    peer = companion(vehicle)
    guided_and_armed(peer)
    peer.stream(lambda: peer.velocity(1.0), hz=20)
    vehicle_sleep(vehicle, 5.0)  # 1.5 m to the wall, then pushing against it
    status = vehicle.status()
    peer.stream(None)
    vehicle.stop()
    assert status["contacts"] == ["central-building"]
    assert status["truth"]["x"] < -8.0 - 0.45, "the chassis stays outside the wall"
    collisions = vehicle.events("collision")
    assert collisions and collisions[0]["obstacle"] == "central-building"
    pushing = [s for s in vehicle.records("state") if s["t"] > collisions[0]["t"] + 1.0 and s["contacts"]]
    assert pushing and max(abs(s["v"]) for s in pushing) < 0.1, "commanded forward, yet stopped by the wall"
