"""The dead-man guardian: a second small process that stops the robot when the daemon dies.

The daemon's own faults end in a zero command, but its death (kill -9, a crash, the OOM
killer, the watchdog's SIGABRT) says nothing, and the autopilot's failsafes take seconds
(runtime.audit). So `Daemon.setup()` starts `python -I -m vcrl.runtime.guardian` with
subprocess (fork + exec at once: a process that holds ONNX Runtime's threads is never
forked to run Python) and keeps one end of a Unix SEQPACKET socket pair; the guardian
holds the other. Over it, never through argv or the environment, the daemon hands:

- `setup`: profile, system and autopilot component ids, the mode that is the daemon's, and
  with signing the key, the link id and the signing-state file;
- `link`: the transport's file descriptor itself (SCM_RIGHTS) and the autopilot's address
  once known, again whenever they change (a udpin latch, a tcpin accept). Sharing the
  descriptor, the guardian speaks from the daemon's own address, port and serial device
  (its lock included), so UDP, TCP and serial links are all covered and nothing has to be
  opened after the daemon is gone;
- `vehicle`: the mode and arming it last saw, on change: the guardian stops only a vehicle
  that was armed in the profile's mode (GUIDED / OFFBOARD), never one a pilot has taken;
- `signing`: its newest signing timestamp, twice a second;
- `bye`: the daemon is ending on its own (it has sent its zero command and --on-finish).

When the socket reaches end of file without `bye`, the daemon is dead: the guardian
sends zero velocity and the HOLD request (`stop_frames`: byte for byte what
`MavlinkLink.stop` and `request_hold` send, signed with timestamps past any the daemon
can have used) `STOP_REPEATS` times over `STOP_WINDOW`, writes one JSON line to stdout
(the journal) and exits. It imports only the standard library and runtime.wire /
runtime.signing (pymavlink's message layouts), not the link, numpy or ONNX Runtime: about
27 MB, ready in under 0.1 s.

It ignores SIGTERM, SIGINT, SIGHUP, SIGQUIT and SIGABRT: a terminal's Ctrl-C, systemd's
stop (KillMode=control-group signals every process of the unit) and the watchdog's abort
must not take it down with the daemon; the pipe alone says whether the daemon ended well.
Only the daemon's end of file or `bye` ends it (or SIGKILL).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from vcrl.runtime.link import MavlinkLink
    from vcrl.runtime.wire import Signer

STOP_REPEATS = 5
"""Zero velocity + HOLD sent this many times (UDP may drop one)..."""
STOP_WINDOW = 0.4
"""...spread over this many seconds after the daemon's death; then the guardian exits."""
START_TIMEOUT = 20.0
"""Wall seconds the daemon waits for a starting guardian's `ready` (its imports on a loaded computer)."""
SIGNING_REPORT_PERIOD = 0.5
"""How often the daemon hands over its newest signing timestamp (s)."""
MAX_FRAME_RATE = 10_000
"""Frames per second the daemon cannot exceed: each may move its signing timestamp one tick past the clock."""
LIVENESS_PERIOD = 1.0
"""How often the daemon checks that the guardian still runs (s)."""
MESSAGE_BYTES = 65536
IGNORED_SIGNALS = ("SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT", "SIGABRT")
COMPANION_COMPONENT = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the daemon's component id (runtime.link)."""
MAV_CMD_DO_SET_MODE = 176
CUSTOM_MODE_ENABLED = 1.0
"""MAV_MODE_FLAG_CUSTOM_MODE_ENABLED."""
STOP_COMMANDS: dict[str, tuple[int, int, tuple[float, ...]]] = {
    "ardupilot": (8, 1511, (CUSTOM_MODE_ENABLED, 4.0)),
    "px4": (1, 3527, (CUSTOM_MODE_ENABLED, 4.0, 3.0)),
}
"""Per profile: the zero target's frame and type_mask (BODY_NED with vx, vy, yaw_rate; LOCAL_NED with
vx, vy, vz) and DO_SET_MODE's parameters (Rover HOLD = 4; PX4 AUTO = 4, LOITER = 3), as runtime.link's."""


