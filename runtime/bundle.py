"""Bundles: what `vcrl export` writes and the onboard runtime loads.

A bundle is a directory, or one `.tar`, `.tar.gz`/`.tgz` or `.zip` archive of
it (files at the archive's root or in one top-level directory), holding
`manifest.json` (schema and checks: `core.manifest`), one `.onnx` file per
subtask the meta-policy uses, and optionally `manifest.sig`, an Ed25519
signature of the manifest (`runtime.authenticity`).

`load_bundle` verifies everything before it returns: the manifest
(`core.manifest.check_manifest`), the files present and nothing stray, every
sha256, each model's inputs, outputs and `vcrl.*` metadata against the manifest
(`core.manifest.metadata_problems`, the check `vcrl verify` applies too), a
forward pass at probe observations that must give finite actions within the
bounds, and the measured worst-case cost of a tick (inference and the site
check over every obstacle vertex), which must fit the control period. The
first problem raises `BundleError` naming the file and the field. Models are
loaded from the same bytes that were hashed, and archives are read in memory,
never extracted, so there is nothing to traverse out of and no window between
checking a file and loading it.
"""

from __future__ import annotations

import functools
import hashlib
import math
import stat
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import numpy.typing as npt

from vcrl.core.errors import BundleError, ConfigError, RuntimeFault
from vcrl.core.jsonio import loads_json
from vcrl.core.manifest import (
    BUNDLE_SCHEMA,
    MANIFEST_NAME,
    META_OBS_VERSION,
    META_SUBTASK_ID,
    MODEL_SUFFIX,
    ActionSpec,
    BundleSite,
    Guarantee,
    HlmPlan,
    Manifest,
    MissionSubset,
    ObservationSpec,
    SubtaskRecord,
    TaskSubset,
    check_manifest,
    metadata_problems,
    region_to_json,
    statistics_problems,
    utc_now,
    write_manifest,
)
from vcrl.core.observation import observe
from vcrl.core.policy_metadata import PolicyMetadata
from vcrl.core.regions import PoseRegion, circle_touches_polygon
from vcrl.runtime.policy import Policy

if TYPE_CHECKING:  # cryptography (OpenSSL, ~10 MB resident) is loaded only for --trust
    from vcrl.runtime.authenticity import TrustedKey

__all__ = [  # the manifest's records, re-exported: the loader's callers need both
    "BUNDLE_SCHEMA",
    "MANIFEST_NAME",
    "META_OBS_VERSION",
    "META_SUBTASK_ID",
    "MODEL_SUFFIX",
    "ActionSpec",
    "Bundle",
    "BundleFiles",
    "BundleSite",
    "Guarantee",
    "HlmPlan",
    "Manifest",
    "MissionSubset",
    "ObservationSpec",
    "SubtaskRecord",
    "TaskSubset",
    "TickCost",
    "check_manifest",
    "load_bundle",
    "measure_tick_cost",
    "probe_observations",
    "read_bundle_files",
    "region_to_json",
    "utc_now",
    "write_manifest",
]

# An archive larger than this is not a bundle (a few 2x64 actors are ~30 kB each).
MAX_ARCHIVE_BYTES = 256 * 2**20
SIGNATURE_NAME = "manifest.sig"
"""Ed25519 signature of manifest.json's bytes (runtime.authenticity), when the bundle is signed."""
TICK_BUDGET = 0.5
"""Share of the control period the measured worst-case tick work may take (the rest: the link, the
record, the scheduler, and a margin for a loaded machine)."""
TICK_OVERHEAD = 150e-6
"""What a tick costs besides inference and the site check (parse, safety, observation, send; measured
p99 on the reference machine, benchmarks/bench_tick.py)."""
COST_REPEATS = 30


# --- reading a bundle's files -----------------------------------------------------------------


@dataclass(frozen=True)
class BundleFiles:
    source: Path
    contents: Mapping[str, bytes]
    """Top-level file name -> bytes (only manifest.json and *.onnx are read)."""
    describe: Callable[[str], str]
    """File name -> how errors name it."""


def _wanted(name: str) -> bool:
    return name in (MANIFEST_NAME, SIGNATURE_NAME) or name.endswith(MODEL_SUFFIX)


