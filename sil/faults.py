"""Faults the vehicle can inject, and what it measures about the runtime's reaction.

Kinds (a spec string is `KIND@T[+D][=VALUE]`, T and D in vehicle seconds; over the
control socket the same fields come as JSON, and `"after": "motion"` counts T from the
first accepted motion command instead of from boot, so a fault lands at the same moment
of the mission however fast the vehicle runs):
- `freeze@T+D`: the state streams (ATTITUDE, LOCAL_POSITION_NED, ODOMETRY,
  GLOBAL_POSITION_INT) stop for D s; heartbeats and replies go on.
- `stuck@T+D`: the state streams go on at their rates but repeat the last sample,
  time stamp and all (a hung estimator behind a live link).
- `nan@T+D`: the float state messages carry NaN (fresh time stamps);
  GLOBAL_POSITION_INT, all integers, is not sent meanwhile.
- `cut@T+D`: the link is down both ways (everything in flight is lost too).
- `loss@T+D=P`: extra loss probability P both ways.
- `mode@T=NAME`: the autopilot switches to mode NAME (as a pilot's RC switch would).

For every fault the vehicle records when it began and when the first zero-velocity
command arrived after it (and any motion command that arrived after that while the
fault lasted): the stop latency of issue 8's fault matrix.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

from vcrl.sil.errors import SilError

KINDS = ("freeze", "stuck", "nan", "cut", "loss", "mode")
_NEEDS_DURATION = ("freeze", "stuck", "nan", "cut", "loss")
_SPEC = re.compile(r"^(?P<kind>[a-z]+)(?:@(?P<at>[^+=]+))?(?:\+(?P<duration>[^=]+))?(?:=(?P<value>.+))?$")
TIME_EPS = 1e-9
"""Seconds by which a step time may miss a fault's start or end and still be it: step times are
`steps / physics_hz` in floats, so 1.5 s can be a hair below the 360th step of 240 Hz."""
ZERO_SPEED = 1e-6
"""A command whose speed and yaw rate are both below this (m/s, rad/s) is a stop."""


class TelemetryState(Enum):
    """What the state streams do at a moment."""

    NORMAL = "normal"
    SILENT = "silent"
    STUCK = "stuck"
    NAN = "nan"


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    at: float | None
    """Start in vehicle time (s); None starts it when it is scheduled."""
    duration: float = 0.0
    value: str | None = None
    """The mode name (mode) or the loss probability as text (loss)."""
    after: str | None = None
    """None: `at` is vehicle time; `motion`: seconds after the first accepted motion command."""


ANCHORS = ("motion",)


class SpecParts(NamedTuple):
    """The fields of a `KIND@T[+D][=VALUE]` spec, T and D still unchecked."""

    kind: str
    at: float | None
    duration: float | None
    value: str | None


def split_spec(text: str, where: str) -> SpecParts:
    """The one grammar of fault specs, `KIND@T[+D][=VALUE]` (the vehicle's `--fault` and `vcrl sil --faults`)."""
    m = _SPEC.match(text.strip())
    if m is None:
        msg = f"{where}: expected KIND@T[+D][=VALUE], got {text.strip()!r}"
        raise SilError(msg)

    def number(name: str) -> float | None:
        raw = m.group(name)
        if raw is None:
            return None
        try:
            return float(raw)
        except ValueError:
            msg = f"{where}: {name}: expected a number of seconds, got {raw!r}"
            raise SilError(msg) from None

    return SpecParts(m.group("kind"), number("at"), number("duration"), m.group("value"))


def make_fault(
    kind: str, at: float | None, duration: float | None, value: str | None, where: str, after: str | None = None
) -> FaultSpec:
    """Validate one fault's fields; `where` names the source in messages (`--fault`, `control`)."""
    if after is not None and after not in ANCHORS:
        msg = f"{where}: after: expected one of {', '.join(ANCHORS)} or none, got {after!r}"
        raise SilError(msg)
    if kind not in KINDS:
        msg = f"{where}: kind: expected one of {', '.join(KINDS)}, got {kind!r}"
        raise SilError(msg)
    if at is not None and not (math.isfinite(at) and at >= 0.0):
        msg = f"{where}: at: expected a time >= 0 (s), got {at!r}"
        raise SilError(msg)
    if kind in _NEEDS_DURATION:
        if duration is None or not (math.isfinite(duration) and duration > 0.0):
            msg = f"{where}: duration: expected > 0 s for {kind}, got {duration!r}"
            raise SilError(msg)
    elif duration:
        msg = f"{where}: duration: {kind} takes none, got {duration!r}"
        raise SilError(msg)
    if kind == "loss":
        try:
            p = float(value) if value is not None else math.nan
        except ValueError:
            p = math.nan
        if not 0.0 <= p <= 1.0:
            msg = f"{where}: value: expected a loss probability in [0, 1], got {value!r}"
            raise SilError(msg)
    if kind == "mode" and not value:
        msg = f"{where}: value: expected a mode name (e.g. HOLD), got {value!r}"
        raise SilError(msg)
    return FaultSpec(kind, at, duration or 0.0, value, after)


def parse_fault(text: str) -> FaultSpec:
    """Parse `KIND@T[+D][=VALUE]` (e.g. `freeze@10+2`, `loss@0+30=0.5`, `mode@8=HOLD`)."""
    where = f"--fault {text.strip()}"
    return make_fault(*split_spec(text, where), where)


@dataclass
class FaultRecord:
    """One fault as it happened."""

    id: int
    spec: FaultSpec
    start: float
    """Vehicle time it began (s)."""
    end: float
    """Vehicle time it ends (s); equal to start for instantaneous faults."""
    start_wall: float | None = None
    first_zero_command: float | None = None
    """Vehicle time the first zero-velocity command arrived after the start (s)."""
    motion_after_stop: int = 0
    """Motion commands that arrived after that first stop while the fault lasted."""
    commands_during: int = 0
    """Commands of any kind that arrived while the fault lasted."""
    started: bool = field(default=False, repr=False)

    @property
    def stop_latency(self) -> float | None:
        return None if self.first_zero_command is None else self.first_zero_command - self.start

    def active(self, now: float) -> bool:
        return self.started and self.start - TIME_EPS <= now < self.end - TIME_EPS

    def as_dict(self) -> dict[str, object]:
        return {
            "id": self.id,
            "kind": self.spec.kind,
            "value": self.spec.value,
            "start": self.start,
            "end": self.end,
            "start_wall": self.start_wall,
            "first_zero_command": self.first_zero_command,
            "stop_latency": self.stop_latency,
            "motion_after_stop": self.motion_after_stop,
            "commands_during": self.commands_during,
        }


class FaultBoard:
    """The scheduled and past faults of one run."""

    def __init__(self) -> None:
        self.records: list[FaultRecord] = []
        self.motion: float | None = None
        """Vehicle time of the first accepted motion command (the `motion` anchor), None before."""

    def when(self, at: float | None, after: str | None, now: float) -> float | None:
        """The vehicle time of `at` (s) counted from boot or from the anchor; None while the anchor is to come."""
        if after is None:
            return now if at is None else max(at, now)
        if self.motion is None:
            return None
        return max(self.motion + (at or 0.0), now)

    def schedule(self, spec: FaultSpec, now: float) -> FaultRecord:
        start = self.when(spec.at, spec.after, now)
        begin = math.inf if start is None else start
        record = FaultRecord(len(self.records) + 1, spec, begin, begin + spec.duration)
        self.records.append(record)
        return record

    def anchor_motion(self, now: float) -> None:
        """The first accepted motion command arrived: place the faults that count from it."""
        if self.motion is not None:
            return
        self.motion = now
        for r in self.records:
            if r.spec.after == "motion" and not r.started:
                r.start = self.motion + (r.spec.at or 0.0)
                r.end = r.start + r.spec.duration

    def starting(self, now: float, wall: float) -> list[FaultRecord]:
        """Faults that begin at or before now and have not begun yet (marks them begun)."""
        begun = []
        for record in self.records:
            if not record.started and record.start - TIME_EPS <= now:
                record.started = True
                record.start_wall = wall
                begun.append(record)
        return begun

    def _active(self, now: float, kind: str) -> bool:
        return any(r.spec.kind == kind and r.active(now) for r in self.records)

    def telemetry(self, now: float) -> TelemetryState:
        if not self.records:
            return TelemetryState.NORMAL
        if self._active(now, "freeze"):
            return TelemetryState.SILENT
        if self._active(now, "nan"):
            return TelemetryState.NAN
        if self._active(now, "stuck"):
            return TelemetryState.STUCK
        return TelemetryState.NORMAL

    def link_cut(self, now: float) -> bool:
        return self._active(now, "cut")

    def extra_loss(self, now: float) -> float:
        keep = 1.0
        for r in self.records:
            if r.spec.kind == "loss" and r.active(now):
                keep *= 1.0 - float(r.spec.value or 0.0)
        return 1.0 - keep

    def note_command(self, now: float, speed: float, yaw_rate: float) -> list[FaultRecord]:
        """Account a motion command that arrived at now; returns the faults it is the first stop after."""
        is_stop = abs(speed) < ZERO_SPEED and abs(yaw_rate) < ZERO_SPEED
        firsts = []
        for r in self.records:
            if not r.started or now < r.start - TIME_EPS:
                continue
            if now < r.end - TIME_EPS:
                r.commands_during += 1
            if r.first_zero_command is None:
                if is_stop:
                    r.first_zero_command = now
                    firsts.append(r)
            elif not is_stop and now < r.end - TIME_EPS:
                r.motion_after_stop += 1
        return firsts
