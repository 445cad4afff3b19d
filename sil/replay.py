"""Replaying a bag through the onboard runtime: what would the policies have commanded?

`prepare_replay` reads a bag (any format, see `sil.bags`), converts its
nav_msgs/Odometry into the runtime's `Telemetry` in the site frame, and keeps the
recorded velocity commands when there are some. `replay` then drives the runtime's
own tick (`runtime.loop.ControlTick`: safety monitor, meta-policy state machine,
observation function, ONNX policies, flight recorder) at the bundle's control rate
in the bag's time. No wall clock is read on that path, so a replay is a pure
function of the bag and the bundle (`on_tick` lets a caller pace the output).

Time: every stamp becomes seconds since the bag's first odometry message on the
chosen clock, `header` (header.stamp: sim time near 0 or epoch, either works) or
`receive` (the recorder's log time). Tick k runs at k / control_hz and sees the
newest odometry message stamped at or before it, as the live loop sees the newest
sample that arrived. Nothing in a bag says what the autopilot's mode was, so the
vehicle counts as ready (in the expected mode and armed) throughout, except in a
flight record, where it follows the record's states. (The runtime's tick times its
own work with perf_counter for its statistics; nothing decided reads a clock.)

Frames: odometry follows REP 105 (pose in the odom/map frame, ENU; twist in the
base frame), so x, y, yaw come from the pose and v = twist.linear.x,
omega = twist.angular.z. With `align="first-pose"` the mission is laid onto the bag
by the rigid 2D transform that puts the bag's first pose on the mission's initial
pose; with `align="none"` the bag's frame is the site frame.

A vcrl flight record (it has /vcrl/diagnostics, `runtime.record`) is replayed at
its own recorded tick times, and each tick is compared with the record: state,
subtask, the observation the policy got and the command sent.
`Determinism.first_divergence` says at which tick and why they part (and names the
record's transition at that tick, and a different bundle when the record names
its bundle with a `BUNDLE_NOTICE` event, as replay outputs do).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from vcrl.core.frames import IDENTITY, FrameTransform
from vcrl.core.mission import Pose
from vcrl.core.observation import OBS_NAMES
from vcrl.runtime.daemon import build_mission
from vcrl.runtime.loop import ControlTick, TickRecorder, TickTimings
from vcrl.runtime.mission import MissionConfig, MissionState, TickOutput
from vcrl.runtime.record import (
    DIAGNOSTICS_TOPIC,
    EVENTS_TOPIC,
    STRING_TYPE,
    TICK_TYPE,
    FlightRecorder,
    decode_tick,
)
from vcrl.runtime.safety import SafetyConfig, SafetyMonitor
from vcrl.runtime.telemetry import Telemetry, VehicleStatus
from vcrl.sil.assess import Poses, first_pose_alignment
from vcrl.sil.bags import Clock, CommandTrack, OdometryTrack, open_bag
from vcrl.sil.errors import SilError

Align = Literal["first-pose", "none"]
REPLAY_MODE = "REPLAY"
"""The mode the synthetic vehicle reports and the safety monitor expects."""
COMMAND_HOLD = 0.5
"""A recorded command counts as in force for this long after it was published (s)."""
DETERMINISM_TOLERANCE = 1e-6
BUNDLE_NOTICE = "bundle"
"""Reason of the notice event naming the bundle a record was made with ("<path> manifest sha256 <hex>")."""

EPOCH_FLOOR_NS = 946_684_800 * 10**9
"""2000-01-01 UTC: stamps before it are sim time (or a publisher that never set them), after it wall clock."""
MAX_CLOCK_JUMP_NS = 365 * 86_400 * 10**9
"""A jump between consecutive stamps longer than a year is a clock reset, not a pause in the recording."""
GAP_WARNING_NS = 60 * 10**9
"""Gaps without odometry longer than a minute are reported (the replay runs through them)."""

F64 = npt.NDArray[np.float64]
_SHA256 = re.compile(r"\b[0-9a-f]{64}\b")


class ReplayError(SilError):
    """A bag that cannot be replayed (no usable stamps, nothing to replay); the CLI exits 2."""


@dataclass(frozen=True)
class RecordedCommands:
    topic: str
    msgtype: str
    t: F64
    """Seconds on the replay's time axis."""
    v: F64
    omega: F64


