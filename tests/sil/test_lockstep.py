"""Lockstep SIL: the vehicle and the onboard daemon on one simulated clock carried over MAVLink.

The vehicle sends its time as TIMESYNC requests at every control period and steps no
further until the daemon answers; the daemon ticks on those beacons (`vcrl run --clock
vehicle`). So a loaded machine slows a run down but cannot change it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.sil.conftest import Companion, VehicleProcess, run_sil_cli

PERIOD_NS = 12_500_000  # 80 Hz


@pytest.fixture
def manual() -> Iterator[Callable[[VehicleProcess], Companion]]:
    """A companion that answers no beacon by itself: the test plays the daemon's side of the handshake."""
    made: list[Companion] = []

    def make(vehicle: VehicleProcess) -> Companion:
        peer = Companion(vehicle.address)
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.close()


def _requests(peer: Companion) -> list[Any]:
    return [m for m in peer.received("TIMESYNC") if m.tc1 == 0]


def _answer(peer: Companion, ns: int) -> None:
    peer.send(peer.mav.timesync_encode(max(1, ns), ns))


@pytest.mark.timeout(60)
def test_the_vehicle_waits_for_its_peer_and_steps_one_control_period_per_answer(start_vehicle, manual) -> None:
    vehicle: VehicleProcess = start_vehicle("--lockstep-hz", "80", "--speedup", "max", "--lockstep-timeout", "30")
    time.sleep(0.5)
    assert vehicle.status()["t"] == 0.0, "no time passes before the daemon is there"
    peer = manual(vehicle)  # its heartbeat is the peer's first datagram
    peer.wait_for("TIMESYNC", lambda m: m.tc1 == 0 and m.ts1 == 0)
    time.sleep(0.5)
    assert vehicle.status()["t"] == 0.0, "no step past the first period before its answer"
    for k in range(10):
        peer.wait_for("TIMESYNC", lambda m, k=k: m.tc1 == 0 and m.ts1 == k * PERIOD_NS)
        _answer(peer, k * PERIOD_NS)
    peer.wait_for("TIMESYNC", lambda m: m.tc1 == 0 and m.ts1 == 10 * PERIOD_NS)
    time.sleep(0.3)
    assert vehicle.status()["t"] == pytest.approx(10 * PERIOD_NS / 1e9), "held at the unanswered period"
    beacons = sorted({m.ts1 for m in _requests(peer)})
    assert beacons == [k * PERIOD_NS for k in range(11)], "one beacon per control period, whole nanoseconds"
    summary = vehicle.stop()
    assert summary["lockstep"]["answered"] == 10 and summary["lockstep"]["timeouts"] == 0


@pytest.mark.timeout(60)
def test_an_unanswered_beacon_is_sent_again_and_a_silent_daemon_is_given_up_on(start_vehicle, manual) -> None:
    vehicle: VehicleProcess = start_vehicle("--lockstep-hz", "80", "--speedup", "max", "--lockstep-timeout", "1")
    peer = manual(vehicle)
    peer.wait_for("TIMESYNC", lambda m: m.tc1 == 0)
    time.sleep(0.6)
    repeats = [m.ts1 for m in _requests(peer)]
    assert len(repeats) >= 4 and set(repeats) == {0}, "the same beacon again every 0.1 s (its answer may be lost)"
    time.sleep(1.0)
    moved = vehicle.status()["t"]
    assert moved > 0.5, "after the bounded wait the vehicle runs on: a lost datagram cannot deadlock it"
    # An answer locks it again: it waits at the next beacon.
    newest = max(m.ts1 for m in _requests(peer))
    _answer(peer, newest)
    time.sleep(0.5)
    held = vehicle.status()["t"]
    time.sleep(0.3)
    assert vehicle.status()["t"] == held
    summary = vehicle.stop()
    assert summary["lockstep"]["timeouts"] >= 1 and summary["lockstep"]["retries"] >= 4
    events = [e["event"] for e in vehicle.records("event")]
    assert "lockstep_lost" in events and "lockstep_regained" in events


