"""Mission files: the site, the robot, the subtasks, the task, rates and budgets.

`load_mission(path)` reads a `vcrl.mission/1` YAML file into frozen records and
validates every field; an error names the file, the key path and the problem,
e.g. `missions/x.yaml: subtasks[3].exit.radius: must be > 0, got -1`. Unknown
keys are errors too (a typo must not silently fall back to a default).

This module checks the file's own consistency (types, ranges, references,
geometry of obstacles). Composability of the subtasks and compatibility with
the task are the HLM's definitions and are checked by `hlm` on top of this.
"""

from __future__ import annotations

import contextlib
import gc
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from vcrl.core.errors import ConfigError
from vcrl.core.jsonio import brief
from vcrl.core.regions import PoseRegion, wrap_angle

if TYPE_CHECKING:
    from types import ModuleType

MISSION_SCHEMA = "vcrl.mission/1"


class Pose(NamedTuple):
    """(x, y, psi) in the site frame (m, m, rad); built through `pose()` so psi is wrapped."""

    x: float
    y: float
    psi: float


def pose(x: float, y: float, psi: float) -> Pose:
    """A `Pose` with psi wrapped to (-pi, pi]."""
    return Pose(float(x), float(y), wrap_angle(float(psi)))


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle in the site frame (m)."""

    xmin: float
    xmax: float
    ymin: float
    ymax: float

    def vertices(self) -> tuple[tuple[float, float], ...]:
        return ((self.xmin, self.ymin), (self.xmax, self.ymin), (self.xmax, self.ymax), (self.xmin, self.ymax))


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle: a simple polygon (counter-clockwise vertices) extruded up."""

    name: str
    """Name from the mission file, used in collision reports."""
    kind: str
    """`building` or `barricade`."""
    vertices: tuple[tuple[float, float], ...]
    """Polygon vertices in the site frame (m), counter-clockwise, not closed."""
    height: float
    """Extrusion height (m), for the SIL world."""


@dataclass(frozen=True)
class GroundPatch:
    """Ground with other friction (e.g. loose gravel); modelled only in the SIL vehicle."""

    name: str
    vertices: tuple[tuple[float, float], ...]
    friction: float
    """Lateral friction coefficient of the patch (pybullet's default ground is 1.0)."""


@dataclass(frozen=True)
class GeodeticAnchor:
    """Where the site frame lies on the Earth, so the map lands on the real ground."""

    latitude: float
    """Latitude of the site origin (deg)."""
    longitude: float
    """Longitude of the site origin (deg)."""
    altitude: float
    """Altitude of the site origin (m, AMSL)."""
    rotation: float
    """Rotation of the site's +x axis from east, counter-clockwise (rad)."""


@dataclass(frozen=True)
class Site:
    bounds: Rect
    """The operating area; leaving it (by the footprint) is a collision."""
    obstacles: tuple[Obstacle, ...]
    ground_patches: tuple[GroundPatch, ...]
    anchor: GeodeticAnchor | None


@dataclass(frozen=True)
class Dynamics:
    """Low-fidelity actuator model: first-order lag with acceleration limits."""

    tau_v: float
    """Time constant of the forward-speed response (s)."""
    tau_omega: float
    """Time constant of the yaw-rate response (s)."""
    accel_max: float
    """Largest forward acceleration magnitude (m/s^2)."""
    alpha_max: float
    """Largest yaw acceleration magnitude (rad/s^2)."""


@dataclass(frozen=True)
class Robot:
    v_min: float
    v_max: float
    omega_min: float
    omega_max: float
    footprint_radius: float
    """Radius of the circle that bounds the robot's footprint (m)."""
    dynamics: Dynamics


@dataclass(frozen=True)
class Tolerance:
    radius: float
    """Position tolerance (m)."""
    heading: float
    """Heading tolerance, the half-width of the interval (rad)."""


@dataclass(frozen=True)
class SubtaskSpec:
    id: str
    start: str
    """Waypoint the entry region is centred on."""
    end: str
    """Waypoint the exit region is centred on; the subtask's goal pose."""
    entry: PoseRegion
    exit: PoseRegion
    max_duration: float
    """Longest the subtask may run before it counts as failed (s)."""

    @property
    def goal(self) -> Pose:
        return pose(self.exit.cx, self.exit.cy, self.exit.heading)


