"""Assessment of recorded runs: subtask attempts, their outcomes, and the outcome data the HLM takes.

A record is segmented into attempts of subtasks in one of two ways:

* From the runtime's own transitions (the flight record's `/vcrl/events`), when
  present: an attempt starts when the state machine enters EXECUTING with a
  subtask and ends at its next transition, with the state machine's reason.
* From the poses and the regions otherwise (hardware bags recorded by the robot's
  own stack, SIL runs of other controllers). An attempt starts when the robot is
  inside a subtask's entry region and the meta-policy would run that subtask: the
  one chosen for the HLM state the previous success led to, or, at the start and
  after a failure, a subtask the meta-policy uses whose entry holds the pose
  (without a bundle, any subtask whose entry holds the pose; when several could
  start, the attempt goes to the one whose exit is reached, else the one that got
  closest). A first attempt, and one after a failure, starts only once the robot
  moves (a robot waiting at the start is not running a subtask yet), and after a
  failure only once the robot has left every entry region and come back. It
  succeeds on the first pose inside the exit region within max_duration. When
  the poses say the robot moves, and when it stopped, is `Motion` (settable with
  `vcrl assess --motion-speed/--motion-turn-rate/--motion-window/--still-after`).

Failure causes (`FAILURE_CAUSES`): `timeout` (max_duration passed), `left_site` and
`collision` (the footprint, checked by the runtime's own `SiteCheck`), `stopped`
(the vehicle stopped: disarmed or left its mode, the operator aborted, or, from
poses, the robot stood still for `Motion.still_after` s), `fault` (stale or non-finite
telemetry, lost link, a policy fault; from poses, a run of non-finite poses is one
fault, as the runtime's own check makes it), `record_ended` (the record stops inside an
attempt). Every failure counts as a trial: an interrupted attempt is not a success,
and counting it keeps a guarantee computed from these numbers conservative.

`outcome_json(traces)` gives the outcome data `vcrl plan` / `vcrl train` accept:

    {"source": "vcrl assess run1.mcap run2.bag",
     "subtasks": {"c0": {"successes": 4, "trials": 5, "failures": {"timeout": 1}}, ...}}

(the format `hlm.outcomes` reads; subtasks without a trial are left out, so the
planner keeps its own estimate for them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from vcrl.core.frames import FrameTransform
from vcrl.core.mission import GroundPatch, MissionFile, Obstacle, Pose, Rect
from vcrl.core.regions import PoseRegion, wrap_angle
from vcrl.runtime.mission import EndReason, SiteCheck
from vcrl.runtime.record import EVENTS_TOPIC, STRING_TYPE
from vcrl.sil.errors import SilError

FAILURE_CAUSES = ("timeout", "left_site", "collision", "stopped", "fault", "record_ended")
SUCCESS = "success"

STILL_DISTANCE = 0.2
"""Metres moved at most over `Motion.still_after` that count as standing still."""
STILL_TURN = 0.1
"""Radians turned at most over `Motion.still_after` that count as standing still."""


@dataclass(frozen=True)
class Motion:
    """When the poses alone say the robot moves, and when it stopped (`vcrl assess --motion-*`).

    Motion is judged from positions over a sliding window, not from the odometry
    twist (it may be missing or zero). The defaults count steady driving at
    0.1 m/s or turning in place at 0.1 rad/s as moving, well above odometry
    noise and below a slow robot's cruise (a TurtleBot drives at 0.2 m/s).
    """

    window: float = 0.5
    """Seconds over which motion is judged."""
    speed: float = 0.1
    """Average speed over the window (m/s) at or above which the robot moves."""
    turn_rate: float = 0.1
    """Average yaw rate over the window (rad/s) at or above which the robot moves (skid-steer turns in place)."""
    still_after: float = 3.0
    """Seconds within which the robot moves at most `STILL_DISTANCE` and turns at most `STILL_TURN`
    that count as the robot having stopped."""

    def __post_init__(self) -> None:
        for name in ("window", "speed", "turn_rate", "still_after"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                msg = f"motion threshold {name}: expected a finite number > 0, got {value!r}"
                raise AssessError(msg)


DEFAULT_MOTION = Motion()

# Runtime reason codes (runtime.mission Event.reason) -> failure cause.
_CAUSE_OF_REASON = {
    EndReason.TIMEOUT: "timeout",
    EndReason.LEFT_SITE: "left_site",
    EndReason.COLLISION: "collision",
    "vehicle_not_ready": "stopped",
    "preflight": "stopped",  # the audit holds the start; never a policy outcome
    EndReason.SIGNAL: "stopped",
    "no_link": "fault",
    "link_lost": "fault",
    "no_telemetry": "fault",
    "nonfinite_telemetry": "fault",
    "stale_telemetry": "fault",
    "implausible_telemetry": "fault",
    EndReason.POLICY_FAULT: "fault",
    EndReason.WAIT_TIMEOUT: "fault",
}
# `no_subtask` ends a mission whose subtask reached its exit into an HLM state without a next subtask:
# the attempt itself succeeded (runtime.mission counts it so too).
_SUCCESS_REASONS = frozenset({EndReason.REACHED_EXIT, EndReason.REACHED_TARGET, EndReason.NO_SUBTASK})

F64 = npt.NDArray[np.float64]


class AssessError(SilError):
    """A record that cannot be assessed (no poses, events that do not parse); the CLI exits 2."""


class CourseSubtask(NamedTuple):
    id: str
    entry: PoseRegion
    exit: PoseRegion
    max_duration: float


@dataclass(frozen=True)
class MetaPolicy:
    """The bundle's synthesised meta-policy: which subtask runs in which HLM state."""

    initial_state: str
    target_state: str
    choice: Mapping[str, str]
    """HLM state -> subtask."""
    successor: Mapping[str, str]
    """Subtask -> HLM state on success."""

    @property
    def first(self) -> str | None:
        return self.choice.get(self.initial_state)

    def after(self, subtask: str) -> str | None:
        """The subtask that runs after `subtask` succeeds (None at the target or a dead end)."""
        state = self.successor.get(subtask)
        return None if state is None or state == self.target_state else self.choice.get(state)


