"""The executor seam: jobs run the same through the serial executor and the local process pool,
and a backend another package registers is loaded by its kind only when that kind is asked for."""

from __future__ import annotations

import importlib.metadata
import os
import sys
from concurrent.futures import Executor
from importlib.metadata import EntryPoint

import pytest

from vcrl.core.errors import ConfigError
from vcrl.core.executor import (
    BACKEND_GROUP,
    ExecutorError,
    SerialExecutor,
    WorkerSetup,
    available_cores,
    executor_kinds,
    local_executor,
    make_executor,
    open_channel,
    parse_ray_address,
    require_executor,
    run_all,
    run_completed,
    worker_failures,
)


def _worker_facts(tag: str) -> tuple[str, int, str | None, str | None]:
    return tag, os.getpid(), os.environ.get("OMP_NUM_THREADS"), os.environ.get("VCRL_TEST_MARK")


def mark_worker(threads: int) -> None:
    """A setup's init: leaves a trace of having run, with its thread count."""
    os.environ["VCRL_TEST_MARK"] = f"init {threads}"


def _fail(message: str) -> None:
    raise ConfigError(message)


def _report(channel: object) -> int:
    channel.put(("job", os.getpid()))  # type: ignore[attr-defined]
    return 1


def test_serial_executor_runs_in_process_and_keeps_order() -> None:
    with SerialExecutor() as executor:
        results = run_all(executor, _worker_facts, ["a", "b", "c"])
    assert [r[0] for r in results] == ["a", "b", "c"]
    assert {r[1] for r in results} == {os.getpid()}


def test_failures_surface_from_result() -> None:
    future = SerialExecutor().submit(_fail, "boom")
    assert future.done()
    with pytest.raises(ConfigError, match="boom"):
        future.result()


def test_local_pool_workers_get_the_setup_before_their_jobs() -> None:
    setup = WorkerSetup(env=(("VCRL_TEST_ENV", "x"),), threads=2, init=mark_worker)
    with local_executor(workers=1, setup=setup) as executor:
        results = run_all(executor, _worker_facts, ["x", "y"])
    assert [r[0] for r in results] == ["x", "y"]
    assert all(pid != os.getpid() for _, pid, _, _ in results)
    assert {(threads, mark) for _, _, threads, mark in results} == {("2", "init 2")}
    assert setup.environment() == {"VCRL_TEST_ENV": "x", "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}


def test_default_pool_honours_the_available_cores() -> None:
    executor = make_executor("local")
    try:
        assert executor._max_workers == available_cores()  # type: ignore[attr-defined]
    finally:
        executor.shutdown()
    assert isinstance(make_executor("serial"), SerialExecutor)
    with pytest.raises(ExecutorError, match="executor: expected one of local, serial, ray, got 'cluster'"):
        make_executor("cluster")
    with pytest.raises(ExecutorError, match="workers: must be >= 1, got 0"):
        local_executor(0)


def test_ray_addresses_parse_or_fail_clearly() -> None:
    assert parse_ray_address("none") == "local"
    assert parse_ray_address("auto") == "auto"
    assert parse_ray_address("10.0.0.5:6379") == "10.0.0.5:6379"
    assert parse_ray_address("head-node.lab:6379") == "head-node.lab:6379"
    for bad in ("", "6379", "host:", "host:99999", "ho st:1", "ray://x"):
        with pytest.raises(ExecutorError, match="--ray-address"):
            parse_ray_address(bad)


PARENT = """
import os, sys, time
from vcrl.core.executor import local_executor
pool = local_executor(workers=1)
print(pool.submit(os.getpid).result(), flush=True)
time.sleep(60)
"""


def test_workers_die_with_a_killed_parent() -> None:
    import signal
    import subprocess
    import sys
    import time

    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        worker = int(parent.stdout.readline())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)
        os.kill(worker, signal.SIGKILL)
        raise AssertionError(f"worker {worker} outlived its SIGKILLed parent")
    finally:
        if parent.poll() is None:
            parent.kill()