@dataclass(frozen=True)
class GuardianConfig:
    """What the guardian needs to speak for the daemon."""

    profile: str
    """`ardupilot` or `px4` (runtime.link.Profile's values)."""
    system_id: int
    autopilot_component: int
    expected_mode: str
    """The mode in which the vehicle is the daemon's to stop (GUIDED / OFFBOARD)."""
    signing_key: bytes | None = None
    link_id: int = 0
    signing_store: Path | None = None


# -- the daemon's side ------------------------------------------------------------------------


class Guardian:
    """The daemon's handle on its guardian process: `start()` in setup, `update()` every tick, `close()` at the end."""

    def __init__(self, config: GuardianConfig) -> None:
        self.config = config
        self.process: subprocess.Popen[bytes] | None = None
        self.error: str | None = None
        """Set when the guardian has died under a living daemon (the daemon's death would go unguarded)."""
        self.dropped = 0
        """Messages the guardian's socket could not take at once (never waited for: the loop goes on)."""
        self._sock: socket.socket | None = None
        self._sent_link: tuple[int, object] | None = None
        self._sent_vehicle: tuple[str, bool] | None = None
        self._last_signing = -math.inf
        self._last_liveness = -math.inf

    def start(self) -> None:
        """Spawn the guardian, hand it the setup, wait for its `ready` (`RuntimeFault` if it never comes)."""
        from vcrl.core.errors import RuntimeFault

        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-I", "-m", "vcrl.runtime.guardian", "--fd", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, close_fds=True,
            )
        finally:
            theirs.close()
        self._sock = ours
        c = self.config
        ours.sendall(json.dumps({"setup": {
            "profile": c.profile, "system_id": c.system_id, "autopilot_component": c.autopilot_component,
            "expected_mode": c.expected_mode, "signing_key": None if c.signing_key is None else c.signing_key.hex(),
            "link_id": c.link_id, "signing_store": None if c.signing_store is None else str(c.signing_store),
        }}).encode())
        ours.settimeout(START_TIMEOUT)
        try:
            answer = ours.recv(MESSAGE_BYTES)
        except TimeoutError:
            answer = b""
        if answer != b'{"ready": true}':
            code = self.process.poll()
            self.close()
            msg = f"the guardian did not start (exit {code}, answer {answer[:80]!r}): the daemon's death would go unguarded"
            raise RuntimeFault(msg)
        ours.setblocking(False)

    def update(self, link: MavlinkLink, now: float) -> None:
        """Hand over what changed (transport, vehicle state, signing timestamp); cheap when nothing did."""
        transport = link.transport
        if transport is not None:
            current = (transport.fileno(), transport.peer)
            if current != self._sent_link:
                peer = transport.peer
                address = list(peer) if isinstance(peer, tuple) else None
                if self._send({"link": {"peer": address}}, current[0]):
                    self._sent_link = current
        vehicle = link.vehicle()
        if (vehicle is not None and (vehicle.mode, vehicle.armed) != self._sent_vehicle
                and self._send({"vehicle": {"mode": vehicle.mode, "armed": vehicle.armed}})):
            self._sent_vehicle = (vehicle.mode, vehicle.armed)
        if link.signing is not None and now - self._last_signing >= SIGNING_REPORT_PERIOD:
            self._last_signing = now
            self._send({"signing": link.signing.timestamp})
        if now - self._last_liveness >= LIVENESS_PERIOD:
            self._last_liveness = now
            process = self.process
            if process is not None and process.poll() is not None and self.error is None:
                self.error = f"the guardian exited ({process.returncode}): the daemon's death would go unguarded"

    def _send(self, message: dict[str, object], fd: int | None = None) -> bool:
        sock = self._sock
        if sock is None:
            return False
        data = json.dumps(message).encode()
        try:
            if fd is None:
                sock.send(data)
            else:
                socket.send_fds(sock, [data], [fd])
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
            return False
        except OSError:  # the guardian is gone; update() says so
            return False
        return True

    def close(self, timeout: float = 2.0) -> None:
        """Say `bye` (the daemon ends on its own, its stop sent), close the socket, reap the guardian."""
        if self._sock is not None:
            self._send({"bye": True})
            self._sock.close()
            self._sock = None
        process = self.process
        if process is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout)  # it exits on bye at once; if not, it exits by itself on end of file