@dataclass(frozen=True)
class Course:
    """What assessment and plots need of a mission: the site, the subtasks, and the meta-policy if known."""

    name: str
    bounds: Rect
    obstacles: tuple[Obstacle, ...]
    footprint_radius: float
    v_max: float
    initial: Pose
    subtasks: tuple[CourseSubtask, ...]
    meta_policy: MetaPolicy | None = None
    ground_patches: tuple[GroundPatch, ...] = ()
    """Drawn on the map; a bundle's mission subset has none (take them from the mission file)."""

    @classmethod
    def from_mission(cls, mission: MissionFile) -> Course:
        return cls(
            name=mission.name,
            bounds=mission.site.bounds,
            obstacles=mission.site.obstacles,
            footprint_radius=mission.robot.footprint_radius,
            v_max=mission.robot.v_max,
            initial=mission.task.initial,
            subtasks=tuple(CourseSubtask(s.id, s.entry, s.exit, s.max_duration) for s in mission.subtasks),
            ground_patches=mission.site.ground_patches,
        )

    @classmethod
    def from_bundle(cls, bundle: Any) -> Course:
        """From a loaded `runtime.bundle.Bundle`: its mission subset, subtasks and meta-policy."""
        manifest = bundle.manifest
        hlm = manifest.hlm
        return cls(
            name=manifest.mission.name,
            bounds=manifest.mission.site.bounds,
            obstacles=manifest.mission.site.obstacles,
            footprint_radius=manifest.mission.footprint_radius,
            v_max=manifest.action.high[0],
            initial=manifest.mission.task.initial,
            # In the order the meta-policy runs them, so plots read along the path.
            subtasks=tuple(
                CourseSubtask(sid, r.entry, r.exit, r.max_duration)
                for sid, r in sorted(manifest.subtasks.items(), key=lambda item: _path_order(hlm.path, item[0]))
            ),
            meta_policy=MetaPolicy(hlm.initial_state, hlm.target_state, dict(hlm.meta_policy), dict(hlm.successor)),
        )

    def index(self, subtask_id: str) -> int:
        for k, subtask in enumerate(self.subtasks):
            if subtask.id == subtask_id:
                return k
        msg = f"{self.name}: no subtask {subtask_id!r} (have {', '.join(s.id for s in self.subtasks)})"
        raise AssessError(msg)

    def site_check(self) -> SiteCheck:
        return SiteCheck(self.bounds, ((o.name, o.vertices) for o in self.obstacles), self.footprint_radius)


def _path_order(path: Sequence[str], subtask_id: str) -> tuple[int, str]:
    return (path.index(subtask_id) if subtask_id in path else len(path), subtask_id)


