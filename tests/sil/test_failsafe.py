"""The pre-flight audit, the guardian and the autopilot's own failsafes against the SIL vehicle's personalities.

The SIL autopilots boot with their firmware's failsafe parameters at the firmware's
defaults and run the firmware's failsafes on the vehicle's clock. The daemon runs in
lockstep with the vehicle (`--clock vehicle`), so the times asserted are simulated
seconds whatever the machine's load: the vehicle is paused while the test kills, so
the kill happens at one vehicle instant, and whatever the guardian sends meanwhile is
taken at that instant on resume. Once the killed daemon stops answering, the vehicle
runs on by itself after `--lockstep-timeout` wall seconds. Two deaths:

- the daemon alone (kill -9): its guardian sends zero velocity and HOLD;
- the daemon and its guardian together (the companion's power cut): only the firmware's
  failsafe is left, and it must act when the audit's model says, which the audit printed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.fixtures.bundles import make_test_bundle
from tests.sil.conftest import LOCKSTEP, ROOT, VehicleProcess
from vcrl.sil.autopilot import GCS_CHECK_PERIOD, GCS_LOSS_DETECT

LIMIT = 1.5
"""The audit's default limit (s) on how long the daemon's death may leave the rover driving."""
FIXED_FS_TIMEOUT = 1.0
"""What --fix-params sets FS_TIMEOUT to: its smallest documented value."""
TICK = 1.0 / 50.0
"""ArduPilot's main loop period at SCHED_LOOP_RATE 50."""
GUARDIAN_BOUND = 0.1
"""Vehicle seconds from the kill to the guardian's HOLD: its datagrams are queued while the vehicle is paused
and taken in the first step after resume, so the bound is the link's delay and a loop pass, not the machine."""
TOLERANCE = 0.03
"""Vehicle seconds the failsafe may miss the audit's window by: the physics step (1 ms) on which the 10 Hz checks
land, the link's delay for the last heartbeat, and (PX4) the last setpoint's age at the kill, up to one 80 Hz tick."""


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_bundle(tmp_path_factory.mktemp("bundle") / "b", subtask_ids=["c0"])


