"""End to end in the low-fidelity simulator: the shipped missions' subtasks train as the plan needs (slow)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vcrl.core.executor import local_executor, run_all
from vcrl.core.mission import MissionFile
from vcrl.training.estimate import EstimateJob, run_estimate_job
from vcrl.training.ppo import TrainJob, run_train_job
from vcrl.training.workers import torch_worker

from .conftest import BARRICADE, WARTHOG


@pytest.mark.slow
def test_every_warthog_subtask_reaches_the_threshold_within_the_initial_budget(
    warthog: MissionFile, tmp_path: Path
) -> None:
    steps = warthog.training.initial_steps
    ids = [s.id for s in warthog.subtasks]
    models = {c: str(tmp_path / f"{c}.zip") for c in ids}
    with local_executor(workers=2, setup=torch_worker()) as executor:
        cards = run_all(executor, run_train_job, [TrainJob(str(WARTHOG), c, steps, models[c]) for c in ids])
        jobs = [EstimateJob(str(WARTHOG), models[c], seed=1, eval_hz=hz) for c in ids for hz in (10.0, 80.0)]
        estimates = run_all(executor, run_estimate_job, jobs)
    assert all(card.steps <= warthog.training.max_steps for card in cards)
    below = [(e.subtask, e.eval_hz, e.p_hat) for e in estimates if e.p_hat < warthog.task.threshold]
    assert not below


@pytest.mark.slow
def test_barricaded_c2_cannot_be_learned(barricade: MissionFile, tmp_path: Path) -> None:
    model = str(tmp_path / "c2.zip")
    run_train_job(TrainJob(str(BARRICADE), "c2", barricade.training.initial_steps, model))
    result = run_estimate_job(EstimateJob(str(BARRICADE), model, seed=1))
    assert result.p_hat <= 0.05
    assert result.successes + result.collisions + result.timeouts == result.trials