@dataclass(frozen=True)
class Attempt:
    subtask: str
    start: float
    """Seconds from the record's first pose."""
    end: float
    outcome: str
    """`success` or one of FAILURE_CAUSES."""
    detail: str = ""


@dataclass(frozen=True)
class Poses:
    """A robot's poses over time: t (s from the first), site frame ENU."""

    t: F64
    x: F64
    y: F64
    psi: F64
    v: F64
    omega: F64

    def __len__(self) -> int:
        return len(self.t)

    def transformed(self, transform: FrameTransform) -> Poses:
        """The poses moved from a bag's frame into the site frame (`transform` = site pose in the bag frame)."""
        c, s = math.cos(transform.yaw), math.sin(transform.yaw)
        with np.errstate(invalid="ignore"):  # a non-finite pose stays non-finite, silently
            dx, dy = self.x - transform.x, self.y - transform.y
            x, y = c * dx + s * dy, -s * dx + c * dy
        psi = np.array([wrap_angle(a) if math.isfinite(a := float(p) - transform.yaw) else math.nan for p in self.psi])
        return Poses(self.t, x, y, psi, self.v, self.omega)


def first_pose_alignment(x0: float, y0: float, psi0: float, initial: Pose) -> FrameTransform:
    """The rigid 2D transform that lays the mission onto a bag so the bag's first pose is `initial`.

    Returned as the site frame's pose in the bag's frame (`FrameTransform`), so
    `local_to_site(x0, y0, psi0)` gives `initial`.
    """
    yaw = wrap_angle(psi0 - initial.psi)
    c, s = math.cos(yaw), math.sin(yaw)
    return FrameTransform(x0 - (c * initial.x - s * initial.y), y0 - (s * initial.x + c * initial.y), yaw)


def align_first_pose(poses: Poses, initial: Pose, where: str) -> tuple[Poses, str | None]:
    """`poses` laid into the site frame by `first_pose_alignment` on the first finite pose, and a warning.

    Non-finite poses before it are skipped for the alignment (they stay in the
    poses, where the runtime's non-finite check sees them) and the warning says
    how many; a record with no finite pose at all is an `AssessError`.
    """
    finite = np.flatnonzero(np.isfinite(poses.x) & np.isfinite(poses.y) & np.isfinite(poses.psi))
    if len(finite) == 0:
        msg = f"{where}: --align first-pose: none of the {len(poses)} poses is finite; nothing to align on"
        raise AssessError(msg)
    i = int(finite[0])
    transform = first_pose_alignment(float(poses.x[i]), float(poses.y[i]), float(poses.psi[i]), initial)
    warning = None
    if i > 0:
        warning = (
            f"{where}: --align first-pose: the first {i} pose(s) are not finite; aligned on pose {i} "
            f"(t={float(poses.t[i]):.3f} s) instead"
        )
    return poses.transformed(transform), warning


@dataclass(frozen=True)
class RecordTrace:
    """One record assessed: its poses, the active subtask over time, and its attempts."""

    source: str
    poses: Poses
    attempts: tuple[Attempt, ...]
    segmented_by: str
    """`events` (the runtime's transitions) or `poses` (the regions)."""
    course: Course
    warnings: tuple[str, ...] = field(default=())

    @property
    def t(self) -> F64:
        return self.poses.t

    @property
    def x(self) -> F64:
        return self.poses.x

    @property
    def y(self) -> F64:
        return self.poses.y

    @property
    def psi(self) -> F64:
        return self.poses.psi

    @property
    def v(self) -> F64:
        return self.poses.v

    @property
    def active(self) -> npt.NDArray[np.int64]:
        """Index (into course.subtasks) of the subtask active at each pose, -1 when none."""
        out = np.full(len(self.poses), -1, dtype=np.int64)
        for attempt in self.attempts:
            k = self.course.index(attempt.subtask)
            out[(self.t >= attempt.start) & (self.t < attempt.end)] = k
        return out


# --- from poses ----------------------------------------------------------------------------


def _window_start(t: F64, seconds: float) -> npt.NDArray[np.intp]:
    """For each sample, the index of the first sample at most `seconds` earlier."""
    return np.searchsorted(t, t - seconds, side="left")


