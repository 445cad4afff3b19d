"""The harness's child processes: start, follow, signal and stop them, and reach the vehicle's control socket.

Both children run in their own sessions; they are always stopped (SIGTERM to the process
group, SIGKILL after a grace period), also when the harness fails or is interrupted, and on
Linux the kernel kills them should the harness itself die.
"""

from __future__ import annotations

import array
import contextlib
import json
import math
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Literal

from vcrl.sil.errors import SilError

VEHICLE_READY_TIMEOUT = 30.0
"""Seconds for the vehicle's ready line (imports and the world take 1-3 s on a loaded machine)."""
STOP_GRACE = 5.0
"""Seconds between SIGTERM and SIGKILL when stopping a child."""
SERVER_READY_TIMEOUT = 60.0
"""Seconds for a fork server's preload (the imports of a child, once)."""
SPAWN_TIMEOUT = 10.0
"""Seconds for a fork server to answer a request with the child's PID."""
MAX_REPLY = 4096
"""Bytes of the largest message a fork server sends (one JSON object per datagram)."""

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


class ForkedProcess:
    """A child of a fork server, followed like a `subprocess.Popen`: `poll`, `wait`, `returncode`, `stdout`.

    The server keeps it unreaped until `release()`, so its PID (and process group) stays
    this child's for as long as the harness may signal it.
    """

    def __init__(self, pid: int, conn: socket.socket, stdout: IO[str]) -> None:
        self.pid = pid
        self.stdout: IO[str] | None = stdout
        self.returncode: int | None = None
        self._conn = conn
        self._lock = threading.Lock()

    def _take(self, timeout: float | None) -> None:
        with self._lock:
            if self.returncode is not None or self._conn.fileno() < 0:
                return
            ready, _, _ = select.select([self._conn], [], [], timeout)
            if not ready:
                return
            try:
                data = self._conn.recv(MAX_REPLY)
            except OSError:
                data = b""
            # No answer but the end of the connection: the server died, and the kernel killed its children.
            self.returncode = int(json.loads(data)["exit"]) if data else -signal.SIGKILL

    def poll(self) -> int | None:
        self._take(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            remaining = math.inf if deadline is None else deadline - time.monotonic()
            if remaining <= 0.0:
                raise subprocess.TimeoutExpired(str(self.pid), timeout or 0.0)
            self._take(min(remaining, 0.1))  # in slices: a poll() from another thread waits no longer
        return self.returncode

    def release(self) -> None:
        """Done with the child: the server reaps it (after SIGKILL to its group if it still runs)."""
        with self._lock:
            self._conn.close()


class ForkServer:
    """A `vcrl.sil.forkserver` process: a kind of child's imports done once, a child forked per `spawn`.

    `__init__` configures; `setup()` starts the server and waits for its preload; `close()`
    stops it and whatever children it still has. The server gets SIGKILL from the kernel when
    the thread that called `launch()` dies, and its children when it dies.
    """

    def __init__(self, kind: Literal["vehicle", "daemon"], python: str = sys.executable,
                 on_failure: Callable[[str], None] = lambda text: None) -> None:
        self.kind = kind
        self.python = python
        self.info: Json = {}
        """The server's ready message (pid, modules, threads) once it came."""
        self.failure: str | None = None
        self._on_failure = on_failure
        self._proc: subprocess.Popen[bytes] | None = None
        self._control: socket.socket | None = None
        self._lock = threading.Lock()
        self._ready_lock = threading.Lock()

    def setup(self) -> None:
        self.launch()
        self.await_ready()

    def launch(self) -> None:
        """Start the server (`await_ready` waits for its preload: servers can load side by side)."""
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        # One thread in the server: numpy's BLAS pool would be a second (the children inherit this).
        env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
        command = [self.python, "-m", "vcrl.sil.forkserver", self.kind, str(theirs.fileno())]
        try:
            self._proc = subprocess.Popen(
                command, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, env=env, start_new_session=True, preexec_fn=_die_with_supervisor(),
            )
        except OSError as exc:
            mine.close()
            msg = f"{self.kind} fork server: cannot start {self.python}: {exc.strerror or exc}"
            raise HarnessFault(msg) from exc
        finally:
            theirs.close()
        self._control = mine

    def await_ready(self) -> None:
        """Wait for the preload (once; a HarnessFault if the server failed or was closed before)."""
        with self._ready_lock:
            if self.info:
                return
            control = self._control
            ready, _, _ = select.select([control], [], [], SERVER_READY_TIMEOUT) if control else ([], [], [])
            data = control.recv(MAX_REPLY) if control and ready else None
            reply = json.loads(data) if data else {}
            if not reply.get("ready"):
                self.close()
                why = reply.get("error") or (
                    "closed" if control is None else
                    "exited before its ready message" if data == b"" else
                    f"no ready message within {SERVER_READY_TIMEOUT:g} s")
                msg = f"{self.kind} fork server: {why}"
                raise HarnessFault(msg)
            self.info = reply

    def accepts(self, command: Sequence[str]) -> bool:
        """Whether the server runs `command`: `python -m vcrl.core.cli ...` with the server's python, once
        its preload is done (waited for here: a child starts as soon as its own server is ready). A server
        that failed is reported to `on_failure` once and accepts nothing."""
        if self.failure is not None or list(command[:3]) != [self.python, "-m", "vcrl.core.cli"]:
            return False
        try:
            self.await_ready()
        except HarnessFault as exc:
            with self._lock:
                first, self.failure = self.failure is None, str(exc)
            if first:
                self._on_failure(self.failure)
            return False
        return True

    def spawn(self, command: Sequence[str], stderr: int) -> ForkedProcess:
        """A child running `command` (see `accepts`), its stdout a pipe to the harness, its stderr `stderr`."""
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        read_end, write_end = os.pipe()
        request = json.dumps({"args": list(command[3:]), "cwd": os.getcwd()}).encode()
        fds = array.array("i", [theirs.fileno(), write_end, stderr])
        reply: Json = {"error": "the server is closed"}
        try:
            with self._lock:
                if self._control is not None:
                    self._control.sendmsg([request], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, fds.tobytes())])
                    reply = {}
            if not reply:
                ready, _, _ = select.select([mine], [], [], SPAWN_TIMEOUT)
                reply = json.loads(mine.recv(MAX_REPLY) or b"{}") if ready else {}
        except OSError as exc:
            reply = {"error": exc.strerror or str(exc)}
        finally:
            theirs.close()
            os.close(write_end)
        if "pid" not in reply:
            mine.close()
            os.close(read_end)
            why = reply.get("error") or "no answer (the server died?)"
            msg = f"{self.kind} fork server: cannot start {' '.join(command[3:5])}: {why}"
            raise HarnessFault(msg)
        return ForkedProcess(int(reply["pid"]), mine, open(read_end, encoding="utf-8", errors="replace"))

    def close(self) -> None:
        """Stop the server: it SIGKILLs and reaps the children it still has, then exits (one still
        importing, never ready, has none: it is killed)."""
        if self._proc is not None and not self.info:
            self._proc.kill()  # first: its end closes, so a thread waiting for its ready message wakes
        with self._lock:
            if self._control is not None:
                self._control.close()
                self._control = None
        if self._proc is not None:
            try:
                self._proc.wait(STOP_GRACE)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None


