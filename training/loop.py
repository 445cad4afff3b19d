"""The iterative compositional RL loop, driven by the HLM (paper, Sec. III-V).

    estimate every subtask that has a policy (none yet: p_hat 0 with 0 trials)
    repeat:
        solve the HLM requirement decomposition -> meta-policy, specifications p_c
        the estimates meet every specification on its path -> done
        no meta-policy can reach 1 - delta (exhausted subtasks pinned to p_hat) -> failed
        train: every untrained subtask on the path (initial_steps each, in parallel), else
               the one with the largest gap p_c - p_hat_c (steps_per_round), the paper's rule
        a subtask whose steps reach max_steps is exhausted: p_c <= p_hat_c from then on, so
               the next solve routes around it
        re-estimate what was trained
    certify (docs/certification.md): attempt j spends (1 - confidence) / 2^j; it draws fresh
        whole-mission and per-subtask rollouts, sized from the requirement before drawing, and
        the run is done when the whole-mission Clopper-Pearson bound meets 1 - delta; a failed
        attempt trains the subtask furthest short and the loop goes round again
    then: whole-mission rollouts of the composition, and the report.

Only subtasks the plan asks for are trained (the paper trains all ten first; training the
path's subtasks gives the same answer at a fraction of the steps). The schedule depends on
the estimates only, never on --jobs or timing: parallel jobs are independent subtasks.

Resumable: every completed unit of work (an estimate, a training job, a solve) is
committed to RUNDIR/state.json atomically before anything depends on it, and the loop is
a function of that state. A job killed half-way is redone from the subtask's installed
model, which only a committed job replaces; a new model's seed is derived from (seed,
subtask), and a continued one reseeds itself from its own seed and step count, so a
resumed run trains exactly what an uninterrupted one would and ends with the same plan.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import queue
import shutil
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from vcrl.core.errors import OptionError
from vcrl.core.executor import WorkerFailure, worker_failures
from vcrl.core.jsonio import file_sha256, write_json_atomic
from vcrl.core.mission import MissionFile
from vcrl.core.rundir import EstimateRecord, Job, LoopState, ReuseRecord, RunDir, ScheduleEntry, SubtaskState
from vcrl.training.errors import NoReliablePlan, TrainingError

if TYPE_CHECKING:  # the planner (and its solver stack) loads only when the loop plans
    from vcrl.hlm.model import Hlm
    from vcrl.hlm.outcomes import OutcomeData
    from vcrl.hlm.synthesis import Decomposition

OUTCOME_MODES = ("combine", "override")


def derive_seed(seed: int, *parts: object) -> int:
    """A 31-bit seed from the run's seed and a purpose, stable across processes and versions."""
    digest = hashlib.sha256(json.dumps([seed, *parts]).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class Budgets:
    """The mission's training budgets after --budget-scale."""

    initial_steps: int
    steps_per_round: int
    max_steps: int
    rollouts: int
    """Rollouts per success estimate."""

    @staticmethod
    def of(mission: MissionFile, scale: float, rollouts: int | None = None) -> Budgets:
        if not scale > 0.0:
            raise OptionError("budget_scale", "a number > 0", scale)
        t = mission.training

        def scaled(steps: int) -> int:
            return max(1, round(steps * scale))

        initial = scaled(t.initial_steps)
        return Budgets(
            initial_steps=initial,
            steps_per_round=scaled(t.steps_per_round),
            max_steps=max(initial, scaled(t.max_steps)),
            rollouts=rollouts if rollouts is not None else t.estimation_rollouts,
        )


@dataclass(frozen=True)
class TrainConfig:
    mission: Path
    out: Path
    seed: int = 0
    budget_scale: float = 1.0
    workers: int | None = None
    """Parallel jobs (default: the available cores)."""
    executor: str = "local"
    ray_address: str | None = None
    """For --executor ray: `auto`, `HOST:PORT`, or None for a new Ray on this machine."""
    rollouts: int | None = None
    """Rollouts per estimate (default: the mission's estimation_rollouts)."""
    composition_rollouts: int = 100
    reuse: Path | None = None
    outcomes: tuple[Path, ...] = ()
    outcomes_mode: str = "combine"
    confidence: float | None = None
    """Confidence of the guarantee and the certificate (default: the mission's task.confidence)."""
    certify: bool = True
    """Done only when certified (False: when the estimates meet the specifications, as the paper)."""


@dataclass(frozen=True)
class TableRow:
    """One line of the live table."""

    subtask: str
    p_hat: float
    trials: int
    lower_bound: float
    """One-sided Clopper-Pearson lower bound on p at the run's confidence."""
    required: float | None
    """Specification p_c (subtasks on the plan's path only)."""
    steps: int
    budget: int
    exhausted: bool
    reused: bool

    @property
    def gap(self) -> float | None:
        return None if self.required is None else self.required - self.p_hat


@dataclass(frozen=True)
class RoundSummary:
    """What a solve decided, for the live table."""

    solve: int
    round: int
    path: tuple[str, ...]
    feasible: bool
    predicted_reach: float
    """HLM reach with p = the specifications."""
    reach_with_estimates: float
    """HLM reach of the path with p = p_hat."""
    threshold: float
    rows: tuple[TableRow, ...]
    jobs: tuple[Job, ...]
    verdict: str


class Progress(Protocol):
    """Where the loop reports what it does (the terminal, a log, nothing)."""

    wants_job_progress: bool

    def note(self, text: str) -> None: ...

    def round(self, summary: RoundSummary) -> None: ...

    def job_started(self, job: Job, start_step: int) -> None: ...

    def job_progress(self, job: Job, done: int, total: int) -> None: ...

    def job_finished(self, job: Job, entry: ScheduleEntry) -> None: ...

    def estimated(self, subtask: str, record: EstimateRecord) -> None: ...


class Silent:
    """A `Progress` that reports nothing (--quiet, tests)."""

    wants_job_progress = False

    def note(self, text: str) -> None:
        pass

    def round(self, summary: RoundSummary) -> None:
        pass

    def job_started(self, job: Job, start_step: int) -> None:
        pass

    def job_progress(self, job: Job, done: int, total: int) -> None:
        pass

    def job_finished(self, job: Job, entry: ScheduleEntry) -> None:
        pass

    def estimated(self, subtask: str, record: EstimateRecord) -> None:
        pass


@dataclass(frozen=True)
class LoopResult:
    status: str
    """'done' or 'failed'."""
    message: str
    final: dict[str, Any] | None
    """final.json (None when the loop failed)."""
    rundir: Path


# --- work that runs in the executor's workers (top-level, picklable) ---------------------------


class QueueSink:
    """Progress of a training job in a worker, sent to the loop as (key, done, total)."""

    def __init__(self, channel: Any, key: str) -> None:
        self.channel = channel
        self.key = key

    def __call__(self, done: int, total: int) -> None:
        self.channel.put((self.key, done, total))


@dataclass(frozen=True)
class TrainTask:
    mission_path: str
    subtask: str
    steps: int
    model_path: str
    seed: int
    progress: QueueSink | None = None
    start_path: str | None = None
    """The model the job starts from (None: a new one); read, never written, so a retried attempt
    (a worker that died) starts from the same model and ends with the same one."""


@dataclass(frozen=True)
class TrainOutcome:
    steps: int
    """Steps of the model after the job."""
    wall_s: float


def run_train_task(task: TrainTask) -> TrainOutcome:
    from vcrl.hlm.mission import load_checked_mission
    from vcrl.training.ppo import train

    mission = load_checked_mission(task.mission_path)
    callback = _progress_callback(task) if task.progress is not None else None
    started = time.perf_counter()
    # Each attempt trains its own copy and only a finished one lands on model_path (atomically).
    target = Path(task.model_path)
    attempt = target.with_name(f"attempt-{os.getpid()}-{time.monotonic_ns()}.zip")
    if task.start_path is not None:
        start = Path(task.start_path)
        shutil.copyfile(start.with_suffix(".json"), attempt.with_suffix(".json"))
        shutil.copyfile(start, attempt)
    card = train(mission, task.subtask, task.steps, attempt, task.seed, callback=callback)
    os.replace(attempt.with_suffix(".json"), target.with_suffix(".json"))
    os.replace(attempt, target)
    return TrainOutcome(card.steps, round(time.perf_counter() - started, 3))


def _set_aside_start(model_path: Path) -> Path | None:
    """Move a job's starting model (and card) to start.zip beside it, where no attempt writes."""
    if not model_path.is_file():
        return None
    start = model_path.with_name("start.zip")
    os.replace(model_path.with_suffix(".json"), start.with_suffix(".json"))
    os.replace(model_path, start)
    return start


def _progress_callback(task: TrainTask) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    if task.progress is None:
        msg = "a progress callback needs a progress sink"
        raise TrainingError(msg)
    sink: QueueSink = task.progress

    class ProgressCallback(BaseCallback):
        """Reports the job's steps about a hundred times (at rollout ends, where SB3 is between updates)."""

        def _on_training_start(self) -> None:
            self._start = self.model.num_timesteps
            self._every = max(1, task.steps // 100)
            self._last = 0
            sink(0, task.steps)

        def _on_step(self) -> bool:
            done = self.model.num_timesteps - self._start
            if done - self._last >= self._every:
                self._last = done
                sink(min(done, task.steps), task.steps)
            return True

        def _on_training_end(self) -> None:
            sink(self.model.num_timesteps - self._start, task.steps)

    return ProgressCallback()


# --- the loop ---------------------------------------------------------------------------------


class TrainingLoop:
    """One run of `vcrl train`: `execute()` runs (or resumes) it to the end."""

    def __init__(self, config: TrainConfig, progress: Progress | None = None) -> None:
        from vcrl.hlm.mission import load_checked_mission

        if config.outcomes_mode not in OUTCOME_MODES:
            raise OptionError("outcomes_mode", f"one of {', '.join(OUTCOME_MODES)}", config.outcomes_mode)
        if config.composition_rollouts < 1:
            raise OptionError("composition_rollouts", "an integer >= 1", config.composition_rollouts)
        if config.rollouts is not None and config.rollouts < 1:
            raise OptionError("rollouts", "an integer >= 1", config.rollouts)
        self.config = config
        self.progress: Progress = progress or Silent()
        self.run = RunDir(config.out)
        self.mission = load_checked_mission(config.mission)
        self.budgets = Budgets.of(self.mission, config.budget_scale, config.rollouts)
        self.confidence = config.confidence if config.confidence is not None else self.mission.task.confidence
        if not 0.0 < self.confidence < 1.0:
            msg = f"--confidence: expected a number in (0, 1), got {self.confidence!r}"
            raise TrainingError(msg)
        self.outcomes = self._load_outcomes(config.outcomes)
        self._executor: Executor | None = None
        self._channel: Any = None
        self._close_channel: Callable[[], None] | None = None
        self._session_started = time.monotonic()
        self._wall_before = 0.0

    # lifecycle ---------------------------------------------------------------------------

    def execute(self) -> LoopResult:
        with self.run.lock():
            return self._execute()

    def _settings(self) -> dict[str, Any]:
        """The options besides run.json's that change what the run computes (not --jobs: it never does)."""
        from vcrl.hlm.outcomes import outcomes_to_dict

        outcomes = None
        if self.outcomes is not None:
            outcomes = hashlib.sha256(json.dumps(outcomes_to_dict(self.outcomes), sort_keys=True).encode()).hexdigest()
        return {
            "rollouts": self.budgets.rollouts,
            "composition_rollouts": self.config.composition_rollouts,
            "confidence": self.confidence,
            "certify": self.config.certify,
            "outcomes_sha256": outcomes,
            "outcomes_mode": self.config.outcomes_mode if outcomes else None,
        }

    def _execute(self) -> LoopResult:
        reused_from = str(self.config.reuse.resolve()) if self.config.reuse is not None else None
        resumed = self.run.start(
            Path(self.config.mission), self.mission.name, self.config.seed, self.config.budget_scale, reused_from
        )
        # Jobs read the run's own copy of the mission (same content, checked by sha256).
        from vcrl.hlm.mission import load_checked_mission

        self.mission = load_checked_mission(self.run.mission_yaml)
        settings = self._settings()
        state = self.run.load_state()
        if state is None:
            state = LoopState(subtasks={s.id: SubtaskState(s.id) for s in self.mission.subtasks}, extra={"settings": settings})
            self.run.save_state(state)
        else:
            for key, value in settings.items():
                used = state.extra["settings"][key]
                if used != value:
                    msg = (
                        f"{self.run.state_json}: settings.{key}: this run used {used!r}, the command asks for "
                        f"{value!r}; resume with the same options or use a new --out"
                    )
                    raise TrainingError(msg)
            if resumed:
                self.progress.note(f"resuming {self.run.root} (status {state.status}, {state.solves} solves done)")
        self._wall_before = state.wall_s
        self._session_started = time.monotonic()
        try:
            state = self._repair_installs(state)
            if not state.reuse_done:
                state = self._reuse(state)
            while state.status in ("running", "certifying"):
                state = self._step(state)
            if state.status in ("trained", "done"):
                # A finished run only gets its final.json and report rewritten (from the state).
                state = self._finish(state)
        finally:
            self._shutdown()
        if state.status == "failed":
            self._report_failure(state)
            raise NoReliablePlan(state.message)
        final = json.loads(self.run.final_json.read_text(encoding="utf-8"))
        return LoopResult(state.status, state.message, final, self.run.root)

    def _save(self, state: LoopState) -> LoopState:
        state = replace(state, wall_s=round(self._wall_before + time.monotonic() - self._session_started, 3))
        self.run.save_state(state)
        return state

    def _executor_ready(self) -> Executor:
        if self._executor is None:
            from vcrl.core.executor import make_executor, open_channel
            from vcrl.training.workers import torch_worker

            self._executor = make_executor(self.config.executor, self.config.workers, self.config.ray_address,
                                           torch_worker())
            if self.progress.wants_job_progress:
                self._channel, self._close_channel = open_channel(self._executor)
        return self._executor

    def _shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self._close_channel is not None:
            self._close_channel()
            self._close_channel = None

    # one iteration -----------------------------------------------------------------------

    def _step(self, state: LoopState) -> LoopState:
        stale = [s.id for s in state.subtasks.values() if s.needs_estimate]
        if stale:
            return self._estimate(state, stale)
        if state.pending:
            return self._train(state)
        if state.status == "certifying":
            return self._certify(state)
        return self._solve(state)

    def _estimate(self, state: LoopState, subtask_ids: Sequence[str]) -> LoopState:
        from vcrl.training.estimate import EstimateJob, run_estimate_job

        tasks = {}
        for subtask_id in subtask_ids:
            record = state.subtask(subtask_id)
            tasks[subtask_id] = EstimateJob(
                mission_path=str(self.run.mission_yaml),
                model_path=str(self.run.model_zip(subtask_id)),
                rollouts=self.budgets.rollouts,
                seed=derive_seed(self.config.seed, "estimate", subtask_id, record.steps),
            )

        def commit(state: LoopState, subtask_id: str, result: Any) -> LoopState:
            record = state.subtask(subtask_id)
            estimate = EstimateRecord(
                steps=record.steps,
                successes=result.successes,
                trials=result.trials,
                p_hat=result.p_hat,
                failures=result.failures,
                eval_hz=result.eval_hz,
                seed=result.seed,
            )
            state = self._save(state.with_subtask(replace(record, estimates=(*record.estimates, estimate))))
            self.progress.estimated(subtask_id, estimate)
            return state

        return self._run_parallel(state, run_estimate_job, tasks, commit)

    def _train(self, state: LoopState) -> LoopState:
        tasks = {}
        for job in state.pending:
            model_path = self.run.prepare_job(job)
            start = _set_aside_start(model_path)
            key = f"{job.subtask}#{job.index}"
            sink = QueueSink(self._channel_ready(), key) if self.progress.wants_job_progress else None
            tasks[key] = TrainTask(
                str(self.run.mission_yaml), job.subtask, job.steps, str(model_path), job.seed, sink,
                None if start is None else str(start),
            )
            self.progress.job_started(job, state.subtask(job.subtask).steps)
        jobs = {f"{j.subtask}#{j.index}": j for j in state.pending}

        def commit(state: LoopState, key: str, result: TrainOutcome) -> LoopState:
            job = jobs[key]
            record = state.subtask(job.subtask)
            model = self.run.job_dir(job.subtask, job.index) / "model.zip"
            entry = ScheduleEntry(
                subtask=job.subtask,
                start_step=record.steps,
                steps=result.steps - record.steps,
                wall_s=result.wall_s,
                round=job.round,
                reason=job.reason,
            )
            record = replace(
                record,
                steps=result.steps,
                jobs=record.jobs + 1,
                model_sha256=file_sha256(model),
                exhausted=result.steps >= self.budgets.max_steps,
            )
            # Jobs of a round finish in any order; the schedule lists them in mission order.
            order = [s.id for s in self.mission.subtasks]
            schedule = sorted((*state.schedule, entry), key=lambda e: (e.round, order.index(e.subtask)))
            state = replace(
                state.with_subtask(record),
                pending=tuple(j for j in state.pending if j != job),
                schedule=tuple(schedule),
            )
            state = self._save(state)
            self.run.install_model(job.subtask, model)
            for stray in model.parent.glob("attempt-*"):  # what attempts whose workers died left behind
                stray.unlink()
            self.progress.job_finished(job, entry)
            return state

        return self._run_parallel(state, run_train_task, tasks, commit, progress_jobs=jobs)

    def _channel_ready(self) -> Any:
        self._executor_ready()
        return self._channel

    def _run_parallel(
        self,
        state: LoopState,
        fn: Callable[[Any], Any],
        tasks: Mapping[str, Any],
        commit: Callable[[LoopState, str, Any], LoopState],
        progress_jobs: Mapping[str, Job] | None = None,
    ) -> LoopState:
        """Run the tasks on the executor and commit each result as soon as it is in."""
        executor = self._executor_ready()
        futures: dict[Future[Any], str] = {executor.submit(fn, task): key for key, task in tasks.items()}
        waiting = set(futures)
        while waiting:
            done, waiting = wait(waiting, timeout=0.25, return_when=FIRST_COMPLETED)
            self._drain_progress(progress_jobs or {})
            for failure in worker_failures(executor):
                state = self._record_failure(state, failure)
            # Commit in a fixed order within a batch: the state file's history then does not depend on timing.
            for future in sorted(done, key=lambda f: futures[f]):
                state = commit(state, futures[future], future.result())
        self._drain_progress(progress_jobs or {})
        for failure in worker_failures(executor):
            state = self._record_failure(state, failure)
        return state

    def _record_failure(self, state: LoopState, failure: WorkerFailure) -> LoopState:
        """A worker that died under a job: kept in the state (extra.worker_failures) and noted."""
        failures = [*state.extra.get("worker_failures", []), asdict(failure)]
        state = self._save(replace(state, extra={**state.extra, "worker_failures": failures}))
        then = "retrying" if failure.retried else "giving up"
        self.progress.note(f"worker lost under {failure.task} (attempt {failure.attempt}): {failure.error}; {then}")
        return state

    def _drain_progress(self, jobs: Mapping[str, Job]) -> None:
        if self._channel is None:
            return
        while True:
            try:
                key, done, total = self._channel.get_nowait()
            except queue.Empty:
                return
            if key in jobs:
                self.progress.job_progress(jobs[key], done, total)

    # planning ----------------------------------------------------------------------------

    def hlm(self, state: LoopState) -> Hlm:
        """The HLM with the current estimates, outcome data and exhausted budgets."""
        from vcrl.hlm.mission import mission_hlm, state_estimates
        from vcrl.hlm.outcomes import OutcomeData, apply_outcomes

        hlm = mission_hlm(self.mission, state_estimates(state))
        if self.outcomes is not None:
            # Outcome data describe the policies the run started from: once the loop retrains
            # a subtask they no longer describe its policy (and it needs testing again).
            applicable = {
                c: o
                for c, o in self.outcomes.subtasks.items()
                if c in state.subtasks and state.subtask(c).jobs == 0 and state.subtask(c).steps > 0
            }
            hlm = apply_outcomes(
                hlm,
                OutcomeData(self.outcomes.source, applicable),
                replace_counts=self.config.outcomes_mode == "override",
            )
        return hlm

    def _solve(self, state: LoopState) -> LoopState:
        from vcrl.core.stats import clopper_pearson_lower
        from vcrl.hlm.model import hlm_to_dict
        from vcrl.hlm.planner import make_plan, plan_to_json

        hlm = self.hlm(state)
        plan = make_plan(hlm, confidence=self.confidence)
        d = plan.decomposition
        index = state.solves
        self.run.write_solve(index, hlm_to_dict(hlm), plan_to_json(plan))
        reach_hat = math.prod(hlm.subtask(c).p_hat for c in d.path)
        jobs: tuple[Job, ...] = ()
        if not d.feasible:
            status = "failed"
            exhausted = [c.id for c in hlm.subtasks if c.exhausted]
            message = (
                f"no meta-policy can reach {d.threshold:g}: the best any can get, with every trainable subtask "
                f"perfect and the exhausted ones ({', '.join(exhausted) or 'none'}) at their estimates, is "
                f"{d.best.reach:.4g} (via {' '.join(d.best.path)}); see {self.run.solve_json(index)}"
            )
            verdict = "infeasible: " + message
        elif d.next_to_train is None:
            status = "certifying" if self.config.certify else "trained"
            message = (
                f"the estimates meet every specification: predicted success {reach_hat:.4f} >= {d.threshold:g} "
                f"along {' '.join(d.path)}"
            )
            verdict = message + ("; certify" if self.config.certify else "")
        else:
            status = "running"
            jobs = self._choose_jobs(state, hlm, d, d.next_to_train, state.round + 1)
            message = ""
            verdict = "train " + ", ".join(f"{j.subtask} ({j.reason})" for j in jobs)
        rows = []
        for c in hlm.subtasks:
            record = state.subtask(c.id)
            rows.append(
                TableRow(
                    subtask=c.id,
                    p_hat=c.p_hat,
                    trials=c.trials,
                    lower_bound=clopper_pearson_lower(c.successes, c.trials, self.confidence),
                    required=d.required.get(c.id),
                    steps=record.steps,
                    budget=self.budgets.max_steps,
                    exhausted=c.exhausted,
                    reused=record.reused is not None,
                )
            )
        state = replace(
            state,
            solves=index + 1,
            round=state.round + (1 if jobs else 0),
            pending=jobs,
            status=status,
            message=message,
        )
        state = self._save(state)
        self.progress.round(
            RoundSummary(
                solve=index,
                round=state.round,
                path=d.path,
                feasible=d.feasible,
                predicted_reach=d.predicted_reach,
                reach_with_estimates=reach_hat,
                threshold=d.threshold,
                rows=tuple(rows),
                jobs=jobs,
                verdict=verdict,
            )
        )
        return state

    def _choose_jobs(
        self, state: LoopState, hlm: Hlm, d: Decomposition, largest_gap: str, round_no: int
    ) -> tuple[Job, ...]:
        """Every untrained subtask on the path (one initial job each), else the one with the largest gap."""
        untrained = [c for c in d.path if state.subtask(c).steps == 0 and not hlm.subtask(c).exhausted]
        if untrained:
            return tuple(
                Job(
                    subtask=c,
                    index=state.subtask(c).jobs,
                    steps=self.budgets.initial_steps,
                    round=round_no,
                    reason=f"untrained, on the path (required {d.required[c]:.3f})",
                    seed=derive_seed(self.config.seed, "train", c),
                )
                for c in untrained
            )
        c = largest_gap
        record = state.subtask(c)
        gap = d.required[c] - hlm.subtask(c).p_hat
        steps = min(self.budgets.steps_per_round, self.budgets.max_steps - record.steps)
        return (
            Job(
                subtask=c,
                index=record.jobs,
                steps=steps,
                round=round_no,
                reason=f"largest gap {gap:.3f} (p_hat {hlm.subtask(c).p_hat:.3f}, required {d.required[c]:.3f})",
                seed=derive_seed(self.config.seed, "train", c),
            ),
        )

    # certification -----------------------------------------------------------------------

    def _certify(self, state: LoopState) -> LoopState:
        """One certification attempt (docs/certification.md), or the training it needs first."""
        from vcrl.training.certify import furthest_short, plan_attempt, run_attempt
        from vcrl.training.estimate import sb3_policy
        from vcrl.training.ppo import load_model

        solve = self.run.read_solve(state.solves - 1)
        path = tuple(solve["outputs"]["path"])
        record = dict(state.extra.get("certification", {"attempts": [], "skipped": 0}))
        attempt = len(record["attempts"]) + 1
        counts = {}
        for c in path:
            latest = state.subtask(c).latest
            counts[c] = (latest.successes, latest.trials) if latest is not None else (0, 0)
        plan = plan_attempt(attempt, self.confidence, self.mission.task.threshold, path, counts)
        trainable = [c for c in path if not state.subtask(c).exhausted]
        if not plan.worth_trying and trainable:
            # Decided from the training estimates alone: no certifying rollout is drawn, no confidence spent.
            c = min(trainable, key=lambda c: plan.p_plan[c])
            reason = (
                f"certification would pass with probability {plan.power:.2f} only (planned p {plan.p_plan[c]:.4f})"
            )
            self.progress.note(f"certification: not attempted ({reason}); training {c}")
            record["skipped"] += 1
            return self._train_for_certificate(state, c, reason, record)
        self.progress.note(
            f"certification attempt {attempt} (alpha {plan.alpha:.4g}): {plan.missions} missions, "
            + ", ".join(f"{c} {n}" for c, n in plan.rollouts.items())
            + " rollouts, fresh seeds"
        )
        policies = {c: sb3_policy(load_model(self.run.model_zip(c), self.mission)[0], self.mission.robot) for c in path}
        seeds = {c: derive_seed(self.config.seed, "certify", attempt, c) for c in path}
        seeds["missions"] = derive_seed(self.config.seed, "certify", attempt, "missions")
        result = run_attempt(
            self.mission, plan, policies, confidence=self.confidence,
            mission_sha256=file_sha256(self.run.mission_yaml), seeds=seeds,
        )
        record["attempts"] = [*record["attempts"], result.to_json()]
        cert = result.certificate
        self.progress.note(f"certification attempt {attempt}: {cert.describe()}")
        if cert.certified:
            message = (
                f"certified: P(reach goal) >= {cert.lower_bound:.4f} >= {cert.required:g} at "
                f"{cert.confidence:.0%} confidence ({cert.method.value}, attempt {attempt}) along {' '.join(path)}"
            )
            extra = {**state.extra, "certification": record}
            return self._save(replace(state, status="trained", message=message, extra=extra))
        target = furthest_short(result, trainable)
        if target is None:
            message = (
                f"not certified: the bound {cert.lower_bound:.4f} < {cert.required:g} after {attempt} attempt(s), "
                f"and every subtask on the route ({' '.join(path)}) has spent its training budget"
            )
            extra = {**state.extra, "certification": record}
            return self._save(replace(state, status="failed", message=message, extra=extra))
        reason = f"certification attempt {attempt} failed ({cert.lower_bound:.4f} < {cert.required:g}): furthest short"
        return self._train_for_certificate(state, target, reason, record)

    def _train_for_certificate(
        self, state: LoopState, subtask_id: str, reason: str, record: dict[str, Any]
    ) -> LoopState:
        sub = state.subtask(subtask_id)
        job = Job(
            subtask=subtask_id,
            index=sub.jobs,
            steps=min(self.budgets.steps_per_round, self.budgets.max_steps - sub.steps),
            round=state.round + 1,
            reason=reason,
            seed=derive_seed(self.config.seed, "train", subtask_id),
        )
        extra = {**state.extra, "certification": record}
        return self._save(replace(state, status="running", pending=(job,), round=state.round + 1, extra=extra))

    # reuse and repair --------------------------------------------------------------------

    def _reused_zip(self, subtask_id: str) -> Path:
        return self.run.subtask_dir(subtask_id) / "reused" / "model.zip"

    def _reuse(self, state: LoopState) -> LoopState:
        notes: list[str] = []
        if self.config.reuse is not None:
            from vcrl.training.reuse import adopt, find_reusable

            found, notes = find_reusable(self.config.reuse, self.mission)
            for item in found:
                zip_path = adopt(item, self.mission, self._reused_zip(item.subtask))
                record = SubtaskState(
                    id=item.subtask,
                    steps=item.steps,
                    model_sha256=file_sha256(zip_path),
                    exhausted=item.steps >= self.budgets.max_steps,
                    reused=ReuseRecord(str(self.config.reuse), item.source_subtask, item.steps),
                )
                state = state.with_subtask(record)
                notes.append(f"reused {item.subtask} from {item.source_subtask} ({item.steps} steps)")
            unmatched = [s.id for s in self.mission.subtasks if s.id not in {i.subtask for i in found}]
            if unmatched:
                notes.append(f"no earlier policy with the same geometry for {', '.join(unmatched)}")
        covered = sorted(self.outcomes.subtasks) if self.outcomes is not None else []
        for subtask_id in covered:
            if state.subtask(subtask_id).steps == 0:
                notes.append(f"outcome data for {subtask_id} ignored: this run has no policy of it to describe")
        extra = {**state.extra, "reuse_notes": notes, "outcome_subtasks": covered}
        state = self._save(replace(state, reuse_done=True, extra=extra))
        for record in state.subtasks.values():
            if record.reused is not None:
                self.run.install_model(record.id, self._reused_zip(record.id))
        for note in notes:
            self.progress.note(note)
        return state

    def _repair_installs(self, state: LoopState) -> LoopState:
        """Finish installs a kill interrupted: each subtask's model must be the committed one."""
        for record in state.subtasks.values():
            if record.model_sha256 is None or self.run.installed_sha256(record.id) == record.model_sha256:
                continue
            if record.jobs > 0:
                source = self.run.job_dir(record.id, record.jobs - 1) / "model.zip"
            else:
                source = self._reused_zip(record.id)
            if not source.is_file() or file_sha256(source) != record.model_sha256:
                msg = (
                    f"{self.run.state_json}: subtasks.{record.id}.model_sha256: the committed model is gone "
                    f"({source} missing or changed); the run directory was modified, start a new --out"
                )
                raise TrainingError(msg)
            self.run.install_model(record.id, source)
        return state

    # after the loop ----------------------------------------------------------------------

    def _finish(self, state: LoopState) -> LoopState:
        from vcrl.training.report import write_report

        final_solve = self.run.read_solve(state.solves - 1)
        if state.composition is None:
            state = self._save(replace(state, composition=self._compose(state, final_solve)))
        final = self._final(state, final_solve)
        write_json_atomic(self.run.final_json, final)
        write_report(self.run, self.mission, replace(state, status="done"), final, self.budgets)
        if state.status != "done":
            state = self._save(replace(state, status="done"))
            self.run.set_status("done")
        return state

    def _report_failure(self, state: LoopState) -> None:
        """The report of a run that found no plan: what was tried and why it fell short."""
        from vcrl.training.report import write_report

        final_solve = self.run.read_solve(state.solves - 1)
        write_report(self.run, self.mission, state, self._final(state, final_solve), self.budgets)
        self.run.set_status("failed")

    def _compose(self, state: LoopState, final_solve: Mapping[str, Any]) -> dict[str, Any]:
        """Whole-mission rollouts at the training decision rate and at the robot's control rate."""
        from vcrl.core.stats import clopper_pearson_interval
        from vcrl.hlm.model import hlm_from_dict
        from vcrl.training.composition import route_of, run_composition
        from vcrl.training.estimate import sb3_policy
        from vcrl.training.ppo import load_model

        hlm = hlm_from_dict(final_solve["inputs"])
        successor = {c.id: c.target for c in hlm.subtasks}
        route = route_of(final_solve["outputs"]["meta_policy"], successor, hlm.initial, hlm.goal)
        policies = {c: sb3_policy(load_model(self.run.model_zip(c), self.mission)[0], self.mission.robot) for c in route}
        rates = sorted({self.mission.rates.decision_hz, self.mission.rates.control_hz})
        results = []
        for rate in rates:
            self.progress.note(f"composition check: {self.config.composition_rollouts} missions at {rate:g} Hz")
            result = run_composition(
                self.mission,
                route,
                policies,
                rollouts=self.config.composition_rollouts,
                seed=derive_seed(self.config.seed, "composition"),
                eval_hz=rate,
            )
            lo, hi = clopper_pearson_interval(result.successes, result.rollouts, 0.95)
            results.append(
                {
                    "eval_hz": result.eval_hz,
                    "rollouts": result.rollouts,
                    "successes": result.successes,
                    "ci95": [lo, hi],
                    "stages": [asdict(s) for s in result.stages],
                    "collided_with": result.collided_with,
                }
            )
        return {"route": list(route), "seed": derive_seed(self.config.seed, "composition"), "by_rate": results}

    def _final(self, state: LoopState, final_solve: Mapping[str, Any]) -> dict[str, Any]:
        from vcrl.hlm.model import hlm_from_dict

        hlm = hlm_from_dict(final_solve["inputs"], str(self.run.solve_json(state.solves - 1)))
        plan = final_solve["outputs"]
        composition = None
        if state.composition is not None:
            primary = next(r for r in state.composition["by_rate"] if r["eval_hz"] == self.mission.rates.decision_hz)
            composition = {"rollouts": primary["rollouts"], "successes": primary["successes"], "ci95": primary["ci95"]}
        return {
            "plan": plan,
            "hlm": {
                "initial_state": hlm.initial,
                "target_state": hlm.goal,
                "successor": {c.id: c.target for c in hlm.subtasks},
                "meta_policy": plan["meta_policy"],
            },
            "estimates": {
                c.id: {"successes": c.successes, "trials": c.trials, "p_hat": c.p_hat} for c in hlm.subtasks if c.trials
            },
            "composition": composition,
            "total_steps": sum(e.steps for e in state.schedule),
            "wall_s": state.wall_s,
            **self._certification_summary(state),
        }

    @staticmethod
    def _certification_summary(state: LoopState) -> dict[str, Any]:
        """final.json's certificate (the passing attempt's) and what certifying cost."""
        record = state.extra.get("certification")
        if record is None:
            return {"certificate": None, "certification": None}
        attempts = record["attempts"]
        last = attempts[-1]["certificate"] if attempts else None
        return {
            "certificate": last if last is not None and last["certified"] else None,
            "certification": {
                "attempts": len(attempts),
                "skipped": record["skipped"],
                "last": last,
                "missions": sum(a["certificate"]["missions"]["trials"] for a in attempts),
                "subtask_rollouts": sum(
                    n["trials"] for a in attempts for n in a["certificate"]["per_subtask"]["counts"].values()
                ),
                "env_steps": sum(a["env_steps"] for a in attempts),
                "wall_s": round(sum(a["wall_s"] for a in attempts), 3),
            },
        }

    # outcome data ------------------------------------------------------------------------

    def _load_outcomes(self, paths: Iterable[Path]) -> OutcomeData | None:
        from vcrl.hlm.outcomes import load_outcomes, pool

        data = [load_outcomes(p) for p in paths]
        if not data:
            return None
        pooled = pool(data)
        known = {s.id for s in self.mission.subtasks}
        unknown = sorted(set(pooled.subtasks) - known)
        if unknown:
            msg = f"outcome data ({pooled.source}): unknown subtask id(s) {', '.join(unknown)} (have {', '.join(sorted(known))})"
            raise TrainingError(msg)
        return pooled


def run_training(config: TrainConfig, progress: Progress | None = None) -> LoopResult:
    """Run (or resume) `vcrl train` with this configuration."""
    return TrainingLoop(config, progress).execute()