def _moving(poses: Poses, motion: Motion) -> npt.NDArray[np.bool_]:
    back = _window_start(poses.t, motion.window)
    moved = np.hypot(poses.x - poses.x[back], poses.y - poses.y[back])
    turned = np.abs(np.angle(np.exp(1j * (poses.psi - poses.psi[back]))))
    # A little below the threshold, so a speed of exactly `motion.speed` counts despite rounding.
    scale = motion.window * (1.0 - 1e-9)
    return np.asarray((moved >= motion.speed * scale) | (turned >= motion.turn_rate * scale), dtype=np.bool_)


def _still_for(poses: Poses, seconds: float) -> npt.NDArray[np.bool_]:
    """True where the robot has not moved over the last `seconds` (and the record is that long)."""
    back = _window_start(poses.t, seconds)
    long_enough = poses.t - poses.t[back] >= seconds - 1e-9
    moved = np.hypot(poses.x - poses.x[back], poses.y - poses.y[back])
    turned = np.abs(np.angle(np.exp(1j * (poses.psi - poses.psi[back]))))
    return np.asarray(long_enough & (moved <= STILL_DISTANCE) & (turned <= STILL_TURN), dtype=np.bool_)


def _first(mask: npt.NDArray[np.bool_], start: int, stop: int) -> int | None:
    hits = np.flatnonzero(mask[start:stop])
    return int(hits[0]) + start if len(hits) else None


def _nonfinite_runs(finite: npt.NDArray[np.bool_], t: F64) -> tuple[list[tuple[str, str] | None], npt.NDArray[np.intp]]:
    """Per sample: the fault of a run of non-finite poses (at its first sample only), and the
    index of the last non-finite sample at or before it (-1 when none)."""
    faults: list[tuple[str, str] | None] = [None] * len(finite)
    bad = np.flatnonzero(~finite)
    if len(bad):
        starts = bad[np.concatenate(([True], np.diff(bad) > 1))]
        ends = bad[np.concatenate((np.diff(bad) > 1, [True]))]
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            faults[a] = ("fault", f"non-finite pose: {b - a + 1} sample(s) from t={float(t[a]):.3f} s")
    last_bad = np.where(~finite, np.arange(len(finite)), -1)
    return faults, np.maximum.accumulate(last_bad) if len(finite) else last_bad


def segment_by_poses(course: Course, poses: Poses, motion: Motion = DEFAULT_MOTION) -> list[Attempt]:
    """Attempts of subtasks found from the poses and the regions (rules in the module docstring)."""
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite poses are handled as faults below
        return _segment_by_poses(course, poses, motion)


