"""Training on Ray against a real Ray: the session's head node (`ray start --head` on 127.0.0.1), no mock.

A training task declares one CPU and runs one torch thread in the reproducible environment;
a fork-mission run on Ray gives the same models, estimates and plan as the serial reference,
and so does a run whose driver was SIGKILLed half-way and rerun. The executor's own mechanics
are tested in tests/training/test_executor_ray.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from vcrl.core.rundir import Job, RunDir
from vcrl.training import REPRODUCIBLE_ENV
from vcrl.training.executor_ray import RayExecutor
from vcrl.training.loop import Silent, TrainConfig, run_training
from vcrl.training.workers import torch_worker

from .fingerprint import fingerprint
from .forkmission import write_fork

ROOT = Path(__file__).resolve().parents[2]

# Ray is not imported here: it reads its token settings when first imported, after `ray_cluster` set them.


@pytest.fixture(scope="module")
def head(ray_cluster: str) -> str:
    return ray_cluster


@pytest.fixture(scope="module")
def executor(head: str) -> Iterator[RayExecutor]:
    ex = RayExecutor(head, max_pending=2, setup=torch_worker()).setup()
    try:
        yield ex
    finally:
        ex.shutdown()


def _facts(_: int) -> dict[str, object]:
    import ray
    import torch

    return {
        "threads": torch.get_num_threads(),
        "interop": torch.get_num_interop_threads(),
        "resources": ray.get_runtime_context().get_assigned_resources(),
        "env": {k: os.environ.get(k) for k in (*REPRODUCIBLE_ENV, "OMP_NUM_THREADS")},
    }


def test_a_training_task_declares_one_cpu_and_runs_one_torch_thread(executor: RayExecutor) -> None:
    facts = executor.submit(_facts, 0).result(timeout=300)
    assert facts["threads"] == facts["interop"] == 1
    assert facts["resources"] == {"CPU": 1.0}
    assert facts["env"] == {**REPRODUCIBLE_ENV, "OMP_NUM_THREADS": "1"}


# --- the loop on Ray ------------------------------------------------------------------------------


class JobProgress(Silent):
    """Keeps the live progress of every training job, as a terminal's bars would draw it."""

    wants_job_progress = True

    def __init__(self) -> None:
        self.seen: dict[str, list[tuple[int, int]]] = {}

    def job_progress(self, job: Job, done: int, total: int) -> None:
        self.seen.setdefault(f"{job.subtask}#{job.index}", []).append((done, total))


def test_a_run_on_ray_equals_the_serial_run(head: str, executor: RayExecutor, fork_reference: Path, tmp_path: Path) -> None:
    mission = write_fork(tmp_path / "fork.yaml")
    config = TrainConfig(
        mission=mission, out=tmp_path / "run", seed=0, executor="ray", ray_address=head, composition_rollouts=20
    )
    progress = JobProgress()
    assert run_training(config, progress).status == "done"
    assert fingerprint(tmp_path / "run") == fingerprint(fork_reference)
    # Live progress came back from the Ray workers for every job, up to its end.
    state = RunDir(tmp_path / "run").load_state()
    assert state is not None
    keys = {f"{r.id}#{i}" for r in state.subtasks.values() for i in range(r.jobs)}
    assert set(progress.seen) == keys
    assert all(reports[-1][0] >= reports[-1][1] > 0 for reports in progress.seen.values())


def _cli(mission: Path, out: Path, head: str) -> list[str]:
    return [
        sys.executable, "-m", "vcrl.core.cli", "train", str(mission), "--out", str(out), "--seed", "0",
        "--composition-rollouts", "20", "--quiet", "--executor", "ray", "--ray-address", head,
    ]


# Two drivers, each starting its Ray workers: 25 s on a quiet 2-core machine, 135 s with five agents on it.
def test_a_driver_killed_mid_run_resumes_on_ray_to_the_same_plan(head: str, fork_reference: Path, tmp_path: Path) -> None:
    mission = write_fork(tmp_path / "fork.yaml")
    out = tmp_path / "run"
    driver = subprocess.Popen(_cli(mission, out, head), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 600
        # Kill it once the first training job is committed and the next ones are under way.
        while True:
            state = RunDir(out).load_state() if (out / "state.json").is_file() else None
            if state is not None and len(state.schedule) >= 1:
                break
            assert driver.poll() is None, driver.stderr.read().decode() if driver.stderr else ""
            assert time.monotonic() < deadline, "the first job never finished"
            time.sleep(0.2)
        driver.send_signal(signal.SIGKILL)
        driver.wait(30)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert json.loads((out / "state.json").read_text())["status"] == "running"
    subprocess.run(_cli(mission, out, head), cwd=ROOT, check=True, capture_output=True, timeout=900)
    assert fingerprint(out) == fingerprint(fork_reference)


WITHOUT_RAY = """
import sys
sys.modules["ray"] = None  # as where the cluster extra is not installed: find_spec('ray') is None
from vcrl.core.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_ray_not_installed_is_one_line_and_exit_2_before_the_run_directory(tmp_path: Path) -> None:
    mission = write_fork(tmp_path / "fork.yaml")
    done = subprocess.run(
        [sys.executable, "-c", WITHOUT_RAY, "train", str(mission), "--out", str(tmp_path / "run"), "--executor", "ray"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["error: --executor ray: Ray is not installed (pip install 'vcrl[cluster]')"]
    assert not (tmp_path / "run").exists()


def test_a_bad_ray_address_is_one_line_and_exit_2(tmp_path: Path) -> None:
    mission = write_fork(tmp_path / "fork.yaml")
    done = subprocess.run(
        [sys.executable, "-m", "vcrl.core.cli", "train", str(mission), "--out", str(tmp_path / "run"),
         "--executor", "ray", "--ray-address", "head:port"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "error: --ray-address: expected auto, none or HOST:PORT (e.g. 10.0.0.5:6379), got 'head:port'"
    ]
    assert not (tmp_path / "run").exists()
