"""The dead-man guardian on its own: a stand-in daemon process (a real Guardian handle, a real UDP socket or a
pty as its link) is killed with SIGKILL, and what the guardian then writes is parsed as MAVLink."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from vcrl.runtime.guardian import STOP_REPEATS, Guardian, GuardianConfig
from vcrl.runtime.signing import SigningState, clock_timestamp
from vcrl.runtime.telemetry import VehicleStatus
from vcrl.runtime.wire import check_signature, parse

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
TIMEOUT = 20.0


class _Transport:
    def __init__(self, fd: int, peer: object) -> None:
        self.fd, self.peer = fd, peer

    def fileno(self) -> int:
        return self.fd


class _Link:
    """What Guardian.update reads of a MavlinkLink."""

    def __init__(self, transport: _Transport, mode: str, armed: bool, signing: SigningState | None) -> None:
        self.transport, self.signing = transport, signing
        self._vehicle = VehicleStatus(0.0, mode, armed, 1, 1, 0)

    def vehicle(self) -> VehicleStatus:
        return self._vehicle


def stand_in_daemon() -> None:
    """The child: open the link like the daemon, start its guardian, hand it the link, then wait to be killed
    (or, told `bye` on stdin, close the guardian as the daemon's own end does)."""
    spec = json.loads(sys.argv[1])
    if spec["serial"]:
        fd = os.open(spec["serial"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        transport = _Transport(fd, spec["serial"])
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.connect(("127.0.0.1", spec["port"]))
        sock.setblocking(False)
        transport = _Transport(sock.fileno(), sock.getpeername())
    signing = None
    key = None if spec["key"] is None else bytes.fromhex(spec["key"])
    if key is not None:
        signing = SigningState(key, None)
        signing.open()
        signing.timestamp = spec["timestamp"]
    guardian = Guardian(GuardianConfig(
        profile=spec["profile"], system_id=1, autopilot_component=1,
        expected_mode=spec["expected_mode"], signing_key=key,
        signing_store=None if spec["store"] is None else Path(spec["store"]),
    ))
    guardian.start()
    guardian.update(_Link(transport, spec["mode"], True, signing), 0.0)  # type: ignore[arg-type]
    assert guardian.process is not None
    print(json.dumps({"guardian": guardian.process.pid, "source": None if spec["serial"] else sock.getsockname()}),
          flush=True)
    if sys.stdin.readline().strip() == "bye":
        guardian.close()
        print(json.dumps({"closed": True}), flush=True)
    time.sleep(60)


class StandIn:
    def __init__(self, tmp_path: Path, **spec: Any) -> None:
        spec = {"port": 0, "serial": None, "profile": "ardupilot", "expected_mode": "GUIDED", "mode": "GUIDED",
                "key": None, "timestamp": 0, "store": None, **spec}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from tests.runtime.test_guardian import stand_in_daemon; stand_in_daemon()",
             json.dumps(spec)],
            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], TIMEOUT)
        assert ready, "the stand-in daemon did not start"
        started = json.loads(self.proc.stdout.readline())
        self.guardian = int(started["guardian"])
        self.source = None if started["source"] is None else tuple(started["source"])

    def kill(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(TIMEOUT)

    def lines(self) -> list[dict[str, Any]]:
        """Every JSON line written to the shared stdout, once the guardian is gone too (end of file)."""
        out, _ = self.proc.communicate(timeout=TIMEOUT)
        return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


@pytest.fixture
def receiver() -> Any:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def received(sock: socket.socket, quiet: float = 1.0) -> list[tuple[bytes, Any]]:
    """Datagrams until none has come for `quiet` s."""
    out = []
    while select.select([sock], [], [], quiet)[0]:
        out.append(sock.recvfrom(65535))
    return out


def decoded(frames: list[bytes]) -> list[Any]:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out = []
    for raw in frames:
        msgs = parser.parse_buffer(raw) or []
        out.extend(msgs)
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat").read_text().split()
    return stat[2] != "Z"


def test_kill_9_of_its_daemon_makes_the_guardian_send_zero_and_hold_from_the_daemons_address(
        tmp_path: Path, receiver: socket.socket) -> None:
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1])
    daemon.kill()
    datagrams = received(receiver)
    lines = daemon.lines()
    assert {source for _, source in datagrams} == {daemon.source}, "the daemon's own port"
    msgs = decoded([data for data, _ in datagrams])
    targets = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    holds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
    assert len(targets) == len(holds) == STOP_REPEATS
    assert all(t.vx == t.vy == t.yaw_rate == 0.0 and t.type_mask == 1511 and t.coordinate_frame == 8 for t in targets)
    assert all(h.command == mavlink.MAV_CMD_DO_SET_MODE and (h.param1, h.param2) == (1.0, 4.0) for h in holds)
    assert {m.get_srcSystem() for m in msgs} == {1} and {m.get_srcComponent() for m in msgs} == {191}
    (said,) = [line for line in lines if line.get("kind") == "guardian"]
    assert said["sent"] == 2 * STOP_REPEATS and said["send_failures"] == 0 and said["first_stop_ms"] < 1000
    assert not alive(daemon.guardian)


