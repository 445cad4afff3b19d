"""Rollout estimates of a subtask policy's success probability (phat) in the low-fidelity simulator.

N rollouts (default: the mission's `training.estimation_rollouts`) start from entry
states drawn uniformly with a seeded generator and run as one batch; the policy is
deterministic. The evaluation rate says how often the policy is asked: at the
training decision rate (the command is held in between) or at the control rate
the robot runs (re-decided every tick). The same seed gives the same entry states
at every rate, so success against evaluation rate compares like with like.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt
from stable_baselines3.common.base_class import BaseAlgorithm

from vcrl.core.mission import MissionFile, Robot, load_mission
from vcrl.training.envs import TIMEOUT, SubtaskBatch, action_to_command
from vcrl.training.lowfi import COLLISION, RUNNING, SUCCESS, FloatArray


class CommandPolicy(Protocol):
    """A batch of observations (N, 8) float32 to physical commands (N, 2): [v (m/s), omega (rad/s)].

    Physical, so that an SB3 model (through `sb3_policy`) and an exported ONNX
    graph (which outputs commands already mapped and clipped) plug in alike.
    """

    def __call__(self, observations: npt.NDArray[np.float32]) -> FloatArray: ...


class _Sb3Policy:
    def __init__(self, model: BaseAlgorithm, robot: Robot) -> None:
        self._model = model
        self._robot = robot

    def __call__(self, observations: npt.NDArray[np.float32]) -> FloatArray:
        actions, _ = self._model.predict(observations, deterministic=True)
        return action_to_command(actions, self._robot)


def sb3_policy(model: BaseAlgorithm, robot: Robot) -> CommandPolicy:
    """The deterministic command policy of an SB3 model (actions mapped by `action_to_command`)."""
    return _Sb3Policy(model, robot)


@dataclass(frozen=True)
class Estimate:
    """Outcome counts of N rollouts of one subtask policy."""

    subtask: str
    successes: int
    trials: int
    collisions: int
    timeouts: int
    eval_hz: float
    """How often the policy was asked (Hz)."""
    seed: int
    mean_success_seconds: float | None
    """Mean time to reach the exit region over the successful rollouts (decision resolution)."""
    collided_with: dict[str, int] = field(default_factory=dict)
    """Collisions by what was hit (obstacle name or 'site bounds')."""
    env_steps: int = 0
    """Policy decisions taken over all rollouts (each robot until its outcome)."""

    @property
    def p_hat(self) -> float:
        return self.successes / self.trials

    @property
    def failures(self) -> dict[str, int]:
        """Failure causes: {'collision': n, 'timeout': m}."""
        return {"collision": self.collisions, "timeout": self.timeouts}


def estimate(
    mission: MissionFile,
    subtask_id: str,
    policy: CommandPolicy,
    rollouts: int | None = None,
    seed: int = 0,
    eval_hz: float | None = None,
) -> Estimate:
    """Roll `policy` out `rollouts` times from uniform entry states of the subtask.

    `eval_hz` (default: the mission's decision rate) must divide the control rate;
    `mission.rates.control_hz` re-queries the policy every control tick, as on the robot.
    """
    n = rollouts if rollouts is not None else mission.training.estimation_rollouts
    batch = SubtaskBatch(mission, subtask_id, n, decision_hz=eval_hz)
    batch.reset(slice(None), np.random.default_rng(seed))
    outcome = np.full(n, RUNNING, dtype=np.int64)
    seconds = np.zeros(n)
    collided: Counter[str] = Counter()
    env_steps = 0
    while (outcome == RUNNING).any():
        env_steps += int((outcome == RUNNING).sum())
        # Finished robots are stepped along (their outcome is kept) so the batch keeps its shape.
        step = batch.step(policy(batch.observe()))
        new = (step.outcome != RUNNING) & (outcome == RUNNING)
        outcome[new] = step.outcome[new]
        seconds[new] = batch.elapsed[new] / mission.rates.control_hz
        for i in np.flatnonzero(new & (step.outcome == COLLISION)):
            collided[batch.collided_with(int(i))] += 1
    success = outcome == SUCCESS
    return Estimate(
        subtask=subtask_id,
        successes=int(success.sum()),
        trials=n,
        collisions=int((outcome == COLLISION).sum()),
        timeouts=int((outcome == TIMEOUT).sum()),
        eval_hz=batch.decision_hz,
        seed=seed,
        mean_success_seconds=float(seconds[success].mean()) if success.any() else None,
        collided_with=dict(sorted(collided.items())),
        env_steps=env_steps,
    )


def estimate_model(
    model_path: str | Path,
    mission: MissionFile,
    rollouts: int | None = None,
    seed: int = 0,
    eval_hz: float | None = None,
) -> Estimate:
    """`estimate` for a saved SB3 model (its card names the subtask; a stale model is refused)."""
    from vcrl.training.ppo import load_model

    model, card = load_model(model_path, mission)
    return estimate(mission, card.subtask, sb3_policy(model, mission.robot), rollouts, seed, eval_hz)


@dataclass(frozen=True)
class EstimateJob:
    """A picklable estimation job for `vcrl.core.executor`."""

    mission_path: str
    model_path: str
    rollouts: int | None = None
    seed: int = 0
    eval_hz: float | None = None


def run_estimate_job(job: EstimateJob) -> Estimate:
    return estimate_model(job.model_path, load_mission(job.mission_path), job.rollouts, job.seed, job.eval_hz)


def evaluation_rates(mission: MissionFile) -> tuple[float, ...]:
    """The decision rate, the control rate and the whole-tick rates in between (e.g. 10, 20, 40, 80 Hz)."""
    control = mission.rates.control_hz
    rates = [mission.rates.decision_hz]
    while rates[-1] * 2 < control and math.isclose(
        control / (rates[-1] * 2), round(control / (rates[-1] * 2))
    ):
        rates.append(rates[-1] * 2)
    if rates[-1] != control:
        rates.append(control)
    return tuple(rates)