@dataclass(frozen=True)
class TaskSpec:
    initial: Pose
    goal: str
    """Waypoint of the target region."""
    target: PoseRegion
    """The target set: the exit tolerance around the goal waypoint."""
    delta: float
    """Allowed failure probability: the specification is P(reach target) >= 1 - delta."""
    confidence: float = 0.95
    """Confidence at which `vcrl train` certifies the specification (docs/certification.md)."""

    @property
    def threshold(self) -> float:
        return 1.0 - self.delta


@dataclass(frozen=True)
class Rates:
    control_hz: float
    """Rate the onboard runtime infers and commands at (Hz)."""
    decision_hz: float
    """Decision rate the policies are trained at in the low-fidelity simulator (Hz)."""


@dataclass(frozen=True)
class RewardWeights:
    success: float
    """Terminal reward on reaching the exit region."""
    collision: float
    """Terminal reward on a collision (negative)."""
    distance: float
    """Per-step penalty per metre of distance to the subtask goal."""
    heading: float
    """Per-step penalty per radian of heading error to the goal heading."""
    heading_change: float
    """Per-step penalty per radian of heading change since the last step."""


@dataclass(frozen=True)
class Budgets:
    initial_steps: int
    """Environment steps of the first training job of each subtask."""
    steps_per_round: int
    """Environment steps of each further training job."""
    max_steps: int
    """A subtask's training budget; past it the subtask is 'exhausted'."""
    estimation_rollouts: int
    """Rollouts per success estimate."""


@dataclass(frozen=True)
class MissionFile:
    path: Path
    name: str
    site: Site
    robot: Robot
    tolerances: tuple[Tolerance, Tolerance]
    """Default (entry, exit) tolerances."""
    waypoints: Mapping[str, Pose]
    subtasks: tuple[SubtaskSpec, ...]
    task: TaskSpec
    rates: Rates
    reward: RewardWeights
    training: Budgets

    def subtask(self, subtask_id: str) -> SubtaskSpec:
        for subtask in self.subtasks:
            if subtask.id == subtask_id:
                return subtask
        msg = f"{self.path}: subtasks: no subtask {brief(subtask_id)} (have {_names(s.id for s in self.subtasks)})"
        raise ConfigError(msg)