# -- the guardian's side ----------------------------------------------------------------------


@dataclass
class _Watch:
    """What the guardian knows of the daemon, from its messages."""

    setup: GuardianConfig | None = None
    fd: int | None = None
    peer: tuple[str, int] | None = None
    mode: str | None = None
    armed: bool = False
    signing: int | None = None
    signing_at: float = 0.0
    clean: bool = False


class _Inherited:
    """The daemon's transport descriptor, written to after the daemon is gone (never read: that is the daemon's)."""

    def __init__(self, fd: int, peer: tuple[str, int] | None) -> None:
        self.fd = fd
        self.address = peer
        self.sock: socket.socket | None = None
        self.connected = False
        try:
            self.sock = socket.socket(fileno=os.dup(fd))
        except OSError:  # a serial device, not a socket
            os.set_blocking(fd, True)  # the daemon is gone: a full output buffer may make us wait a little
            return
        self.sock.settimeout(STOP_WINDOW)
        with contextlib.suppress(OSError):
            self.sock.getpeername()
            self.connected = True

    def send(self, data: bytes) -> bool:
        try:
            if self.sock is None:
                os.write(self.fd, data)
            elif self.connected:
                self.sock.send(data)
            elif self.address is not None:
                self.sock.sendto(data, self.address)
            else:
                return False
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()


def _watch(sock: socket.socket) -> _Watch:
    """Read the daemon's messages until `bye` or end of file."""
    watch = _Watch()
    while True:
        try:
            data, fds, _, _ = socket.recv_fds(sock, MESSAGE_BYTES, 4)
        except (ConnectionResetError, InterruptedError):
            data, fds = b"", []
        if not data:
            return watch
        message: dict[str, Any] = json.loads(data)
        if "setup" in message:
            s = message["setup"]
            watch.setup = GuardianConfig(
                profile=s["profile"], system_id=int(s["system_id"]),
                autopilot_component=int(s["autopilot_component"]), expected_mode=s["expected_mode"],
                signing_key=None if s["signing_key"] is None else bytes.fromhex(s["signing_key"]),
                link_id=int(s["link_id"]), signing_store=None if s["signing_store"] is None else Path(s["signing_store"]),
            )
            sock.send(b'{"ready": true}')
            # After the answer, so the daemon's start does not wait for them; before the daemon can drive.
            import vcrl.runtime.signing
            import vcrl.runtime.wire  # noqa: F401
        elif "link" in message and fds:
            if watch.fd is not None:
                os.close(watch.fd)
            watch.fd = fds[0]
            for extra in fds[1:]:
                os.close(extra)
            peer = message["link"]["peer"]
            watch.peer = None if peer is None else (str(peer[0]), int(peer[1]))
        elif "vehicle" in message:
            watch.mode, watch.armed = str(message["vehicle"]["mode"]), bool(message["vehicle"]["armed"])
        elif "signing" in message:
            watch.signing, watch.signing_at = int(message["signing"]), time.monotonic()
        elif message.get("bye"):
            watch.clean = True
            return watch


def _signing_state(config: GuardianConfig, watch: _Watch, now: float) -> Any:
    """A signing state whose next timestamp is past any the daemon can have used (and persisted on close)."""
    from vcrl.core.errors import VcrlError
    from vcrl.runtime.signing import TICKS_PER_SECOND, SigningState

    assert config.signing_key is not None
    state = SigningState(config.signing_key, config.signing_store, config.link_id)
    try:
        state.open()  # the daemon is gone: its store holds its last persisted timestamps
    except VcrlError:
        state = SigningState(config.signing_key, None, config.link_id)
        state.open()
    if watch.signing is not None:
        elapsed = max(0.0, now - watch.signing_at)
        bound = watch.signing + math.ceil(elapsed * TICKS_PER_SECOND) + math.ceil(elapsed * MAX_FRAME_RATE) + 1
        state.timestamp = max(state.timestamp, bound)
    return state