def _read_directory(path: Path) -> BundleFiles:
    """The wanted files of a bundle directory: regular files only (a symbolic link could point anywhere
    outside the bundle), each sized before it is read, within the same total as an archive."""
    contents: dict[str, bytes] = {}
    total = 0
    for entry in sorted(path.iterdir()):
        if not _wanted(entry.name):
            continue
        info = entry.lstat()
        if stat.S_ISLNK(info.st_mode) or not stat.S_ISREG(info.st_mode):
            kind = "a symbolic link" if stat.S_ISLNK(info.st_mode) else "not a regular file"
            msg = f"{entry}: expected a regular file inside the bundle, got {kind}"
            raise BundleError(msg)
        total += info.st_size
        if total > MAX_ARCHIVE_BYTES:
            msg = f"{path}: size: expected at most {MAX_ARCHIVE_BYTES} bytes of manifest and models, got more"
            raise BundleError(msg)
        with open(entry, "rb") as stream:  # no more than was sized: a file growing meanwhile is cut, then fails its hash
            contents[entry.name] = stream.read(info.st_size)
    return BundleFiles(path, contents, lambda name: str(path / name))


def _member_name(archive: Path, name: str) -> PurePosixPath:
    member = PurePosixPath(name)
    if member.is_absolute() or ".." in member.parts or "\\" in name or not member.parts:
        msg = f"{archive}: member {name!r}: expected a relative path inside the bundle, got a path that leaves it"
        raise BundleError(msg)
    return member


def _zip_members(path: Path) -> Iterator[tuple[str, int, Callable[[], bytes]]]:
    import zipfile

    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if info.is_dir():
                continue
            if stat.S_ISLNK(info.external_attr >> 16):
                msg = f"{path}: member {info.filename!r}: expected a regular file, got a symbolic link"
                raise BundleError(msg)
            yield info.filename, info.file_size, functools.partial(archive.read, info)


def _tar_members(path: Path) -> Iterator[tuple[str, int, Callable[[], bytes]]]:
    import tarfile

    with tarfile.open(path, "r:*") as archive:
        for info in archive:
            if info.isdir():
                continue
            if not info.isfile():
                msg = f"{path}: member {info.name!r}: expected a regular file, got a link or device"
                raise BundleError(msg)
            extracted = archive.extractfile(info)
            assert extracted is not None  # a regular file always has data
            yield info.name, info.size, extracted.read


def _archive_members(path: Path) -> dict[PurePosixPath, bytes]:
    """The manifest and models in an archive, read in memory (nothing is extracted to disk).

    tarfile and zipfile (with the compressors they pull in) are imported only
    here: most robots load a directory, and the daemon's memory is budgeted.
    """
    import lzma
    import tarfile
    import zipfile
    import zlib

    members: dict[PurePosixPath, bytes] = {}
    total = 0
    try:
        for filename, size, read in (_zip_members if path.name.endswith(".zip") else _tar_members)(path):
            name = _member_name(path, filename)
            total += size
            if total > MAX_ARCHIVE_BYTES:
                msg = f"{path}: size: expected at most {MAX_ARCHIVE_BYTES} bytes unpacked, got more"
                raise BundleError(msg)
            if _wanted(name.name):
                members[name] = read()
    except (OSError, tarfile.TarError, zipfile.BadZipFile, EOFError, zlib.error, lzma.LZMAError) as exc:
        msg = f"{path}: not a readable bundle archive: {exc}"
        raise BundleError(msg) from exc
    return members


def _read_archive(path: Path) -> BundleFiles:
    members = _archive_members(path)
    top_level = {n.parts[0] for n in members if len(n.parts) > 1}
    if PurePosixPath(MANIFEST_NAME) not in members and len(top_level) == 1:
        root = PurePosixPath(top_level.pop())
    else:
        root = PurePosixPath()
    contents = {n.name: data for n, data in members.items() if n.parent == root}

    def describe(name: str) -> str:
        return f"{path}:{root / name}"

    return BundleFiles(path, contents, describe)


def read_bundle_files(path: Path) -> BundleFiles:
    """The manifest and model bytes of a bundle directory or archive, read as the loader reads them."""
    if path.is_dir():
        return _read_directory(path)
    if path.is_file() and path.name.endswith((".tar", ".tar.gz", ".tgz", ".zip")):
        return _read_archive(path)
    if not path.exists():
        msg = f"{path}: no such bundle (expected a directory or a .tar, .tar.gz, .tgz or .zip archive)"
    else:
        msg = f"{path}: not a bundle: expected a directory or a .tar, .tar.gz, .tgz or .zip archive"
    raise BundleError(msg)


