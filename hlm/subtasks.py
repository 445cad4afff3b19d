"""Subtasks, the task, and the paper's exact checks: composable, compatible with the task.

A region is any object offering exact `contains(x, y, psi)`, `subset_of(other)` and
`disjoint_from(other)` (the `Region` Protocol), so `runtime.regions.PoseRegion` plugs in
without `hlm` importing `runtime`. When a region also exposes the disk-times-heading
attributes (`cx, cy, radius, heading, half_width`), error messages carry witness poses:
one in both regions, and one of the exit outside the entry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeGuard

from vcrl.core.jsonio import brief
from vcrl.hlm.errors import CompatibilityError, CompositionError

Pose = tuple[float, float, float]


class Region(Protocol):
    """A set of poses (x, y, psi) with exact membership, inclusion and disjointness."""

    def contains(self, x: float, y: float, psi: float) -> bool: ...

    def subset_of(self, other: Any) -> bool: ...

    def disjoint_from(self, other: Any) -> bool: ...


class DiskHeadingRegion(Region, Protocol):
    """A region that is a disk of positions times a heading interval: witness poses in errors, the entry index."""

    cx: float
    cy: float
    radius: float
    heading: float
    half_width: float


def is_disk(region: object) -> TypeGuard[DiskHeadingRegion]:
    """What `isinstance` against a runtime-checkable `DiskHeadingRegion` tests (the attributes are there),
    at a hundredth of its cost: typing's Protocol check took ~60 us a call, 3 s of a 5,000-subtask plan."""
    return (
        hasattr(region, "cx") and hasattr(region, "cy") and hasattr(region, "radius")
        and hasattr(region, "heading") and hasattr(region, "half_width")
    )


@dataclass(frozen=True)
class Subtask:
    """A subtask: run its policy from its entry region until it reaches its exit region."""

    id: str
    entry: Region
    exit: Region
    max_duration: float
    """Longest the subtask may run before it counts as failed (s)."""


@dataclass(frozen=True)
class Task:
    """Reach `target` from `initial` with probability at least 1 - delta."""

    initial: Pose
    target: Region
    delta: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.delta <= 1.0:
            msg = f"task.delta: expected a probability in [0, 1], got {brief(self.delta)}"
            raise CompatibilityError(msg)

    @property
    def threshold(self) -> float:
        return 1.0 - self.delta


def _wrap(angle: float) -> float:
    wrapped = math.fmod(angle + math.pi, 2.0 * math.pi)
    if wrapped <= 0.0:
        wrapped += 2.0 * math.pi
    return wrapped - math.pi


def _pose_text(pose: Pose) -> str:
    # Full precision: a witness near a boundary must still be one once read back.
    return f"({float(pose[0])!r}, {float(pose[1])!r}, {float(pose[2])!r})"


def _common_pose(a: DiskHeadingRegion, b: DiskHeadingRegion) -> Pose:
    """A pose in both regions, assuming they are not disjoint."""
    dx, dy = b.cx - a.cx, b.cy - a.cy
    distance = math.hypot(dx, dy)
    # Along the segment between the centres, in the middle of the stretch both disks cover.
    lo, hi = max(0.0, distance - b.radius), min(a.radius, distance)
    t = 0.5 * (lo + hi)
    ux, uy = (dx / distance, dy / distance) if distance > 0.0 else (1.0, 0.0)
    wa, wb = min(a.half_width, math.pi), min(b.half_width, math.pi)
    if wa >= math.pi:
        psi = b.heading
    elif wb >= math.pi:
        psi = a.heading
    else:
        offset = _wrap(b.heading - a.heading)
        psi = a.heading + 0.5 * (max(-wa, offset - wb) + min(wa, offset + wb))
    return (a.cx + t * ux, a.cy + t * uy, _wrap(psi))


def _pose_outside(a: DiskHeadingRegion, b: DiskHeadingRegion) -> Pose:
    """A pose of `a` that is not in `b`, assuming `a` is not a subset of `b`.

    It sits half the excess inside a's boundary, so rounding cannot push it out of `a`.
    """
    dx, dy = a.cx - b.cx, a.cy - b.cy
    distance = math.hypot(dx, dy)
    excess = distance + a.radius - b.radius
    if excess > 0.0:
        ux, uy = (dx / distance, dy / distance) if distance > 0.0 else (1.0, 0.0)
        reach = max(0.0, a.radius - 0.5 * excess)
        return (a.cx + reach * ux, a.cy + reach * uy, a.heading)
    # The disk is inside: the heading interval sticks out. b's opposite heading if `a` has it,
    # else towards the end of a's interval that is farther from b's centre heading.
    opposite = _wrap(b.heading + math.pi)
    if abs(_wrap(opposite - a.heading)) <= min(a.half_width, math.pi):
        return (a.cx, a.cy, opposite)
    offset = _wrap(a.heading - b.heading)
    side = 1.0 if offset >= 0.0 else -1.0
    turn = a.half_width - 0.5 * (abs(offset) + a.half_width - b.half_width)
    return (a.cx, a.cy, _wrap(a.heading + side * turn))


def overlap_witnesses(a: Region, b: Region) -> str:
    """' (pose in both: ..., pose of the first outside the second: ...)', or '' without geometry.

    Each witness is checked with `contains`, so a message never shows a wrong pose.
    """
    if not (is_disk(a) and is_disk(b)):
        return ""
    parts = []
    both = _common_pose(a, b)
    if a.contains(*both) and b.contains(*both):
        parts.append(f"pose in both: {_pose_text(both)}")
    outside = _pose_outside(a, b)
    if a.contains(*outside) and not b.contains(*outside):
        parts.append(f"pose of the first outside the second: {_pose_text(outside)}")
    return f" ({'; '.join(parts)})" if parts else ""