@dataclass(frozen=True)
class RecordedTicks:
    """The ticks of a vcrl flight record (its /vcrl/diagnostics): when they ran and what the runtime did."""

    t: F64
    """Seconds on the replay's time axis (the tick's bag time)."""
    state: tuple[str, ...]
    subtask: tuple[str | None, ...]
    obs: tuple[tuple[float, ...] | None, ...]
    """The observation the policy got (None when no policy ran)."""
    command: tuple[tuple[float, float], ...]
    """(v, omega) sent, zero when stopped."""
    events: tuple[tuple[float, str, str], ...]
    """(time s, reason, detail) of the record's state transitions, to explain a divergence."""
    bundle_sha256: str | None = None
    """The bundle the record says it was made with (a `BUNDLE_NOTICE` event), if it says."""
    odom: tuple[int | None, ...] | None = None
    """Per tick, the odometry sample the tick used: its index in `ReplayInput.poses` (None before
    the first). None for a record that does not say (older records), replayed by time instead."""


@dataclass(frozen=True)
class ReplayInput:
    source: Path
    bag_format: str
    odom_topic: str
    clock: Clock
    origin_ns: int
    """Stamp (ns, on `clock`) of the first odometry message: time 0 of the replay."""
    transform: FrameTransform
    """The site frame's pose in the bag's odometry frame (identity without alignment)."""
    poses: Poses
    """Odometry in the site frame, t in seconds from the first message."""
    commands: RecordedCommands | None
    ticks: RecordedTicks | None
    """Present when the bag is a vcrl flight record."""
    warnings: tuple[str, ...] = field(default=())


def _relative_seconds(stamps_ns: npt.NDArray[np.int64], origin_ns: int) -> F64:
    # Integer difference first (epoch nanoseconds do not fit a double exactly), then a correctly rounded
    # division, so a stamp of exactly k / rate s lands on the same double as tick k.
    return np.asarray(stamps_ns - origin_ns, dtype=np.float64) / 1e9


def _stamp_text(ns: int) -> str:
    return f"{ns} ns ({ns / 1e9:.9f} s)"


def _check_one_clock(
    where: str, stamps: npt.NDArray[np.int64], order: npt.NDArray[np.intp], warnings: list[str]
) -> None:
    """Refuse stamps that cannot be one clock; warn about long gaps, which the replay runs through.

    `stamps` are in bag order, `order` sorts them. Sim time (before `EPOCH_FLOOR_NS`)
    mixed with wall-clock stamps, or a jump of more than `MAX_CLOCK_JUMP_NS` between
    consecutive stamps, is an error naming the offending message (its index in the bag)
    and its stamp. A shorter gap is sound to replay: the runtime's own stale-telemetry
    check sees it, as it would live.
    """
    epoch = stamps >= EPOCH_FLOOR_NS
    n_epoch = int(np.count_nonzero(epoch))
    if 0 < n_epoch < len(stamps):
        minority = ~epoch if n_epoch * 2 >= len(stamps) else epoch
        i = int(np.flatnonzero(minority)[0])
        kind = "wall-clock" if n_epoch * 2 >= len(stamps) else "sim-time"
        msg = (
            f"{where}: message {i} is stamped {_stamp_text(int(stamps[i]))}, but most messages carry {kind} "
            f"stamps: the stamps are not one clock (fix the bag, or use --clock receive)"
        )
        raise ReplayError(msg)
    if len(stamps) < 2:
        return
    gaps = np.diff(stamps[order])
    j = int(np.argmax(gaps))
    gap = int(gaps[j])
    if gap > MAX_CLOCK_JUMP_NS:
        i = int(order[j + 1])
        msg = (
            f"{where}: message {i} is stamped {_stamp_text(int(stamps[i]))}, {gap / 86400e9:.0f} days after the "
            f"message before it in time: the stamps are not one clock (fix the bag, or use --clock receive)"
        )
        raise ReplayError(msg)
    if gap > GAP_WARNING_NS:
        i = int(order[j + 1])
        warnings.append(
            f"{where}: no odometry for {gap / 1e9:.1f} s before message {i} (stamped {_stamp_text(int(stamps[i]))}); "
            "the runtime sees the gap as stale telemetry"
        )


