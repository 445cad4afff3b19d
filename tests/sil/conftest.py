"""Fixtures for SIL tests: the vehicle as a real subprocess, and a pymavlink companion computer.

`start_vehicle(*args)` starts `vcrl sil-vehicle` (listening on a free UDP port on
127.0.0.1, with a control socket and a truth log in tmp_path), waits for its ready
line and returns a `VehicleProcess`. Every process started is killed (by PID) at
teardown, whatever the test did; the ready wait and every request have timeouts, and
the tests carry pytest-timeout marks, so nothing here can hang CI.

`companion(vehicle)` is the "companion computer": a real UDP socket speaking MAVLink 2
with pymavlink, receiving in a background thread and optionally streaming a setpoint
at a fixed rate.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "missions" / "warthog.yaml"
READY_TIMEOUT = 20.0
"""Seconds to wait for the vehicle's ready line (imports and the world take about 1 s)."""
LIFETIME = 120.0
"""Vehicle seconds after which a test's vehicle ends by itself (a test needs 10 at most)."""

GUIDED = 15
HOLD = 4
BODY_NED = 8
BODY_FRD = 12
LOCAL_NED = 1
VELOCITY_AND_YAW_RATE = 1511
"""type_mask: vx, vy, vz and yaw_rate used, everything else ignored (ArduPilot Rover's GUIDED mask)."""


class VehicleProcess:
    """A running `vcrl sil-vehicle` and the ways to reach it."""

    def __init__(
        self, proc: subprocess.Popen[str], info: dict[str, Any], truth_log: Path, stderr_path: Path
    ) -> None:
        self.proc = proc
        self.info = info
        self.truth_log = truth_log
        self.stderr_path = stderr_path
        self.address = ("127.0.0.1", int(info["mavlink_port"]))
        self.control_address = ("127.0.0.1", int(str(info["control"]).rsplit(":", 1)[1]))
        self.summary: dict[str, Any] | None = None

    def control(self, op: str, timeout: float = 3.0, **fields: Any) -> dict[str, Any]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(timeout)
            sock.sendto(json.dumps({"op": op, **fields}).encode(), self.control_address)
            reply: dict[str, Any] = json.loads(sock.recv(1 << 20))
        return reply

    def status(self) -> dict[str, Any]:
        return self.control("status")

    def fault(self, kind: str, **fields: Any) -> dict[str, Any]:
        reply = self.control("fault", kind=kind, **fields)
        assert reply["ok"], reply
        return dict(reply["fault"])

    def stop(self, timeout: float = 10.0) -> dict[str, Any]:
        """SIGTERM, wait, and return the stopped line's summary."""
        if self.proc.poll() is None:
            self.proc.terminate()
        out, _ = self.proc.communicate(timeout=timeout)
        lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        stopped = [line for line in lines if line.get("stopped")]
        assert stopped, f"no stopped line in {out!r}; stderr: {self.stderr_path.read_text()[-2000:]}"
        self.summary = stopped[-1]["summary"]
        return self.summary

    def records(self, kind: str | None = None) -> list[dict[str, Any]]:
        from vcrl.sil.truth import read_truth_log

        records = read_truth_log(self.truth_log)
        return [r for r in records if kind is None or r["type"] == kind]

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.records("event") if r["event"] == name]

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, 9)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)
        for stream in (self.proc.stdout,):
            if stream is not None:
                stream.close()


