"""A start-up server for the harness's children: `python -m vcrl.sil.forkserver KIND FD`.

Every SIL run starts two fresh Python processes (the vehicle, the daemon), and each spends
most of a second of CPU importing numpy, pybullet, pymavlink and the project before
it does anything. A fork server imports the modules of one KIND of child once (`PRELOAD`),
then forks a child per request that runs `vcrl.core.cli.main(ARGS)`, the same code path as
`python -m vcrl.core.cli ARGS`, and exits the way that interpreter would (`sys.exit`).

Forking is only safe from a process with one thread: nothing that starts threads is created
before the fork. The server refuses to serve when it has more than one (`Preload.check`):
ONNX Runtime starts a thread when it is imported, so the daemon's server leaves it (and
`vcrl.runtime.policy`, `bundle`, `daemon`, which import it) to the child; numpy's OpenBLAS
starts its pool at import unless OPENBLAS_NUM_THREADS=1, which the harness sets for the
server (a child that needs BLAS threads starts them again). Its sessions, sockets and
threads are all made after the fork, in the child.

Protocol over the AF_UNIX SEQPACKET socket FD (harness side: `sil.children.ForkServer`): the
server sends `{"ready": ...}` (or `{"error": ...}`) once, then takes requests `{"args": [...],
"cwd": ...}`, each carrying three descriptors (SCM_RIGHTS): a connection for that child, its
stdout and its stderr. On the connection the server answers `{"pid": N}`, later `{"exit": CODE}`
(negative: the signal) once the child ended; it keeps the child unreaped (a zombie: its PID
cannot be reused while the harness may still signal its group) until the harness closes the
connection. When the harness closes FD, the server kills what is left and exits. Each child is
in its own session and gets SIGKILL from the kernel should the server die (which in turn gets
it when the harness dies).
"""

from __future__ import annotations

import array
import contextlib
import ctypes
import gc
import importlib
import json
import os
import select
import signal
import socket
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

MAX_MESSAGE = 1 << 16
PR_SET_PDEATHSIG = 1

PRELOAD: dict[str, tuple[str, ...]] = {
    "vehicle": (
        "vcrl.core.cli", "vcrl.core.mission", "vcrl.core.frames", "vcrl.sil.vehicle_cli", "vcrl.sil.vehicle",
        "vcrl.sil.world", "vcrl.sil.autopilot", "vcrl.sil.estimator", "vcrl.sil.faults", "vcrl.sil.netem",
        "vcrl.sil.truth", "pybullet", "pybullet_data", "pybullet_utils.bullet_client", "yaml",
        "email.parser",
    ),
    # Not onnxruntime, nor the runtime modules that import it (policy, bundle, daemon): see above.
    "daemon": (
        "vcrl.core.cli", "vcrl.runtime.run_cli", "vcrl.core.frames", "vcrl.core.mission", "vcrl.core.manifest",
        "vcrl.core.policy_metadata", "vcrl.core.certificate", "vcrl.core.observation", "vcrl.runtime.link",
        "vcrl.runtime.audit", "vcrl.runtime.guardian", "vcrl.runtime.safety", "vcrl.runtime.mission",
        "vcrl.runtime.loop", "vcrl.runtime.notify", "vcrl.runtime.record", "vcrl.runtime.bagwriter",
        "vcrl.runtime.mcapio", "numpy.ma", "encodings.idna", "email.parser", "queue",
    ),
}  # fmt: skip
"""What each kind of child imports, imported once by its server."""
NOT_BEFORE_FORK = ("onnxruntime", "torch", "ray")
"""Packages that start threads when imported or used: never loaded by a server."""

Json = dict[str, Any]


