"""Real flight records without MAVLink: the daemon's own parts flying a simulated unicycle.

`fly(bundle, record)` runs what `vcrl run` runs per tick (`runtime.daemon.build_mission`,
`SafetyMonitor`, `ControlTick`, `FlightRecorder`) against a unicycle that follows the
commands with a first-order lag; odometry arrives at `odom_hz` with a little receive
jitter, and ticks wake a little late, as on a real loop, so the record's own tick
times and odometry stamps matter. Time is wall-clock-like (epoch seconds) and all of
it is simulated: the function reads no clock.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path

from vcrl.runtime.bundle import load_bundle
from vcrl.runtime.daemon import build_mission
from vcrl.runtime.loop import ControlTick, TickTimings
from vcrl.runtime.mission import MissionConfig
from vcrl.runtime.record import FlightRecorder
from vcrl.runtime.safety import SafetyConfig, SafetyMonitor
from vcrl.runtime.telemetry import Telemetry, VehicleStatus

START_S = 1_717_000_000.0


@dataclass
class Unicycle:
    x: float
    y: float
    psi: float
    v: float = 0.0
    omega: float = 0.0
    tau: float = 0.2

    def step(self, dt: float, v_cmd: float, omega_cmd: float) -> None:
        self.v += (v_cmd - self.v) * min(1.0, dt / self.tau)
        self.omega += (omega_cmd - self.omega) * min(1.0, dt / self.tau)
        self.x += self.v * math.cos(self.psi) * dt
        self.y += self.v * math.sin(self.psi) * dt
        self.psi = math.atan2(math.sin(self.psi + self.omega * dt), math.cos(self.psi + self.omega * dt))


class SimulatedLink:
    """TelemetrySource and CommandSink of the simulated vehicle."""

    def __init__(self, robot: Unicycle, ready_after: float) -> None:
        self.robot = robot
        self.ready_after = ready_after
        self.telemetry: Telemetry | None = None
        self.command = (0.0, 0.0)
        self.now = 0.0

    def latest(self) -> Telemetry | None:
        return self.telemetry

    def vehicle(self) -> VehicleStatus | None:
        ready = self.now >= self.ready_after
        return VehicleStatus(self.now, "GUIDED" if ready else "HOLD", ready, 1, 1, 15 if ready else 4)

    def send(self, stamp: float, v: float, omega: float) -> None:
        self.command = (v, omega)

    def stop(self, stamp: float) -> None:
        self.command = (0.0, 0.0)


def fly(
    bundle: Path,
    record: Path,
    *,
    rate_hz: float = 80.0,
    odom_hz: float = 50.0,
    max_seconds: float = 200.0,
    seed: int = 0,
    start_s: float = START_S,
    stop_burst: float = 0.5,
    ready_after: float = 0.0,
    abort_after: float | None = None,
) -> Path:
    """Fly the bundle's mission from its initial pose, recording to `record`; return `record`.

    The vehicle reports GUIDED and armed from `ready_after` s on (HOLD, disarmed before);
    with `abort_after` the operator stops the mission then (as SIGTERM does).
    """
    loaded = load_bundle(bundle)
    initial = loaded.manifest.mission.task.initial
    robot = Unicycle(initial.x, initial.y, initial.psi)
    link = SimulatedLink(robot, start_s + ready_after)
    timings = TickTimings()
    mission = build_mission(loaded, timings, MissionConfig())
    safety = SafetyMonitor(SafetyConfig(expected_mode="GUIDED"))
    rng = random.Random(seed)
    with FlightRecorder(record, queue_size=1 << 20) as recorder:
        control = ControlTick(mission, safety, link, link, timings, recorder)
        period = 1.0 / rate_hz
        next_odom = 0.0
        stop_at = None
        sim_t = 0.0
        k = 0
        while sim_t < max_seconds:
            woke = k * period + rng.uniform(0.0, 0.0008)  # the tick wakes a little late
            while next_odom <= woke:  # odometry that arrived before the tick woke
                link.telemetry = Telemetry(
                    start_s + next_odom,
                    start_s + min(next_odom + rng.uniform(0.0, 0.0005), woke),
                    robot.x,
                    robot.y,
                    robot.psi,
                    robot.v,
                    robot.omega,
                )
                next_odom += 1.0 / odom_hz
            link.now = start_s + woke
            if abort_after is not None and woke >= abort_after and not mission.state.terminal:
                out = control.abort(start_s + woke, "SIGTERM received: stopping")
            else:
                out = control(start_s + woke)
            robot.step(period, *link.command)
            sim_t = woke
            k += 1
            if out.state.terminal:
                stop_at = woke + stop_burst if stop_at is None else stop_at
                if woke >= stop_at:
                    break
    return record


def with_json_diagnostics(record: Path, out: Path) -> Path:
    """`record` as vcrl wrote it before ticks were TickDiagnostics: /vcrl/diagnostics as std_msgs/String JSON
    (the same values, `stamp` included), every other message as it is."""
    import json

    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    from vcrl.runtime.record import DIAGNOSTICS_TOPIC, STRING_TYPE, decode_tick, record_typestore

    store = record_typestore()
    with Reader(record) as reader:
        messages = [(c.topic, c.msgtype, t, raw) for c, t, raw in reader.messages()]
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, msgtype, stamp, raw in messages:
            if topic == DIAGNOSTICS_TOPIC:
                text = json.dumps({"stamp": stamp, **decode_tick(raw)}, allow_nan=True, separators=(",", ":"))
                raw, msgtype = store.serialize_cdr(store.types[STRING_TYPE](data=text), STRING_TYPE), STRING_TYPE
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], stamp, raw)
    return out
