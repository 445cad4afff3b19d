"""The SIL vehicle's faults, link impairments, noisy telemetry, control socket and process life."""

from __future__ import annotations

import json
import math
import signal
import socket
import statistics
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sil.conftest import LOCKSTEP, MISSION, ROOT, Companion, guided_and_armed, vehicle_sleep

pytestmark = pytest.mark.timeout(60)
SPEEDUP = 4.0
FAST = ("--speedup", str(SPEEDUP), "--ekf-delay", "0", *LOCKSTEP)
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED




def _driving(start_vehicle, companion, *args: str):
    """A vehicle in GUIDED, armed, driving at 1 m/s, with LOCAL_POSITION_NED at 40 Hz."""
    vehicle = start_vehicle(*FAST, "--spawn=-20,-15,0", *args)
    peer = companion(vehicle)
    guided_and_armed(peer)
    assert peer.set_interval(LOCAL_POSITION_NED, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    peer.stream(lambda: peer.velocity(1.0), hz=30)
    vehicle_sleep(vehicle, 1.0)
    return vehicle, peer


def _stamps(peer, kind: str, start: float, end: float) -> list:
    """Messages stamped in [start, end) s, taken in the whole milliseconds inside the window:
    time_boot_ms truncates, so a message sent just after `end` can carry a stamp just before it."""
    first, stop = math.ceil(start * 1000.0), math.floor(end * 1000.0)
    return [m for m in peer.received(kind) if first <= m.time_boot_ms < stop]


def test_freeze_stops_state_streams_and_the_stop_latency_is_measured(start_vehicle, companion) -> None:
    vehicle, peer = _driving(start_vehicle, companion)
    onset = vehicle.status()["t"] + 1.0
    # The companion reacts at the fault's onset, on the vehicle's clock: zero velocity from then on.
    peer.stream_from(onset, lambda: peer.velocity(0.0), hz=30)
    fault = vehicle.fault("freeze", duration=2.0, at=onset)
    vehicle_sleep(vehicle, 4.0)
    start, end = fault["start"], fault["end"]
    assert end - start == pytest.approx(2.0)
    assert _stamps(peer, "LOCAL_POSITION_NED", start, end) == []
    assert _stamps(peer, "ATTITUDE", start, end) == []
    assert len(_stamps(peer, "SYSTEM_TIME", start, end)) == 2, (
        "the link is alive: only the state streams stop"
    )
    assert _stamps(peer, "LOCAL_POSITION_NED", end, end + 0.5), "and they come back"
    record = vehicle.status()["faults"][0]
    assert record["motion_after_stop"] == 0
    vehicle.stop()
    # The stop latency is the arrival of the first zero setpoint after the fault's start.
    first_stop = min(c["t"] for c in vehicle.records("command") if c["t"] >= start and c["speed"] == 0.0)
    assert record["first_zero_command"] == first_stop
    assert record["stop_latency"] == pytest.approx(first_stop - start)
    assert 0.0 <= record["stop_latency"] < 2.0 / 30.0, "the first zero of a 30 Hz stream switched at the onset"
    first_zero = vehicle.events("first_zero_command")
    assert [(e["fault"], e["latency"]) for e in first_zero] == [(fault["id"], record["stop_latency"])]
    assert [e["kind"] for e in vehicle.events("fault")] == ["freeze"]


def test_stuck_estimator_repeats_its_last_sample(start_vehicle, companion) -> None:
    vehicle, peer = _driving(start_vehicle, companion)
    fault = vehicle.fault("stuck", duration=1.5)
    vehicle_sleep(vehicle, 2.0)
    messages = peer.received("LOCAL_POSITION_NED")
    last_fresh = max(
        (m for m in messages if m.time_boot_ms / 1000.0 < fault["start"]), key=lambda m: m.time_boot_ms
    )
    repeated = [m for m in messages if m.time_boot_ms == last_fresh.time_boot_ms]
    assert len(repeated) >= 55, "the stale sample keeps coming at 40 Hz for 1.5 s"
    assert {(m.x, m.y, m.vx) for m in repeated} == {(last_fresh.x, last_fresh.y, last_fresh.vx)}
    fresh = [m for m in messages if m.time_boot_ms / 1000.0 >= fault["end"]]
    assert fresh and fresh[-1].y > last_fresh.y + 1.0, (
        "fresh again after the fault, the robot having moved on east"
    )


def test_nan_burst_sends_nan_state_with_fresh_stamps(start_vehicle, companion) -> None:
    vehicle, peer = _driving(start_vehicle, companion)
    assert peer.set_interval(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0) == mavlink.MAV_RESULT_ACCEPTED
    fault = vehicle.fault("nan", duration=1.0)
    vehicle_sleep(vehicle, 1.6)
    start, end = fault["start"], fault["end"]
    burst = _stamps(peer, "LOCAL_POSITION_NED", start, end)
    assert len(burst) == pytest.approx(40, abs=2)
    assert all(math.isnan(m.x) and math.isnan(m.vx) for m in burst)
    assert all(math.isnan(m.yaw) for m in _stamps(peer, "ATTITUDE", start, end))
    assert _stamps(peer, "GLOBAL_POSITION_INT", start, end) == [], "integers cannot carry NaN: not sent"
    after = _stamps(peer, "LOCAL_POSITION_NED", end, end + 0.5)
    assert after and all(math.isfinite(m.x) for m in after)


def test_link_cut_drops_both_ways_and_the_last_command_is_held(start_vehicle, companion) -> None:
    vehicle, peer = _driving(start_vehicle, companion)
    before = vehicle.status()["commands"]
    fault = vehicle.fault("cut", duration=2.5)
    cut_at = time.monotonic()
    peer.stream(lambda: peer.velocity(0.0), hz=30)  # zero commands that cannot arrive
    vehicle_sleep(vehicle, 1.5)
    during = vehicle.status()
    assert during["commands"] - before <= 2, "nothing arrives during the cut"
    assert during["truth"]["v"] > 0.9, "ArduPilot holds the last command (up to 3 s)"
    assert peer.received("HEARTBEAT", cut_at + 0.05) == []
    vehicle_sleep(vehicle, 2.0)
    record = vehicle.status()["faults"][0]
    # The fault board's own tolerance: start + duration and steps / physics_hz may differ in the last bit.
    assert record["first_zero_command"] >= fault["end"] - 1e-9, "the first stop arrives when the link is back"
    assert peer.received("LOCAL_POSITION_NED", cut_at + 2.5 / SPEEDUP + 0.05)


def test_mode_fault_from_the_command_line(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--fault", "mode@1.5=HOLD")
    peer = companion(vehicle)
    guided_and_armed(peer)
    peer.wait_for("HEARTBEAT", lambda m: m.custom_mode == 4, timeout=3.0)
    vehicle.stop()
    mode = vehicle.events("mode")[-1]
    assert (mode["to"], mode["reason"]) == ("HOLD", "fault")
    assert mode["t"] == pytest.approx(1.5, abs=0.01)


def test_latency_delays_each_direction(start_vehicle, companion) -> None:
    vehicle = start_vehicle("--ekf-delay", "0", "--latency-ms", "120,60")
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    round_trips = []
    for _ in range(3):
        sent = time.monotonic()
        assert peer.set_interval(LOCAL_POSITION_NED, 10.0) == mavlink.MAV_RESULT_ACCEPTED
        round_trips.append(time.monotonic() - sent)
    # 120 + 60 ms, plus the loop and the companion's polling: a delay is never shorter, and only a
    # loaded machine makes it longer (the bound above is for a machine that is not stalled outright).
    assert 0.18 <= min(round_trips) < 2.0, round_trips


def test_loss_thins_the_telemetry(start_vehicle, companion) -> None:
    vehicle = start_vehicle(*FAST, "--loss", "0.5,0")
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    for _ in range(5):  # requests get through (no loss that way); acks may be lost
        peer.send(
            peer.mav.command_long_encode(
                1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, LOCAL_POSITION_NED, 25000, 0, 0, 0, 0, 0
            )
        )
    asked = vehicle.status()["t"] + 0.2
    vehicle_sleep(vehicle, 4.5)
    got = len(_stamps(peer, "LOCAL_POSITION_NED", asked, asked + 4.0))
    assert got == pytest.approx(80, abs=20), "half of 160"
    link = vehicle.status()["link"]["to_runtime"]
    assert link["lost"] / link["sent"] == pytest.approx(0.5, abs=0.1)


def test_telemetry_is_the_noisy_estimate_not_the_truth(start_vehicle, companion) -> None:
    vehicle = start_vehicle(
        *FAST, "--spawn=-20,-15,0", "--noise", "pos=0.1,pos_drift=0,heading=0.05,heading_drift=0"
    )
    peer = companion(vehicle)
    peer.wait_for("HEARTBEAT")
    assert peer.set_interval(LOCAL_POSITION_NED, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 40.0) == mavlink.MAV_RESULT_ACCEPTED
    vehicle_sleep(vehicle, 3.0)
    vehicle.stop()
    north = [m.x for m in peer.received("LOCAL_POSITION_NED")[-100:]]
    east = [m.y for m in peer.received("LOCAL_POSITION_NED")[-100:]]
    yaw = [m.yaw for m in peer.received("ATTITUDE")[-100:]]
    assert statistics.pstdev(north) == pytest.approx(0.1, rel=0.25)
    assert statistics.pstdev(east) == pytest.approx(0.1, rel=0.25)
    assert statistics.pstdev(yaw) == pytest.approx(0.05, rel=0.25)
    assert (statistics.mean(east), statistics.mean(north)) == pytest.approx((-20.0, -15.0), abs=0.05)
    truths = {(round(s["x"], 3), round(s["y"], 3)) for s in vehicle.records("state")[-100:]}
    assert len(truths) == 1, "the robot stands still; only the estimate jitters"


def test_control_socket_answers_and_stops_the_vehicle(start_vehicle) -> None:
    vehicle = start_vehicle(*FAST)
    assert vehicle.control("warp") == {
        "ok": False,
        "error": "control: op: expected status, fault, pause, resume, release or stop, got 'warp'",
    }
    bad = vehicle.control("fault", kind="freeze")
    assert not bad["ok"] and "duration" in bad["error"]
    assert not vehicle.control("fault", kind="mode", value="WARP")["ok"]
    assert vehicle.control("stop")["ok"]
    vehicle.proc.wait(timeout=10)
    assert vehicle.proc.returncode == 0
    assert vehicle.stop()["signal"] is None


def test_duration_and_signals_end_the_process_cleanly(start_vehicle, tmp_path) -> None:
    timed = start_vehicle("--duration", "1", "--speedup", "4")
    timed.proc.wait(timeout=10)
    summary = timed.stop()
    assert summary["t"] == pytest.approx(1.0)
    records = timed.records()
    assert records[0]["type"] == "header" and records[-1]["type"] == "summary"
    assert len([r for r in records if r["type"] == "state"]) == 50
    assert summary["timing"]["steps"] == 240
    interrupted = start_vehicle()
    interrupted.proc.send_signal(signal.SIGINT)
    interrupted.proc.wait(timeout=10)
    assert interrupted.stop()["signal"] == signal.SIGINT
    assert interrupted.proc.returncode == 0


def test_connect_mode_sends_to_the_given_address(start_vehicle) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    vehicle = start_vehicle(*FAST, "--connect", f"udp:127.0.0.1:{port}")
    assert (vehicle.info["mavlink"], vehicle.info["mavlink_mode"]) == (f"udp:127.0.0.1:{port}", "connect")
    peer = Companion(vehicle.address, lockstep_hz=vehicle.info["lockstep_hz"])  # sends to the vehicle's own port...
    peer.sock.close()
    peer.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # ...and listens where the vehicle sends
    peer.sock.bind(("127.0.0.1", port))
    peer.sock.settimeout(0.05)
    try:
        assert peer.wait_for("HEARTBEAT").autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert peer.set_interval(LOCAL_POSITION_NED, 10.0) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        peer.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mission", str(ROOT / "missing.yaml"), "--listen", "udp:127.0.0.1:0"], "missing.yaml"),
        (["--mission", str(MISSION), "--listen", "udp:127.0.0.1:0", "--spawn=0,0,0"], "central-building"),
        (["--mission", str(MISSION), "--listen", "udp:127.0.0.1:0", "--fault", "freeze@1"], "duration"),
        (["--mission", str(MISSION), "--connect", "udp:127.0.0.1:0"], "--connect"),
        (["--mission", str(MISSION), "--listen", "udp:127.0.0.1:0", "--param", "NOPE=1"], "NOPE"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: list[str], message: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "vcrl.core.cli", "sil-vehicle", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], out.stderr
    assert not [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")], "never ready"