def stop_frames(profile: str, system_id: int, autopilot_component: int, seq: int, boot_ms: int,
                signer: Signer | None = None) -> list[bytes]:
    """The zero velocity target and the HOLD request, as two MAVLink 2 frames (sequence numbers seq, seq + 1)."""
    from vcrl.runtime.wire import encode

    frame, mask, mode = STOP_COMMANDS[profile]
    params = (list(mode) + [0.0] * 7)[:7]
    target = encode(
        "set_position_target_local_ned", seq & 0xFF, system_id, COMPANION_COMPONENT, signer,
        time_boot_ms=boot_ms & 0xFFFFFFFF, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0,
        yaw=0.0, yaw_rate=0.0, type_mask=mask, target_system=system_id, target_component=autopilot_component,
        coordinate_frame=frame,
    )
    hold = encode(
        "command_long", (seq + 1) & 0xFF, system_id, COMPANION_COMPONENT, signer, target_system=system_id,
        target_component=autopilot_component, command=MAV_CMD_DO_SET_MODE, confirmation=0, param1=params[0],
        param2=params[1], param3=params[2], param4=params[3], param5=params[4], param6=params[5], param7=params[6],
    )
    return [target, hold]


def _stop(watch: _Watch, died: float, started: float) -> dict[str, object]:
    """Send the stop for a dead daemon; the journal line's fields."""
    config = watch.setup
    line: dict[str, object] = {"type": "notice", "kind": "guardian", "sent": 0}
    if config is None or watch.fd is None:
        line["text"] = "the daemon died before its link was open: nothing to stop"
        return line
    if not (watch.armed and watch.mode == config.expected_mode):
        line["text"] = (f"the daemon died; the vehicle was {'armed' if watch.armed else 'disarmed'} in {watch.mode}, "
                        f"not the daemon's to stop ({config.expected_mode}, armed): nothing sent")
        return line
    transport = _Inherited(watch.fd, watch.peer)
    signing = None if config.signing_key is None else _signing_state(config, watch, time.monotonic())
    first: float | None = None
    sent = failures = 0
    for i in range(STOP_REPEATS):
        boot_ms = int((time.monotonic() - started) * 1e3)
        for frame in stop_frames(config.profile, config.system_id, config.autopilot_component, 2 * i, boot_ms,
                                 signing):
            if transport.send(frame):
                sent += 1
            else:
                failures += 1
        if first is None:
            first = time.monotonic() - died
        if i + 1 < STOP_REPEATS:
            time.sleep(STOP_WINDOW / (STOP_REPEATS - 1))
    if signing is not None:
        signing.close()
    transport.close()
    line.update(sent=sent, send_failures=failures, first_stop_ms=round((first or 0.0) * 1e3, 3))
    line["text"] = (f"the daemon died without a word: zero velocity and HOLD sent {STOP_REPEATS} times over "
                    f"{STOP_WINDOW:g} s, the first {line['first_stop_ms']} ms after its end of file")
    return line


def main(argv: Sequence[str] | None = None) -> int:
    import signal

    for name in IGNORED_SIGNALS:
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    parser = argparse.ArgumentParser(prog="python -m vcrl.runtime.guardian",
                                     description="the vcrl daemon's dead-man guardian (started by the daemon)")
    parser.add_argument("--fd", type=int, required=True, help="the daemon's socket (inherited)")
    args = parser.parse_args(argv)
    started = time.monotonic()
    sock = socket.socket(fileno=args.fd)
    watch = _watch(sock)
    died = time.monotonic()
    sock.close()
    if watch.clean:
        return 0
    line = _stop(watch, died, started)
    with contextlib.suppress(OSError):  # the journal gone too: the stop went out, which is what counts
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
