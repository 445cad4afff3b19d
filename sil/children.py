"""The harness's child processes: start, follow, signal and stop them, and reach the vehicle's control socket.

Both children run in their own sessions; they are always stopped (SIGTERM to the process
group, SIGKILL after a grace period), also when the harness fails or is interrupted, and on
Linux the kernel kills them should the harness itself die.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from vcrl.sil.errors import SilError

VEHICLE_READY_TIMEOUT = 30.0
"""Seconds for the vehicle's ready line (imports and the world take 1-3 s on a loaded machine)."""
STOP_GRACE = 5.0
"""Seconds between SIGTERM and SIGKILL when stopping a child."""

Json = dict[str, Any]


class HarnessFault(SilError):
    """The harness could not run the job (a child would not start, the vehicle died)."""

    exit_code = 3


class HarnessInterrupted(BaseException):
    """SIGINT/SIGTERM reached the harness; raised from the signal handler so cleanup runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _die_with_supervisor() -> Callable[[], None] | None:
    """Linux: a function for the forked child that has the kernel SIGKILL it when the thread that
    started it dies, so a harness killed with -9 (or a Ray worker lost under its run) leaves no
    vehicle or daemon running on; elsewhere nothing (the harness's own cleanup is all there is).

    It runs between fork and exec, so it only calls what was looked up before the fork.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    supervisor = os.getpid()
    pr_set_pdeathsig = 1

    def die_with_supervisor() -> None:
        prctl(pr_set_pdeathsig, signal.SIGKILL)
        if os.getppid() != supervisor:  # it died before the request took hold
            os._exit(1)

    return die_with_supervisor


class Child:
    """A child process in its own session, its stdout read line by line by a thread.

    JSON lines land in `records` (and a queue); every line is copied to `stdout_log`.
    """

    def __init__(self, name: str, command: Sequence[str], stdout_log: Path, stderr_log: Path) -> None:
        self.name = name
        self.command = list(command)
        self.records: list[Json] = []
        self.lines: queue.Queue[Json] = queue.Queue()
        self.output_ended = threading.Event()
        """Set once stdout reached its end (every line is in `records`)."""
        self._log = stdout_log.open("w", encoding="utf-8")
        self._stderr: IO[str] = stderr_log.open("w", encoding="utf-8")
        self.stderr_log = stderr_log
        try:
            self.proc = subprocess.Popen(
                self.command, stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL, text=True,
                start_new_session=True, preexec_fn=_die_with_supervisor(),
            )
        except OSError as exc:
            self._log.close()
            self._stderr.close()
            msg = f"{name}: cannot start {self.command[0]}: {exc.strerror or exc}"
            raise HarnessFault(msg) from exc
        self.pid = self.proc.pid
        self._reader = threading.Thread(target=self._read, name=f"{name}-stdout", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            self._log.flush()
            if line.startswith("{"):
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(record, dict):
                    self.records.append(record)
                    self.lines.put(record)
        self.output_ended.set()

    def next_record(self, timeout: float) -> Json | None:
        """The next JSON line, or None when none came within `timeout`."""
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            return None

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def signal(self, signum: int) -> None:
        """Signal the child's process group (only while the child is unreaped, so the id is still ours)."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, signum)

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, grace: float = STOP_GRACE) -> int | None:
        """SIGTERM, then SIGKILL after `grace` s; returns the exit code (negative: the signal)."""
        if self.proc.poll() is None:
            self.signal(signal.SIGTERM)
            if self.wait(grace) is None:
                self.signal(signal.SIGKILL)
                self.wait(grace)
        return self.proc.poll()

    def close(self) -> None:
        """Stop if still running, then let the reader finish and close the logs."""
        self.stop()
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()
        self._stderr.close()

    def stderr_tail(self, chars: int = 600) -> str:
        try:
            text = self.stderr_log.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return " ".join(text[-chars:].split())


class VehicleControl:
    """The vehicle's JSON control socket (UDP on 127.0.0.1)."""

    def __init__(self, address: str) -> None:
        host, _, port = address.removeprefix("udp:").rpartition(":")
        self.address = (host, int(port))

    def request(self, op: str, timeout: float = 2.0, **fields: Any) -> Json:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(timeout)
            sock.sendto(json.dumps({"op": op, **fields}).encode(), self.address)
            try:
                reply: Json = json.loads(sock.recv(1 << 20))
            except (TimeoutError, OSError) as exc:
                msg = f"vehicle control {self.address[0]}:{self.address[1]}: no reply to {op!r} within {timeout:g} s"
                raise HarnessFault(msg) from exc
        if not reply.get("ok"):
            msg = f"vehicle control: {op}: {reply.get('error', reply)}"
            raise HarnessFault(msg)
        return reply


def wait_ready(vehicle: Child) -> Json:
    deadline = time.monotonic() + VEHICLE_READY_TIMEOUT
    while (remaining := deadline - time.monotonic()) > 0.0:
        record = vehicle.next_record(min(remaining, 0.2))
        if record is not None and record.get("ready"):
            return record
        if record is None and vehicle.output_ended.is_set():
            msg = f"sil-vehicle exited with {vehicle.proc.poll()} before its ready line: {vehicle.stderr_tail()}"
            raise HarnessFault(msg)
    msg = f"sil-vehicle: no ready line within {VEHICLE_READY_TIMEOUT:g} s: {vehicle.stderr_tail()}"
    raise HarnessFault(msg)


def install_signal_handlers() -> Mapping[int, Any]:
    """SIGINT/SIGTERM raise HarnessInterrupted in the main thread (once: later ones are ignored during cleanup)."""

    def handler(signum: int, frame: object) -> None:
        del frame
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
        raise HarnessInterrupted(signum)

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