# --- loading and verifying --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Bundle:
    """A verified bundle: the manifest, its regions, and one loaded `Policy` per subtask."""

    source: Path
    manifest: Manifest
    policies: Mapping[str, Policy]
    tick_cost: TickCost | None = None
    """Measured when it loaded (None for a bundle built otherwise)."""

    def subtask(self, subtask_id: str) -> SubtaskRecord:
        try:
            return self.manifest.subtasks[subtask_id]
        except KeyError:
            msg = f"{self.source}: subtasks: no subtask {subtask_id!r} (have {', '.join(self.manifest.subtasks)})"
            raise BundleError(msg) from None

    def policy(self, subtask_id: str) -> Policy:
        self.subtask(subtask_id)
        return self.policies[subtask_id]

    def entry(self, subtask_id: str) -> PoseRegion:
        return self.subtask(subtask_id).entry

    def exit(self, subtask_id: str) -> PoseRegion:
        return self.subtask(subtask_id).exit

    @property
    def target(self) -> PoseRegion:
        return self.manifest.mission.task.target

    @property
    def initial_state(self) -> str:
        return self.manifest.hlm.initial_state

    @property
    def target_state(self) -> str:
        return self.manifest.hlm.target_state

    @property
    def path(self) -> tuple[str, ...]:
        return self.manifest.hlm.path

    def subtask_for(self, state: str) -> str | None:
        """The subtask the meta-policy runs from an HLM state; None when it has none (the target, or a failure)."""
        return self.manifest.hlm.meta_policy.get(state)

    def successor(self, subtask_id: str) -> str:
        """The HLM state a subtask leads to on success."""
        self.subtask(subtask_id)
        return self.manifest.hlm.successor[subtask_id]

    @property
    def control_hz(self) -> float:
        return self.manifest.mission.rates.control_hz


def probe_observations(record: SubtaskRecord) -> npt.NDArray[np.float32]:
    """Observations a model must map to finite in-bound actions: across the entry region and far out.

    The far poses (50 m off, goal behind, extreme speeds) catch a graph whose
    output is not clipped, which the entry region alone might not.
    """
    entry, goal = record.entry, record.exit
    poses = []
    for fraction in (0.0, 0.5, 1.0):
        for bearing in np.linspace(-math.pi, math.pi, 8, endpoint=False):
            for dpsi in (-1.0, 0.0, 1.0):
                r = fraction * entry.radius
                half = min(entry.half_width, math.pi)
                poses.append((entry.cx + r * math.cos(bearing), entry.cy + r * math.sin(bearing),
                              entry.heading + dpsi * half))
    far = [(goal.cx + 50.0 * math.cos(a), goal.cy + 50.0 * math.sin(a), a + offset)
           for a in np.linspace(-math.pi, math.pi, 8, endpoint=False) for offset in (0.0, math.pi)]
    poses += far
    x, y, psi = (np.array(column) for column in zip(*poses, strict=True))
    speeds = np.resize(np.array([0.0, 2.0, -2.0, 5.0]), len(poses))
    rates = np.resize(np.array([0.0, 1.5, -1.5]), len(poses))
    return observe(x, y, psi, speeds, rates, goal.cx, goal.cy, goal.heading)


def _load_model(files: BundleFiles, manifest: Manifest, manifest_where: str, sid: str, record: SubtaskRecord) -> Policy:
    where = files.describe(record.file)
    data = files.contents[record.file]
    actual = hashlib.sha256(data).hexdigest()
    if actual != record.sha256:
        msg = f"{where}: sha256: expected {record.sha256} ({manifest_where} subtasks.{sid}.sha256), got {actual}"
        raise BundleError(msg)
    action = manifest.action
    policy = Policy(data, name=where, low=action.low, high=action.high)
    for key, expected in ((META_SUBTASK_ID, sid), (META_OBS_VERSION, manifest.observation.version)):
        if key in policy.metadata and policy.metadata[key] != expected:
            msg = f"{where}: metadata_props.{key}: expected {expected!r} (from {manifest_where}), got {policy.metadata[key]!r}"
            raise BundleError(msg)
    # What the model says about itself is hash-protected: an edited manifest field no longer matches it.
    meta = PolicyMetadata.from_props(policy.metadata, where)
    problems = metadata_problems(sid, record, manifest, meta, where, manifest_where)
    if problems:
        raise BundleError(problems[0] if len(problems) == 1 else f"{problems[0]} (and {len(problems) - 1} more)")
    probes = probe_observations(record)
    try:
        actions = policy.act_batch(probes)
    except RuntimeFault as exc:
        msg = f"{where}: action at the probe observations: expected finite values, got a fault: {exc}"
        raise BundleError(msg) from exc
    low = np.asarray(action.low, dtype=np.float32)
    high = np.asarray(action.high, dtype=np.float32)
    outside = ~((actions >= low) & (actions <= high)).all(axis=1)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        msg = (
            f"{where}: action: expected within [{list(action.low)}, {list(action.high)}] ({manifest_where} action.low/high; "
            f"is the export clipped?), got {actions[i].tolist()} at observation {probes[i].tolist()}"
        )
        raise BundleError(msg)
    return policy