class ForkServers:
    """The vehicle's and the daemon's fork servers of one harness job (`with` closes both)."""

    def __init__(self, python: str = sys.executable, on_failure: Callable[[str], None] = lambda text: None) -> None:
        self.vehicle = ForkServer("vehicle", python, on_failure)
        self.daemon = ForkServer("daemon", python, on_failure)

    def setup(self) -> None:
        self.launch()
        self.await_ready()

    def launch(self) -> None:
        """Start both (they preload side by side, and beside whatever the caller does until `await_ready`)."""
        try:
            for server in (self.vehicle, self.daemon):
                server.launch()
        except BaseException:
            self.close()
            raise

    def await_ready(self) -> None:
        try:
            for server in (self.vehicle, self.daemon):
                server.await_ready()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for server in (self.vehicle, self.daemon):
            server.close()

    def __enter__(self) -> ForkServers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Child:
    """A child process in its own session, its stdout read line by line by a thread.

    JSON lines land in `records` (and a queue); every line is copied to `stdout_log`. Started
    by `server` (forked from a process that has its imports done) when it `accepts` the
    command, else by fork and exec.
    """

    def __init__(self, name: str, command: Sequence[str], stdout_log: Path, stderr_log: Path,
                 server: ForkServer | None = None) -> None:
        self.name = name
        self.command = list(command)
        self.records: list[Json] = []
        self.lines: queue.Queue[Json] = queue.Queue()
        self.output_ended = threading.Event()
        """Set once stdout reached its end (every line is in `records`)."""
        self._log = stdout_log.open("w", encoding="utf-8")
        self._stderr: IO[str] = stderr_log.open("w", encoding="utf-8")
        self.stderr_log = stderr_log
        self.proc: subprocess.Popen[str] | ForkedProcess
        try:
            if server is not None and server.accepts(self.command):
                self.proc = server.spawn(self.command, self._stderr.fileno())
            else:
                self.proc = subprocess.Popen(
                    self.command, stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL, text=True,
                    start_new_session=True, preexec_fn=_die_with_supervisor(),
                )
        except (OSError, HarnessFault) as exc:
            self._log.close()
            self._stderr.close()
            if isinstance(exc, HarnessFault):
                raise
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
        if isinstance(self.proc, ForkedProcess):
            self.proc.release()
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