def _square(x: int) -> int:
    return x * x


def test_run_completed_yields_every_job_once_with_its_index() -> None:
    with local_executor(workers=2) as executor:
        results = dict(run_completed(executor, _square, [3, 1, 2]))
    assert results == {0: 9, 1: 1, 2: 4}


def test_a_serial_executor_reports_no_worker_failures() -> None:
    assert worker_failures(SerialExecutor()) == []


def test_a_channel_carries_messages_from_pool_workers_to_the_driver() -> None:
    import queue

    with local_executor(workers=1) as executor:
        channel, close = open_channel(executor)
        try:
            assert executor.submit(_report, channel).result(timeout=60) == 1
            tag, pid = channel.get(timeout=10)
            assert tag == "job" and pid != os.getpid()
            with pytest.raises(queue.Empty):
                channel.get_nowait()
        finally:
            close()
    serial, close = open_channel(SerialExecutor())
    _report(serial)
    assert serial.get_nowait() == ("job", os.getpid())
    close()


class ProbeBackend:
    """A backend plugged in as a package would: it records what the seam asked of it."""

    def __init__(self) -> None:
        self.connected: list[tuple[int | None, str | None, WorkerSetup]] = []
        self.missing: str | None = None

    def require(self) -> None:
        if self.missing is not None:
            raise ExecutorError(self.missing)

    def connect(self, workers: int | None, address: str | None, setup: WorkerSetup) -> Executor:
        self.connected.append((workers, address, setup))
        return SerialExecutor()


PROBE = ProbeBackend()


@pytest.fixture
def probe_plugged_in(monkeypatch: pytest.MonkeyPatch) -> ProbeBackend:
    """The backends installed here replaced by the probe alone, as its own entry point."""
    entry = EntryPoint(name="probe", value=f"{__name__}:PROBE", group=BACKEND_GROUP)
    real = importlib.metadata.entry_points
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda **kw: [entry] if kw == {"group": BACKEND_GROUP} else real(**kw))
    PROBE.connected.clear()
    PROBE.missing = None
    return PROBE


def test_a_registered_backend_is_made_by_its_kind(probe_plugged_in: ProbeBackend) -> None:
    assert executor_kinds() == ("local", "serial", "probe")
    setup = WorkerSetup(threads=2)
    executor = make_executor("probe", 3, "head:1", setup)
    assert isinstance(executor, SerialExecutor)
    assert probe_plugged_in.connected == [(3, "head:1", setup)]
    assert run_all(executor, _square, [2, 3]) == [4, 9]


def test_a_backend_that_cannot_run_here_is_refused_up_front(probe_plugged_in: ProbeBackend) -> None:
    require_executor("probe")
    probe_plugged_in.missing = "--executor probe: not installed"
    with pytest.raises(ExecutorError) as raised:
        require_executor("probe")
    assert str(raised.value) == "--executor probe: not installed"
    require_executor("local")  # the built-in kinds need nothing
    require_executor("serial")
    assert probe_plugged_in.connected == []  # checking connects nothing


def test_a_kind_nobody_registered_is_bad_input(probe_plugged_in: ProbeBackend) -> None:
    for ask in (lambda: make_executor("ray"), lambda: require_executor("ray")):
        with pytest.raises(ExecutorError) as raised:
            ask()
        assert str(raised.value) == "executor: expected one of local, serial, probe, got 'ray'"
        assert raised.value.exit_code == 2


def test_the_seam_loads_no_backend_until_one_is_asked_for() -> None:
    """Making a local pool or listing the kinds imports no backend module (nor, so, a package above core)."""
    import subprocess

    code = ("import sys\nfrom vcrl.core.executor import executor_kinds, make_executor\n"
            "make_executor('serial'); make_executor('local', 1).shutdown(); kinds = executor_kinds()\n"
            "print(kinds, sorted(m for m in sys.modules if m.startswith(('vcrl.training', 'vcrl.sil', 'ray'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "('local', 'serial', 'ray') []"