class TickCost(NamedTuple):
    """The measured worst-case work of one tick for a loaded bundle (s)."""

    inference: float
    """The slowest subtask's model: median of single-observation runs."""
    inference_subtask: str
    site_check: float
    """The site check with every obstacle's polygon tested (a pose inside every grown bounding box)."""
    vertices: int
    overhead: float
    """The rest of the tick (`TICK_OVERHEAD`)."""

    @property
    def total(self) -> float:
        return self.inference + self.site_check + self.overhead

    def describe(self, period: float) -> str:
        return (f"{self.total * 1e3:.2f} ms (inference of {self.inference_subtask} {self.inference * 1e3:.2f} ms, "
                f"site check over {self.vertices} obstacle vertices {self.site_check * 1e3:.2f} ms, the rest "
                f"{self.overhead * 1e3:.2f} ms) of the {period * 1e3:.2f} ms control period")


def _median_time(action: Callable[[], object], repeats: int = COST_REPEATS) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        action()
        times.append(time.perf_counter() - start)
    # Not np.median: its NaN check imports numpy.ma, 0.1 s and memory in every daemon's start.
    ordered, middle = sorted(times), len(times) // 2
    return ordered[middle] if len(times) % 2 else (ordered[middle - 1] + ordered[middle]) / 2.0


def measure_tick_cost(manifest: Manifest, policies: Mapping[str, Policy]) -> TickCost:
    """Time what a tick does that grows with the bundle: inference (per model) and the obstacle check.

    Medians of repeated runs: a worst case of the bundle's own cost, not of the
    machine's load at this moment (the loop's timing statistics show that).
    """
    worst, worst_sid = 0.0, ""
    for sid, policy in policies.items():
        obs = probe_observations(manifest.subtasks[sid])[0]
        policy.act(obs)  # the first run allocates
        cost = _median_time(lambda policy=policy, obs=obs: policy.act(obs))  # type: ignore[misc]
        if cost >= worst:
            worst, worst_sid = cost, sid
    site = manifest.mission.site
    radius = manifest.mission.footprint_radius
    obstacles = [o.vertices for o in site.obstacles]
    # Every polygon tested in full, as at a pose inside all the grown boxes; from a point far off so none short-cuts.
    far_x, far_y = site.bounds.xmax + 1e3, site.bounds.ymax + 1e3
    site_cost = _median_time(lambda: [circle_touches_polygon(far_x, far_y, radius, v) for v in obstacles], 5)
    return TickCost(worst, worst_sid, site_cost, sum(len(v) for v in obstacles), TICK_OVERHEAD)


def load_bundle(path: str | Path, *, trust: TrustedKey | None = None) -> Bundle:
    """Read and verify a bundle directory or archive; `BundleError` names the file and field on any mismatch.

    With `trust`, the bundle must carry a signature of its manifest by that key
    (checked before anything in the manifest is believed).
    """
    files = read_bundle_files(Path(path))
    manifest_where = files.describe(MANIFEST_NAME)
    if MANIFEST_NAME not in files.contents:
        msg = f"{manifest_where}: missing (a bundle holds manifest.json and its .onnx files)"
        raise BundleError(msg)
    if trust is not None:
        trust.verify(files.contents[MANIFEST_NAME], files.contents.get(SIGNATURE_NAME), files.describe(SIGNATURE_NAME))
    try:
        tree = loads_json(files.contents[MANIFEST_NAME], manifest_where, what="bundle manifest")
    except ConfigError as exc:
        raise BundleError(str(exc)) from exc
    manifest = Manifest.from_json(tree, file=manifest_where)

    referenced = {record.file: sid for sid, record in manifest.subtasks.items()}
    for name, sid in referenced.items():
        if name not in files.contents:
            msg = f"{files.describe(name)}: missing (referenced by {manifest_where} subtasks.{sid}.file)"
            raise BundleError(msg)
    for name in files.contents:
        if name.endswith(MODEL_SUFFIX) and name not in referenced:
            msg = f"{files.describe(name)}: not referenced by any subtask in {manifest_where} (a stray or renamed model)"
            raise BundleError(msg)

    problems = statistics_problems(manifest, manifest_where)
    if problems:
        raise BundleError(problems[0])
    policies = {
        sid: _load_model(files, manifest, manifest_where, sid, record) for sid, record in manifest.subtasks.items()
    }
    period = 1.0 / manifest.mission.rates.control_hz
    cost = measure_tick_cost(manifest, policies)
    if cost.total > TICK_BUDGET * period:
        msg = (f"{manifest_where}: tick cost: expected at most {TICK_BUDGET:.0%} of the control period, measured "
               f"{cost.describe(period)}: lower mission.rates.control_hz, simplify the obstacles or use a smaller model")
        raise BundleError(msg)
    return Bundle(files.source, manifest, policies, cost)
