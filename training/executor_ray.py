"""The Ray backend of the executor seam (`vcrl.core.executor`): jobs run as Ray tasks, here or on a cluster.

`RayExecutor` is a `concurrent.futures.Executor`, so anything that takes an executor (the
training loop, the SIL harness) runs on Ray unchanged. It is plugged into the seam as the
executor kind `ray` (`BACKEND`, entry-point group `vcrl.executors` in pyproject.toml): callers
ask `make_executor("ray", ...)` for it and never import this module, which is how `vcrl sil`
runs on Ray although `vcrl.sil` may not import `vcrl.training`. Ray's own patterns:

- results in completion order: a dispatcher thread waits on the tasks in flight with
  `ray.wait` and completes each future as its task finishes;
- a cap on pending tasks: at most `max_pending` in flight, the rest wait here, so a long
  batch neither floods the scheduler nor holds every job's arguments in the object store;
- one task, its declared CPUs (`WorkerSetup.threads`) and that many threads in its libraries
  (the setup's `init`), so Ray's accounting is the machine's and tasks never oversubscribe a node;
- small arguments: jobs carry paths (shared storage on a cluster), and the function itself
  goes by reference (module and name), never by value;
- a dead worker (its process killed, its node lost, out of memory) is recorded as a
  `WorkerFailure` and the job is submitted again, up to `attempts` times; a job's own error
  is not retried. Ray's silent retries are off so that every failure is seen.

Nothing here touches a job's outputs: a job writes them atomically (or sets aside what a lost
attempt left) and its caller commits a result only once it is in. This is the one module of
vcrl that imports `ray`, and only inside functions: importing it costs nothing without Ray
(nor torch: importing `vcrl.training` only sets its `REPRODUCIBLE_ENV` variables, which a SIL
run's children inherit on Ray and ignore).
"""

from __future__ import annotations

import sys
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import CancelledError, Executor, Future
from dataclasses import dataclass, replace
from typing import Any, TextIO

from vcrl.core.executor import (
    LOCAL_RAY,
    PLAIN,
    ExecutorBackend,
    ExecutorError,
    WorkerFailure,
    WorkerLost,
    WorkerSetup,
)