def launch_vehicle(
    tmp_path: Path, *args: str, mission: Path = MISSION, name: str = "vehicle"
) -> VehicleProcess:
    """Start the vehicle (listening on a free port unless args say --connect) and wait for its ready line.

    Unless args give one, a --duration of LIFETIME vehicle seconds ends the process by
    itself should the test process die without its teardown (pytest-timeout's thread
    method, a kill): no orphan outlives a run by more than that.
    """
    truth = tmp_path / f"{name}-truth.jsonl"
    stderr_path = tmp_path / f"{name}-stderr.txt"
    where = [] if "--connect" in args else ["--listen", "udp:127.0.0.1:0"]
    lifetime = [] if "--duration" in args else ["--duration", str(LIFETIME)]
    command = [
        sys.executable, "-m", "vcrl.core.cli", "sil-vehicle", "--mission", str(mission), *where,
        "--control-port", "0", "--truth-log", str(truth), *lifetime, *args,
    ]  # fmt: skip
    with stderr_path.open("w") as stderr:
        proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True)
    deadline = time.monotonic() + READY_TIMEOUT
    assert proc.stdout is not None
    while True:
        remaining = deadline - time.monotonic()
        readable, _, _ = select.select([proc.stdout], [], [], max(remaining, 0.0))
        if not readable:
            os.kill(proc.pid, 9)
            proc.wait(timeout=5)
            pytest.fail(
                f"vehicle not ready after {READY_TIMEOUT} s; stderr: {stderr_path.read_text()[-2000:]}"
            )
        line = proc.stdout.readline()
        if not line:
            proc.wait(timeout=5)
            pytest.fail(
                f"vehicle exited with {proc.returncode} before ready; stderr: {stderr_path.read_text()[-2000:]}"
            )
        if line.startswith("{"):
            info = json.loads(line)
            if info.get("ready"):
                return VehicleProcess(proc, info, truth, stderr_path)


@pytest.fixture
def start_vehicle(tmp_path: Path) -> Iterator[Callable[..., VehicleProcess]]:
    started: list[VehicleProcess] = []

    def start(*args: str, mission: Path = MISSION) -> VehicleProcess:
        vehicle = launch_vehicle(tmp_path, *args, mission=mission, name=f"vehicle{len(started)}")
        started.append(vehicle)
        return vehicle

    yield start
    for vehicle in started:
        vehicle.kill()


LOCKSTEP_HZ = 60.0
"""Control rate of a lockstep test vehicle (`LOCKSTEP`): its companion answers 60 beacons a second."""
LOCKSTEP = ("--lockstep-hz", f"{LOCKSTEP_HZ:g}")
"""Vehicle options that put a test vehicle in lockstep with its `Companion`."""


def vehicle_sleep(vehicle: VehicleProcess, seconds: float, timeout: float = 60.0) -> None:
    """Let `seconds` of vehicle time pass, however fast the vehicle runs on this machine now."""
    end = vehicle.status()["t"] + seconds
    deadline = time.monotonic() + timeout
    while vehicle.status()["t"] < end:
        assert time.monotonic() < deadline, f"the vehicle did not reach t={end:g} s within {timeout:g} s"
        time.sleep(0.01)


