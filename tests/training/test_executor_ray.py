"""The Ray backend of the executor seam against a real Ray: the session's head node (tests/fixtures/raycluster.py), no mock.

Completion order, the cap on tasks in flight, the declared CPUs and the setup each task
gets, a killed worker recorded and retried, a job's own error raised and not retried, and
the backend reached through the seam by its kind, as `vcrl sil` reaches it.
"""

from __future__ import annotations

import itertools
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from vcrl.core.errors import ConfigError
from vcrl.core.executor import (
    WorkerLost,
    WorkerSetup,
    backend,
    executor_kinds,
    make_executor,
    open_channel,
    require_executor,
    run_completed,
)
from vcrl.training import executor_ray
from vcrl.training.executor_ray import RayExecutor

# Ray is not imported at module level: it reads its token settings when first imported, after `ray_cluster` set them.


def mark_worker(threads: int) -> None:
    os.environ["VCRL_TEST_MARK"] = f"init {threads}"


SETUP = WorkerSetup(env=(("VCRL_TEST_ENV", "x"),), threads=1, init=mark_worker)


@pytest.fixture(scope="module")
def executor(ray_cluster: str) -> Iterator[RayExecutor]:
    ex = RayExecutor(ray_cluster, max_pending=2, setup=SETUP).setup()
    try:
        yield ex
    finally:
        ex.shutdown()


# --- jobs (top level: Ray ships them by reference) ----------------------------------------------


def _wait_for(path: str) -> str:
    deadline = time.monotonic() + 120
    while not os.path.exists(path):
        if time.monotonic() > deadline:
            raise TimeoutError(path)
        time.sleep(0.05)
    return "slow"


def _quick(_: str) -> str:
    return "quick"


def _gated_or_quick(job: str) -> str:
    return _wait_for(job) if job.endswith("gate") else _quick(job)


def _interval(path: str) -> tuple[float, float]:
    start = time.time()
    time.sleep(0.5)
    return start, time.time()


def _facts(_: int) -> dict[str, object]:
    import ray

    return {
        "resources": ray.get_runtime_context().get_assigned_resources(),
        "env": {k: os.environ.get(k) for k in ("VCRL_TEST_ENV", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "VCRL_TEST_MARK")},
        "pid": os.getpid(),
    }


def _die_once(marker: str) -> int:
    """SIGKILL this worker on the first attempt (as an OOM killer or a lost node would), succeed on the next."""
    if not os.path.exists(marker):
        Path(marker).write_text("attempted", encoding="utf-8")
        os.kill(os.getpid(), signal.SIGKILL)
    return os.getpid()


def _die_always(_: str) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return 0


def _refuse(text: str) -> None:
    raise ConfigError(text)


def _report(channel: object) -> int:
    channel.put(("job", os.getpid()))  # type: ignore[attr-defined]
    return 1


# --- the executor ---------------------------------------------------------------------------------


def test_results_come_in_completion_order(executor: RayExecutor, tmp_path: Path) -> None:
    gate = tmp_path / "gate"
    jobs = [str(gate), "x"]
    order = []
    for index, result in run_completed(executor, _gated_or_quick, jobs):
        order.append((index, result))
        gate.write_text("open", encoding="utf-8")  # the slow job can finish only after the quick one is in
    assert order == [(1, "quick"), (0, "slow")]


def test_no_more_tasks_in_flight_than_the_cap(ray_cluster: str) -> None:
    capped = RayExecutor(ray_cluster, max_pending=1).setup()
    try:
        futures = [capped.submit(_interval, str(i)) for i in range(3)]
        assert capped.in_flight <= 1
        intervals = sorted(f.result(timeout=300) for f in futures)
    finally:
        capped.shutdown()
    # Two CPUs are free, yet with a cap of one the tasks never overlap.
    assert all(a[1] <= b[0] for a, b in itertools.pairwise(intervals))


def test_each_task_declares_its_cpus_and_runs_after_the_setup(executor: RayExecutor) -> None:
    facts = executor.submit(_facts, 0).result(timeout=300)
    assert facts["resources"] == {"CPU": 1.0}
    assert facts["env"] == {"VCRL_TEST_ENV": "x", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                            "VCRL_TEST_MARK": "init 1"}
    assert facts["pid"] != os.getpid()


def test_a_killed_worker_is_recorded_and_its_job_retried(executor: RayExecutor, tmp_path: Path) -> None:
    executor.take_failures()
    marker = tmp_path / "attempted"
    pid = executor.submit(_die_once, str(marker)).result(timeout=300)
    assert marker.is_file() and pid != os.getpid()
    failures = executor.take_failures()
    assert len(failures) == 1
    assert failures[0].attempt == 1 and failures[0].retried
    assert "_die_once" in failures[0].task and "WorkerCrashedError" in failures[0].error
    assert executor.take_failures() == []  # reported once


def test_a_job_whose_workers_always_die_fails_after_its_attempts(ray_cluster: str) -> None:
    ex = RayExecutor(ray_cluster, attempts=2).setup()
    try:
        with pytest.raises(WorkerLost, match="died 2 time") as raised:
            ex.submit(_die_always, "x").result(timeout=300)
        assert raised.value.exit_code == 1
        assert [(f.attempt, f.retried) for f in ex.take_failures()] == [(1, True), (2, False)]
    finally:
        ex.shutdown()


def test_a_jobs_own_error_is_raised_not_retried(executor: RayExecutor) -> None:
    executor.take_failures()
    with pytest.raises(ConfigError, match="bad job") as raised:
        executor.submit(_refuse, "bad job").result(timeout=300)
    assert type(raised.value) is ConfigError and str(raised.value) == "bad job"  # the job's own, not Ray's wrapper
    assert executor.take_failures() == []


def test_a_channel_carries_messages_from_ray_tasks(executor: RayExecutor) -> None:
    channel, close = open_channel(executor)
    try:
        assert executor.submit(_report, channel).result(timeout=300) == 1
        tag, pid = channel.get(timeout=30)
        assert tag == "job" and pid != os.getpid()
    finally:
        close()


def test_make_executor_joins_the_cluster(ray_cluster: str) -> None:
    ex = make_executor("ray", workers=3, address=ray_cluster)
    try:
        assert isinstance(ex, RayExecutor) and ex.max_pending == 3
        assert ex.submit(_quick, "x").result(timeout=300) == "quick"
    finally:
        ex.shutdown()


def test_the_seams_kind_ray_is_this_backend() -> None:
    """The entry point pyproject.toml declares, as installed: what `vcrl sil` and `vcrl train` get for `ray`."""
    assert "ray" in executor_kinds()
    assert backend("ray") is executor_ray.BACKEND
    require_executor("ray")  # Ray is installed here