def _segment_by_poses(course: Course, poses: Poses, motion: Motion) -> list[Attempt]:
    n = len(poses)
    if n == 0:
        return []
    t = poses.t
    still_after = motion.still_after
    finite = np.asarray(np.isfinite(poses.x) & np.isfinite(poses.y) & np.isfinite(poses.psi), dtype=np.bool_)
    inside_entry = np.array([s.entry.contains_many(poses.x, poses.y, poses.psi) & finite for s in course.subtasks])
    inside_exit = np.array([s.exit.contains_many(poses.x, poses.y, poses.psi) & finite for s in course.subtasks])
    in_some_entry = np.asarray(inside_entry.any(axis=0), dtype=np.bool_)
    moving = _moving(poses, motion) & finite
    motion_began = _window_start(t, motion.window)
    still = _still_for(poses, still_after) & finite
    check = course.site_check()
    # A run of non-finite poses is one fault (as the runtime's own check makes it), at its first sample.
    violations, last_bad = _nonfinite_runs(finite, t)
    for m in np.flatnonzero(finite).tolist():
        violations[m] = check.violation(float(poses.x[m]), float(poses.y[m]))
    violating = np.array([v is not None for v in violations])
    meta = course.meta_policy
    ids = [s.id for s in course.subtasks]
    usable = list(range(len(ids))) if meta is None else sorted({course.index(s) for s in meta.choice.values()})
    first = course.index(meta.first) if meta is not None and meta.first is not None else None

    attempts: list[Attempt] = []
    i = 0
    previous_end = 0
    chain: list[int] | None = None  # what may run right after a success, from the pose it ended at
    armed = True
    while i < n:
        if chain is not None:
            candidates = [k for k in chain if inside_entry[k, i]]
            chain = None
            if not candidates:
                armed = False
                continue
        else:
            if not in_some_entry[i]:
                armed = True
            candidates = [k for k in usable if inside_entry[k, i]]
            if first is not None and first in candidates:
                candidates = [first]
            if not candidates or not armed or not moving[i]:
                i += 1
                continue
            # The subtask began when the motion did, up to a motion window before it showed (never
            # before a non-finite pose).
            i = max(int(motion_began[i]), previous_end, int(last_bad[i]) + 1)
        start = i
        horizon = max(t[start] + course.subtasks[k].max_duration for k in candidates)
        stop = int(np.searchsorted(t, horizon, side="right"))
        hazard = _first(violating, start, stop)
        # Stillness counts only once it lies wholly inside the attempt (not the wait before the start).
        halted = _first(still, max(int(np.searchsorted(t, t[start] + still_after, side="left")), start + 1), stop)
        cut = min(j for j in (hazard, halted, stop) if j is not None)
        successes = []
        for k in candidates:
            limit = int(np.searchsorted(t, t[start] + course.subtasks[k].max_duration, side="right"))
            j = _first(inside_exit[k], start + 1, min(limit, cut))
            if j is not None:
                successes.append((j, k))
        if successes:
            j, k = min(successes)
            attempts.append(Attempt(ids[k], float(t[start]), float(t[j]), SUCCESS))
            i = previous_end = j
            if meta is None:
                chain = [m for m in range(len(ids)) if inside_entry[m, j]] or None
            else:
                following = meta.after(ids[k])
                chain = None if following is None else [course.index(following)]
            armed = chain is not None
            continue
        k = _closest(course, candidates, poses, start, cut)
        deadline = float(t[start] + course.subtasks[k].max_duration)
        own_stop = int(np.searchsorted(t, deadline, side="right"))
        hazard = hazard if hazard is not None and hazard < own_stop else None
        halted = halted if halted is not None and halted < own_stop else None
        if hazard is not None and (halted is None or hazard <= halted):
            cause, detail = violations[hazard] or ("collision", "")
            end = float(t[hazard])
        elif halted is not None:
            cause, end, detail = "stopped", float(t[halted]), f"no motion for {still_after:g} s"
        elif t[-1] > deadline:
            cause, end = "timeout", deadline
            detail = f"not in the exit region within {course.subtasks[k].max_duration:g} s"
        else:
            cause, end, detail = "record_ended", float(t[-1]), "the record ends inside the attempt"
        attempts.append(Attempt(ids[k], float(t[start]), end, cause, detail))
        i = previous_end = max(int(np.searchsorted(t, end, side="left")), start + 1)
        while i < n and not finite[i]:  # past the rest of a non-finite run
            i = previous_end = i + 1
        armed = False
    return attempts


def _closest(course: Course, candidates: Sequence[int], poses: Poses, start: int, stop: int) -> int:
    """The candidate whose exit centre the robot came closest to in [start, stop)."""
    if len(candidates) == 1:
        return candidates[0]
    stop = max(stop, start + 1)
    best = []
    for k in candidates:
        exit_ = course.subtasks[k].exit
        distance = np.hypot(poses.x[start:stop] - exit_.cx, poses.y[start:stop] - exit_.cy)
        best.append((float(distance.min()), k))
    return min(best)[1]


# --- outcome data --------------------------------------------------------------------------


def outcome_counts(attempts: Sequence[Attempt]) -> dict[str, dict[str, Any]]:
    """Per subtask: successes, trials and failures by cause, in subtask order of first appearance."""
    counts: dict[str, dict[str, Any]] = {}
    for attempt in attempts:
        entry = counts.setdefault(attempt.subtask, {"successes": 0, "trials": 0, "failures": {}})
        entry["trials"] += 1
        if attempt.outcome == SUCCESS:
            entry["successes"] += 1
        else:
            entry["failures"][attempt.outcome] = entry["failures"].get(attempt.outcome, 0) + 1
    return counts


def outcome_json(traces: Sequence[RecordTrace]) -> dict[str, Any]:
    """The outcome data of all traces pooled, in `hlm.outcomes`' format."""
    attempts = [a for trace in traces for a in trace.attempts]
    counts = outcome_counts(attempts)
    order = {s.id: k for trace in traces for k, s in enumerate(trace.course.subtasks)}
    return {
        "source": "vcrl assess " + " ".join(trace.source for trace in traces),
        "subtasks": {sid: counts[sid] for sid in sorted(counts, key=lambda s: (order.get(s, len(order)), s))},
    }


# --- from the runtime's events -------------------------------------------------------------


def _cause(reason: str) -> str:
    """`success` or a failure cause; a reason this version does not know counts as a fault."""
    if reason in _SUCCESS_REASONS:
        return SUCCESS
    return _CAUSE_OF_REASON.get(reason, "fault")


