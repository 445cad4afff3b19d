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