def test_px4_gets_zero_local_velocity_and_auto_loiter(tmp_path: Path, receiver: socket.socket) -> None:
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1], profile="px4", expected_mode="OFFBOARD",
                     mode="OFFBOARD")
    daemon.kill()
    msgs = decoded([data for data, _ in received(receiver)])
    daemon.lines()
    targets = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    holds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
    assert len(targets) == len(holds) == STOP_REPEATS
    assert all(t.coordinate_frame == 1 and t.vx == t.vy == t.vz == 0.0 for t in targets)
    assert all((h.param1, h.param2, h.param3) == (1.0, 4.0, 3.0) for h in holds)  # AUTO.LOITER


def test_a_clean_end_says_bye_and_the_guardian_sends_nothing(tmp_path: Path, receiver: socket.socket) -> None:
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1])
    assert daemon.proc.stdin is not None and daemon.proc.stdout is not None
    daemon.proc.stdin.write("bye\n")
    daemon.proc.stdin.flush()
    assert json.loads(daemon.proc.stdout.readline()) == {"closed": True}
    assert not alive(daemon.guardian)  # reaped by close()
    daemon.kill()
    assert received(receiver, quiet=0.5) == []
    assert not [line for line in daemon.lines() if line.get("kind") == "guardian"]


def test_a_vehicle_the_pilot_has_taken_is_left_alone(tmp_path: Path, receiver: socket.socket) -> None:
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1], mode="MANUAL")
    daemon.kill()
    assert received(receiver, quiet=0.5) == []
    (said,) = [line for line in daemon.lines() if line.get("kind") == "guardian"]
    assert said["sent"] == 0 and "armed in MANUAL, not the daemon's to stop" in said["text"]


def test_signals_that_end_the_daemon_do_not_end_the_guardian(tmp_path: Path, receiver: socket.socket) -> None:
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1])
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGABRT):
        os.kill(daemon.guardian, signum)  # systemd's stop, Ctrl-C, a closed terminal, the watchdog's abort
    time.sleep(0.3)
    assert alive(daemon.guardian)
    daemon.kill()
    assert len(decoded([data for data, _ in received(receiver)])) == 2 * STOP_REPEATS
    daemon.lines()


def test_signed_stops_verify_and_are_newer_than_anything_the_daemon_sent(tmp_path: Path,
                                                                          receiver: socket.socket) -> None:
    ahead = clock_timestamp() + 10 * 100_000  # the daemon's timestamp 10 s past the clock (an autopilot ahead)
    store = tmp_path / "signing.timestamps"
    daemon = StandIn(tmp_path, port=receiver.getsockname()[1], key=KEY.hex(), timestamp=ahead, store=str(store))
    daemon.kill()
    raws = [data for data, _ in received(receiver)]
    daemon.lines()
    frames = [frame for raw in raws for frame in parse(raw).frames]
    assert len(frames) == 2 * STOP_REPEATS and all(frame.signed for frame in frames)
    fields = [check_signature(KEY, frame) for frame in frames]
    assert all(f.valid for f in fields)
    stamps = [f.timestamp for f in fields]
    assert stamps[0] > ahead and stamps == sorted(set(stamps))
    persisted = json.loads(store.read_text())["timestamp"]
    assert persisted >= stamps[-1]  # a restarted daemon starts past the guardian's frames


def test_a_serial_link_is_written_through_the_inherited_descriptor(tmp_path: Path) -> None:
    controller, device = os.openpty()
    os.set_blocking(controller, False)
    daemon = StandIn(tmp_path, serial=os.ttyname(device))
    os.close(device)
    import termios
    import tty

    tty.setraw(controller, termios.TCSANOW)
    daemon.kill()
    data = b""
    while select.select([controller], [], [], 1.0)[0]:
        try:
            data += os.read(controller, 65535)
        except OSError:
            break
    daemon.lines()
    os.close(controller)
    msgs = decoded([data])
    assert [m.get_type() for m in msgs].count("COMMAND_LONG") == STOP_REPEATS
    assert [m.get_type() for m in msgs].count("SET_POSITION_TARGET_LOCAL_NED") == STOP_REPEATS