def _command(peer: Companion, stamp_ms: int) -> None:
    peer.send(peer.mav.set_position_target_local_ned_encode(
        stamp_ms, 1, 1, 8, 1511, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # vx and yaw_rate, body frame


@pytest.mark.timeout(60)
def test_a_command_stamped_with_the_beacons_time_answers_it_and_what_follows_waits_a_period(start_vehicle,
                                                                                           manual) -> None:
    from vcrl.runtime.telemetry import lockstep_boot_ms

    vehicle: VehicleProcess = start_vehicle("--lockstep-hz", "80", "--speedup", "max", "--lockstep-timeout", "30")
    peer = manual(vehicle)
    for k in range(8):
        ns = k * PERIOD_NS
        peer.wait_for("TIMESYNC", lambda m, ns=ns: m.tc1 == 0 and m.ts1 == ns)
        if k == 3:
            _command(peer, 999_000)  # not stamped with the beacon's time: no answer
            time.sleep(0.3)
            assert vehicle.status()["t"] == pytest.approx(ns / 1e9), "held: only the tick's own command answers"
        _command(peer, lockstep_boot_ms(ns))
        if k == 5:
            _command(peer, 555_000)  # the same tick's output after its answer
    peer.wait_for("TIMESYNC", lambda m: m.tc1 == 0 and m.ts1 == 8 * PERIOD_NS)
    time.sleep(0.3)
    assert vehicle.status()["t"] == pytest.approx(8 * PERIOD_NS / 1e9), "one period per answering command"
    summary = vehicle.stop()
    assert summary["lockstep"]["answered"] == 8 and summary["lockstep"]["timeouts"] == 0
    arrived = {r["stamp_ms"]: r["t"] for r in vehicle.records("command")}
    assert arrived[lockstep_boot_ms(5 * PERIOD_NS)] == pytest.approx(5 * PERIOD_NS / 1e9)
    assert arrived[555_000] == pytest.approx(6 * PERIOD_NS / 1e9), "handled with the next period's input"
    assert arrived[999_000] == pytest.approx(3 * PERIOD_NS / 1e9), "before the answer: this period's input"


def _cmd_vel(record: Path) -> list[tuple[int, bytes]]:
    """The record's /cmd_vel as it is stored: (log time ns, CDR bytes) per message."""
    from rosbags.rosbag2 import Reader

    with Reader(record) as reader:
        return [(stamp, bytes(raw)) for connection, stamp, raw in reader.messages() if connection.topic == "/cmd_vel"]


@pytest.mark.timeout(600)
def test_one_seed_gives_byte_identical_commands_with_both_cores_loaded(short_bundles: dict[str, Path],
                                                                      short_mission: Path, tmp_path: Path,
                                                                      busy_cores: list[int]) -> None:
    del busy_cores  # two spinning processes load both cores for the whole test
    done: dict[str, Any] = {}

    def sil(name: str) -> None:
        done[name] = run_sil_cli(str(short_bundles["two"]), "--mission", str(short_mission), "--seed", "5",
                                 "--out", str(tmp_path / name), "--json", timeout=500)

    # Both at once: each run competes with the other and with the spinners.
    threads = [threading.Thread(target=sil, args=(name,)) for name in ("a", "b")]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    runs = []
    for name in ("a", "b"):
        assert done[name].returncode == 0, done[name].stderr[-3000:]
        (run,) = done[name].json()["runs"]
        assert run["outcome"] == "success" and run["record"]["complete"], run
        assert run["ticks"]["loop"]["missed"] == 0 and run["ticks"]["loop"]["free_runs"] == 0
        runs.append(run)
    first, second = (_cmd_vel(tmp_path / name / "run-1" / "run-001") for name in ("a", "b"))
    assert len(first) == runs[0]["ticks"]["loop"]["ticks"] > 800
    assert first == second, "the same seed, the same /cmd_vel stream, byte for byte"
    assert [stamp for stamp, _ in first] == [k * PERIOD_NS for k in range(len(first))], "tick k at k / 80 s"
    moving = sum(1 for _, raw in first if raw != first[0][1])
    assert moving > len(first) // 2, "the stream is the mission's commands, not only zeros"


def test_locked_the_periods_telemetry_goes_out_just_before_the_next_beacon(tmp_path: Path) -> None:
    """In process, step by step: nothing leaves the vehicle between two beacons; at the beacon the
    period's frames go first, each in its own datagram, then the beacon (the daemon, whose clock stands
    still until that beacon, stamps them as it would have on the way)."""
    import math
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from tests.sil.conftest import MISSION
    from vcrl.core.mission import load_mission
    from vcrl.sil.vehicle import Endpoint, Vehicle, VehicleConfig

    vehicle = Vehicle(VehicleConfig(mission=load_mission(MISSION), endpoint=Endpoint("127.0.0.1", 0, listen=True),
                                    speedup=math.inf, lockstep_hz=80.0, ekf_delay=0.0))
    daemon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daemon.bind(("127.0.0.1", 0))
    daemon.setblocking(False)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    parser = mavlink.MAVLink(None)

    def send(msg: object) -> None:
        daemon.sendto(msg.pack(mav), vehicle.address())  # type: ignore[attr-defined]

    def received() -> list[str]:
        names = []
        while True:
            try:
                datagram = daemon.recv(65535)
            except BlockingIOError:
                return names
            messages = parser.parse_buffer(datagram) or []
            assert len(messages) == 1, "one frame per datagram"
            names.append(messages[0].get_type())

    try:
        send(mav.heartbeat_encode(18, 8, 0, 0, 4))
        send(mav.command_long_encode(1, 1, 511, 0, 30, 20_000, 0, 0, 0, 0, 0))  # ATTITUDE at 50 Hz
        assert vehicle.await_peer()
        before_beacons = []
        for k in range(8):
            send(mav.timesync_encode(1, k * PERIOD_NS))  # the answer is waiting when the beacon goes out
            vehicle.step()
            names = received()
            assert names[-1] == "TIMESYNC", names
            before_beacons += names[:-1]
            for _ in range(2):
                vehicle.step()
                assert received() == [], "nothing between the beacons while locked"
        assert {"COMMAND_ACK", "HEARTBEAT", "ATTITUDE"} <= set(before_beacons), before_beacons
    finally:
        daemon.close()
        vehicle.close()


def _scripted_run(tmp_path: Path, name: str, ticks: int, *, ahead: bool) -> list[dict[str, Any]]:
    """`ticks` control periods of an in-process vehicle under a scripted daemon (GUIDED, armed, then a
    turning drive, each tick's command its answer); its truth log without the wall-clock stamps."""
    import json
    import math
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from tests.sil.conftest import MISSION
    from vcrl.core.mission import load_mission
    from vcrl.runtime.telemetry import lockstep_boot_ms
    from vcrl.sil.vehicle import Endpoint, Vehicle, VehicleConfig

    truth = tmp_path / f"{name}.jsonl"
    vehicle = Vehicle(VehicleConfig(mission=load_mission(MISSION), endpoint=Endpoint("127.0.0.1", 0, listen=True),
                                    speedup=math.inf, lockstep_hz=80.0, ekf_delay=0.0, truth_log=truth, seed=3,
                                    truth_hz=240.0))  # every step: also those whose physics runs early
    if not ahead:  # the plain order: every step's physics after its input
        plain = vehicle._lockstep
        vehicle._lockstep = lambda t, meanwhile=None: plain(t)  # type: ignore[method-assign]
    daemon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daemon.bind(("127.0.0.1", 0))
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)

    def send(msg: Any) -> None:
        daemon.sendto(msg.pack(mav), vehicle.address())

    try:
        send(mav.heartbeat_encode(18, 8, 0, 0, 4))
        assert vehicle.await_peer()
        for k in range(ticks):
            ns = k * PERIOD_NS
            if k == 10:
                send(mav.command_long_encode(1, 1, 176, 0, 1, 15, 0, 0, 0, 0, 0))  # GUIDED
                send(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm
            speed, rate = (0.0, 0.0) if k < 20 else (1.0, 0.6 * math.sin(k / 25.0))
            send(mav.set_position_target_local_ned_encode(lockstep_boot_ms(ns), 1, 1, 8, 1511, 0, 0, 0, speed, 0, 0,
                                                          0, 0, 0, 0, rate))
            for _ in range(3):
                vehicle.step()
        assert vehicle.lockstep.answered == ticks and vehicle.lockstep.retries == 0
    finally:
        daemon.close()
        vehicle.close()
    records = [json.loads(line) for line in truth.read_text().splitlines()]
    for record in records:
        record.pop("wall", None)
    return records


def test_a_steps_physics_run_while_the_daemon_ticks_changes_nothing(tmp_path: Path) -> None:
    """Without a loop pass at a beacon's step, that step's physics runs while the vehicle waits for
    the tick: the truth log (states, commands, events) is the plain order's, record for record."""
    early = _scripted_run(tmp_path, "early", 240, ahead=True)
    plain = _scripted_run(tmp_path, "plain", 240, ahead=False)
    states = [r for r in early if r["type"] == "state"]
    assert len(states) > 100 and max(abs(r["v"]) for r in states) > 0.5, "the robot drove"
    assert early == plain