def _run_task(setup: WorkerSetup, fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """In the Ray worker: the setup's `init` (its libraries' threads), then the job."""
    if setup.init is not None:
        setup.init(setup.threads)
    return fn(*args, **kwargs)


@dataclass(frozen=True)
class _Pending:
    future: Future[Any]
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    kwargs: dict[str, Any]
    attempt: int = 1

    def describe(self) -> str:
        text = f"{getattr(self.fn, '__qualname__', self.fn)}({', '.join(repr(a) for a in self.args)})"
        return text if len(text) <= 200 else text[:197] + "..."


class RayExecutor(Executor):
    """Jobs as Ray tasks (see the module doc). `__init__` configures, `setup()` connects.

    `address`: `local` (a new Ray on this machine, `num_cpus` CPUs or all), `auto` or
    `HOST:PORT` (join a running cluster). `max_pending` defaults to twice the cluster's
    task slots. `setup`: each task's CPUs, its environment (the Ray job's, set when this
    executor starts Ray) and the function that configures its worker.
    """

    def __init__(
        self,
        address: str | None = LOCAL_RAY,
        *,
        num_cpus: int | None = None,
        max_pending: int | None = None,
        setup: WorkerSetup = PLAIN,
        attempts: int = 3,
    ) -> None:
        if max_pending is not None and max_pending < 1:
            msg = f"max_pending: must be >= 1, got {max_pending}"
            raise ExecutorError(msg)
        if attempts < 1:
            msg = f"attempts: must be >= 1, got {attempts}"
            raise ExecutorError(msg)
        self.address = address or LOCAL_RAY
        self.num_cpus = num_cpus
        self.max_pending = max_pending
        self.worker_setup = setup
        self.attempts = attempts
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._backlog: deque[_Pending] = deque()
        self._running: dict[Any, _Pending] = {}
        self._failures: list[WorkerFailure] = []
        self._closed = False
        self._owns_ray = False
        self._stdout: TextIO | None = None
        self._thread: threading.Thread | None = None
        self._remote: Any = None

    def setup(self) -> RayExecutor:
        """Start or join Ray, and the dispatcher. Raises `ExecutorError` when no cluster answers."""
        import ray

        env = self.worker_setup.environment()
        if not ray.is_initialized():
            try:
                ray.init(
                    address=self.address,
                    num_cpus=self.num_cpus if self.address == LOCAL_RAY else None,
                    include_dashboard=False,
                    log_to_driver=False,
                    runtime_env={"env_vars": env},
                )
            except ConnectionError as exc:
                msg = f"--ray-address {self.address}: no Ray cluster answered ({exc})"
                raise ExecutorError(msg) from exc
            self._owns_ray = True
            # Ray's driver prints its own note of each dead worker (one this executor records as a
            # WorkerFailure) on sys.stdout: while connected, that is stderr, so that a command's
            # stdout (a --json report) stays its own. Restored by shutdown().
            self._stdout = sys.stdout
            sys.stdout = sys.stderr
        if self.max_pending is None:
            resources: dict[str, float] = ray.cluster_resources()  # type: ignore[no-untyped-call]
            slots = float(resources.get("CPU", 1.0)) / self.worker_setup.threads
            self.max_pending = max(1, int(2 * slots))
        # Ray's own retries are off: a retry here is recorded first.
        self._remote = ray.remote(_run_task).options(num_cpus=self.worker_setup.threads, max_retries=0)
        self._thread = threading.Thread(target=self._dispatch, name="vcrl-ray-dispatch", daemon=True)
        self._thread.start()
        return self

    # the Executor interface ------------------------------------------------------------

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        if self._thread is None:
            msg = "RayExecutor.submit before setup()"
            raise RuntimeError(msg)
        future: Future[Any] = Future()
        with self._lock:
            if self._closed:
                msg = "cannot schedule new futures after shutdown"
                raise RuntimeError(msg)
            self._backlog.append(_Pending(future, fn, args, kwargs))
        self._wake.set()
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        import ray

        with self._lock:
            self._closed = True
            if cancel_futures:
                while self._backlog:
                    self._backlog.popleft().future.cancel()
                for ref, item in self._running.items():
                    ray.cancel(ref, force=True)
                    if not item.future.done():
                        item.future.set_exception(CancelledError())
                self._running.clear()
        self._wake.set()
        if wait and self._thread is not None:
            self._thread.join()
        if self._owns_ray:
            ray.shutdown()
            self._owns_ray = False
            if self._stdout is not None:
                sys.stdout, self._stdout = self._stdout, None

    def open_channel(self) -> tuple[Any, Callable[[], None]]:
        """A Ray queue actor that holds no CPU (the task slots stay the jobs'); it ends with the Ray job."""
        from ray.util.queue import Queue

        return Queue(actor_options={"num_cpus": 0}), lambda: None

    def take_failures(self) -> list[WorkerFailure]:
        with self._lock:
            failures, self._failures = self._failures, []
        return failures

    @property
    def in_flight(self) -> int:
        """Tasks submitted to Ray and not finished (never more than `max_pending`)."""
        with self._lock:
            return len(self._running)

    # the dispatcher ----------------------------------------------------------------------

    def _launch(self) -> list[Any]:
        """Move jobs from the backlog to Ray up to the cap; the refs in flight."""
        assert self.max_pending is not None
        with self._lock:
            while self._backlog and len(self._running) < self.max_pending:
                item = self._backlog.popleft()
                if item.attempt == 1 and not item.future.set_running_or_notify_cancel():
                    continue
                ref = self._remote.remote(self.worker_setup, item.fn, item.args, item.kwargs)
                self._running[ref] = item
            return list(self._running)

    def _dispatch(self) -> None:
        import ray
        from ray.exceptions import (
            NodeDiedError,
            ObjectLostError,
            OutOfMemoryError,
            RayTaskError,
            WorkerCrashedError,
        )

        lost_worker = (WorkerCrashedError, NodeDiedError, ObjectLostError, OutOfMemoryError)
        while True:
            refs = self._launch()
            if not refs:
                with self._lock:
                    if self._closed and not self._backlog:
                        return
                self._wake.wait(0.1)
                self._wake.clear()
                continue
            ready, _ = ray.wait(refs, num_returns=1, timeout=0.1)
            for ref in ready:
                with self._lock:
                    item = self._running.pop(ref, None)
                if item is None:  # cancelled by shutdown meanwhile
                    continue
                try:
                    result = ray.get(ref)
                except lost_worker as exc:
                    self._lost(item, exc)
                except RayTaskError as exc:
                    # The job's own error, raised from future.result() as the pool raises it: the original
                    # exception (a one-line VcrlError stays one line), not Ray's wrapper with the remote traceback.
                    cause = exc.cause
                    item.future.set_exception(cause if isinstance(cause, Exception) else exc)
                except Exception as exc:
                    item.future.set_exception(exc)
                else:
                    item.future.set_result(result)

    def _lost(self, item: _Pending, exc: Exception) -> None:
        retry = item.attempt < self.attempts
        first_line = (str(exc).strip().splitlines() or [""])[0]
        error = f"{type(exc).__name__}: {first_line}"
        with self._lock:
            self._failures.append(WorkerFailure(item.describe(), item.attempt, error, retry))
            if retry and not self._closed:
                self._backlog.appendleft(replace(item, attempt=item.attempt + 1))
                return
        msg = f"{item.describe()}: the worker died {item.attempt} time(s), last: {error}"
        item.future.set_exception(WorkerLost(msg))


class RayBackend:
    """The seam's kind `ray`: `RayExecutor`s, refused up front where Ray is not installed."""

    def require(self) -> None:
        from importlib.util import find_spec

        if find_spec("ray") is None:
            msg = "--executor ray: Ray is not installed (pip install 'vcrl[cluster]')"
            raise ExecutorError(msg)

    def connect(self, workers: int | None, address: str | None, setup: WorkerSetup) -> Executor:
        """Joined to `address` (`auto`, `HOST:PORT`; None: a new Ray here), `workers` tasks in flight at most."""
        return RayExecutor(address, max_pending=workers, setup=setup).setup()


BACKEND: ExecutorBackend = RayBackend()
"""What the `vcrl.executors` entry point `ray` names."""