def _odometry_times(
    track: OdometryTrack, clock: Clock, warnings: list[str], where: str
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.intp]]:
    """The stamps on `clock` and the order to replay the messages in (stable by stamp)."""
    stamps = track.stamps_ns(clock)
    if clock == "header" and len(stamps) > 1 and not np.any(stamps != stamps[0]):
        msg = (
            f"{where}: every header stamp is {int(stamps[0])} ns (the publisher does not stamp its "
            "messages); use --clock receive"
        )
        raise ReplayError(msg)
    order = np.argsort(stamps, kind="stable")
    _check_one_clock(where, stamps, order, warnings)
    backwards = int(np.count_nonzero(np.diff(stamps) < 0))
    if backwards:
        warnings.append(f"{where}: {backwards} message(s) stamped earlier than the one before; replayed in stamp order")
    return stamps[order], order


def _command_times(
    commands: CommandTrack, track: OdometryTrack, clock: Clock, origin_ns: int, warnings: list[str]
) -> F64:
    if clock == "receive":
        return _relative_seconds(commands.log_ns, origin_ns)
    if commands.header_ns is not None and np.any(commands.header_ns != 0):
        return _relative_seconds(commands.header_ns, origin_ns)
    if np.array_equal(track.header_ns, track.log_ns):  # one clock (a vcrl flight record)
        return _relative_seconds(commands.log_ns, origin_ns)
    # A plain Twist has no stamp: put its log time on the header clock by the odometry's offset.
    offset = int(np.median(track.header_ns - track.log_ns))
    warnings.append(
        f"{commands.topic}: {commands.msgtype} has no header stamp; its log times are moved onto the "
        f"header clock by the odometry's median offset ({offset * 1e-9:+.6f} s)"
    )
    return _relative_seconds(commands.log_ns + offset, origin_ns)


def _not_a_tick(bag: Any, n: int, got: str) -> ReplayError:
    msg = (
        f"{bag.path}: {DIAGNOSTICS_TOPIC} message {n}: expected a JSON object with state, subtask, obs and "
        f"command (runtime.record.DIAGNOSTICS_FIELDS), got {got[:120]!r}"
    )
    return ReplayError(msg)


def _diagnostics(bag: Any, msgtype: str) -> list[tuple[int, Any]]:
    """(log time ns, values) of the record's ticks: TickDiagnostics, or JSON text in older records."""
    rows: list[tuple[int, Any]] = []
    if msgtype == TICK_TYPE:
        for n, (log_ns, raw) in enumerate(bag.serialized(DIAGNOSTICS_TOPIC, TICK_TYPE)):
            try:
                rows.append((log_ns, decode_tick(raw)))
            except ValueError as exc:
                msg = f"{bag.path}: {DIAGNOSTICS_TOPIC} message {n}: expected a {TICK_TYPE}: {exc}"
                raise ReplayError(msg) from exc
        return rows
    for n, row in enumerate(bag.strings(DIAGNOSTICS_TOPIC)):
        try:
            rows.append((row.log_ns, json.loads(row.data)))
        except json.JSONDecodeError as exc:
            raise _not_a_tick(bag, n, row.data) from exc
    return rows


def _recorded_ticks(bag: Any, origin_ns: int) -> RecordedTicks | None:
    """The record's ticks, when the bag is a vcrl flight record (it has /vcrl/diagnostics)."""
    topic = bag.topics.get(DIAGNOSTICS_TOPIC)
    if topic is None or topic.msgtype not in (TICK_TYPE, STRING_TYPE):
        return None
    rows = _diagnostics(bag, topic.msgtype)
    if not rows:
        return None
    states: list[str] = []
    subtasks: list[str | None] = []
    observations: list[tuple[float, ...] | None] = []
    commands: list[tuple[float, float]] = []
    used: list[int | None] = []
    says = True
    for n, (_, values) in enumerate(rows):
        try:
            state, subtask, obs, command = values["state"], values["subtask"], values["obs"], values["command"]
            observations.append(None if obs is None else tuple(float(o) for o in obs))
            commands.append((float(command[0]), float(command[1])))
            says = says and "odom" in values
            odom = values.get("odom")
            if odom is not None and (isinstance(odom, bool) or not isinstance(odom, int) or odom < 0):
                raise TypeError(odom)
            used.append(odom)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise _not_a_tick(bag, n, str(values)) from exc
        states.append(str(state))
        subtasks.append(None if subtask is None else str(subtask))
    events: list[tuple[float, str, str]] = []
    bundle_sha256 = None
    if EVENTS_TOPIC in bag.topics and bag.topics[EVENTS_TOPIC].msgtype == STRING_TYPE:
        for row in bag.strings(EVENTS_TOPIC):
            try:
                event = json.loads(row.data)
            except json.JSONDecodeError:
                continue  # only used to explain a divergence; assess reports a bad event
            if not isinstance(event, dict):
                continue
            if event.get("to"):
                events.append(((row.log_ns - origin_ns) / 1e9, str(event.get("reason")), str(event.get("detail"))))
            elif event.get("reason") == BUNDLE_NOTICE and (found := _SHA256.search(str(event.get("detail")))):
                bundle_sha256 = found.group(0)
    t = _relative_seconds(np.array([log_ns for log_ns, _ in rows], dtype=np.int64), origin_ns)
    return RecordedTicks(
        t, tuple(states), tuple(subtasks), tuple(observations), tuple(commands), tuple(events), bundle_sha256,
        tuple(used) if says else None,
    )


