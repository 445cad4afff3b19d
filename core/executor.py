"""The executor seam: batches of independent jobs go through one `concurrent.futures`-style interface.

A job is a picklable request and a top-level function that runs it, so any `Executor` can
take it: the local process pool (default), the in-process serial executor (tests,
debugging), or a backend another package plugs in (entry-point group `vcrl.executors`: Ray's
is `vcrl.training.executor_ray`, the `cluster` extra). Training and estimation jobs
(`vcrl.training`) and SIL runs (`vcrl.sil`) use it alike; a caller names a backend by its kind
and never imports it, so SIL runs go to Ray without `vcrl.sil` reaching into `vcrl.training`.
Jobs carry paths, not data: their inputs and outputs are files, which a cluster reads from
shared storage.

Nothing here loads a numerical library: what a worker needs before its jobs (environment
variables, a thread count, a function that configures its libraries) is a `WorkerSetup` the
caller passes in. Results do not depend on the executor as long as each job is seeded by what
it is, never by where or when it runs.
"""

from __future__ import annotations

import ipaddress
import multiprocessing
import os
import queue
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

from vcrl.core.errors import EXIT_JOB_FAILED, ConfigError, VcrlError

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

Job = TypeVar("Job")
Result = TypeVar("Result")

BUILTIN_KINDS = ("local", "serial")
BACKEND_GROUP = "vcrl.executors"
"""The entry-point group of the other kinds: name -> an `ExecutorBackend` (see pyproject.toml)."""
LOCAL_RAY = "local"
"""ray.init's address for a new Ray instance on this machine (rather than joining one it finds)."""


class ExecutorError(ConfigError):
    """A bad executor setting (kind, worker count, Ray address) or Ray missing: bad input."""


class WorkerLost(VcrlError):
    """A job's workers died under it every time it was tried (killed, node lost, out of memory)."""

    exit_code = EXIT_JOB_FAILED


@dataclass(frozen=True)
class WorkerFailure:
    """A job whose worker died under it (process killed, node lost, out of memory): not the job's own error."""

    task: str
    """What ran (function and job, shortened)."""
    attempt: int
    """1 for the first try."""
    error: str
    retried: bool
    """False when the attempts were used up and the job failed."""