class Companion:
    """A MAVLink 2 peer on 127.0.0.1 (system 255, component 191 like the onboard daemon).

    With `lockstep_hz` (a vehicle run with --lockstep-hz) it is the vehicle's lockstep peer:
    at each time beacon it sends its stream's setpoint when due, then answers, so the
    stream's rate and phase are exact on the vehicle's clock whatever the machine's load.
    """

    def __init__(self, address: tuple[str, int], system_id: int = 255, component_id: int = 191,
                 lockstep_hz: float | None = None) -> None:
        self.address = address
        self.lockstep_hz = lockstep_hz
        self._beacons = 0
        self._pending: tuple[int, tuple[Callable[[], Any], float]] | None = None
        self.frames_per_datagram: list[int] = []
        """MAVLink frames in each datagram received, in order."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._lock = threading.Lock()
        self._messages: list[tuple[float, Any]] = []
        self._closing = threading.Event()
        self._stream: tuple[Callable[[], Any], float] | None = None
        self._threads = [
            threading.Thread(target=self._receive, daemon=True),
            threading.Thread(target=self._send_stream, daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        self.send(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
        )

    def _receive(self) -> None:
        while not self._closing.is_set():
            try:
                datagram = self.sock.recv(65535)
            except (TimeoutError, OSError):
                continue
            stamp = time.monotonic()
            messages = self._parser.parse_buffer(datagram) or []
            self.frames_per_datagram.append(len(messages))
            for msg in messages:
                with self._lock:
                    self._messages.append((stamp, msg))
                if self.lockstep_hz is not None and msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                    self._on_beacon(int(msg.ts1))

    def _on_beacon(self, ns: int) -> None:
        assert self.lockstep_hz is not None
        pending = self._pending
        if pending is not None and ns >= pending[0]:
            self._stream, self._pending = pending[1], None
        stream = self._stream
        if stream is not None:
            factory, period = stream
            every = max(1, round(period * self.lockstep_hz))
            if self._beacons % every == 0:
                self.send(factory())
        self._beacons += 1
        self.send(self.mav.timesync_encode(max(1, ns), ns))

    def _send_stream(self) -> None:
        next_send = time.monotonic()
        while not self._closing.is_set():
            if self.lockstep_hz is not None:
                return  # the beacons pace the stream
            stream = self._stream
            now = time.monotonic()
            if stream is None:
                next_send = now
                time.sleep(0.005)
                continue
            factory, period = stream
            if now >= next_send:
                self.send(factory())
                next_send += period
            time.sleep(min(0.005, max(0.0, next_send - time.monotonic())))

    def send(self, msg: Any) -> None:
        with self._lock:
            data = msg.pack(self.mav)
        self.sock.sendto(data, self.address)

    def stream(self, factory: Callable[[], Any] | None, hz: float = 20.0) -> None:
        """Send factory() at hz from a background thread (None stops)."""
        self._stream = None if factory is None else (factory, 1.0 / hz)

    def stream_from(self, t: float, factory: Callable[[], Any], hz: float = 20.0) -> None:
        """Lockstep: switch the stream to factory() at the first beacon at or after vehicle time t (s)."""
        assert self.lockstep_hz is not None, "a switch at a vehicle time needs a lockstep companion"
        self._pending = (round(t * 1e9), (factory, 1.0 / hz))

    def received(self, kind: str, since: float = 0.0, until: float = math.inf) -> list[Any]:
        with self._lock:
            return [m for t, m in self._messages if since <= t < until and m.get_type() == kind]

    def received_at(self, kind: str, since: float = 0.0) -> list[tuple[float, Any]]:
        with self._lock:
            return [(t, m) for t, m in self._messages if t >= since and m.get_type() == kind]

    def count_stamped(self, kind: str, start: float, end: float) -> int:
        """Messages of a kind whose time_boot_ms lies in [start, end) seconds of vehicle time."""
        return sum(1 for m in self.received(kind) if start <= m.time_boot_ms / 1000.0 < end)

    def wait_for(
        self,
        kind: str,
        predicate: Callable[[Any], bool] = lambda m: True,
        timeout: float = 3.0,
        since: float = 0.0,
    ) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for msg in self.received(kind, since):
                if predicate(msg):
                    return msg
            time.sleep(0.01)
        raise AssertionError(f"no {kind} matching within {timeout} s")

    def command(self, command: int, *params: float, timeout: float = 3.0) -> int:
        """Send COMMAND_LONG to system 1 and return the COMMAND_ACK result."""
        p = [*params, *([0.0] * (7 - len(params)))]
        since = time.monotonic()
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        ack = self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout, since)
        return int(ack.result)

    def set_mode(self, custom_mode: int) -> int:
        return self.command(
            mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode
        )

    def arm(self) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def set_interval(self, msg_id: int, hz: float) -> int:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def velocity(
        self,
        vx: float,
        yaw_rate: float = 0.0,
        *,
        vy: float = 0.0,
        frame: int = BODY_NED,
        mask: int = VELOCITY_AND_YAW_RATE,
    ) -> Any:
        """SET_POSITION_TARGET_LOCAL_NED as the runtime sends it (NED/FRD semantics)."""
        return self.mav.set_position_target_local_ned_encode(
            0, 1, 1, frame, mask, 0.0, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate
        )

    def close(self) -> None:
        self._closing.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.sock.close()


@pytest.fixture
def companion() -> Iterator[Callable[[VehicleProcess], Companion]]:
    made: list[Companion] = []

    def make(vehicle: VehicleProcess) -> Companion:
        peer = Companion(vehicle.address, lockstep_hz=vehicle.info.get("lockstep_hz"))
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.close()


def guided_and_armed(peer: Companion, timeout: float = 5.0) -> None:
    """Wait for the EKF (a heartbeat past MAV_STATE_BOOT), then GUIDED and arm (ArduPilot personality)."""
    peer.wait_for("HEARTBEAT", lambda m: m.system_status != mavlink.MAV_STATE_BOOT, timeout=timeout)
    assert peer.set_mode(GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert peer.arm() == mavlink.MAV_RESULT_ACCEPTED


# --- SIL harness: vehicle + onboard daemon in a few lines ------------------------------------------
#
# `short_mission` / `short_bundles`: an open-field mission of two ~6 m subtasks (s0, s1) and its
# test bundles ("one": s0, "two": s0 -> s1), so a SIL run takes seconds. `fly(bundle, mission,
# faults=...)` runs vehicle + daemon once through the harness in this process and returns its
# RunResult; `sil_cli(*args)` runs `vcrl sil ...` as a subprocess. Every child process either
# starts is killed by PID at teardown (checked against /proc so a reused PID is left alone).

SHORT_MISSION_YAML = """\
# An open field with two short subtasks for SIL tests (no buildings: nothing to hit).
schema: vcrl.mission/1
name: sil-short
site:
  bounds: {xmin: -14.0, xmax: 22.0, ymin: -12.0, ymax: 12.0}
  buildings: []
  barricades: []
  ground_patches: []