def _tick_samples(
    ticks: RecordedTicks, order: npt.NDArray[np.intp], where: str, warnings: list[str]
) -> RecordedTicks:
    """The record's per-tick /odom indices (bag order) as indices into the replay's sorted poses."""
    assert ticks.odom is not None
    position = np.empty(len(order), dtype=np.intp)
    position[order] = np.arange(len(order))
    if any(i is not None and i >= len(order) for i in ticks.odom):
        warnings.append(
            f"{where}: the record's ticks used more odometry samples than it holds ({len(order)}; dropped "
            "messages?); its ticks get the newest sample by time instead"
        )
        return dataclasses.replace(ticks, odom=None)
    return dataclasses.replace(ticks, odom=tuple(None if i is None else int(position[i]) for i in ticks.odom))


def prepare_replay(
    bag_path: str | Path,
    initial: Pose,
    *,
    odom_topic: str | None = None,
    cmd_topic: str | None = None,
    clock: Clock = "header",
    align: Align = "none",
) -> ReplayInput:
    """Read what a replay needs from a bag; `initial` is the mission's initial pose (for alignment)."""
    warnings: list[str] = []
    with open_bag(bag_path) as bag:
        warnings += bag.warnings
        topic = bag.find_odometry_topic(odom_topic)
        track = bag.odometry(topic)
        command_topic, why_not = bag.find_command_topic(cmd_topic)
        if command_topic is None and why_not and "several" in why_not:
            warnings.append(f"{bag.path}: {why_not}; recorded commands not compared")
        stamps, order = _odometry_times(track, clock, warnings, f"{bag.path}: {topic} ({clock} clock)")
        origin_ns = int(stamps[0])
        t = _relative_seconds(stamps, origin_ns)
        x, y, psi = track.x[order], track.y[order], track.psi[order]
        poses = Poses(t, x, y, psi, track.v[order], track.omega[order])
        transform = IDENTITY
        if align == "first-pose":
            finite = np.flatnonzero(np.isfinite(x) & np.isfinite(y) & np.isfinite(psi))
            if len(finite) == 0:
                msg = f"{bag.path}: {topic}: --align first-pose: none of the {len(x)} poses is finite"
                raise ReplayError(msg)
            k = int(finite[0])
            transform = first_pose_alignment(float(x[k]), float(y[k]), float(psi[k]), initial)
            if k > 0:
                warnings.append(
                    f"{bag.path}: {topic}: --align first-pose: the first {k} pose(s) are not finite; aligned on "
                    f"pose {k} (t={float(t[k]):.3f} s) instead (the runtime still sees them, as a fault)"
                )
            poses = poses.transformed(transform)
        commands = None
        if command_topic is not None:
            recorded = bag.commands(command_topic)
            if len(recorded):
                commands = RecordedCommands(
                    command_topic, recorded.msgtype,
                    _command_times(recorded, track, clock, origin_ns, warnings), recorded.v, recorded.omega,
                )
        ticks = _recorded_ticks(bag, origin_ns)
        if ticks is not None and ticks.odom is not None:
            ticks = _tick_samples(ticks, order, f"{bag.path}: {topic}", warnings)
        if ticks is not None and clock == "header" and not np.array_equal(track.header_ns, track.log_ns):
            msg = f"{bag.path}: a flight record whose {topic} header stamps differ from its bag times; use --clock receive"
            raise ReplayError(msg)
        bag_format = bag.format
    return ReplayInput(
        Path(bag_path), bag_format, topic, clock, origin_ns, transform, poses, commands, ticks, tuple(warnings)
    )


