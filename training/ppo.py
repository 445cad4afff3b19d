"""PPO training of one subtask policy (Stable-Baselines3), saved with a model card.

The paper's setup: SB3 PPO with its default hyperparameters and an MlpPolicy of
two hidden layers of 64 tanh units for both policy and value. One deliberate
change of form, not of substance: the rollout is collected from `PpoSettings.n_envs`
robots of the native batched `SubtaskVecEnv` for `n_steps` each, with
n_envs * n_steps = 2048, SB3's default rollout size, so every update sees the
same amount of data as with the defaults, only gathered in far fewer policy calls.

A model is `<name>.zip` (SB3) plus `<name>.json` (its `ModelCard`: steps trained,
seed, the hash of the subtask's MDP, rates and action bounds). Training an
existing model resumes it (weights, optimiser state, step count), and refuses
if the mission has changed the subtask under it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from vcrl.core.jsonio import file_sha256, write_json_atomic
from vcrl.core.mission import MissionFile, load_mission
from vcrl.core.observation import OBS_VERSION
from vcrl.core.rundir import CARD_SCHEMA, ModelCard, card_path, read_card
from vcrl.training.envs import SubtaskVecEnv
from vcrl.training.errors import TrainingError


@dataclass(frozen=True)
class PpoSettings:
    """How a subtask is trained; the defaults are the project's reference setup."""

    n_envs: int = 8
    """Robots in the batched env (rollout size n_envs * n_steps)."""
    n_steps: int = 256
    """Steps per robot per rollout: 8 * 256 = 2048, SB3's default rollout size."""
    torch_threads: int = 1
    """The 64x64 MLP is too small for intra-op threads to pay off; the cores serve parallel jobs."""
    hyperparameters: dict[str, float | int] = field(default_factory=dict)
    """Overrides of SB3's PPO defaults (none in the reference setup)."""


def subtask_hash(mission: MissionFile, subtask_id: str) -> str:
    """sha256 over everything that defines the subtask's MDP.

    The entry and exit regions and max duration, the site (bounds, obstacles), the
    robot (bounds, footprint, dynamics), the rates, the reward weights and the
    observation version: a model trained under one of these does not carry over
    to another.
    """
    subtask = mission.subtask(subtask_id)
    site = mission.site
    content = {
        "entry": asdict(subtask.entry),
        "exit": asdict(subtask.exit),
        "max_duration": subtask.max_duration,
        "bounds": asdict(site.bounds),
        "obstacles": [[o.kind, [list(v) for v in o.vertices]] for o in site.obstacles],
        "robot": asdict(mission.robot),
        "rates": asdict(mission.rates),
        "reward": asdict(mission.reward),
        "obs_version": OBS_VERSION,
    }
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _check_card(card: ModelCard, mission: MissionFile, subtask_id: str, model_path: Path) -> None:
    if card.subtask != subtask_id:
        msg = f"{card_path(model_path)}: subtask: expected {subtask_id!r}, got {card.subtask!r}"
        raise TrainingError(msg)
    expected = subtask_hash(mission, subtask_id)
    if card.subtask_hash != expected:
        msg = (
            f"{card_path(model_path)}: subtask_hash: the model was trained for another definition of "
            f"{subtask_id} (geometry, robot, rates or reward changed in {mission.path}); train a new model"
        )
        raise TrainingError(msg)


def new_model(mission: MissionFile, subtask_id: str, seed: int, settings: PpoSettings | None = None) -> PPO:
    """An untrained PPO model on a fresh batched env of the subtask."""
    settings = settings or PpoSettings()
    torch.set_num_threads(settings.torch_threads)
    overrides: dict[str, Any] = dict(settings.hyperparameters)
    env = SubtaskVecEnv(mission, subtask_id, settings.n_envs, seed=seed)
    return PPO(
        "MlpPolicy",
        env,
        n_steps=settings.n_steps,
        policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
        verbose=0,
        **overrides,
    )


SAVE_EXCLUDE = ("start_time", "ep_info_buffer", "ep_success_buffer")
"""Wall-clock state SB3 would save: when learning started and its episode log (with wall times)."""
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
"""The date every member of a model file carries (the zip format's earliest)."""
ZIP_DROP = ("system_info.txt",)
"""SB3's note of the OS and versions of the saving machine: cluster nodes differ in it; the card keeps the versions."""