def daemon(bundle: Path, vehicle: VehicleProcess, profile: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "vcrl.core.cli", "run", str(bundle), "--connect",
         f"udpout:{vehicle.address[0]}:{vehicle.address[1]}", "--profile", profile, "--rt-priority", "0",
         "--set-mode", "--arm", "--json-log", "--clock", "vehicle", "--max-wait", "20", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def finish(proc: subprocess.Popen[str], timeout: float = 90.0) -> tuple[int, list[dict[str, Any]], str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, [json.loads(line) for line in out.splitlines() if line.startswith("{")], err


def start(start_vehicle: Any, personality: str, *params: str) -> VehicleProcess:
    return start_vehicle("--personality", personality, *params, *LOCKSTEP, "--lockstep-timeout", "0.5")


def wait_moving(vehicle: VehicleProcess, proc: subprocess.Popen[str], timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if vehicle.status()["truth"]["v"] > 0.5:
            return
        time.sleep(0.05)
    pytest.fail(f"the rover never drove (daemon exit {proc.poll()})")


def guardian_of(proc: subprocess.Popen[str]) -> int:
    """The daemon's guardian: its one child process (Linux /proc)."""
    (child,) = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    return int(child)


def kill_and_wait(vehicle: VehicleProcess, proc: subprocess.Popen[str], event: str, *, with_guardian: bool = False,
                  ) -> tuple[float, list[dict[str, Any]]]:
    """SIGKILL the daemon mid-drive (and its guardian first, for a dead companion); the vehicle time of the
    kill and the lines the daemon and its guardian wrote. Waits for `event` and the rover at rest."""
    guardian = guardian_of(proc)
    killed = float(vehicle.control("pause")["t"])  # time stands still while the daemon dies
    if with_guardian:
        os.kill(guardian, signal.SIGKILL)
    os.kill(proc.pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=10)  # end of file once the guardian is gone too
    vehicle.control("resume")
    end = time.monotonic() + 60.0
    while time.monotonic() < end and not vehicle.events(event):
        time.sleep(0.1)
    while time.monotonic() < end:
        status = vehicle.status()
        if abs(status["truth"]["v"]) < 0.01 and status["drive_target"][0] == 0.0:
            break
        time.sleep(0.1)
    time.sleep(0.3)  # a few still states in the truth log
    vehicle.stop()
    assert vehicle.events(event), f"no {event} event"
    return killed, [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def halted_at(vehicle: VehicleProcess, since: float) -> float:
    """Vehicle time from which the rover stood still (speed and drive target zero) to the end."""
    states = [r for r in vehicle.records("state") if r["t"] >= since]
    moving = [r["t"] for r in states if abs(r["v"]) > 0.01 or r["drive_target"][0] != 0.0]
    assert states and (not moving or moving[-1] < states[-1]["t"]), "the rover never came to rest"
    return moving[-1] if moving else since


def audit_window(lines: list[dict[str, Any]]) -> tuple[float, float]:
    """The (earliest, latest) seconds after the companion's death the daemon's passing audit printed."""
    (passed,) = [n["text"] for n in lines if n.get("kind") == "audit" and "--fix-params:" not in n["text"]]
    latest = float(re.search(r"the companion's death: stopped within (\d+\.\d+) s", passed).group(1))  # type: ignore[union-attr]
    earliest = float(re.search(r"(\d+\.\d+)-\d+\.\d+ s after", passed).group(1))  # type: ignore[union-attr]
    return earliest, latest


def test_ardupilot_defaults_are_refused_naming_the_parameters(start_vehicle, bundle: Path) -> None:
    vehicle = start(start_vehicle, "ardupilot")
    code, _, err = finish(daemon(bundle, vehicle, "ardupilot"))
    assert code == 2, err
    assert "pre-flight audit: the daemon's death: stopped within 0.10 s (limit 1.5 s)" in err
    assert "the companion's death: nothing stops the robot (limit 3.5 s)" in err
    for shown in ("FS_GCS_ENABLE=0", "FS_ACTION=2", "FS_TIMEOUT=1.5", "SYSID_MYGCS=255",
                  "--fix-params sets FS_GCS_ENABLE=1, SYSID_MYGCS=1, FS_TIMEOUT=1"):
        assert shown in err, shown
    assert not vehicle.events("armed"), "refused before it armed"


def test_without_the_guardian_ardupilot_is_refused_whatever_its_parameters(start_vehicle, bundle: Path) -> None:
    vehicle = start(start_vehicle, "ardupilot")
    code, _, err = finish(daemon(bundle, vehicle, "ardupilot", "--no-guardian", "--fix-params"))
    assert code == 2, err
    assert "the daemon's death: stopped within 3.02 s (limit 1.5 s): no guardian: GUIDED's 3 s" in err
    assert "no parameter values bring it within the limits" in err
    assert not vehicle.events("param") and not vehicle.events("armed")


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_kill_9_of_the_daemon_the_guardian_holds_the_rover_at_once(start_vehicle, bundle: Path,
                                                                   personality: str) -> None:
    vehicle = start(start_vehicle, personality)
    proc = daemon(bundle, vehicle, personality, "--fix-params")
    wait_moving(vehicle, proc)
    killed, lines = kill_and_wait(vehicle, proc, "mode")
    (said,) = [n for n in lines if n.get("kind") == "guardian"]
    assert said["sent"] == 10 and said["send_failures"] == 0, said
    holds = [e for e in vehicle.events("mode") if e["t"] >= killed]
    assert holds and holds[0]["to"] == "HOLD" and holds[0]["reason"] == "command", holds
    print(f"{personality}: HOLD {holds[0]['t'] - killed:.3f} s (vehicle) after the kill; the guardian's first stop "
          f"{said['first_stop_ms']} ms (wall) after the daemon's end of file")
    assert holds[0]["t"] - killed <= GUARDIAN_BOUND < LIMIT
    assert not vehicle.events("gcs_failsafe") and not vehicle.events("offboard_loss")  # HOLD came first
    assert halted_at(vehicle, killed) - killed <= GUARDIAN_BOUND + 2.0 / 1.1  # the decel ramp from 2 m/s


@pytest.mark.parametrize("params", [(), ("--param", "FS_GCS_TIMEOUT=5")], ids=["rover-4.x", "fs-gcs-timeout"])
def test_kill_9_of_daemon_and_guardian_the_gcs_failsafe_holds_when_the_audit_said(start_vehicle, bundle: Path,
                                                                                   params: tuple[str, ...]) -> None:
    vehicle = start(start_vehicle, "ardupilot", *params)
    proc = daemon(bundle, vehicle, "ardupilot", "--fix-params")
    wait_moving(vehicle, proc)
    killed, lines = kill_and_wait(vehicle, proc, "gcs_failsafe", with_guardian=True)
    fixes = " ".join(n["text"] for n in lines if n.get("kind") == "audit")
    assert "--fix-params: setting FS_GCS_ENABLE=1 (was 0)" in fixes and "SYSID_MYGCS=1" in fixes
    set_to = {e["name"]: e["value"] for e in vehicle.events("param")}
    assert set_to["FS_GCS_ENABLE"] == 1.0 and set_to["SYSID_MYGCS"] == 1.0 and set_to["FS_TIMEOUT"] == FIXED_FS_TIMEOUT
    if params:
        assert set_to["FS_GCS_TIMEOUT"] == 2.0  # its smallest documented value
    assert not [n for n in lines if n.get("kind") == "guardian"], "the guardian died with the daemon"
    earliest, latest = audit_window(lines)
    (fired,) = vehicle.events("gcs_failsafe")
    print(f"firmware path: GCS failsafe {fired['t'] - killed:.3f} s after the kill; audit said {earliest}-{latest} s")
    assert earliest - TOLERANCE <= fired["t"] - killed <= latest + TOLERANCE
    since_heartbeat = fired["t"] - fired["last_heartbeat"]
    assert GCS_LOSS_DETECT + FIXED_FS_TIMEOUT < since_heartbeat <= latest + TOLERANCE
    assert fired["action"] == 2 and ("HOLD", "gcs failsafe") in [(e["to"], e["reason"]) for e in vehicle.events("mode")]


def test_px4_defaults_pass_and_offboard_loss_holds_when_the_audit_said(start_vehicle, bundle: Path) -> None:
    vehicle = start(start_vehicle, "px4")
    proc = daemon(bundle, vehicle, "px4")
    wait_moving(vehicle, proc)
    killed, lines = kill_and_wait(vehicle, proc, "offboard_loss", with_guardian=True)
    audit = [n["text"] for n in lines if n.get("kind") == "audit"]
    assert any("COM_OF_LOSS_T=1" in text and "COM_OBL_RC_ACT=0" in text for text in audit), audit
    assert not vehicle.events("param"), "PX4's defaults pass: nothing set"
    (fired,) = vehicle.events("offboard_loss")
    assert fired["action"] == 0  # Position mode, which without RC falls back to Hold
    earliest, latest = audit_window(lines)
    print(f"firmware path: offboard loss {fired['t'] - killed:.3f} s after the kill; audit said {earliest}-{latest} s")
    assert earliest - TOLERANCE <= fired["t"] - killed <= latest + TOLERANCE
    assert ("HOLD", "offboard loss") in [(e["to"], e["reason"]) for e in vehicle.events("mode")]


def test_px4_a_long_offboard_loss_timeout_is_refused_and_fixed(start_vehicle, bundle: Path) -> None:
    vehicle = start_vehicle("--personality", "px4", "--param", "COM_OF_LOSS_T=5", *LOCKSTEP)
    code, _, err = finish(daemon(bundle, vehicle, "px4"))
    assert code == 2, err
    assert "COM_OF_LOSS_T=5" in err and "--fix-params sets COM_OF_LOSS_T=1" in err


@pytest.mark.parametrize(("personality", "profile", "named"), [
    ("ardupilot", "px4", "got a HEARTBEAT from MAV_AUTOPILOT_ARDUPILOTMEGA (3)"),
    ("px4", "ardupilot", "got a HEARTBEAT from MAV_AUTOPILOT_PX4 (12)"),
])  # fmt: skip
def test_a_wrong_profile_exits_2_naming_both(start_vehicle, bundle: Path, personality: str, profile: str,
                                             named: str) -> None:
    vehicle = start_vehicle("--personality", personality, *LOCKSTEP)
    code, _, err = finish(daemon(bundle, vehicle, profile, "--fix-params"))
    assert code == 2, err
    assert f"--profile {profile}: expected" in err and named in err
    assert not vehicle.events("armed")


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
@pytest.mark.parametrize("on_finish", ["hold", "disarm"])
def test_on_finish_is_answered_by_each_personality(start_vehicle, bundle: Path, personality: str,
                                                   on_finish: str) -> None:
    vehicle = start_vehicle("--personality", personality, *LOCKSTEP)
    code, lines, err = finish(daemon(bundle, vehicle, personality, "--fix-params", "--on-finish", on_finish))
    vehicle.stop()
    assert code == 0, err
    assert lines[-1]["state"] == "succeeded"
    kinds = [(n.get("kind"), n.get("text", "")) for n in lines if n.get("type") == "notice"]
    asked = next(i for i, (kind, _) in enumerate(kinds) if kind == "on_finish")
    assert any(kind == "command_ack" and "MAV_RESULT_ACCEPTED" in text for kind, text in kinds[asked:]), kinds
    if on_finish == "hold":
        assert vehicle.events("mode")[-1]["to"] == "HOLD"
    else:
        assert vehicle.events("disarmed")[-1]["reason"] == "command"



# -- the firmware's failsafe logic, loop pass by loop pass, over real MAVLink bytes ---------------------------


def _rover(**params: float) -> Any:
    from vcrl.sil.autopilot import ArduPilotRover, geodesy_for
    from vcrl.sil.estimator import NO_NOISE

    return ArduPilotRover(geodesy=geodesy_for(None, None), noise=NO_NOISE, ekf_delay=0.0, params=params or None)


def _fly(autopilot: Any, start: float, until: float, heartbeat_from: int | None, heartbeat_until: float) -> None:
    """Run the 50 Hz loop from `start` to `until`, with a 1 Hz heartbeat from a system until `heartbeat_until`."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from vcrl.sil.estimator import Estimate
    from vcrl.sil.faults import TelemetryState

    sender = mavlink.MAVLink(None, srcSystem=heartbeat_from or 1, srcComponent=191)
    heartbeat = sender.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    t = start
    while t < until - 1e-9:
        t = round(t + TICK, 6)
        if heartbeat_from is not None and t <= heartbeat_until and abs(t - round(t)) < 1e-6:
            autopilot.receive(bytes(heartbeat.pack(sender)), t)
        autopilot.tick(t, Estimate(t, *(0.0,) * 13), TelemetryState.NORMAL)
        autopilot.drain()


def _failsafes(autopilot: Any) -> list[dict[str, object]]:
    return [e for e in autopilot.events if e["event"] == "gcs_failsafe"]


def test_the_gcs_failsafe_fires_2_s_plus_fs_timeout_after_the_last_heartbeat_and_clears() -> None:
    rover = _rover(FS_GCS_ENABLE=1.0, SYSID_MYGCS=7.0, FS_TIMEOUT=1.0)
    rover.set_mode("GUIDED", 0.0, "test")
    _fly(rover, 0.0, 10.0, heartbeat_from=7, heartbeat_until=5.0)
    (fired,) = _failsafes(rover)
    assert fired["last_heartbeat"] == 5.0
    assert 8.0 < float(fired["t"]) <= 8.0 + 2 * GCS_CHECK_PERIOD
    assert rover.mode == "HOLD"
    _fly(rover, 10.0, 12.0, heartbeat_from=7, heartbeat_until=12.0)  # the GCS is back
    assert any(e.get("text") == "GCS Failsafe Cleared" for e in rover.events)


@pytest.mark.parametrize("gcs_timeout", [None, 2.0, 5.0], ids=["rover-4.x", "fs-gcs-timeout-2", "fs-gcs-timeout-5"])
@pytest.mark.parametrize("phase", [0.0, 0.02, 0.5, 0.98])
def test_the_audits_window_holds_the_failsafe_wherever_between_heartbeats_the_companion_dies(
        gcs_timeout: float | None, phase: float) -> None:
    from vcrl.runtime.audit import ardupilot_stop

    params = {"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": 7.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.0}
    if gcs_timeout is not None:
        params["FS_GCS_TIMEOUT"] = gcs_timeout
    rover = _rover(**params)
    rover.set_mode("GUIDED", 0.0, "test")
    death = 5.0 + phase  # 1 Hz heartbeats (the daemon's rate) at whole seconds, the last at 5 s
    _fly(rover, 0.0, death + 10.0, heartbeat_from=7, heartbeat_until=death)
    (fired,) = _failsafes(rover)
    stop = ardupilot_stop(params, 7, heartbeat_period=1.0)
    assert stop.earliest <= float(fired["t"]) - death <= stop.latest, (fired, stop)


@pytest.mark.parametrize(("params", "heartbeat_from", "why"), [
    ({}, 7, "FS_GCS_ENABLE 0 (the default): off"),
    ({"FS_GCS_ENABLE": 1.0}, 7, "SYSID_MYGCS 255 (the default): system 7 is not the GCS"),
    ({"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": 7.0, "FS_ACTION": 0.0}, 7, "FS_ACTION 0: nothing done"),
    ({"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": 7.0}, None, "a GCS never seen is never lost"),
])  # fmt: skip
def test_the_gcs_failsafe_leaves_the_rover_in_guided(params: dict[str, float], heartbeat_from: int | None,
                                                     why: str) -> None:
    rover = _rover(**params)
    rover.set_mode("GUIDED", 0.0, "test")
    _fly(rover, 0.0, 10.0, heartbeat_from=heartbeat_from, heartbeat_until=2.0)
    assert rover.mode == "GUIDED", why


def test_the_gcs_failsafe_in_hold_waits_for_fs_options_and_action_5_disarms() -> None:
    rover = _rover(FS_GCS_ENABLE=1.0, SYSID_MYGCS=7.0)
    rover.set_mode("HOLD", 0.0, "test")
    _fly(rover, 0.0, 8.0, heartbeat_from=7, heartbeat_until=2.0)
    assert not _failsafes(rover), "not active in HOLD without FS_OPTIONS bit 0"
    rover = _rover(FS_GCS_ENABLE=1.0, SYSID_MYGCS=7.0, FS_ACTION=5.0)
    rover.set_armed(True, 0.0, "test")
    rover.set_mode("GUIDED", 0.0, "test")
    _fly(rover, 0.0, 8.0, heartbeat_from=7, heartbeat_until=2.0)
    assert not rover.armed and rover.events[-1]["reason"] == "gcs failsafe"


@pytest.mark.parametrize(("personality", "names"), [
    ("ardupilot", {"FS_GCS_ENABLE": 0.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "SYSID_MYGCS": 255.0}),
    ("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "NAV_DLL_ACT": 0.0}),
])  # fmt: skip
def test_param_read_and_set_are_answered_with_param_value(personality: str, names: dict[str, float]) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from vcrl.sil.autopilot import PERSONALITIES, geodesy_for
    from vcrl.sil.estimator import NO_NOISE

    autopilot = PERSONALITIES[personality](geodesy=geodesy_for(None, None), noise=NO_NOISE)
    gcs = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    parser = mavlink.MAVLink(None)

    def answers(msg: Any) -> dict[str, float]:
        autopilot.receive(bytes(msg.pack(gcs)), 0.0)
        values = [parser.parse_char(frame) for frame in autopilot.drain()]
        return {v.param_id: v.param_value for v in values if v is not None and v.get_type() == "PARAM_VALUE"}

    for name, default in names.items():
        assert answers(gcs.param_request_read_encode(1, 1, name.encode(), -1)) == {name: default}
    first = next(iter(names))
    set_msg = gcs.param_set_encode(1, 1, first.encode(), 3.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert answers(set_msg) == {first: 3.0}
    assert answers(gcs.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1)) == {}, "unknown names: no answer"
