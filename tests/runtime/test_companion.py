"""What a team needs to leave the daemon on a robot: identification, signing diagnostics, a loop-driven heartbeat."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.fixtures.bundles import make_test_bundle
from tests.runtime.mavlink_peer import AutopilotPeer
from tests.runtime.test_safety import Monotonic
from vcrl.core.frames import yaw_ned_from_enu
from vcrl.runtime.daemon import Daemon, DaemonConfig
from vcrl.runtime.mission import MissionState

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
LOCKSTEP = ("--clock", "vehicle")
"""Closed-loop flights on the peer's simulated clock, so a loaded machine cannot spoil them."""
OTHER_KEY = bytes(range(1, 33))


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_bundle(tmp_path_factory.mktemp("bundle") / "b", subtask_ids=["c0"])


def run(bundle: Path, peer: AutopilotPeer, *args: str | Path, timeout: float = 60) -> tuple[int, list[dict[str, Any]], str]:
    proc = subprocess.run(
        [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0", "--json-log",
         *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )
    return proc.returncode, [json.loads(line) for line in proc.stdout.splitlines() if line.strip()], proc.stderr


def test_a_wrong_profile_exits_2_naming_both_and_asks_for_streams_a_bounded_number_of_times(bundle: Path) -> None:
    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0)).start() as peer:
        code, lines, err = run(bundle, peer, "--profile", "px4", "--max-wait", "5")
        requests = [r for r in peer.requests if r[0] == 511]
    assert code == 2, err
    assert "--profile px4: expected a MAV_AUTOPILOT_PX4 (12) ground vehicle, got a HEARTBEAT from " \
           "MAV_AUTOPILOT_ARDUPILOTMEGA (3) (MAV_TYPE_GROUND_ROVER (10))" in err
    assert len(err.strip().splitlines()) == 1
    assert len(requests) <= 6  # not 49 a second
    assert lines[-1]["type"] == "summary" and lines[-1]["link"]["commands"] >= 1  # it stopped the robot on its way out


def test_a_wrong_signing_key_is_named_as_such(bundle: Path, tmp_path: Path) -> None:
    key = tmp_path / "link.key"
    key.write_bytes(OTHER_KEY)
    with AutopilotPeer(signing_key=KEY).start() as peer:
        code, lines, _ = run(bundle, peer, "--signing-key", key, "--max-wait", "3")
    assert code == 3
    said = [n["text"] for n in lines if n["type"] == "notice" and n["kind"] == "link_diagnosis"]
    assert said and "failed the signature check: wrong --signing-key?" in said[0]
    assert len(said) <= 2  # every 5 s at most, not a flood
    assert lines[-1]["link"]["signing"]["bad_signature"] >= 3


def test_a_vehicle_that_signs_while_the_daemon_has_no_key_is_named(bundle: Path) -> None:
    with AutopilotPeer(signing_key=KEY, mode=0, armed=False).start() as peer:
        code, lines, _ = run(bundle, peer, "--max-wait", "3")
    assert code == 3
    said = [n["text"] for n in lines if n["type"] == "notice" and n["kind"] == "link_diagnosis"]
    assert said and "signs its messages" in said[0] and "no --signing-key" in said[0]


def test_a_stalled_loop_stops_heartbeating_within_one_period(bundle: Path, tmp_path: Path) -> None:
    """The heartbeat comes from the control loop itself: a loop stuck in a tick sends none (the log and
    record threads keep running), so the autopilot's GCS failsafe sees a dead companion.

    A wall-clock test by nature (the stall is the computer's); the generous staleness limit keeps a
    loaded machine from ending the flight before the stall, and the assertion is about absence.
    """
    peer = AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0)).start()
    daemon = Daemon(DaemonConfig(bundle=bundle, connect=peer.url, realtime_priority=0, max_wait=10.0,
                                 stale_after=1.0, record=tmp_path / "record"), out=io.StringIO(), clock=Monotonic())
    stall = threading.Event()
    policy = daemon.mission.policies["c0"]

    class Stalling:
        def act(self, obs: Any) -> tuple[float, float]:
            if stall.is_set():
                time.sleep(2.5)  # the loop hangs inside a tick
                stall.clear()
            return policy.act(obs)

    daemon.mission.policies["c0"] = Stalling()
    stalled_at: list[float] = []

    def stall_soon() -> None:
        give_up = time.monotonic() + 30.0
        while daemon.mission.state is not MissionState.EXECUTING and time.monotonic() < give_up:
            time.sleep(0.005)
        time.sleep(1.2)
        stalled_at.append(time.monotonic())
        stall.set()
        time.sleep(2.7)
        daemon._signal = 15  # then stop it

    try:
        daemon.setup()
        threading.Thread(target=stall_soon, daemon=True).start()
        daemon.run()
    finally:
        peer.close()
    arrivals = peer.companion_heartbeat_times
    start = stalled_at[0]
    during = [t for t in arrivals if start + 1.0 + 0.1 < t < start + 2.4]
    assert during == [], "a heartbeat went out while the loop was stuck"
    assert any(t < start for t in arrivals) and any(t > start + 2.5 for t in arrivals)