def save_model(model: PPO, model_path: Path) -> None:
    """Save atomically, as bytes that depend on the weights and optimiser state only.

    SB3 stamps each zip member with the time of saving, stores wall-clock state and
    notes memory addresses and the saving machine's OS; all are left out, so the same
    seed gives the same file, and sha256, in any process and on any node of one kind.
    """
    tmp = model_path.with_name(model_path.stem + ".tmp.zip")
    raw = model_path.with_name(model_path.stem + ".raw.zip")
    model.save(raw, exclude=list(SAVE_EXCLUDE))
    with zipfile.ZipFile(raw) as source, zipfile.ZipFile(tmp, "w") as target:
        for info in source.infolist():
            if info.filename in ZIP_DROP:
                continue
            member = zipfile.ZipInfo(info.filename, date_time=ZIP_EPOCH)
            member.compress_type = info.compress_type
            member.external_attr = 0o644 << 16
            content = source.read(info)
            if info.filename == "data":
                content = _without_addresses(content)
            target.writestr(member, content)
    raw.unlink()
    os.replace(tmp, model_path)


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _without_addresses(data: bytes) -> bytes:
    """SB3's `data` member without the readable notes that print memory addresses.

    Beside each pickled value (":serialized:", what loading uses) SB3 writes readable
    notes; those of classes list their methods as `<function ... at 0x7f...>`, which
    differ from process to process.
    """
    tree = json.loads(data)
    for value in tree.values():
        if isinstance(value, dict) and ":serialized:" in value:
            for key in [k for k, v in value.items() if not k.startswith(":") and _ADDRESS.search(str(v))]:
                del value[key]
    return json.dumps(tree, indent=4).encode()


def load_model(model_path: str | Path, mission: MissionFile | None = None) -> tuple[PPO, ModelCard]:
    """A saved model and its card; with `mission`, refuses a model of another subtask definition.

    The model comes back without an env (enough to predict); `train` attaches one.
    """
    model_path = Path(model_path)
    card = read_card(model_path)
    if mission is not None:
        _check_card(card, mission, card.subtask, model_path)
    if not model_path.is_file():
        msg = f"{model_path}: no such model file"
        raise TrainingError(msg)
    return PPO.load(model_path, device="cpu"), card


def train(
    mission: MissionFile,
    subtask_id: str,
    steps: int,
    model_path: str | Path,
    seed: int = 0,
    settings: PpoSettings | None = None,
    callback: BaseCallback | None = None,
) -> ModelCard:
    """Train the subtask's model at `model_path` (`.zip`) for `steps` more env steps.

    `callback` (an SB3 callback) sees the learning as it goes, e.g. for a progress bar.

    Starts a new model when none is there, otherwise resumes the saved one (same
    subtask definition required). PPO trains in whole rollouts, so the step count
    reached is rounded up to a multiple of n_envs * n_steps. `settings` apply to a
    new model; a resumed one keeps those it was created with. Returns the new card.
    """
    settings = settings or PpoSettings()
    model_path = Path(model_path)
    if model_path.suffix != ".zip":
        msg = f"{model_path}: a model path must end in .zip"
        raise TrainingError(msg)
    if steps < 0:
        msg = f"steps: must be >= 0, got {steps}"
        raise TrainingError(msg)
    torch.set_num_threads(settings.torch_threads)
    if model_path.exists():
        previous = read_card(model_path)
        _check_card(previous, mission, subtask_id, model_path)
        env = SubtaskVecEnv(mission, subtask_id, previous.n_envs)
        model = PPO.load(model_path, env=env, device="cpu")
        # A distinct, reproducible seed per session: the same (seed, steps so far) gives the same run
        # (loading with an env drops the saved last observation, so learning starts with a seeded reset).
        model.set_random_seed(previous.seed + previous.steps)
        seed = previous.seed
        spent = previous.train_seconds
        hyperparameters = previous.hyperparameters
    else:
        model = new_model(mission, subtask_id, seed, settings)
        spent = 0.0
        hyperparameters = dict(settings.hyperparameters)
    started = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False, callback=callback)
    spent += time.perf_counter() - started
    model_path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, model_path)
    card = _card(mission, subtask_id, model, seed, spent, hyperparameters, file_sha256(model_path))
    write_json_atomic(card_path(model_path), asdict(card))
    return card


def _card(
    mission: MissionFile,
    subtask_id: str,
    model: PPO,
    seed: int,
    spent: float,
    hyperparameters: dict[str, float | int],
    model_sha256: str,
) -> ModelCard:
    robot = mission.robot
    env = model.get_env()
    assert isinstance(env, SubtaskVecEnv)
    return ModelCard(
        schema=CARD_SCHEMA,
        mission=mission.name,
        mission_path=str(mission.path),
        subtask=subtask_id,
        subtask_hash=subtask_hash(mission, subtask_id),
        seed=seed,
        steps=int(model.num_timesteps),
        train_seconds=round(spent, 3),
        decision_hz=mission.rates.decision_hz,
        control_hz=mission.rates.control_hz,
        obs_version=OBS_VERSION,
        action_low=(robot.v_min, robot.omega_min),
        action_high=(robot.v_max, robot.omega_max),
        n_envs=env.num_envs,
        n_steps=int(model.n_steps),
        hyperparameters=hyperparameters,
        versions={
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
        model_sha256=model_sha256,
    )


@dataclass(frozen=True)
class TrainJob:
    """A picklable training job for `vcrl.core.executor`: `train(...)` on the mission file at `mission_path`."""

    mission_path: str
    subtask: str
    steps: int
    model_path: str
    seed: int = 0
    settings: PpoSettings = field(default_factory=PpoSettings)


def run_train_job(job: TrainJob) -> ModelCard:
    return train(
        load_mission(job.mission_path), job.subtask, job.steps, job.model_path, job.seed, job.settings
    )