def segment_by_events(events: Sequence[tuple[float, Mapping[str, Any]]], end: float) -> list[Attempt]:
    """Attempts from the state machine's transitions: (time s, `runtime.mission.Event.as_dict()`) pairs.

    An attempt starts on a transition into `executing` with a subtask and ends on
    the next transition out of that attempt (its reason decides the outcome); one
    still running at `end` (s) counts as `record_ended`. Entries that are not
    transitions (the daemon's notices, the recorder's closing event: no from/to
    state) are skipped.
    """
    attempts: list[Attempt] = []
    running: tuple[str, float] | None = None
    for stamp, event in events:
        source, target = event.get("from"), event.get("to")
        if source is None or target is None:
            continue
        reason = str(event.get("reason", ""))
        if running is not None and source == "executing":
            subtask, since = running
            attempts.append(Attempt(subtask, since, stamp, _cause(reason), f"{reason}: {event.get('detail', '')}"))
            running = None
        if target == "executing" and event.get("subtask"):
            running = (str(event["subtask"]), stamp)
    if running is not None:
        subtask, since = running
        attempts.append(Attempt(subtask, since, max(end, since), "record_ended", "the record ends inside the attempt"))
    return attempts


def parse_events(texts: Sequence[tuple[int, str]], where: str) -> list[tuple[int, dict[str, Any]]]:
    """(log time ns, JSON object) of an events topic; an entry that does not parse is an error naming it."""
    events = []
    for n, (log_ns, text) in enumerate(texts):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            msg = f"{where}: message {n}: not JSON ({exc.msg}): {text[:80]!r}"
            raise AssessError(msg) from exc
        if not isinstance(value, dict):
            msg = f"{where}: message {n}: expected a JSON object, got {text[:80]!r}"
            raise AssessError(msg)
        events.append((log_ns, value))
    return events



def assess_record(
    path: str,
    course: Course,
    *,
    odom_topic: str | None = None,
    clock: str = "header",
    align: str = "none",
    use_events: bool = True,
    motion: Motion = DEFAULT_MOTION,
) -> RecordTrace:
    """One record (any bag format) as poses in the site frame and its attempts."""
    from vcrl.sil.bags import open_bag

    with open_bag(path) as bag:
        warnings = list(bag.warnings)
        track = bag.odometry(bag.find_odometry_topic(odom_topic))
        events_text = (
            [(m.log_ns, m.data) for m in bag.strings(EVENTS_TOPIC)]
            if use_events and EVENTS_TOPIC in bag.topics and bag.topics[EVENTS_TOPIC].msgtype == STRING_TYPE
            else []
        )
    stamps = track.stamps_ns("header" if clock == "header" else "receive")
    return trace_of_poses(path, course, stamps, track.x, track.y, track.psi, track.v, track.omega, events_text,
                          warnings, align=align, motion=motion)


def trace_of_poses(
    path: str,
    course: Course,
    stamps: npt.NDArray[np.int64],
    x: F64,
    y: F64,
    psi: F64,
    v: F64,
    omega: F64,
    events_text: Sequence[tuple[int, str]],
    warnings: list[str],
    *,
    align: str = "none",
    motion: Motion = DEFAULT_MOTION,
) -> RecordTrace:
    """The trace of one record's odometry (stamps in ns, in bag order; at least one) and its events
    topic ((log time ns, JSON text), empty when not used): what `assess_record` gives once it has read them."""
    order = np.argsort(stamps, kind="stable")
    origin_ns = int(stamps[order[0]])
    t = np.asarray(stamps[order] - origin_ns, dtype=np.float64) / 1e9
    poses = Poses(t, x[order], y[order], psi[order], v[order], omega[order])
    if align == "first-pose":
        poses, warning = align_first_pose(poses, course.initial, path)
        if warning is not None:
            warnings.append(warning)
    events = parse_events(events_text, f"{path}: {EVENTS_TOPIC}")
    # The record stamps an event with its bag time; on the odometry's clock that is the receive time.
    transitions = [((log_ns - origin_ns) / 1e9, e) for log_ns, e in events if e.get("from") and e.get("to")]
    if transitions:
        attempts = segment_by_events(transitions, float(t[-1]))
        return RecordTrace(path, poses, tuple(attempts), "events", course, tuple(warnings))
    return RecordTrace(path, poses, tuple(segment_by_poses(course, poses, motion)), "poses", course, tuple(warnings))
