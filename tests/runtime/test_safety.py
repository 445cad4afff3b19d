"""Safety: the monitor's rules, and each hazard stopping a real flight within one tick.

The flights run the real daemon in this process (test bundle with ONNX go-to-goal
models, MAVLink over UDP on 127.0.0.1, flight record on) against the scripted
autopilot peer, inject a fault mid-subtask and check, at the peer, that zero
velocity arrived within one control tick of the fault becoming detectable, that
the right event was raised, and, in the record, that no command was computed from
stale or non-finite data.

They fly in lockstep (`--clock vehicle`): the peer's simulated time is the daemon's,
so every latency here is simulated time, exact to the tick and the same on a loaded
machine. One real-time flight (marked `realtime`) keeps the wall-clock path honest.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.fixtures.bundles import make_test_bundle
from tests.runtime.mavlink_peer import GUIDED, HOLD, AutopilotPeer
from vcrl.core.frames import yaw_ned_from_enu
from vcrl.runtime.daemon import ClockSource, Daemon, DaemonConfig
from vcrl.runtime.mission import MissionState
from vcrl.runtime.record import FlightRecord, read_record
from vcrl.runtime.safety import Hazard, SafetyConfig, SafetyMonitor, StalePolicy
from vcrl.runtime.telemetry import Telemetry, VehicleStatus

CONTROL_HZ = 80.0  # the test bundle's
TICK = 1.0 / CONTROL_HZ
EPS = 1e-6

# -- the monitor's rules ----------------------------------------------------------------------

MONITOR = SafetyMonitor(SafetyConfig(expected_mode="GUIDED", stale_after=0.1, heartbeat_timeout=1.5))
VEHICLE = VehicleStatus(9.0, "GUIDED", True, 1, 1, 15)


def telemetry(received: float, **values: float) -> Telemetry:
    base = {"x": 1.0, "y": 2.0, "psi": 0.5, "v": 0.0, "omega": 0.0}
    return Telemetry(received, received, **{**base, **values})


@pytest.mark.parametrize(
    ("now", "sample", "vehicle", "hazard"),
    [
        (10.0, telemetry(9.95), None, Hazard.NO_LINK),
        (10.0, telemetry(9.95), VEHICLE._replace(received=8.49), Hazard.LINK_LOST),
        (10.0, None, VEHICLE, Hazard.NO_TELEMETRY),
        (10.0, telemetry(9.95, y=math.nan), VEHICLE, Hazard.NONFINITE_TELEMETRY),
        (10.0, telemetry(9.95, omega=math.inf), VEHICLE, Hazard.NONFINITE_TELEMETRY),
        (10.0, telemetry(9.899), VEHICLE, Hazard.STALE_TELEMETRY),
        (10.0, telemetry(9.95), VEHICLE._replace(mode="HOLD"), Hazard.VEHICLE_NOT_READY),
        (10.0, telemetry(9.95), VEHICLE._replace(armed=False), Hazard.VEHICLE_NOT_READY),
        (10.0, telemetry(9.9), VEHICLE._replace(received=8.5), None),  # both exactly at their limits
        # Finite values whose sum overflows are not "non-finite" (the fast finite test falls back to the exact one).
        (10.0, telemetry(9.95, x=1.7e308, y=1.7e308), VEHICLE, None),
        (10.0, telemetry(9.95, x=1.7e308, y=-math.inf), VEHICLE, Hazard.NONFINITE_TELEMETRY),
    ],
)
def test_monitor_rules(now: float, sample: Telemetry | None, vehicle: VehicleStatus | None, hazard: Hazard | None) -> None:
    verdict = MONITOR.check(now, sample, vehicle)
    assert verdict.hazard is hazard
    assert verdict.ok == (hazard is None) and bool(verdict.detail) == (hazard is not None)


def test_monitor_detail_names_the_bad_field_and_the_age() -> None:
    assert "y=nan" in MONITOR.check(10.0, telemetry(9.95, y=math.nan), VEHICLE).detail
    assert "250 ms old" in MONITOR.check(10.0, telemetry(9.75), VEHICLE).detail
    assert "HOLD disarmed" in MONITOR.check(10.0, telemetry(9.95), VEHICLE._replace(mode="HOLD", armed=False)).detail


def test_config_rejects_nonsense_limits() -> None:
    with pytest.raises(ValueError, match="stale_after"):
        SafetyConfig(expected_mode="GUIDED", stale_after=0.0)


# -- hazards in flight ------------------------------------------------------------------------


class Monotonic:
    """The daemon's clock in real-time flights: plain monotonic time, the peer's time base too."""

    def now(self) -> float:
        return time.monotonic()


@dataclass
class Flight:
    exit_code: int
    daemon: Daemon
    peer: AutopilotPeer
    log: list[dict[str, Any]]
    fault_at: float
    record: FlightRecord
    lockstep: bool

    def events(self) -> list[dict[str, Any]]:
        return [line for line in self.log if line["type"] == "event"]

    def event(self, reason: str) -> dict[str, Any]:
        return next(e for e in self.events() if e["reason"] == reason)

    def ticks(self) -> list[dict[str, Any]]:
        """Per-tick diagnostics, stamps in seconds on the daemon's (= the peer's) clock."""
        return [{**d, "stamp": d["stamp"] * 1e-9} for d in self.record.diagnostics]

    def tick_at(self, stamp: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """The tick that ran at `stamp` (an event's) and the one before it."""
        ticks = self.ticks()
        i = min(range(len(ticks)), key=lambda k: abs(ticks[k]["stamp"] - stamp))
        assert abs(ticks[i]["stamp"] - stamp) < EPS
        return ticks[i], ticks[i - 1]


def fly(tmp_path: Path, inject: Callable[[AutopilotPeer], float], *, read_back: bool = True, realtime: bool = False,
        speedup: float | None = None, after: float = 0.5, **config: Any) -> Flight:
    """Fly c0 of the test bundle; `inject(peer)` runs `after` s into the subtask and returns the fault time.

    In lockstep (default) the peer runs `inject` at the period boundary `after` simulated seconds
    after the daemon entered EXECUTING; `realtime=True` flies on the wall clock, injecting from a thread.
    `speedup` (lockstep): simulated time at most that many times the wall clock's pace, for what
    runs on the wall clock anyway (the record's flush). `read_back=False` leaves the record unread
    (`Flight.record` empty), for tests that break it."""
    bundle = make_test_bundle(tmp_path / "bundle", subtask_ids=["c0"])
    x, y, psi = (-26.0, 0.0, 0.0)  # warthog 'start', c0's entry centre
    peer = AutopilotPeer(north=y, east=x, yaw_ned=yaw_ned_from_enu(psi), lockstep_hz=None if realtime else CONTROL_HZ,
                         speedup=speedup)
    out = io.StringIO()
    settings = {"realtime_priority": 0, "max_wait": 10.0,
                "clock": ClockSource.MONOTONIC if realtime else ClockSource.VEHICLE, **config}
    daemon = Daemon(
        DaemonConfig(bundle=bundle, connect=peer.url, record=tmp_path / "record", **settings), out=out,
        clock=Monotonic() if realtime else None,
    )
    fault_at: list[float] = []

    def injector() -> None:
        while daemon.mission.state is not MissionState.EXECUTING:
            time.sleep(0.005)
        time.sleep(after)
        fault_at.append(inject(peer))

    thread = threading.Thread(target=injector, daemon=True) if realtime else None
    if thread is None:
        # Read at a period boundary: the daemon has done every tick due by then and waits.
        peer.when(lambda: daemon.mission.state is MissionState.EXECUTING, lambda: fault_at.append(inject(peer)),
                  after=after)
    try:
        peer.start()
        daemon.setup()
        if thread is not None:
            thread.start()
        code = daemon.run()
        if thread is not None:
            thread.join(timeout=5.0)
    finally:
        peer.close()
    log = [json.loads(line) for line in out.getvalue().splitlines()]
    assert fault_at, "the flight never reached EXECUTING"
    if not realtime:
        assert peer.lockstep.timeouts == 0 and daemon.loop.stats()["free_runs"] == 0, "lockstep held throughout"
    record = read_record(tmp_path / "record") if read_back else FlightRecord(tmp_path / "record")
    return Flight(code, daemon, peer, log, fault_at[0], record, not realtime)


def assert_stopped_at(flight: Flight, event: dict[str, Any], until: float | None = None) -> None:
    """The tick of the event commanded zero (the one before still moved), and the vehicle got only
    zeros from then until `until` (default 0.4 s later). In lockstep the zero reaches the vehicle at
    the event's own simulated instant (before the vehicle steps on); on the wall clock the bound at
    the peer is loose on purpose (this VM stalls 70-150 ms at times, more when loaded)."""
    tick, before = flight.tick_at(event["stamp"])
    assert tick["command"] == [0.0, 0.0] and tick["state"] == event["to"]
    assert before["command"] != [0.0, 0.0] and before["state"] == "executing"
    zeros = flight.peer.zero_commands_after(event["stamp"] - 0.001)
    if flight.lockstep:
        assert zeros[0].time == pytest.approx(event["stamp"], abs=EPS)
    else:
        assert zeros[0].time - event["stamp"] < 1.0
    end = event["stamp"] + 0.4 if until is None else until
    assert all(c.vx == 0.0 and c.yaw_rate == 0.0 for c in zeros if c.time < end)


def assert_no_command_from_bad_data(flight: Flight, stale_after: float = 0.1) -> None:
    ticks = flight.ticks()
    assert len(ticks) == flight.daemon.loop.ticks  # every tick is in the record
    moving = [d for d in ticks if d["command"] != [0.0, 0.0]]
    assert moving, "the robot never moved"
    for tick in moving:
        assert tick["obs_age"] is not None and 0.0 <= tick["obs_age"] <= stale_after
        assert all(math.isfinite(v) for v in tick["obs"])


def _check_stale_flight(flight: Flight) -> dict[str, Any]:
    assert flight.exit_code == 3
    fault = flight.events()[-1]
    assert (fault["to"], fault["reason"]) == ("fault", "stale_telemetry")
    assert_stopped_at(flight, fault)
    # The first tick that saw the last sample older than 100 ms is the one that stopped.
    last_received = max(o.stamp for o in flight.record.odom) * 1e-9
    first_stale = next(t for t in flight.ticks() if t["stamp"] - last_received > 0.1)
    assert first_stale["stamp"] == pytest.approx(fault["stamp"], abs=EPS)
    assert_no_command_from_bad_data(flight)
    return fault


def test_stale_telemetry_stops_within_one_tick_and_faults(tmp_path: Path) -> None:
    flight = fly(tmp_path, lambda peer: peer.set(freeze=True))
    fault = _check_stale_flight(flight)
    # Stop latency in simulated time: the last sample came at least a period before the freeze,
    # and 100 ms after it the next tick stops.
    assert 0.1 - 2 * TICK - EPS <= fault["stamp"] - flight.fault_at <= 0.1 + EPS


def test_stuck_telemetry_is_stale_telemetry(tmp_path: Path) -> None:
    """Samples that repeat, time stamp and all (a hung estimator behind a live link), are no news."""
    flight = fly(tmp_path, lambda peer: peer.set(stuck=True))
    fault = _check_stale_flight(flight)
    assert flight.daemon.link.counters.dropped_samples > 0  # the repeats arrived and were dropped
    assert 0.1 - 2 * TICK - EPS <= fault["stamp"] - flight.fault_at <= 0.1 + EPS


@pytest.mark.realtime
def test_stale_telemetry_stops_on_the_wall_clock(tmp_path: Path) -> None:
    """The robot's path (monotonic clock, fixed-rate loop); bounds at the peer loose for a loaded machine."""
    flight = fly(tmp_path, lambda peer: peer.set(freeze=True), realtime=True)
    fault = _check_stale_flight(flight)
    assert 0.0 < fault["stamp"] - flight.fault_at < 1.0


def test_nan_telemetry_stops_within_one_tick_and_faults(tmp_path: Path) -> None:
    flight = fly(tmp_path, lambda peer: peer.set(nan=True))
    assert flight.exit_code == 3
    fault = flight.events()[-1]
    assert (fault["to"], fault["reason"]) == ("fault", "nonfinite_telemetry")
    assert_stopped_at(flight, fault)
    # The first tick after the first NaN sample arrived is the one that stopped (in lockstep a
    # sample arriving between beacons is stamped with the one before: the tick at that stamp ran).
    first_nan = min(o.stamp for o in flight.record.odom if not math.isfinite(o.y)) * 1e-9
    assert next(t for t in flight.ticks() if t["stamp"] > first_nan + EPS)["stamp"] == pytest.approx(fault["stamp"], abs=EPS)
    assert_no_command_from_bad_data(flight)
    # Within one telemetry period (40 Hz) and a tick of simulated time.
    assert 0.0 < fault["stamp"] - flight.fault_at <= 0.025 + TICK + EPS


def test_heartbeat_loss_stops_and_faults(tmp_path: Path) -> None:
    flight = fly(tmp_path, lambda peer: peer.set(no_heartbeat=True))
    assert flight.exit_code == 3
    fault = flight.events()[-1]
    assert (fault["to"], fault["reason"]) == ("fault", "link_lost")
    assert_stopped_at(flight, fault)  # telemetry kept flowing: it moved right up to this tick
    silence = fault["stamp"] - flight.peer.last_heartbeat_sent
    assert 1.5 < silence <= 1.5 + TICK + EPS  # the first tick past the 1.5 s timeout


def test_mode_change_stops_waits_and_resumes(tmp_path: Path) -> None:
    def hold_then_guided(peer: AutopilotPeer) -> float:
        at = peer.set(mode=HOLD)
        peer.at(at + 0.5, lambda: peer.set(mode=GUIDED))
        return at

    flight = fly(tmp_path, hold_then_guided)
    stop = flight.event("vehicle_not_ready")
    assert stop["to"] == "waiting_for_vehicle"
    resume = flight.event("resumed")
    assert_stopped_at(flight, stop, until=resume["stamp"])
    # The heartbeat announcing HOLD goes out at once: the next tick stops; GUIDED again likewise resumes.
    assert stop["stamp"] - flight.fault_at == pytest.approx(TICK, abs=EPS)
    assert resume["stamp"] - flight.fault_at == pytest.approx(0.5 + TICK, abs=EPS)
    assert flight.exit_code == 0 and flight.events()[-1]["reason"] == "reached_target"


def test_pause_policy_resumes_when_telemetry_is_fresh_again(tmp_path: Path) -> None:
    def freeze_briefly(peer: AutopilotPeer) -> float:
        at = peer.set(freeze=True)
        peer.at(at + 0.4, lambda: peer.set(freeze=False))
        return at

    flight = fly(tmp_path, freeze_briefly, on_stale=StalePolicy.PAUSE)
    pause = flight.event("stale_telemetry")
    assert pause["to"] == "paused"
    resume = flight.event("resumed")
    assert resume["stamp"] > pause["stamp"]
    assert_stopped_at(flight, pause, until=resume["stamp"])
    # Fresh telemetry from the unfreeze on: it resumes within a telemetry period and a tick.
    assert 0.4 < resume["stamp"] - flight.fault_at <= 0.4 + 0.025 + TICK + EPS
    assert flight.exit_code == 0 and flight.events()[-1]["reason"] == "reached_target"
    assert_no_command_from_bad_data(flight)
    summary = flight.log[-1]
    assert summary["type"] == "summary" and [o["result"] for o in summary["outcomes"]] == ["interrupted", "succeeded"]