def _check_ids(subtasks: Sequence[Subtask]) -> None:
    seen: set[str] = set()
    for subtask in subtasks:
        if subtask.id in seen:
            msg = f"subtasks: duplicate subtask id {brief(subtask.id)}"
            raise CompositionError(msg)
        seen.add(subtask.id)


class EntryIndex:
    """The entry regions of some subtasks, indexed so `near(region)` finds those that may meet it.

    Disk-and-heading regions go into a uniform grid of their bounding squares (cell size
    the median entry diameter), so a query costs the entries near it, not all of them:
    the composability check is near-linear instead of quadratic. An entry that `near`
    does not return lies farther from the region than their two radii (with a margin far
    above rounding), so it is disjoint from it, and the region is no subset of it.
    Regions of other kinds are always returned, so the exact checks stay the judge.
    """

    MAX_CELLS = 4096
    """An entry covering more grid cells than this is kept in a list every query returns."""

    def __init__(self, subtasks: Sequence[Subtask]) -> None:
        self._subtasks = list(subtasks)
        disks = [s.entry for s in self._subtasks if is_disk(s.entry)]
        self._always: list[int] = [k for k, s in enumerate(self._subtasks) if not is_disk(s.entry)]
        diameters = sorted(2.0 * float(entry.radius) for entry in disks)
        self._cell = diameters[len(diameters) // 2] if diameters else 1.0
        self._grid: dict[tuple[int, int], list[int]] = {}
        for k, subtask in enumerate(self._subtasks):
            entry = subtask.entry
            if not is_disk(entry):
                continue
            cells = self._cells(entry)
            if cells is None:
                self._always.append(k)
                continue
            for cell in cells:
                self._grid.setdefault(cell, []).append(k)

    def _span(self, centre: float, radius: float) -> tuple[int, int]:
        margin = 1e-9 * (1.0 + abs(centre) + radius)
        return math.floor((centre - radius - margin) / self._cell), math.floor((centre + radius + margin) / self._cell)

    def _cells(self, region: DiskHeadingRegion) -> list[tuple[int, int]] | None:
        x0, x1 = self._span(float(region.cx), float(region.radius))
        y0, y1 = self._span(float(region.cy), float(region.radius))
        if (x1 - x0 + 1) * (y1 - y0 + 1) > self.MAX_CELLS:
            return None
        return [(i, j) for i in range(x0, x1 + 1) for j in range(y0, y1 + 1)]

    def near(self, region: Region) -> list[Subtask]:
        """The subtasks (in their order) whose entry may share a pose with `region`."""
        if not is_disk(region):
            return list(self._subtasks)
        cells = self._cells(region)
        if cells is None:
            return list(self._subtasks)
        found = set(self._always)
        for cell in cells:
            found.update(self._grid.get(cell, ()))
        return [self._subtasks[k] for k in sorted(found)]


def check_composable(subtasks: Sequence[Subtask], index: EntryIndex | None = None) -> None:
    """Every exit region lies inside or is disjoint from every entry region (its own included).

    Raises `CompositionError` naming both subtasks and the overlap found. Only the
    entries near each exit are checked (`EntryIndex`): the others are disjoint from it.
    """
    _check_ids(subtasks)
    index = index or EntryIndex(subtasks)
    for first in subtasks:
        for second in index.near(first.exit):
            if first.exit.subset_of(second.entry) or first.exit.disjoint_from(second.entry):
                continue
            msg = (
                f"subtasks are not composable: the exit region of {brief(first.id)} overlaps the entry region "
                f"of {brief(second.id)} without lying inside it{overlap_witnesses(first.exit, second.entry)}"
            )
            raise CompositionError(msg)


def same_region(a: Region, b: Region) -> bool:
    return bool(a.subset_of(b) and b.subset_of(a))


def check_compatible(subtasks: Sequence[Subtask], task: Task) -> None:
    """The paper's three conditions: the initial pose is in some entry region, some exit region
    equals the target, and every other exit region is disjoint from the target.

    Raises `CompatibilityError` naming the subtask(s) and the target.
    """
    _check_ids(subtasks)
    x, y, psi = task.initial
    if task.target.contains(x, y, psi):
        msg = f"task: the initial pose {_pose_text(task.initial)} already lies in the target region"
        raise CompatibilityError(msg)
    if not any(s.entry.contains(x, y, psi) for s in subtasks):
        msg = f"task: the initial pose {_pose_text(task.initial)} lies in no subtask's entry region"
        raise CompatibilityError(msg)
    finishing = [s.id for s in subtasks if same_region(s.exit, task.target)]
    if not finishing:
        msg = "task: no subtask's exit region equals the target region (missing goal)"
        raise CompatibilityError(msg)
    for subtask in subtasks:
        if subtask.id in finishing or subtask.exit.disjoint_from(task.target):
            continue
        msg = (
            f"subtasks are not compatible with the task: the exit region of {brief(subtask.id)} overlaps the "
            f"target region (the exit region of {brief(finishing[0])}) without equalling it"
            f"{overlap_witnesses(subtask.exit, task.target)}"
        )
        raise CompatibilityError(msg)
