"""Rollout estimates: reproducible under a seed, failure causes counted, evaluation at the robot's rate."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vcrl.core.executor import SerialExecutor, run_all
from vcrl.core.mission import MissionFile, Pose
from vcrl.training.estimate import (
    EstimateJob,
    estimate,
    estimate_model,
    evaluation_rates,
    run_estimate_job,
)
from vcrl.training.ppo import PpoSettings, train


def _poses(obs: npt.NDArray[np.float32], goal: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot poses recovered from observations of a known goal (the observation is invertible)."""
    o = obs.astype(np.float64)
    psi = goal.psi - np.arctan2(o[:, 2], o[:, 3])
    c, s = np.cos(psi), np.sin(psi)
    x = goal.x - (c * o[:, 0] - s * o[:, 1])
    y = goal.y - (s * o[:, 0] + c * o[:, 1])
    return x, y, psi


class Steer:
    """Drive at `speed` towards a fixed point (a real, if simple, controller); counts and records calls."""

    def __init__(self, goal: Pose, target: tuple[float, float], speed: float) -> None:
        self.goal, self.target, self.speed = goal, target, speed
        self.calls = 0
        self.seen: list[npt.NDArray[np.float32]] = []

    def __call__(self, observations: npt.NDArray[np.float32]) -> np.ndarray:
        self.calls += 1
        self.seen.append(observations.copy())
        x, y, psi = _poses(observations, self.goal)
        bearing = np.arctan2(self.target[1] - y, self.target[0] - x) - psi
        bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
        return np.stack((np.full_like(x, self.speed), np.clip(2.0 * bearing, -1.0, 1.0)), axis=1)


def test_same_seed_same_estimate(warthog: MissionFile) -> None:
    goal = warthog.subtask("c0").goal
    runs = [Steer(goal, (goal.x, goal.y), 1.5) for _ in range(3)]
    first = estimate(warthog, "c0", runs[0], rollouts=50, seed=4)
    again = estimate(warthog, "c0", runs[1], rollouts=50, seed=4)
    other = estimate(warthog, "c0", runs[2], rollouts=50, seed=5)
    assert first == again
    assert first.trials == 50 and first.successes + first.collisions + first.timeouts == 50
    assert all(np.array_equal(a, b) for a, b in zip(runs[0].seen, runs[1].seen, strict=True))
    assert not np.array_equal(runs[0].seen[0], runs[2].seen[0])
    assert other.seed == 5


def test_failure_causes_are_counted(warthog: MissionFile) -> None:
    c1 = warthog.subtask("c1")
    crash = estimate(warthog, "c1", Steer(c1.goal, (0.0, 0.0), 2.0), rollouts=30, seed=0)
    assert (crash.successes, crash.collisions, crash.timeouts) == (0, 30, 0)
    assert crash.collided_with == {"central-building": 30}
    assert crash.failures == {"collision": 30, "timeout": 0}
    idle = estimate(warthog, "c1", Steer(c1.goal, (0.0, 0.0), 0.0), rollouts=30, seed=0)
    assert (idle.successes, idle.collisions, idle.timeouts) == (0, 0, 30)
    assert idle.p_hat == 0.0 and idle.mean_success_seconds is None


def test_a_competent_controller_succeeds(warthog: MissionFile) -> None:
    # c2 runs straight east: steering for a point past the goal keeps the heading near the goal's.
    c2 = warthog.subtask("c2")
    result = estimate(warthog, "c2", Steer(c2.goal, (c2.goal.x + 6.0, c2.goal.y), 1.0), rollouts=40, seed=0)
    assert result.p_hat > 0.5
    assert result.mean_success_seconds is not None
    assert 0.0 < result.mean_success_seconds <= c2.max_duration


def test_evaluation_at_the_control_rate_requeries_every_tick(warthog: MissionFile) -> None:
    goal = warthog.subtask("c1").goal
    slow, fast = Steer(goal, (0.0, 0.0), 0.0), Steer(goal, (0.0, 0.0), 0.0)
    at_decision = estimate(warthog, "c1", slow, rollouts=5, seed=0)
    at_control = estimate(warthog, "c1", fast, rollouts=5, seed=0, eval_hz=warthog.rates.control_hz)
    assert (at_decision.eval_hz, at_control.eval_hz) == (warthog.rates.decision_hz, warthog.rates.control_hz)
    ticks = round(warthog.subtask("c1").max_duration * warthog.rates.control_hz)
    assert fast.calls == ticks
    assert slow.calls * round(warthog.rates.control_hz / warthog.rates.decision_hz) == ticks
    # Same seed: the same entry states at either rate.
    np.testing.assert_array_equal(slow.seen[0], fast.seen[0])


def test_evaluation_rates_run_from_decision_to_control_rate(warthog: MissionFile) -> None:
    assert evaluation_rates(warthog) == (10.0, 20.0, 40.0, 80.0)


def test_default_rollouts_come_from_the_mission(warthog: MissionFile) -> None:
    goal = warthog.subtask("c0").goal
    assert (
        estimate(warthog, "c0", Steer(goal, (goal.x, goal.y), 2.0)).trials
        == warthog.training.estimation_rollouts
    )


def test_saved_model_estimate_is_reproducible_through_a_job(warthog: MissionFile, tmp_path: Path) -> None:
    path = tmp_path / "c0.zip"
    train(warthog, "c0", 1024, path, seed=0, settings=PpoSettings(n_envs=4, n_steps=256))
    jobs = [
        EstimateJob(str(warthog.path), str(path), rollouts=20, seed=s, eval_hz=hz)
        for s, hz in ((1, None), (1, None), (1, 80.0))
    ]
    with SerialExecutor() as executor:
        a, b, c = run_all(executor, run_estimate_job, jobs)
    assert a == b
    assert c.eval_hz == 80.0
    assert estimate_model(path, warthog, rollouts=20, seed=1) == a
    assert math.isclose(a.p_hat, a.successes / 20)
