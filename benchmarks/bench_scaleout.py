"""Scale-out on Ray: one training round and one SIL batch on 1 and on 2 Ray workers, and the pool beside Ray.

The training round is four PPO jobs of the fork mission (tests/training/forkmission.py),
one per subtask, as the loop submits them (`run_train_job`, a model path per job); the SIL
batch is N lockstep runs of the test fixture bundle on warthog.yaml from the entry centre,
as `vcrl sil --runs N` runs them (`sil.harness.run_harness`): on Ray one task per run (its
vehicle and daemon processes in the task's worker), locally `--jobs 2` threads of the driver
supervising them. Each training executor is warmed first (every worker has imported torch
and SB3), so the times are of the work, not of starting Python.

Figures: wall time of each batch on a local Ray of 1 and of 2 CPUs and the speed-up
(goal >= 1.7); Ray's overhead per task, as the round trip of an empty task on a warm
worker and as the batch's wall time beyond the time spent inside the jobs, per job, in
% of a training job (goal <= 5 %); the same round and the same SIL batch on the local pool
of 2 against Ray's 2 workers, and whether every SIL batch gave the same runs (lockstep: the
same seed, the same outcome and tick count). The machine is shared: the load average before
and after goes with the figures, and so does each job's slowdown when two run at once (1.0
on two free cores), which bounds the speed-up whatever the executor.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from pathlib import Path
from typing import Any

NAME = "scaleout"
ROOT = Path(__file__).resolve().parent.parent
SUBTASKS = ("a0", "a1", "b0", "b1")


def _warm(_: int) -> int:
    """Import the training stack in a worker and hold it a moment, so each worker gets one."""
    import vcrl.training.ppo  # noqa: F401

    time.sleep(1.0)
    return os.getpid()


def _warm_all(executor: Executor, workers: int) -> None:
    """Warm until every worker has run `_warm` (a worker still starting would otherwise import inside a timed job)."""
    seen: set[int] = set()
    for _ in range(20):
        seen.update(executor.map(_warm, range(workers)))
        if len(seen) >= workers:
            return
    msg = f"only {len(seen)} of {workers} workers answered the warm-up"
    raise RuntimeError(msg)


def _empty(_: int) -> None:
    return None


def _timed_train(job: Any) -> float:
    from vcrl.training.ppo import run_train_job

    started = time.perf_counter()
    run_train_job(job)
    return time.perf_counter() - started


def _batch(executor: Executor, fn: Callable[[Any], float], jobs: Sequence[Any]) -> dict[str, float]:
    from vcrl.core.executor import run_completed

    started = time.perf_counter()
    inside = [seconds for _, seconds in run_completed(executor, fn, jobs)]
    wall = time.perf_counter() - started
    return {"wall_s": round(wall, 3), "inside_s": round(sum(inside), 3), "mean_job_s": round(statistics.mean(inside), 3)}


def _train_jobs(scratch: Path, tag: str, steps: int) -> list[Any]:
    from tests.training.forkmission import write_fork
    from vcrl.training.ppo import TrainJob

    mission = scratch / "fork.yaml"
    if not mission.exists():
        write_fork(mission)
    return [TrainJob(str(mission), s, steps, str(scratch / tag / s / "model.zip"), seed=i) for i, s in enumerate(SUBTASKS)]


def _sil_config(scratch: Path, tag: str, runs: int, executor: str, jobs: int = 1) -> Any:
    from tests.fixtures.bundles import make_test_bundle
    from vcrl.sil.runs import HarnessConfig

    mission = ROOT / "missions" / "warthog.yaml"
    bundle = scratch / "bundle"
    if not bundle.exists():
        make_test_bundle(bundle, mission)
    records = scratch / tag
    records.mkdir(parents=True)
    return HarnessConfig(bundle=bundle, mission=mission, record_dir=records, runs=runs, start="centre", jobs=jobs,
                         executor=executor)


def _sil_batch(config: Any, executor: Executor | None = None) -> dict[str, Any]:
    """The batch as `vcrl sil` runs it: wall time, time inside the runs, and what each run gave."""
    from vcrl.sil.harness import run_harness

    started = time.perf_counter()
    report = run_harness(config, executor=executor)
    wall = time.perf_counter() - started
    inside = [run.wall_time for run in report.runs]
    return {"wall_s": round(wall, 3), "inside_s": round(sum(inside), 3), "mean_job_s": round(statistics.mean(inside), 3),
            "runs": [f"{run.outcome.value} {run.ticks.get('loop', {}).get('ticks')} ticks" for run in report.runs]}


def _on_ray(cpus: int, scratch: Path, steps: int, sil_runs: int) -> dict[str, Any]:
    from vcrl.core.executor import PLAIN
    from vcrl.training.executor_ray import RayExecutor
    from vcrl.training.workers import torch_worker

    started = time.perf_counter()
    ray = RayExecutor("local", num_cpus=cpus, setup=torch_worker()).setup()
    figures: dict[str, Any] = {"startup_s": round(time.perf_counter() - started, 3)}
    try:
        _warm_all(ray, cpus)
        trips = []
        for i in range(20):
            t0 = time.perf_counter()
            ray.submit(_empty, i).result()
            trips.append(time.perf_counter() - t0)
        figures["empty_task_ms"] = round(1000 * statistics.median(trips), 2)
        figures["train"] = _batch(ray, _timed_train, _train_jobs(scratch, f"ray{cpus}", steps))
        sil_ray = RayExecutor("local", setup=PLAIN).setup()  # joins the Ray above; a SIL run loads no torch
        try:
            figures["sil"] = _sil_batch(_sil_config(scratch, f"sil{cpus}", sil_runs, "ray"), sil_ray)
        finally:
            sil_ray.shutdown()
    finally:
        ray.shutdown()
    return figures


def _on_pool(workers: int, scratch: Path, steps: int, sil_runs: int) -> dict[str, Any]:
    from vcrl.core.executor import local_executor
    from vcrl.training.workers import torch_worker

    with local_executor(workers, torch_worker()) as pool:
        _warm_all(pool, workers)
        train = _batch(pool, _timed_train, _train_jobs(scratch, f"pool{workers}", steps))
    return {"train": train, "sil": _sil_batch(_sil_config(scratch, f"silpool{workers}", sil_runs, "local", jobs=workers))}


def _overhead(result: dict[str, Any]) -> dict[str, float]:
    """Per job: the batch's wall time on one worker beyond the time inside the jobs."""
    train = result["train"]
    per_job = (train["wall_s"] - train["inside_s"]) / len(SUBTASKS)
    return {
        "per_job_s": round(per_job, 3),
        "per_job_pct_of_job": round(100 * per_job / train["mean_job_s"], 2),
        "empty_task_pct_of_job": round(100 * result["empty_task_ms"] / 1000 / train["mean_job_s"], 3),
    }