@dataclass(frozen=True)
class WorkerSetup:
    """What each worker process gets before it runs a job.

    `init` must be a top-level function (a worker receives it by reference). It is called with
    `threads` in a worker before its jobs run: once per pool worker, before each task on Ray (whose
    workers outlive an executor), so it must be cheap and idempotent (e.g. pin torch's thread pools).
    """

    env: tuple[tuple[str, str], ...] = ()
    """Environment variables of the worker, set before its jobs load their libraries."""
    threads: int = 1
    """Threads a job may use: the CPUs a Ray task declares, and OMP_NUM_THREADS / MKL_NUM_THREADS."""
    init: Callable[[int], None] | None = None

    def environment(self) -> dict[str, str]:
        threads = str(self.threads)
        return {**dict(self.env), "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}


PLAIN = WorkerSetup()
"""A worker with no setup beyond one thread a job (jobs that load no numerical library: SIL runs)."""


@runtime_checkable
class ReportsFailures(Protocol):
    """An executor that retries jobs whose workers died and tells what it retried."""

    def take_failures(self) -> list[WorkerFailure]:
        """The failures since the last call (each is reported once)."""
        ...


@runtime_checkable
class OpensChannels(Protocol):
    """An executor with its own way for jobs to send small messages (progress) back to the driver."""

    def open_channel(self) -> tuple[Any, Callable[[], None]]:
        """A queue (`put` in a job, `get_nowait` in the driver, raising `queue.Empty`) and how to close it."""
        ...


def worker_failures(executor: Executor) -> list[WorkerFailure]:
    """The worker failures the executor has seen since the last call (none for one that does not retry)."""
    return executor.take_failures() if isinstance(executor, ReportsFailures) else []


def open_channel(executor: Executor) -> tuple[Any, Callable[[], None]]:
    """A queue its jobs can put into from their workers and the driver drains, and how to close it.

    In-process for the serial executor, a manager process's queue for the local pool, the
    backend's own otherwise (Ray: a queue actor).
    """
    if isinstance(executor, OpensChannels):
        return executor.open_channel()
    if isinstance(executor, SerialExecutor):
        return queue.Queue(), lambda: None
    manager = multiprocessing.get_context("spawn").Manager()
    return manager.Queue(), manager.shutdown


class SerialExecutor(Executor):
    """Runs each job in this process at submit time; the future is done when `submit` returns.

    A `WorkerSetup` does not apply: this process is configured by its caller.
    """

    def submit(self, fn: Callable[..., Result], /, *args: Any, **kwargs: Any) -> Future[Result]:
        future: Future[Result] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # the caller sees it from future.result(), as with a pool
            future.set_exception(exc)
        return future


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this worker when its parent dies (a SIGKILLed driver must not orphan
    its workers); elsewhere the pool's own shutdown is all there is."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL)


def _init_worker(setup: WorkerSetup) -> None:
    _die_with_parent()
    os.environ.update(setup.environment())
    if setup.init is not None:
        setup.init(setup.threads)


def local_executor(workers: int | None = None, setup: WorkerSetup = PLAIN) -> ProcessPoolExecutor:
    """A process pool of `workers` (default: the available cores), each configured by `setup` once.

    Workers are spawned, not forked: forking a process that has started a library's thread
    pools (torch's, OpenMP's) can deadlock the child.
    """
    count = workers if workers is not None else available_cores()
    if count < 1:
        msg = f"workers: must be >= 1, got {count}"
        raise ExecutorError(msg)
    return ProcessPoolExecutor(
        max_workers=count,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(setup,),
    )


def parse_ray_address(text: str) -> str:
    """`auto` (the cluster this machine belongs to), `HOST:PORT` (its head node) or `none` (a new local Ray).

    Returns the address for `ray.init` (`local` for `none`).
    """
    if text == "none":
        return LOCAL_RAY
    if text == "auto":
        return text
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        msg = f"--ray-address: expected auto, none or HOST:PORT (e.g. 10.0.0.5:6379), got {text!r}"
        raise ExecutorError(msg)
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        if not all(part and (part.replace("-", "").isalnum()) for part in host.split(".")):
            msg = f"--ray-address: {host!r} is neither an IP address nor a host name"
            raise ExecutorError(msg) from None
    return text


class ExecutorBackend(Protocol):
    """An executor kind a package plugs in under `BACKEND_GROUP`; its module imports its library lazily."""

    def require(self) -> None:
        """Raise `ExecutorError` if this backend cannot run here (its library missing); cheap, nothing connected."""
        ...

    def connect(self, workers: int | None, address: str | None, setup: WorkerSetup) -> Executor:
        """A connected executor: `workers` caps the jobs in flight (None: the backend's default), `address`
        is where to run (None: this machine), `setup` configures each worker."""
        ...


def _plugged_in() -> dict[str, EntryPoint]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=BACKEND_GROUP)}


def executor_kinds() -> tuple[str, ...]:
    """The kinds `make_executor` takes here: the built-in ones, then the installed backends'."""
    return (*BUILTIN_KINDS, *sorted(_plugged_in()))


def backend(kind: str) -> ExecutorBackend:
    """The backend registered as `kind`, its module imported now (which loads no library of its own)."""
    found = _plugged_in().get(kind)
    if found is None:
        msg = f"executor: expected one of {', '.join(executor_kinds())}, got {kind!r}"
        raise ExecutorError(msg)
    plugin: ExecutorBackend = found.load()
    return plugin


def require_executor(kind: str) -> None:
    """Refuse an executor kind up front (before any output is written) that cannot run here."""
    if kind not in BUILTIN_KINDS:
        backend(kind).require()


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None,
                  setup: WorkerSetup = PLAIN) -> Executor:
    """`local` (process pool over the available cores), `serial` (in this process) or a backend's kind (`ray`).

    For a backend, `workers` caps the tasks in flight and `address` is where it runs (Ray: `auto`,
    `HOST:PORT` or None, a local Ray on this machine); the executor is connected on return.
    """
    if kind == "local":
        return local_executor(workers, setup)
    if kind == "serial":
        return SerialExecutor()
    return backend(kind).connect(workers, address, setup)


def run_all(executor: Executor, fn: Callable[[Job], Result], jobs: Sequence[Job]) -> list[Result]:
    """Submit every job, then collect the results in job order (the first failure is raised)."""
    futures = [executor.submit(fn, job) for job in jobs]
    return [future.result() for future in futures]


def run_completed(executor: Executor, fn: Callable[[Job], Result], jobs: Sequence[Job]) -> Iterator[tuple[int, Result]]:
    """Submit every job and yield (index of the job, result) as each finishes (the first failure is raised).

    For work that folds results as they come (rollout batches of a certificate, SIL runs stored
    by index): what is computed from them must not depend on the order, which depends on timing.
    """
    futures = {executor.submit(fn, job): i for i, job in enumerate(jobs)}
    for future in as_completed(futures):
        yield futures[future], future.result()