def median_period(inp: ReplayInput) -> float:
    """Median time between consecutive odometry messages (s); NaN with fewer than two."""
    return float(np.median(np.diff(inp.poses.t))) if len(inp.poses) > 1 else math.nan


STALE_MARGIN = 1.25
"""A bag whose median odometry period times this exceeds the stale limit gets a hint (jitter does the rest)."""


def stale_hint(inp: ReplayInput, stale_after: float) -> str | None:
    """A warning when the bag's odometry comes too slowly for the stale limit (gaps would be faults)."""
    period = median_period(inp)
    if not period * STALE_MARGIN > stale_after:
        return None
    return (
        f"{inp.source}: {inp.odom_topic}: the median odometry period is {period:.3g} s, too close to the stale "
        f"limit {stale_after:g} s or above it: the safety monitor will stop the mission whenever a message comes "
        f"late (for a bag recorded at {1.0 / period:.3g} Hz, raise --stale-ms to {2000.0 * period:.0f} or more)"
    )


class BagTelemetry:
    """The loop's `TelemetrySource` over a bag: odometry released by bag time, a synthetic vehicle.

    The vehicle is ready (in `REPLAY_MODE`, armed, heartbeat now) unless told
    otherwise with `advance(now, ready=False)`: a bag holds no heartbeat.
    """

    def __init__(self, poses: Poses) -> None:
        self._t = poses.t.tolist()
        self._columns = list(zip(poses.x.tolist(), poses.y.tolist(), poses.psi.tolist(), poses.v.tolist(),
                                 poses.omega.tolist(), strict=True))
        self._next = 0
        self._selected: int | None = None
        self._latest: Telemetry | None = None
        self._vehicle: VehicleStatus | None = None
        self.released = 0

    def advance(self, now: float, *, ready: bool = True) -> None:
        """Release every message stamped at or before `now`; the vehicle's heartbeat is `now`."""
        n = len(self._t)
        i = self._next
        while i < n and self._t[i] <= now:
            i += 1
        if i != self._next:
            stamp = self._t[i - 1]
            self._latest = Telemetry(stamp, stamp, *self._columns[i - 1])
            self.released += i - self._next
            self._next = i
        self._vehicle = VehicleStatus(now, REPLAY_MODE if ready else "HOLD", ready, 1, 1, 0)

    def select(self, index: int | None, now: float, *, ready: bool = True) -> None:
        """Make sample `index` the newest (None: none yet), as a record says its tick used it."""
        if index is None:
            self._latest = None
        elif index != self._selected:
            stamp = self._t[index]
            self._latest = Telemetry(stamp, stamp, *self._columns[index])
            self.released += 1
        self._selected = index
        self._vehicle = VehicleStatus(now, REPLAY_MODE if ready else "HOLD", ready, 1, 1, 0)

    def latest(self) -> Telemetry | None:
        return self._latest

    def vehicle(self) -> VehicleStatus | None:
        return self._vehicle