robot:
  v_min: 0.0
  v_max: 2.0
  omega_min: -1.0
  omega_max: 1.0
  footprint_radius: 0.6
  dynamics: {tau_v: 0.25, tau_omega: 0.15, accel_max: 1.5, alpha_max: 3.0}
tolerances:
  entry: {radius: 3.0, heading: 0.5}
  exit: {radius: 1.0, heading: 0.4}
waypoints:
  a: [-6.0, 0.0, 0.0]
  b: [0.0, 0.0, 0.0]
  c: [5.0, 3.0, 0.6]
subtasks:
  - {id: s0, from: a, to: b, max_duration: 12.0}
  - {id: s1, from: b, to: c, max_duration: 12.0}
task: {initial: a, goal: c, delta: 0.05}
rates: {control_hz: 80.0, decision_hz: 10.0}
reward: {success: 5.0, collision: -20.0, distance: 0.01, heading: 0.01, heading_change: 0.05}
training: {initial_steps: 1000, steps_per_round: 1000, max_steps: 4000, estimation_rollouts: 10}
"""
SIL_CLI_TIMEOUT = 240.0
"""Seconds a `vcrl sil` subprocess may take before the fixture interrupts it."""
_CHILD_MARKERS = ("sil-vehicle", "vcrl.core.cli run", "vcrl.sil.forkserver")


@pytest.fixture(scope="session")
def short_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sil-mission") / "sil-short.yaml"
    path.write_text(SHORT_MISSION_YAML, encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def short_bundles(short_mission: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from tests.fixtures.bundles import make_test_bundle

    root = tmp_path_factory.mktemp("sil-bundles")
    return {
        "one": make_test_bundle(root / "one", short_mission, ["s0"]),
        "two": make_test_bundle(root / "two", short_mission, ["s0", "s1"]),
    }


def certified_half_bundle(root: Path) -> tuple[Path, Path]:
    """The short mission asking only 0.5 (delta 0.5), and a fixture bundle for it whose certificate
    states that threshold (80% confidence; the sequential looks fall at 4, 8, 16, 32 missions)."""
    from tests.fixtures.bundles import edit_manifest, make_test_bundle
    from vcrl.core.certificate import Certificate, Count

    mission = root / "sil-short-half.yaml"
    mission.write_text(SHORT_MISSION_YAML.replace("delta: 0.05", "delta: 0.5"), encoding="utf-8")
    bundle = make_test_bundle(root / "certified", mission, ["s0"])
    manifest = json.loads((bundle / "manifest.json").read_text(encoding="utf-8"))
    cert = Certificate.derive(confidence=0.8, attempt=1, required=0.5,
                              mission_sha256=manifest["mission"]["source_sha256"], eval_hz=10.0,
                              missions=Count(20, 20, 7), per_subtask={"s0": Count(20, 20, 8)})
    edit_manifest(bundle, lambda tree: tree.__setitem__("certificate", cert.to_json()))
    return bundle, mission


def kill_sil_children(pids: list[int]) -> None:
    """SIGKILL each PID that is still one of our vehicle or daemon processes."""
    for pid in pids:
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if any(marker in cmdline for marker in _CHILD_MARKERS):
            import contextlib

            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)


@pytest.fixture
def fly(tmp_path: Path) -> Iterator[Callable[..., Any]]:
    """fly(bundle, mission, faults="", on_stale=None, **HarnessConfig fields) -> sil.sil_runs.RunResult."""
    from vcrl.sil import faultplan, harness
    from vcrl.sil import runs as sil_runs

    pids: list[int] = []
    runs = [0]

    def run(bundle: Path, mission: Path, faults: str = "", on_stale: str | None = None, **fields: Any) -> Any:
        runs[0] += 1
        record_dir = tmp_path / f"fly-{runs[0]}"
        record_dir.mkdir()
        config = sil_runs.HarnessConfig(bundle=bundle, mission=mission, record_dir=record_dir, **fields)
        ctx = harness.load_context(config)
        return harness.run_once(
            ctx, 1, faultplan.parse_fault_plans(faults), on_stale, started=lambda child: pids.append(child.pid)
        )

    yield run
    kill_sil_children(pids)


class SilCli:
    """A finished `vcrl sil` subprocess: exit code, stdout, stderr, and the children it reported."""

    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode = returncode
        self.stdout = stdout
        self.stderr = stderr
        self.child_pids = child_pids(stderr)

    def json(self) -> dict[str, Any]:
        report: dict[str, Any] = json.loads(self.stdout)
        return report


def child_pids(progress: str) -> list[int]:
    """The vehicle and daemon PIDs in the harness's progress lines (`vehicle pid N ..., daemon pid M`)."""
    import re

    return [int(pid) for pid in re.findall(r"(?:vehicle|daemon) pid (\d+)", progress)]