def test_place_at_start_flies_from_wherever_the_rover_stands_and_holds_at_the_end(bundle: Path) -> None:
    # The rover stands 30 m away from the site's start, facing somewhere else entirely.
    with AutopilotPeer(north=12.0, east=40.0, yaw_ned=2.0, lockstep_hz=80.0).start() as peer:
        code, lines, err = run(bundle, peer, "--place-at-start", "--max-wait", "20", *LOCKSTEP)
        mode, armed = peer.mode, peer.armed
    assert code == 0, err
    placed = next(n["text"] for n in lines if n["type"] == "notice" and n["text"].startswith("placed at start"))
    assert "--frame-offset=" in placed
    assert lines[-1]["state"] == "succeeded"
    # --on-finish hold (the default): asked once the mission ended, and the autopilot's answer is logged.
    kinds = [(n["kind"], n["text"]) for n in lines if n["type"] == "notice"]
    asked = next(i for i, (kind, _) in enumerate(kinds) if kind == "on_finish")
    assert any(kind == "command_ack" and "MAV_CMD_DO_SET_MODE: MAV_RESULT_ACCEPTED" in text for kind, text in kinds[asked:])
    assert (mode, armed) == (4, True)  # HOLD


def test_on_finish_disarm_and_an_explicit_zero_offset_is_named(bundle: Path) -> None:
    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), lockstep_hz=80.0).start() as peer:
        code, lines, err = run(bundle, peer, "--on-finish", "disarm", "--frame-offset=0,0,0", "--max-wait", "20",
                               *LOCKSTEP)
        armed = peer.armed
    assert code == 0, err
    assert not armed
    placement = next(n["text"] for n in lines if n["type"] == "notice" and n["kind"] == "placement")
    assert "(--frame-offset=0,0,0)" in placement and "no --frame-offset" not in placement


def test_the_audit_refuses_default_failsafes_and_fix_params_makes_kill_9_stop_the_rover(bundle: Path) -> None:
    import os
    import signal as signals

    from tests.runtime.mavlink_peer import ARDUPILOT_DEFAULTS, HOLD

    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), params=ARDUPILOT_DEFAULTS).start() as peer:
        code, _, err = run(bundle, peer, "--max-wait", "10")
        assert code == 2, err
        assert "pre-flight audit: the daemon's death: stopped within 0.10 s (limit 1.5 s)" in err
        assert "the companion's death: nothing stops the robot (limit 3.5 s)" in err
        assert "FS_GCS_ENABLE=0" in err and "SYSID_MYGCS=255" in err and "--fix-params" in err
        assert not any(c.vx > 0.0 for c in peer.commands)  # refused before it moved

    # Lockstep: the peer's clock is simulated; once the killed daemon stops answering, the peer runs on
    # after 0.5 s of wall time, and its failsafe acts on simulated time, whatever the machine's load.
    for with_guardian in (False, True):
        with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), params=ARDUPILOT_DEFAULTS,
                           lockstep_hz=80.0, lockstep_timeout=0.5).start() as peer:
            proc = subprocess.Popen(
                [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0",
                 "--json-log", "--fix-params", "--max-wait", "10", *LOCKSTEP],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )
            end = time.monotonic() + 60.0
            while time.monotonic() < end and not any(c.vx > 0.5 for c in peer.commands_since(0.0)):
                time.sleep(0.01)
            assert peer.params is not None and peer.params["FS_GCS_ENABLE"] == 1.0 and peer.params["SYSID_MYGCS"] == 1.0
            (guardian,) = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
            killed = peer.now()
            if with_guardian:
                os.kill(int(guardian), signals.SIGKILL)
            os.kill(proc.pid, signals.SIGKILL)
            out, _ = proc.communicate(timeout=10)
            end = time.monotonic() + 30.0
            while peer.failsafe_at is None and peer.mode != HOLD and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.2)
            stopped, failsafe = peer.mode == HOLD, peer.failsafe_at
            holds = [t for (command, params), t in zip(peer.requests, peer.request_times, strict=True)
                     if command == 176 and params[1] == HOLD]
        assert stopped
        if with_guardian:  # the companion's death: the firmware's GCS failsafe, 2 s + FS_TIMEOUT 1 s after
            assert failsafe is not None and not holds and 2.0 <= failsafe - killed <= 3.22
        else:  # the daemon's death: its guardian's HOLD, at once
            assert failsafe is None and holds and holds[0] - killed <= 0.1
        fixes = [json.loads(line) for line in out.splitlines() if '"audit"' in line]
        assert any("--fix-params: setting FS_GCS_ENABLE=1 (was 0)" in n["text"] for n in fixes)