class CommandLog:
    """The loop's `CommandSink` in a replay: keeps what would have been sent (stop = zero)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.v: list[float] = []
        self.omega: list[float] = []

    def send(self, stamp: float, v: float, omega: float) -> None:
        self.t.append(stamp)
        self.v.append(v)
        self.omega.append(omega)

    def stop(self, stamp: float) -> None:
        self.send(stamp, 0.0, 0.0)


@dataclass(frozen=True)
class Difference:
    ticks: int
    rms_v: float
    rms_omega: float
    max_v: float
    max_omega: float

    def as_dict(self) -> dict[str, float | int]:
        return {"ticks": self.ticks, "rms_v": self.rms_v, "rms_omega": self.rms_omega,
                "max_v": self.max_v, "max_omega": self.max_omega}


def _difference(dv: F64, domega: F64) -> Difference:
    if len(dv) == 0:
        return Difference(0, math.nan, math.nan, math.nan, math.nan)
    return Difference(
        len(dv), float(np.sqrt(np.mean(dv**2))), float(np.sqrt(np.mean(domega**2))),
        float(np.max(np.abs(dv))), float(np.max(np.abs(domega))),
    )


@dataclass(frozen=True)
class CommandComparison:
    """Recorded minus replayed commands at the replay's ticks (recorded held up to COMMAND_HOLD s)."""

    topic: str
    overall: Difference
    per_subtask: dict[str, Difference]
    """By the replay's active subtask at the tick ("-" when none ran)."""
    over_time: list[tuple[float, Difference]]
    """(window start s, difference) over consecutive 1 s windows."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "overall": self.overall.as_dict(),
            "per_subtask": {k: d.as_dict() for k, d in self.per_subtask.items()},
            "over_time": [{"t": t, **d.as_dict()} for t, d in self.over_time],
        }


def compare_commands(
    recorded: RecordedCommands, t: F64, v: F64, omega: F64, subtasks: Sequence[str | None], window: float = 1.0
) -> CommandComparison:
    """Compare replayed commands (v, omega at ticks t) with the recorded ones in force at each tick."""
    k = np.searchsorted(recorded.t, t, side="right") - 1
    held = (k >= 0) & (t - recorded.t[np.maximum(k, 0)] <= COMMAND_HOLD)
    k = np.maximum(k, 0)
    dv = np.where(held, recorded.v[k] - v, np.nan)
    domega = np.where(held, recorded.omega[k] - omega, np.nan)
    per: dict[str, list[int]] = {}
    for i, subtask in enumerate(subtasks):
        if held[i]:
            per.setdefault(subtask or "-", []).append(i)
    over_time = []
    if len(t):
        bins = np.floor(t / window).astype(np.int64)
        for b in np.unique(bins[held]):
            mask = held & (bins == b)
            over_time.append((float(b * window), _difference(dv[mask], domega[mask])))
    return CommandComparison(
        recorded.topic,
        _difference(dv[held], domega[held]),
        {name: _difference(dv[idx], domega[idx]) for name, idx in per.items()},
        over_time,
    )


@dataclass(frozen=True)
class Divergence:
    tick: int
    t: float
    reason: str
    """One line: what differs (state, subtask, distance, heading error, command) and the two values."""


@dataclass(frozen=True)
class Determinism:
    ticks: int
    """Ticks compared."""
    max_command_difference: float
    first_divergence: Divergence | None
    bundle_note: str | None = None
    """Set when the record names another bundle than the one replayed."""

    @property
    def reproduced(self) -> bool:
        return self.first_divergence is None

    def as_dict(self) -> dict[str, Any]:
        d = self.first_divergence
        return {
            "ticks": self.ticks,
            "reproduced": self.reproduced,
            "max_command_difference": self.max_command_difference,
            "first_divergence": None if d is None else {"tick": d.tick, "t": d.t, "reason": d.reason},
            "bundle_note": self.bundle_note,
        }


def _explain(recorded: RecordedTicks, i: int) -> str:
    """What the record says happened at tick i (its transition then), for a divergence report."""
    t = recorded.t[i]
    previous = recorded.t[i - 1] if i else -math.inf
    said = [f"{reason}: {detail}" for when, reason, detail in recorded.events if previous < when <= t + 1e-9]
    return f"; the record's event: {said[0]}" if said else ""


def check_determinism(
    recorded: RecordedTicks, outputs: Sequence[TickOutput], v: F64, omega: F64, bundle_sha256: str,
    tolerance: float = DETERMINISM_TOLERANCE,
) -> Determinism:
    """Tick by tick: the replay against the record, naming the first difference and why."""
    note = None
    if recorded.bundle_sha256 is not None and recorded.bundle_sha256 != bundle_sha256:
        note = f"the record was made with bundle manifest sha256 {recorded.bundle_sha256}, replayed with {bundle_sha256}"
    n = min(len(recorded.t), len(outputs))
    worst = 0.0
    first: Divergence | None = None
    for i in range(n):
        out = outputs[i]
        gap = max(abs(recorded.command[i][0] - v[i]), abs(recorded.command[i][1] - omega[i]))
        worst = max(worst, gap)
        if first is not None:
            continue
        why = ""
        obs = recorded.obs[i]
        if out.state.value != recorded.state[i]:
            why = f"state {recorded.state[i]} in the record, {out.state.value} in the replay"
        elif out.subtask != recorded.subtask[i]:
            why = f"subtask {recorded.subtask[i]} in the record, {out.subtask} in the replay"
        elif (obs is None) != (out.obs is None):
            why = f"observation {'none' if obs is None else 'present'} in the record, {'none' if out.obs is None else 'present'} in the replay"
        elif obs is not None and out.obs is not None and float(np.max(np.abs(np.asarray(obs) - out.obs))) > tolerance:
            k = int(np.argmax(np.abs(np.asarray(obs) - out.obs)))
            why = (
                f"different observation: {OBS_NAMES[k]} {obs[k]:.9g} in the record, {float(out.obs[k]):.9g} in the "
                "replay (different odometry reached the tick)"
            )
        elif gap > tolerance:
            why = (
                f"command ({recorded.command[i][0]:.9g}, {recorded.command[i][1]:.9g}) in the record, "
                f"({v[i]:.9g}, {omega[i]:.9g}) in the replay from the same observation (a different policy or bundle?)"
            )
        if why:
            first = Divergence(i, float(recorded.t[i]), why + _explain(recorded, i) + (f"; {note}" if note else ""))
    if first is None and len(recorded.t) != len(outputs):
        first = Divergence(
            n, float(recorded.t[n - 1]) if n else 0.0, f"the record has {len(recorded.t)} ticks, the replay {len(outputs)}"
        )
    return Determinism(n, worst, first, note)


@dataclass(frozen=True)
class ReplayResult:
    input: ReplayInput
    t: F64
    """Tick times (s from the first odometry message)."""
    v: F64
    omega: F64
    """Commands the runtime would have sent at each tick (0 when it stopped the robot)."""
    subtask: tuple[str | None, ...]
    state: tuple[str, ...]
    outputs: tuple[TickOutput, ...]
    events: tuple[dict[str, object], ...]
    final_state: MissionState
    result_reason: str
    outcomes: tuple[Any, ...]
    """`runtime.mission.SubtaskOutcome` of each attempt."""
    telemetry_used: int
    """Odometry messages released to the runtime."""
    comparison: CommandComparison | None
    determinism: Determinism | None
    timings: dict[str, object]


def tick_times(inp: ReplayInput, rate_hz: float) -> Iterator[float]:
    """The replay's ticks, one at a time: the record's own for a flight record, else k / rate over the bag.

    Generated, never listed: memory does not grow with the bag's time span (a long gap
    costs ticks only until the mission ends on stale telemetry).
    """
    if inp.ticks is not None:
        yield from inp.ticks.t.tolist()
        return
    end = float(inp.poses.t[-1])
    for k in range(math.floor(end * rate_hz + 1e-9) + 1):
        yield k / rate_hz


def replay(
    inp: ReplayInput,
    bundle: Any,
    *,
    recorder: TickRecorder | None = None,
    stale_after: float = 0.1,
    on_tick: Callable[[float, TickOutput], None] | None = None,
) -> ReplayResult:
    """Drive the runtime's tick over the bag (see the module docstring).

    A plain bag is replayed until the mission ends or the odometry does; a flight
    record over all its ticks. Its vehicle inputs, which a record does not hold,
    follow what it did: the vehicle counts as not ready where the record waited for
    the vehicle, and the operator's stop comes where the record was aborted.
    """
    timings = TickTimings()
    mission = build_mission(bundle, timings, MissionConfig())
    safety = SafetyMonitor(SafetyConfig(expected_mode=REPLAY_MODE, stale_after=stale_after))
    source = BagTelemetry(inp.poses)
    sink = CommandLog()
    tick = ControlTick(mission, safety, source, sink, timings, recorder)
    outputs: list[TickOutput] = []
    recorded = inp.ticks
    started = False
    for i, now in enumerate(tick_times(inp, bundle.control_hz)):
        state = recorded.state[i] if recorded is not None else None
        ready = state != MissionState.WAITING_FOR_VEHICLE.value
        if recorded is not None and not started:
            # The daemon's pre-flight audit holds the mission (SafetyMonitor.gate) before it starts, which
            # no telemetry shows: the replay holds where the record waited.
            safety.gate = "pre-flight (as in the record)" if state == MissionState.WAITING_FOR_LINK.value else None
        if recorded is not None and recorded.odom is not None:
            source.select(recorded.odom[i], now, ready=ready)  # the sample the record's tick used
        else:
            source.advance(now, ready=ready)
        if state == MissionState.ABORTED.value and not mission.state.terminal:
            out = tick.abort(now, "operator stop (as in the record)")
        else:
            out = tick(now)
        outputs.append(out)
        started = started or out.state is MissionState.EXECUTING
        if on_tick is not None:
            on_tick(now, out)
        if recorded is None and out.state.terminal:
            break
    t = np.asarray(sink.t, dtype=np.float64)
    v = np.asarray(sink.v, dtype=np.float64)
    omega = np.asarray(sink.omega, dtype=np.float64)
    subtasks = tuple(o.subtask if o.state is MissionState.EXECUTING else None for o in outputs)
    comparison = None
    if inp.commands is not None and recorded is None:
        comparison = compare_commands(inp.commands, t, v, omega, subtasks)
    return ReplayResult(
        input=inp, t=t, v=v, omega=omega, subtask=subtasks, state=tuple(o.state.value for o in outputs),
        outputs=tuple(outputs), events=tuple(e.as_dict() for o in outputs for e in o.events),
        final_state=mission.state, result_reason=mission.result_reason, outcomes=tuple(mission.outcomes),
        telemetry_used=source.released, comparison=comparison,
        determinism=None if recorded is None else check_determinism(recorded, outputs, v, omega, bundle_digest(bundle)),
        timings=timings.as_dict(),
    )


def bundle_digest(bundle: Any) -> str:
    """sha256 of the bundle's canonical manifest (which holds every model's sha256)."""
    return hashlib.sha256(bundle.manifest.dumps().encode("utf-8")).hexdigest()


def report(result: ReplayResult, bundle: Any) -> dict[str, Any]:
    """The replay as one JSON-able summary (what `vcrl replay --json` prints)."""
    inp = result.input
    return {
        "bag": str(inp.source),
        "format": inp.bag_format,
        "odom_topic": inp.odom_topic,
        "odometry_messages": len(inp.poses),
        "duration_s": float(inp.poses.t[-1]),
        "clock": inp.clock,
        "origin_ns": inp.origin_ns,
        "alignment": {"x": inp.transform.x, "y": inp.transform.y, "yaw": inp.transform.yaw},
        "bundle": str(bundle.source),
        "bundle_sha256": bundle_digest(bundle),
        "rate_hz": bundle.control_hz,
        "ticks": len(result.t),
        "telemetry_used": result.telemetry_used,
        "final_state": result.final_state.value,
        "reason": result.result_reason,
        "attempts": [o._asdict() for o in result.outcomes],
        "events": list(result.events),
        "commands": None if result.comparison is None else result.comparison.as_dict(),
        "determinism": None if result.determinism is None else result.determinism.as_dict(),
        "warnings": list(inp.warnings),
        "timings": result.timings,
    }


def replay_record_path(out: str | Path) -> Path:
    """Where `--out` writes, by its suffix (and `open_bag` reads every one of them back).

    `X.mcap` (`run.mcap`, `run.bag.mcap`) is one MCAP file at exactly that path, which
    viewers (Foxglove, PlotJuggler) open; any other name is a rosbag2 directory `X/`
    holding `X.mcap` and `metadata.yaml`, for `ros2 bag`. `.bag` and `.db3` are refused:
    they name ROS 1 and sqlite3 bags, which this output is not.
    """
    out = Path(out)
    if out.suffix in (".bag", ".db3"):
        msg = (
            f"{out}: a replay writes MCAP: expected a name ending in .mcap (one MCAP file) or without a "
            f"bag suffix (a rosbag2 directory), got {out.suffix}"
        )
        raise ReplayError(msg)
    if out.exists():
        msg = f"{out}: the replay output exists already; expected a new path"
        raise ReplayError(msg)
    return out


def open_replay_record(out: str | Path, inp: ReplayInput, bundle: Any) -> FlightRecorder:
    """A runtime `FlightRecorder` for the replay's output (`replay_record_path`), stamped on the input bag's clock.

    The replay's output is a flight record like the daemon's: /odom (the odometry the
    runtime used, in the site frame), /cmd_vel, /vcrl/events, /vcrl/diagnostics.
    """
    final = replay_record_path(out)
    # Replays run far faster than real time: written in this thread, a batch at a time (no drops).
    # The recorder applies the naming rule (runtime.record.staging_directory): X.mcap is one file.
    recorder = FlightRecorder(final, queue_size=1 << 22, background=False, clock_offset=inp.origin_ns / 1e9)
    recorder.open()
    # Provenance, in the shape of the daemon's notices (no from/to state).
    notice = {"from": None, "to": None, "subtask": None}
    recorder.event(0.0, {**notice, "reason": "replay", "detail": f"replay of {inp.source} ({inp.odom_topic}, clock {inp.clock})"})
    recorder.event(0.0, {**notice, "reason": BUNDLE_NOTICE, "detail": f"{bundle.source} manifest sha256 {bundle_digest(bundle)}"})
    return recorder
