"""A training worker of the local pool: one torch thread and the reproducible environment, before its first job."""

from __future__ import annotations

import os

from vcrl.core.executor import local_executor, run_all
from vcrl.training import REPRODUCIBLE_ENV
from vcrl.training.workers import torch_worker


def _worker_facts(tag: str) -> tuple[str, int, int, int, dict[str, str | None]]:
    import torch

    env = {k: os.environ.get(k) for k in (*REPRODUCIBLE_ENV, "OMP_NUM_THREADS")}
    return tag, os.getpid(), torch.get_num_threads(), torch.get_num_interop_threads(), env


def test_local_pool_runs_training_jobs_in_workers_with_one_torch_thread() -> None:
    with local_executor(workers=1, setup=torch_worker()) as executor:
        results = run_all(executor, _worker_facts, ["x", "y"])
    assert [r[0] for r in results] == ["x", "y"]
    assert all(pid != os.getpid() for _, pid, _, _, _ in results)
    assert {(threads, interop) for _, _, threads, interop, _ in results} == {(1, 1)}
    assert all(env == {**REPRODUCIBLE_ENV, "OMP_NUM_THREADS": "1"} for *_, env in results)