# -- the daemon's hooks: a clean end and Ctrl-C say bye, so only --on-finish's HOLD goes out ----------------


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.fixtures.bundles import make_test_bundle

    return make_test_bundle(tmp_path_factory.mktemp("bundle") / "b", subtask_ids=["c0"])


@pytest.mark.parametrize("ending", ["goal", "ctrl-c", "systemctl-stop"])
def test_a_clean_end_or_ctrl_c_sends_nothing_beyond_on_finish(bundle: Path, ending: str) -> None:
    from tests.runtime.mavlink_peer import HOLD, AutopilotPeer
    from vcrl.core.frames import yaw_ned_from_enu

    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), lockstep_hz=80.0).start() as peer:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0",
             "--json-log", "--frame-offset=0,0,0", "--max-wait", "20", "--clock", "vehicle"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        if ending != "goal":
            end = time.monotonic() + 60.0
            while time.monotonic() < end and not any(c.vx > 0.5 for c in peer.commands_since(0.0)):
                time.sleep(0.01)
            # A terminal's Ctrl-C, and systemd's stop under KillMode=control-group, reach both processes.
            os.killpg(proc.pid, signal.SIGINT if ending == "ctrl-c" else signal.SIGTERM)
        out, err = proc.communicate(timeout=90)  # end of file: the guardian has exited too
        time.sleep(0.5)
        holds = [params for command, params in peer.requests if command == mavlink.MAV_CMD_DO_SET_MODE
                 and params[1] == HOLD]
    expected = {"goal": 0, "ctrl-c": 128 + signal.SIGINT, "systemctl-stop": 128 + signal.SIGTERM}[ending]
    assert proc.returncode == expected, err
    lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [n for n in lines if n.get("kind") == "on_finish"]
    assert len(holds) == 1, holds  # --on-finish hold's request, and no guardian's
    assert not [n for n in lines if n.get("kind") == "guardian"]


class _Capture:
    """A transport that keeps what the link writes."""

    datagrams = True
    peer = ("127.0.0.1", 9)

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    def close(self) -> None:
        pass


class _Frozen:
    def now(self) -> float:
        return 0.0


@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
@pytest.mark.parametrize("signed", [False, True])
def test_the_guardians_frames_are_byte_for_byte_the_links_stop_and_hold(profile: str, signed: bool) -> None:
    from vcrl.runtime.guardian import stop_frames
    from vcrl.runtime.link import LinkConfig, MavlinkLink, Profile

    link = MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", profile=Profile(profile), system_id=3,
                                  autopilot_component=2), _Frozen())
    capture = _Capture()
    link.transport = capture  # type: ignore[assignment]
    link.signing = SigningState(KEY, None, wall_clock=lambda: 1.6e9) if signed else None
    link.stop(0.0)
    link.request_hold()
    signer = SigningState(KEY, None, wall_clock=lambda: 1.6e9) if signed else None
    assert stop_frames(profile, 3, 2, seq=1, boot_ms=0, signer=signer) == capture.sent


def test_a_daemon_whose_guardian_dies_stops_the_mission(bundle: Path) -> None:
    from tests.runtime.mavlink_peer import AutopilotPeer
    from vcrl.core.frames import yaw_ned_from_enu

    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), lockstep_hz=80.0).start() as peer:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0",
             "--json-log", "--frame-offset=0,0,0", "--max-wait", "20", "--clock", "vehicle"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        end = time.monotonic() + 60.0
        while time.monotonic() < end and not any(c.vx > 0.5 for c in peer.commands_since(0.0)):
            time.sleep(0.01)
        (guardian,) = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        os.kill(int(guardian), signal.SIGKILL)
        lost = peer.now()
        out, err = proc.communicate(timeout=60)
        later = peer.commands_since(lost)
    assert proc.returncode == 3, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["reason"] == "guardian_lost" and "the daemon's death would go unguarded" in summary["detail"]
    stopped = next(i for i, c in enumerate(later) if c.vx == 0.0)
    assert later[stopped].time - lost <= 1.1  # checked once a second on the daemon's clock
    assert all(c.vx == 0.0 for c in later[stopped:])
