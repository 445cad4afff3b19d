"""What a `vcrl sil` job is asked to do and what one run of it gave: the configuration, the run's
result as a value, its outcome class, and the statistics of a batch."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from vcrl.runtime.mission import EndReason
from vcrl.sil.errors import SilError
from vcrl.sil.faultplan import FaultPlan
from vcrl.sil.forensics import FaultResult

CONFIDENCE = 0.95
POLICY_FAILURES: frozenset[str] = frozenset({EndReason.TIMEOUT, EndReason.COLLISION, EndReason.LEFT_SITE})
"""Mission reasons that are the policy's failure: they count against its subtask's p_hat. Any other
end but success (stale telemetry, link loss, a bad model, a stall) is the system's: reported, failing
the job, not counted."""

Json = dict[str, Any]


@dataclass(frozen=True)
class HarnessConfig:
    bundle: Path
    mission: Path
    """The full mission YAML the vehicle builds its world from (the bundle's source)."""
    record_dir: Path
    runs: int = 1
    faults: tuple[FaultPlan, ...] = ()
    seed: int = 0
    noise: str = "default"
    personality: str = "ardupilot"
    stale_ms: float = 100.0
    on_stale: str = "fault"
    max_wait: float = 20.0
    start: str = "sample"
    """`sample`: uniform over the first entry region; `centre`: its centre pose."""
    link: tuple[str, ...] = ()
    """Extra vehicle options for the link (--latency-ms, --jitter-ms, --loss and values)."""
    python: str = sys.executable
    lockstep: bool = True
    """Vehicle and daemon on one simulated clock (`vcrl run --clock vehicle`); False: each on the wall clock."""
    speedup: float = math.inf
    """Lockstep: at most this many times real time (inf: as fast as both go)."""
    jobs: int = 1
    """Runs at once (each its own vehicle and daemon); on Ray, the cap on runs in flight."""
    executor: str = "local"
    """`local`: runs supervised by threads of this process; `ray`: each run one Ray task (the executor seam's Ray backend)."""
    fork_server: bool = True
    """Start the children from fork servers that did their imports once (`sil.forkserver`); False: each by
    fork and exec of a fresh interpreter. Runs on an executor (Ray) always start theirs by exec."""
    physics_hz: float = 240.0
    """The vehicle's physics step rate (`vcrl sil-vehicle --physics-hz`); 240 Hz is pybullet's own
    default and the rate the SIL's fidelity figures are measured at (docs/sil-vehicle.md)."""


def fresh_directory(parent: Path) -> Path:
    """A new numbered directory `parent/run-N` (N = 1, 2, ...) for one invocation's outputs.

    `vcrl demo` and `vcrl sil` share the rule, so running either twice never mixes or refuses outputs.
    """
    if parent.exists() and not parent.is_dir():
        msg = f"{parent}: expected a directory for the outputs, got a file"
        raise SilError(msg)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        msg = f"{parent}: cannot create the output directory: {exc.strerror or exc}"
        raise SilError(msg) from exc
    n = 1
    while (parent / f"run-{n}").exists():
        n += 1
    directory = parent / f"run-{n}"
    directory.mkdir()
    return directory.resolve()


class RunOutcome(Enum):
    """What a run says about the policy."""

    SUCCESS = "success"
    """The mission reached its target."""
    POLICY_FAILURE = "policy_failure"
    """The policy failed: a subtask timed out, collided or left the site. A trial, counted."""
    SYSTEM_FAULT = "system_fault"
    """Stale telemetry, link loss, a stalled harness, a bad model: no trial of the policy; reported,
    and the job fails."""
    INJECTED = "injected"
    """A fault was injected on purpose: judged by the fault checks, no trial."""
    STOPPED = "stopped"
    """Stopped by a signal or a mode change: no trial."""


def classify(run: RunResult) -> RunOutcome:
    """The run's outcome class from the daemon's verdict and the harness's own view."""
    if run.faults:
        return RunOutcome.INJECTED
    if run.stalled:
        return RunOutcome.SYSTEM_FAULT
    if run.success:
        return RunOutcome.SUCCESS
    if run.reason in POLICY_FAILURES:
        return RunOutcome.POLICY_FAILURE
    if run.reason in (EndReason.SIGNAL, "vehicle_not_ready"):
        return RunOutcome.STOPPED
    return RunOutcome.SYSTEM_FAULT


@dataclass(frozen=True)
class RunResult:
    """One run, assessed: built once from what the supervision collected (`sil.harness.run_once`)."""

    index: int
    seed: int
    start: tuple[float, float, float]
    on_stale: str
    success: bool = False
    exit_code: int | None = None
    state: str | None = None
    reason: str | None = None
    mission_time: float | None = None
    """First entry into executing to the terminal event (s, daemon clock)."""
    wall_time: float = 0.0
    attempts: list[Json] = field(default_factory=list)
    """Every subtask attempt: subtask, outcome, start, end (s from the record's first pose), detail, counted."""
    ticks: Json = field(default_factory=dict)
    latency: Json = field(default_factory=dict)
    record: Json = field(default_factory=dict)
    vehicle: Json = field(default_factory=dict)
    faults: list[FaultResult] = field(default_factory=list)
    transitions: list[str] = field(default_factory=list)
    """The daemon's state transitions, `from -> to (reason)`."""
    paths: Json = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    stalled: bool = False
    """The harness stopped a run past its hard timeout, or the lockstep handshake gave up."""
    sim_time: float | None = None
    """Vehicle (simulated) seconds the run lasted."""

    @property
    def outcome(self) -> RunOutcome:
        return classify(self)

    def as_dict(self) -> Json:
        return {
            "run": self.index,
            "outcome": self.outcome.value,
            "sim_time_s": self.sim_time,
            "seed": self.seed,
            "start": list(self.start),
            "on_stale": self.on_stale,
            "success": self.success,
            "exit_code": self.exit_code,
            "state": self.state,
            "reason": self.reason,
            "mission_time_s": self.mission_time,
            "wall_time_s": self.wall_time,
            "attempts": self.attempts,
            "ticks": self.ticks,
            "latency": self.latency,
            "record": self.record,
            "vehicle": self.vehicle,
            "faults": [f.as_dict() for f in self.faults],
            "transitions": self.transitions,
            "paths": self.paths,
            "warnings": self.warnings,
        }