def threads() -> int:
    """Threads of this process (the kernel's count: also those no Python code started)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return -1


@dataclass(frozen=True)
class Preload:
    """What a server loaded, and whether it may fork."""

    kind: str
    modules: int
    threads: int
    refused: tuple[str, ...]
    """Packages of NOT_BEFORE_FORK that the preload pulled in."""

    def check(self) -> str | None:
        """Why this server must not fork, or None."""
        if self.refused:
            return f"the {self.kind} preload imported {', '.join(self.refused)}, which start threads"
        if self.threads != 1:
            return f"the {self.kind} server has {self.threads} threads after its preload, expected 1"
        return None


def preload(kind: str) -> Preload:
    if kind == "daemon":
        from vcrl.runtime.run_cli import lean_pymavlink

        lean_pymavlink()  # as `vcrl run` does first, so the dialect it pins is the one imported here
    for name in PRELOAD[kind]:
        importlib.import_module(name)
    from vcrl.core.cli import discover

    discover()  # the plugin modules, and importlib.metadata's caches of the installed distributions
    gc.collect()
    gc.freeze()  # the preloaded objects stay out of the children's collections (fewer copied pages)
    refused = tuple(name for name in NOT_BEFORE_FORK if name in sys.modules)
    return Preload(kind, len(sys.modules), threads(), refused)


def _send(sock: socket.socket, message: Json) -> None:
    with contextlib.suppress(OSError):
        sock.send(json.dumps(message).encode())


def _exit_code(status: os.waitid_result) -> int:
    return status.si_status if status.si_code == os.CLD_EXITED else -status.si_status


class _Server:
    """The server's loop; `serve()` returns in a forked child only (its request)."""

    def __init__(self, control: socket.socket) -> None:
        self.control = control
        self.children: dict[int, socket.socket] = {}
        """Live or unreaped children and their connections."""
        self.reported: set[int] = set()
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)
        self.pid = os.getpid()

    def serve(self) -> Json | None:
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda signum, frame: None)
        try:
            while True:
                watched: list[socket.socket | int] = [self.control, self.wake_r, *self.children.values()]
                readable, _, _ = select.select(watched, [], [])
                if self.wake_r in readable:
                    with contextlib.suppress(BlockingIOError):
                        os.read(self.wake_r, 4096)
                self._note_exits()
                for pid, conn in list(self.children.items()):
                    if conn in readable:
                        self._release(pid)
                if self.control in readable:
                    request = self._take_request()
                    if request is None:
                        return None
                    if request.get("child"):
                        return request
        finally:
            if os.getpid() == self.pid:
                self._shutdown()

    def _note_exits(self) -> None:
        for pid, conn in self.children.items():
            if pid in self.reported:
                continue
            status = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            if status is not None:
                self.reported.add(pid)
                _send(conn, {"exit": _exit_code(status)})

    def _release(self, pid: int) -> None:
        """The harness closed the child's connection: it is done with it (reap, killing it first if need be)."""
        conn = self.children.pop(pid)
        conn.close()
        if pid not in self.reported:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        self.reported.discard(pid)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, 0)

    def _take_request(self) -> Json | None:
        """Fork a child for the next request; in the child, the request (marked `child`); None at EOF."""
        fds = array.array("i")
        data, ancdata, _, _ = self.control.recvmsg(MAX_MESSAGE, socket.CMSG_SPACE(3 * fds.itemsize))
        if not data:
            return None
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fds.frombytes(payload[: len(payload) - len(payload) % fds.itemsize])
        if len(fds) != 3:
            for fd in fds:
                os.close(fd)
            return {}
        conn = socket.socket(fileno=fds[0])
        request: Json = json.loads(data)
        if threads() != 1:
            _send(conn, {"error": f"the server has {threads()} threads: it does not fork"})
            conn.close()
            os.close(fds[1])
            os.close(fds[2])
            return {}
        pid = os.fork()
        if pid == 0:
            self._become_child(conn, fds[1], fds[2])
            return {**request, "child": True}
        os.close(fds[1])
        os.close(fds[2])
        self.children[pid] = conn
        _send(conn, {"pid": pid})
        return {}

    def _become_child(self, conn: socket.socket, stdout: int, stderr: int) -> None:
        """In the forked child: its own session, the kernel's SIGKILL should the server die, the given
        stdio, none of the server's descriptors, and the signal dispositions of a fresh interpreter."""
        os.setsid()
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != self.pid:  # the server died before the request took hold
            os._exit(1)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        devnull = os.open(os.devnull, os.O_RDONLY)
        for fd, target in ((devnull, 0), (stdout, 1), (stderr, 2)):
            os.dup2(fd, target)
            os.close(fd)
        conn.close()
        self.control.close()
        for other in self.children.values():
            other.close()  # this process's copies only: the server keeps its own
        self.children = {}
        os.close(self.wake_r)
        os.close(self.wake_w)

    def _shutdown(self) -> None:
        """The harness is gone or done: stop what is left and reap it."""
        for pid in list(self.children):
            self._release(pid)
        self.control.close()


def run_child(request: Json) -> int:
    """The forked child: `vcrl ARGS` in the harness's working directory, as `python -m vcrl.core.cli ARGS` runs it."""
    from vcrl.core import cli

    args = [str(arg) for arg in request["args"]]
    os.chdir(str(request["cwd"]))
    sys.argv = [str(cli.__file__), *args]
    return cli.main(args)


def main(argv: Sequence[str]) -> int:
    kind, fd = argv
    control = socket.socket(fileno=int(fd))
    try:
        loaded = preload(kind)
    except Exception as exc:  # a broken install: the harness reports it and starts its children itself
        _send(control, {"error": f"{kind} preload: {type(exc).__name__}: {exc}"})
        return 1
    refusal = loaded.check()
    if refusal is not None:
        _send(control, {"error": refusal})
        return 1
    _send(control, {"ready": True, "pid": os.getpid(), "kind": kind, "modules": loaded.modules,
                    "threads": loaded.threads})
    request = _Server(control).serve()
    if request is None:
        return 0
    return run_child(request)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