class _Reader:
    """Typed access to a parsed YAML tree that reports `<file>: <key path>: <problem>`."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> ConfigError:
        msg = f"{self.path}: {key}: {problem}"
        return ConfigError(msg)

    def mapping(self, node: object, key: str, required: Sequence[str], optional: Sequence[str] = ()) -> dict[str, Any]:
        if not isinstance(node, dict):
            raise self.fail(key, f"expected a mapping, got {type(node).__name__} {brief(node)}")
        allowed = set(required) | set(optional)
        for name in node:
            if name not in allowed:
                raise self.fail(_join(key, str(name)), f"unknown key (expected one of {', '.join(sorted(allowed))})")
        for name in required:
            if name not in node:
                raise self.fail(_join(key, name), "missing")
        return node

    def sequence(self, node: object, key: str) -> list[Any]:
        if not isinstance(node, list):
            raise self.fail(key, f"expected a list, got {type(node).__name__} {brief(node)}")
        return node

    def number(
        self,
        node: object,
        key: str,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
    ) -> float:
        if isinstance(node, bool) or not isinstance(node, int | float):
            raise self.fail(key, f"expected a number, got {type(node).__name__} {brief(node)}")
        value = float(node)
        if not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {brief(value)}")
        if gt is not None and not value > gt:
            raise self.fail(key, f"must be > {gt:g}, got {value:g}")
        if ge is not None and not value >= ge:
            raise self.fail(key, f"must be >= {ge:g}, got {value:g}")
        if lt is not None and not value < lt:
            raise self.fail(key, f"must be < {lt:g}, got {value:g}")
        if le is not None and not value <= le:
            raise self.fail(key, f"must be <= {le:g}, got {value:g}")
        return value

    def integer(self, node: object, key: str, *, ge: int) -> int:
        if isinstance(node, bool) or not isinstance(node, int):
            raise self.fail(key, f"expected an integer, got {type(node).__name__} {brief(node)}")
        if node < ge:
            raise self.fail(key, f"must be >= {ge}, got {node}")
        return node

    def string(self, node: object, key: str) -> str:
        if not isinstance(node, str) or not node:
            raise self.fail(key, f"expected a non-empty string, got {brief(node)}")
        return node


def _names(names: Iterable[str], limit: int = 10) -> str:
    """Up to `limit` names, comma separated, and how many more there are."""
    listed = list(names)
    shown = ", ".join(brief(str(n), 40) for n in listed[:limit])
    return shown + (f" and {len(listed) - limit} more" if len(listed) > limit else "")


def _join(key: str, name: str) -> str:
    name = name if len(name) <= 60 else name[:57] + "..."
    return f"{key}.{name}" if key else name


def load_mission(path: str | Path) -> MissionFile:
    """Read and validate a mission file."""
    path = Path(path)
    with _collector_paused():
        return parse_mission(read_mission_yaml(path), path)


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off while a mission's tree and records are built.

    They hold no reference cycles for it to find, and its passes over the growing tree took
    40% of the YAML load of a 5,000-subtask mission. The previous setting comes back after.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


MAX_MISSION_BYTES = 16 << 20
"""Largest mission file read (16 MiB; a 5,000-subtask mission is about 1 MiB)."""
MAX_YAML_DEPTH = 32
"""Deepest nesting of mappings and lists accepted in a mission file (the schema needs 5)."""


def _yaml() -> tuple[ModuleType, Any]:
    """PyYAML and its loader: libyaml's parser when PyYAML has it (ten times faster on a 5,000-subtask
    mission), else PyYAML's. Imported when a mission file is read, not with this module: the daemon
    reads only bundles (JSON) and so never loads PyYAML."""
    import yaml

    return yaml, getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _check_events(text: str) -> None:
    """Refuse aliases and deep nesting before anything is built, from the parser's event stream.

    Aliases are refused, not expanded: a few lines of `&a [*b, *b]` anchors grow
    exponentially when expanded (an "alias bomb"), and a mission file never needs them.
    The depth limit keeps the tree far from the interpreter's recursion limit.
    """
    yaml, loader = _yaml()
    depth = 0
    for event in yaml.parse(text, Loader=loader):
        mark: Any = event.start_mark
        if isinstance(event, yaml.AliasEvent):
            problem = f"alias *{event.anchor} (YAML anchors and aliases are not allowed in a mission file)"
            raise yaml.MarkedYAMLError(None, None, problem, mark)
        if isinstance(event, yaml.MappingStartEvent | yaml.SequenceStartEvent):
            depth += 1
            if depth > MAX_YAML_DEPTH:
                raise yaml.MarkedYAMLError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels", mark)
        elif isinstance(event, yaml.MappingEndEvent | yaml.SequenceEndEvent):
            depth -= 1


def read_mission_yaml(path: Path) -> object:
    """The YAML tree of a mission file, read within `MAX_MISSION_BYTES` and `MAX_YAML_DEPTH`, no aliases.

    Every failure is one `ConfigError` naming the file (and the line and column).
    """
    try:
        size = path.stat().st_size
        if size > MAX_MISSION_BYTES:
            msg = f"{path}: mission file: expected at most {MAX_MISSION_BYTES >> 20} MiB, got {size} bytes"
            raise ConfigError(msg)
        data = path.read_bytes()
    except OSError as exc:
        msg = f"{path}: cannot read the mission file: {exc.strerror or exc}"
        raise ConfigError(msg) from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        msg = f"{path}: not UTF-8 text: byte {data[exc.start]:#04x} at line {line}, column {column}"
        raise ConfigError(msg) from exc
    yaml, loader = _yaml()
    try:
        _check_events(text)
        return yaml.load(text, Loader=loader)  # a safe loader; aliases refused above
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        msg = f"{path}: not valid YAML{where}: {' '.join(str(problem).split())[:200]}"
        raise ConfigError(msg) from exc
    except RecursionError as exc:
        msg = f"{path}: not valid YAML: nested deeper than {MAX_YAML_DEPTH} levels"
        raise ConfigError(msg) from exc


def parse_mission(tree: object, path: Path) -> MissionFile:
    """Validate an already parsed mission tree (`path` is used in messages)."""
    r = _Reader(path)
    top = r.mapping(
        tree,
        "",
        required=("schema", "name", "site", "robot", "waypoints", "subtasks", "task", "rates"),
        optional=("tolerances", "reward", "training"),
    )
    schema = top["schema"]
    if schema != MISSION_SCHEMA:
        raise r.fail("schema", f"expected {MISSION_SCHEMA!r}, got {brief(schema)}")
    name = r.string(top["name"], "name")
    site = _site(r, top["site"])
    robot = _robot(r, top["robot"])
    tolerances = _tolerances(r, top.get("tolerances", {}))
    waypoints = _waypoints(r, top["waypoints"], site)
    subtasks = _subtasks(r, top["subtasks"], waypoints, tolerances)
    task = _task(r, top["task"], waypoints, tolerances[1], site)
    rates = _rates(r, top["rates"])
    reward = _reward(r, top.get("reward", {}))
    budgets = _budgets(r, top.get("training", {}))
    return MissionFile(
        path=path,
        name=name,
        site=site,
        robot=robot,
        tolerances=tolerances,
        waypoints=waypoints,
        subtasks=subtasks,
        task=task,
        rates=rates,
        reward=reward,
        training=budgets,
    )


def _rect(r: _Reader, node: object, key: str) -> Rect:
    m = r.mapping(node, key, required=("xmin", "xmax", "ymin", "ymax"))
    rect = Rect(*(r.number(m[k], f"{key}.{k}") for k in ("xmin", "xmax", "ymin", "ymax")))
    if not rect.xmin < rect.xmax:
        raise r.fail(f"{key}.xmax", f"must be > xmin ({rect.xmin:g}), got {rect.xmax:g}")
    if not rect.ymin < rect.ymax:
        raise r.fail(f"{key}.ymax", f"must be > ymin ({rect.ymin:g}), got {rect.ymax:g}")
    return rect


def _polygon(r: _Reader, node: Mapping[str, Any], key: str) -> tuple[tuple[float, float], ...]:
    """A `rect:` or a `polygon:` (list of [x, y]); returned counter-clockwise."""
    if ("rect" in node) == ("polygon" in node):
        raise r.fail(key, "expected exactly one of 'rect' or 'polygon'")
    if "rect" in node:
        return _rect(r, node["rect"], f"{key}.rect").vertices()
    points = r.sequence(node["polygon"], f"{key}.polygon")
    if len(points) < 3:
        raise r.fail(f"{key}.polygon", f"expected at least 3 vertices, got {len(points)}")
    vertices: list[tuple[float, float]] = []
    for i, point in enumerate(points):
        k = f"{key}.polygon[{i}]"
        pair = r.sequence(point, k)
        if len(pair) != 2:
            raise r.fail(k, f"expected [x, y], got {brief(point)}")
        vertices.append((r.number(pair[0], f"{k}[0]"), r.number(pair[1], f"{k}[1]")))
    area2 = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(vertices, vertices[1:] + vertices[:1], strict=True))
    if area2 == 0.0:
        raise r.fail(f"{key}.polygon", "has zero area")
    if area2 < 0.0:
        vertices.reverse()
    return tuple(vertices)


def _inside_bounds(vertices: Sequence[tuple[float, float]], bounds: Rect) -> bool:
    return all(bounds.xmin <= x <= bounds.xmax and bounds.ymin <= y <= bounds.ymax for x, y in vertices)


def _site(r: _Reader, node: object) -> Site:
    m = r.mapping(node, "site", required=("bounds",), optional=("buildings", "barricades", "ground_patches", "anchor"))
    bounds = _rect(r, m["bounds"], "site.bounds")
    obstacles: list[Obstacle] = []
    for kind, group in (("building", "buildings"), ("barricade", "barricades")):
        for i, item in enumerate(r.sequence(m.get(group, []), f"site.{group}")):
            key = f"site.{group}[{i}]"
            entry = r.mapping(item, key, required=("name",), optional=("rect", "polygon", "height"))
            vertices = _polygon(r, entry, key)
            if not _inside_bounds(vertices, bounds):
                raise r.fail(key, "lies (partly) outside site.bounds")
            height = r.number(entry.get("height", 3.0 if kind == "building" else 1.0), f"{key}.height", gt=0.0)
            obstacles.append(Obstacle(r.string(entry["name"], f"{key}.name"), kind, vertices, height))
    patches: list[GroundPatch] = []
    for i, item in enumerate(r.sequence(m.get("ground_patches", []), "site.ground_patches")):
        key = f"site.ground_patches[{i}]"
        entry = r.mapping(item, key, required=("name", "friction"), optional=("rect", "polygon"))
        vertices = _polygon(r, entry, key)
        friction = r.number(entry["friction"], f"{key}.friction", gt=0.0)
        patches.append(GroundPatch(r.string(entry["name"], f"{key}.name"), vertices, friction))
    anchor = None
    if "anchor" in m:
        a = r.mapping(m["anchor"], "site.anchor", required=("latitude", "longitude", "altitude"), optional=("rotation",))
        anchor = GeodeticAnchor(
            latitude=r.number(a["latitude"], "site.anchor.latitude", ge=-90.0, le=90.0),
            longitude=r.number(a["longitude"], "site.anchor.longitude", ge=-180.0, le=180.0),
            altitude=r.number(a["altitude"], "site.anchor.altitude"),
            rotation=r.number(a.get("rotation", 0.0), "site.anchor.rotation"),
        )
    return Site(bounds, tuple(obstacles), tuple(patches), anchor)


def _robot(r: _Reader, node: object) -> Robot:
    m = r.mapping(
        node, "robot", required=("v_min", "v_max", "omega_min", "omega_max", "footprint_radius", "dynamics")
    )
    v_min = r.number(m["v_min"], "robot.v_min")
    v_max = r.number(m["v_max"], "robot.v_max", gt=v_min)
    omega_min = r.number(m["omega_min"], "robot.omega_min")
    omega_max = r.number(m["omega_max"], "robot.omega_max", gt=omega_min)
    radius = r.number(m["footprint_radius"], "robot.footprint_radius", gt=0.0)
    d = r.mapping(m["dynamics"], "robot.dynamics", required=("tau_v", "tau_omega", "accel_max", "alpha_max"))
    dynamics = Dynamics(
        tau_v=r.number(d["tau_v"], "robot.dynamics.tau_v", ge=0.0),
        tau_omega=r.number(d["tau_omega"], "robot.dynamics.tau_omega", ge=0.0),
        accel_max=r.number(d["accel_max"], "robot.dynamics.accel_max", gt=0.0),
        alpha_max=r.number(d["alpha_max"], "robot.dynamics.alpha_max", gt=0.0),
    )
    return Robot(v_min, v_max, omega_min, omega_max, radius, dynamics)


def _tolerance(r: _Reader, node: object, key: str, default: Tolerance | None) -> Tolerance:
    if default is None:
        m = r.mapping(node, key, required=("radius", "heading"))
    else:
        m = r.mapping(node, key, required=(), optional=("radius", "heading"))
    radius = r.number(m.get("radius", default.radius if default else None), f"{key}.radius", gt=0.0)
    heading = r.number(m.get("heading", default.heading if default else None), f"{key}.heading", gt=0.0)
    return Tolerance(radius, heading)


# The reference case study's tolerances (paper, Sec. V).
DEFAULT_ENTRY = Tolerance(radius=3.0, heading=0.5)
DEFAULT_EXIT = Tolerance(radius=1.0, heading=0.4)


def _tolerances(r: _Reader, node: object) -> tuple[Tolerance, Tolerance]:
    m = r.mapping(node, "tolerances", required=(), optional=("entry", "exit"))
    entry = _tolerance(r, m.get("entry", {}), "tolerances.entry", DEFAULT_ENTRY)
    exit_ = _tolerance(r, m.get("exit", {}), "tolerances.exit", DEFAULT_EXIT)
    return entry, exit_


def _pose(r: _Reader, node: object, key: str) -> Pose:
    triple = r.sequence(node, key)
    if len(triple) != 3:
        raise r.fail(key, f"expected [x, y, heading], got {brief(node)}")
    x, y, psi = (r.number(v, f"{key}[{i}]") for i, v in enumerate(triple))
    return pose(x, y, psi)


def _waypoints(r: _Reader, node: object, site: Site) -> dict[str, Pose]:
    if not isinstance(node, dict) or not node:
        raise r.fail("waypoints", f"expected a non-empty mapping of name: [x, y, heading], got {brief(node)}")
    waypoints: dict[str, Pose] = {}
    for name, value in node.items():
        key = f"waypoints.{name}"
        where = _pose(r, value, key)
        b = site.bounds
        if not (b.xmin <= where.x <= b.xmax and b.ymin <= where.y <= b.ymax):
            raise r.fail(key, f"lies outside site.bounds ({where.x:g}, {where.y:g})")
        waypoints[str(name)] = where
    return waypoints


def _region(centre: Pose, tolerance: Tolerance) -> PoseRegion:
    return PoseRegion(centre.x, centre.y, tolerance.radius, centre.psi, tolerance.heading)


def _waypoint_ref(r: _Reader, node: object, key: str, waypoints: Mapping[str, Pose]) -> str:
    name = r.string(node, key)
    if name not in waypoints:
        raise r.fail(key, f"unknown waypoint {brief(name)} (have {_names(waypoints)})")
    return name


def _subtasks(
    r: _Reader, node: object, waypoints: Mapping[str, Pose], tolerances: tuple[Tolerance, Tolerance]
) -> tuple[SubtaskSpec, ...]:
    items = r.sequence(node, "subtasks")
    if not items:
        raise r.fail("subtasks", "expected at least one subtask")
    subtasks: list[SubtaskSpec] = []
    seen: set[str] = set()
    for i, item in enumerate(items):
        key = f"subtasks[{i}]"
        m = r.mapping(item, key, required=("id", "from", "to", "max_duration"), optional=("entry", "exit"))
        subtask_id = r.string(m["id"], f"{key}.id")
        if subtask_id in seen:
            raise r.fail(f"{key}.id", f"duplicate subtask id {brief(subtask_id)}")
        seen.add(subtask_id)
        start = _waypoint_ref(r, m["from"], f"{key}.from", waypoints)
        end = _waypoint_ref(r, m["to"], f"{key}.to", waypoints)
        if start == end:
            raise r.fail(f"{key}.to", f"must differ from 'from', got {brief(end)} for both")
        entry_tol = _tolerance(r, m.get("entry", {}), f"{key}.entry", tolerances[0])
        exit_tol = _tolerance(r, m.get("exit", {}), f"{key}.exit", tolerances[1])
        max_duration = r.number(m["max_duration"], f"{key}.max_duration", gt=0.0)
        subtasks.append(
            SubtaskSpec(
                id=subtask_id,
                start=start,
                end=end,
                entry=_region(waypoints[start], entry_tol),
                exit=_region(waypoints[end], exit_tol),
                max_duration=max_duration,
            )
        )
    return tuple(subtasks)


def _task(r: _Reader, node: object, waypoints: Mapping[str, Pose], exit_tol: Tolerance, site: Site) -> TaskSpec:
    m = r.mapping(node, "task", required=("initial", "goal", "delta"), optional=("confidence",))
    initial_node = m["initial"]
    if isinstance(initial_node, str):
        initial = waypoints[_waypoint_ref(r, initial_node, "task.initial", waypoints)]
    else:
        initial = _pose(r, initial_node, "task.initial")
    goal = _waypoint_ref(r, m["goal"], "task.goal", waypoints)
    delta = r.number(m["delta"], "task.delta", ge=0.0, lt=1.0)
    confidence = r.number(m.get("confidence", 0.95), "task.confidence", gt=0.0, lt=1.0)
    return TaskSpec(
        initial=initial, goal=goal, target=_region(waypoints[goal], exit_tol), delta=delta, confidence=confidence
    )


def _rates(r: _Reader, node: object) -> Rates:
    m = r.mapping(node, "rates", required=("control_hz",), optional=("decision_hz",))
    control = r.number(m["control_hz"], "rates.control_hz", gt=0.0, le=1000.0)
    decision = r.number(m.get("decision_hz", control), "rates.decision_hz", gt=0.0, le=control)
    return Rates(control, decision)


def _reward(r: _Reader, node: object) -> RewardWeights:
    names = ("success", "collision", "distance", "heading", "heading_change")
    defaults = RewardWeights(success=5.0, collision=-20.0, distance=0.01, heading=0.01, heading_change=0.05)
    m = r.mapping(node, "reward", required=(), optional=names)
    values = {n: r.number(m.get(n, getattr(defaults, n)), f"reward.{n}") for n in names}
    for n in ("distance", "heading", "heading_change"):
        if values[n] < 0.0:
            raise r.fail(f"reward.{n}", f"must be >= 0 (a penalty weight), got {values[n]:g}")
    return RewardWeights(**values)


def _budgets(r: _Reader, node: object) -> Budgets:
    names = ("initial_steps", "steps_per_round", "max_steps", "estimation_rollouts")
    defaults = Budgets(initial_steps=100_000, steps_per_round=50_000, max_steps=400_000, estimation_rollouts=100)
    m = r.mapping(node, "training", required=(), optional=names)
    values = {n: r.integer(m.get(n, getattr(defaults, n)), f"training.{n}", ge=1) for n in names}
    if values["max_steps"] < values["initial_steps"]:
        raise r.fail("training.max_steps", f"must be >= initial_steps ({values['initial_steps']}), got {values['max_steps']}")
    return Budgets(**values)