def run_sil_cli(*args: str, timeout: float = SIL_CLI_TIMEOUT) -> SilCli:
    """`vcrl sil ARGS` to the end; interrupted (SIGINT, then SIGKILL) past `timeout`; children killed by PID."""
    command = [sys.executable, "-m", "vcrl.core.cli", "sil", *args]
    proc = subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, 2)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, 9)
            out, err = proc.communicate(timeout=5)
        kill_sil_children(child_pids(err))
        pytest.fail(f"vcrl sil {' '.join(args)} ran over {timeout:g} s; stderr: {err[-2000:]}")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, 9)
            proc.wait(timeout=5)
    result = SilCli(proc.returncode, out, err)
    kill_sil_children(result.child_pids)
    return result


@pytest.fixture
def busy_cores() -> Iterator[list[int]]:
    """Two processes that spin for the whole test, loading both cores of the machine (killed by PID)."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield [p.pid for p in spinners]
    finally:
        for proc in spinners:
            proc.kill()
            proc.wait(timeout=5)


# --- the replay tests' bundle and route (module-scoped; a test module's own fixture wins) ---------------


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.fixtures.bundles import make_test_bundle

    return make_test_bundle(tmp_path_factory.mktemp("bundle") / "south")


@pytest.fixture(scope="module")
def bundle(bundle_dir: Path) -> Any:
    from vcrl.runtime.bundle import load_bundle

    return load_bundle(bundle_dir)


@pytest.fixture(scope="module")
def south() -> Any:
    from tests.sil.bagfactory import route
    from tests.sil.routes import MISSION, SOUTH

    return route([MISSION.waypoints[n] for n in SOUTH], rate_hz=50.0)