def run(quick: bool) -> dict[str, Any]:
    steps = 2048 if quick else 8192
    sil_runs = 2 if quick else 4
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="vcrl-scaleout-") as tmp:
        scratch = Path(tmp)
        one = _on_ray(1, scratch, steps, sil_runs)
        two = _on_ray(2, scratch, steps, sil_runs)
        pool = _on_pool(2, scratch, steps, sil_runs)
    figures: dict[str, Any] = {
        "steps_per_job": steps,
        "jobs": len(SUBTASKS),
        "ray_1_worker": one,
        "ray_2_workers": two,
        "pool_2_workers": pool,
        "train_speedup_1_to_2": round(one["train"]["wall_s"] / two["train"]["wall_s"], 3),
        "train_speedup_goal": 1.7,
        # Above 1 when two jobs at once get less than two cores (a shared machine): the bound on the speed-up.
        "train_job_slowdown_1_to_2": round(two["train"]["mean_job_s"] / one["train"]["mean_job_s"], 3),
        "ray_overhead": _overhead(one),
        "ray_overhead_goal_pct": 5.0,
        "pool_over_ray_wall_ratio": round(pool["train"]["wall_s"] / two["train"]["wall_s"], 3),
        "load_average_1min": {"before": round(load_before[0], 2), "after": round(os.getloadavg()[0], 2)},
        "cores_available": len(os.sched_getaffinity(0)),
    }
    figures["sil_runs"] = sil_runs
    figures["sil_speedup_1_to_2"] = round(one["sil"]["wall_s"] / two["sil"]["wall_s"], 3)
    figures["sil_speedup_goal"] = 1.7
    figures["sil_run_slowdown_1_to_2"] = round(two["sil"]["mean_job_s"] / one["sil"]["mean_job_s"], 3)
    figures["sil_pool_over_ray_wall_ratio"] = round(pool["sil"]["wall_s"] / two["sil"]["wall_s"], 3)
    figures["sil_same_runs_everywhere"] = one["sil"]["runs"] == two["sil"]["runs"] == pool["sil"]["runs"]
    return figures
