"""The SIL harness: the SIL vehicle and the unmodified onboard daemon, run N times, assessed.

Each run starts `vcrl sil-vehicle` (its own process, listening on a free UDP port on
127.0.0.1, spawned at a start pose sampled uniformly from the first subtask's entry
region, with a truth log and a control socket), waits for its ready line, then starts
`vcrl run BUNDLE --connect udpout:... --set-mode --arm --record ... --json-log` as a
second process and follows it to its end (`sil.children` starts, signals and stops both).

Clocks: in lockstep (the default) the vehicle runs with `--lockstep-hz` (the bundle's
control rate) and the daemon with `--clock vehicle`, so both live on the vehicle's
simulated clock and a loaded machine slows a run down without changing it; faults are
placed at the vehicle before the daemon starts, T s after the first accepted motion
command, and a kill is a pause of the vehicle at that moment during which the daemon
is killed. In real time both run on the wall clock and faults are injected over the
control socket T s (wall) after the daemon's executing event, as on a robot.

Fault plans: `sil.faultplan`. What a run's evidence shows (record, latency, each fault's
checks): `sil.forensics`. The result of a run (`RunResult`, a value built once from the
evidence), its outcome class and the batch statistics: `sil.runs`; the report: `sil.report`.

Per-subtask outcomes come from the record's events through `sil.assess` (the daemon's
JSON log when the record is unreadable). An attempt that was running when a fault was
injected is no trial of its policy and is left out of the outcome data; so are the fault
matrix's runs, which all start at the entry centre rather than from sampled poses, and
every attempt a system fault ended.
"""

from __future__ import annotations

import functools
import math
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from vcrl.sil.children import STOP_GRACE, Child, ForkServers, HarnessFault, VehicleControl, wait_ready
from vcrl.sil.errors import SilError
from vcrl.sil.faultplan import FaultPlan, MatrixCase
from vcrl.sil.forensics import (
    GUIDED_TIMEOUT,
    HALT_HOLD,
    HALT_SPEED,
    Injected,
    fault_result,
    latency,
    read_checked_record,
)
from vcrl.sil.report import HarnessReport, run_line
from vcrl.sil.runs import HarnessConfig, RunResult

SHUTDOWN_MARGIN = 15.0
"""Seconds added to a run's hard timeout beyond its waits and max durations."""
KILL_HALT_LIMIT = 12.0
"""Seconds (vehicle time) the harness waits after kill -9 for the vehicle to stop by itself."""
HALT_LIMIT = 6.0
"""Seconds (vehicle time) the harness waits after a faulted run's daemon exited for the robot to stand still."""
KILL_FLUSH_WAIT = 1.5
"""Lockstep kill: wall seconds the vehicle holds time still before the SIGKILL. The daemon's record is
flushed every wall second (`runtime.record`); at full speed a kill 1 s into the mission can come before
the first flush, which on a robot only a kill in the first wall second would meet."""
LOCKSTEP_WALL_FACTOR = 4.0
"""A lockstep run's hard timeout in wall seconds: this many times its simulated-time limit (a loaded
machine may run the simulation slower than real time; lockstep then waits, it does not fail)."""

Json = dict[str, Any]


# --- start poses -----------------------------------------------------------------------------


def sample_start(entry: Any, rng: random.Random, margin_radius: float = 0.0, margin_heading: float = 0.0,
                 allowed: Callable[[float, float], bool] = lambda x, y: True) -> tuple[float, float, float]:
    """A pose uniform over the entry region (a disk times a heading interval) shrunk by the margins.

    The margins keep the pose inside by more than the estimator's noise, so the daemon
    sees it inside too; `allowed(x, y)` rejects poses the site forbids.
    """
    from vcrl.core.regions import wrap_angle

    radius = entry.radius - margin_radius
    half_width = entry.half_width - margin_heading
    if radius <= 0.0 or half_width <= 0.0:
        msg = f"entry region {entry}: expected it larger than the noise margins ({margin_radius:g} m, {margin_heading:g} rad)"
        raise SilError(msg)
    for _ in range(10_000):
        r = radius * math.sqrt(rng.random())
        bearing = rng.uniform(-math.pi, math.pi)
        x, y = entry.cx + r * math.cos(bearing), entry.cy + r * math.sin(bearing)
        psi = wrap_angle(entry.heading + rng.uniform(-half_width, half_width))
        if entry.contains(x, y, psi) and allowed(x, y):
            return x, y, psi
    msg = f"entry region {entry}: no start pose found clear of the site's obstacles and bounds"
    raise SilError(msg)


def start_margins(noise: str) -> tuple[float, float]:
    """Four sigmas of the estimator's position (2D) and heading noise."""
    from vcrl.sil.estimator import parse_noise

    spec = parse_noise(noise)
    return 4.0 * math.sqrt(2.0) * spec.position_sigma, 4.0 * spec.heading_sigma


# --- one run ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class HarnessContext:
    """What every run of a job shares: the loaded bundle and derived limits."""

    config: HarnessConfig
    bundle: Any
    course: Any
    site_ok: Callable[[float, float], bool]
    margins: tuple[float, float]
    path_duration: float
    expected_mode: str
    control_hz: float
    servers: ForkServers | None = None
    """The job's fork servers (`run_harness` starts them), None: children started by exec."""


def load_context(config: HarnessConfig) -> HarnessContext:
    from vcrl.core.errors import VcrlError
    from vcrl.runtime.bundle import load_bundle
    from vcrl.sil.assess import Course

    try:
        bundle = load_bundle(config.bundle)
    except VcrlError as exc:
        msg = f"{config.bundle}: {exc}"
        raise SilError(msg) from exc
    course = Course.from_bundle(bundle)
    check = course.site_check()
    path = bundle.path
    return HarnessContext(
        config=config,
        bundle=bundle,
        course=course,
        site_ok=lambda x, y: check.violation(x, y) is None,
        margins=start_margins(config.noise),
        path_duration=sum(bundle.subtask(sid).max_duration for sid in path),
        expected_mode="GUIDED" if config.personality == "ardupilot" else "OFFBOARD",
        control_hz=bundle.control_hz,
    )


def run_timeout(ctx: HarnessContext, faults: Sequence[FaultPlan], on_stale: str) -> float:
    """Hard limit of one daemon run: the start wait, the path's max durations, the faults, a margin."""
    config = ctx.config
    fault_time = sum(plan.at + plan.duration for plan in faults)
    resume_wait = config.max_wait * len(faults) if on_stale == "pause" or any(p.kind == "mode" for p in faults) else 0.0
    return config.max_wait + ctx.path_duration + fault_time + resume_wait + SHUTDOWN_MARGIN


def _first_entry(ctx: HarnessContext) -> Any:
    return ctx.bundle.entry(ctx.bundle.path[0])


def choose_start(ctx: HarnessContext, seed: int) -> tuple[float, float, float]:
    entry = _first_entry(ctx)
    if ctx.config.start == "centre":
        return entry.cx, entry.cy, entry.heading
    return sample_start(entry, random.Random(seed), *ctx.margins, allowed=ctx.site_ok)


def _vehicle_command(ctx: HarnessContext, start: tuple[float, float, float], seed: int, truth: Path) -> list[str]:
    config = ctx.config
    x, y, psi = start
    lockstep = []
    if config.lockstep:
        speedup = "max" if math.isinf(config.speedup) else f"{config.speedup:g}"
        lockstep = ["--lockstep-hz", f"{ctx.control_hz:g}", "--speedup", speedup]
    return [
        config.python, "-m", "vcrl.core.cli", "sil-vehicle",
        "--mission", str(config.mission), "--listen", "udp:127.0.0.1:0", "--control-port", "0",
        f"--spawn={x!r},{y!r},{psi!r}", "--truth-log", str(truth), "--seed", str(seed),
        "--noise", config.noise, "--personality", config.personality, "--physics-hz", f"{config.physics_hz:g}",
        *config.link, *lockstep,
    ]  # fmt: skip


def _daemon_command(config: HarnessConfig, port: int, record: Path, on_stale: str) -> list[str]:
    return [
        config.python, "-m", "vcrl.core.cli", "run", str(config.bundle),
        "--connect", f"udpout:127.0.0.1:{port}", "--profile", config.personality,
        "--record", str(record), "--set-mode", "--arm", "--json-log",
        "--stale-ms", f"{config.stale_ms:g}", "--on-stale", on_stale, "--max-wait", f"{config.max_wait:g}",
        "--clock", "vehicle" if config.lockstep else "monotonic",
        # The SIL autopilot boots with its firmware's failsafe defaults, which the audit refuses on
        # ArduPilot: the daemon sets them as a robot install would (and records that it did).
        "--fix-params",
    ]  # fmt: skip


@dataclass
class _Supervision:
    """What the harness noticed while it followed a run (the run's result is built from it at the end)."""

    warnings: list[str] = field(default_factory=list)
    stalled: bool = False


@dataclass
class _Injection:
    plan: FaultPlan
    due: float
    """Wall time to inject."""
    restore_due: float | None = None
    done: bool = False
    restored: bool = False
    fault_id: int | None = None
    kill_wall: float | None = None
    kill_monotonic: float | None = None
    kill_vehicle_t: float | None = None


def _schedule_lockstep(control: VehicleControl, faults: Sequence[FaultPlan], ctx: HarnessContext) -> list[_Injection]:
    """Lockstep: every fault placed at the vehicle before the daemon starts, `at` s after the first
    accepted motion command (the mission's start at the vehicle), so it lands at the same simulated
    moment at any speed; a kill becomes a pause at that moment, during which the harness kills."""
    injections = []
    for plan in faults:
        injection = _Injection(plan, math.inf, done=True)
        if plan.kind == "kill":
            control.request("pause", at=plan.at, after="motion")
            injection.done = False
        elif plan.kind == "mode":
            reply = control.request("fault", kind="mode", at=plan.at, value=plan.value, after="motion")
            injection.fault_id = int(reply["fault"]["id"])
            if plan.duration:
                control.request("fault", kind="mode", at=plan.at + plan.duration, value=ctx.expected_mode,
                                after="motion")
                injection.restored = True
        else:
            reply = control.request("fault", kind=plan.kind, at=plan.at, duration=plan.duration, value=plan.value,
                                    after="motion")
            injection.fault_id = int(reply["fault"]["id"])
        injections.append(injection)
    return injections


@dataclass(frozen=True)
class _Run:
    """The facts of a run the supervision gathered, before the evidence is read."""

    index: int
    seed: int
    start: tuple[float, float, float]
    on_stale: str
    paths: dict[str, str]
    exit_code: int | None
    vehicle: Json
    wall_time: float


def _injected(injection: _Injection) -> Injected:
    return Injected(injection.plan, injection.done, injection.fault_id, injection.kill_wall, injection.kill_vehicle_t)


def run_once(ctx: HarnessContext, index: int, faults: Sequence[FaultPlan] = (), on_stale: str | None = None,
             progress: Callable[[str], None] = lambda text: None,
             started: Callable[[Child], None] = lambda child: None) -> RunResult:
    """One run: vehicle + daemon, faults injected, everything collected and both processes stopped.

    `started(child)` hears of each child process as soon as it exists (test fixtures
    keep the PIDs to kill them should the test itself be killed).
    """
    config = ctx.config
    on_stale = on_stale or config.on_stale
    seed = config.seed + index - 1
    start = choose_start(ctx, seed)
    stem = config.record_dir / f"run-{index:03d}"
    paths = {
        "record": str(stem),
        "truth_log": f"{stem}-truth.jsonl",
        "daemon_log": f"{stem}-daemon.jsonl",
        "daemon_stderr": f"{stem}-daemon.err",
        "vehicle_log": f"{stem}-vehicle.jsonl",
        "vehicle_stderr": f"{stem}-vehicle.err",
    }
    notes = _Supervision()
    exit_code: int | None = None
    vehicle_summary: Json = {}
    began = time.monotonic()
    vehicle: Child | None = None
    daemon: Child | None = None
    injections: list[_Injection] = []
    try:
        servers = ctx.servers
        vehicle = Child("sil-vehicle", _vehicle_command(ctx, start, seed, Path(paths["truth_log"])),
                        Path(paths["vehicle_log"]), Path(paths["vehicle_stderr"]), servers.vehicle if servers else None)
        started(vehicle)
        ready = wait_ready(vehicle)
        control = VehicleControl(str(ready["control"]))
        if config.lockstep:
            injections = _schedule_lockstep(control, faults, ctx)
        daemon = Child("vcrl run", _daemon_command(config, int(ready["mavlink_port"]), stem, on_stale),
                       Path(paths["daemon_log"]), Path(paths["daemon_stderr"]), servers.daemon if servers else None)
        started(daemon)
        progress(f"run {index}: vehicle pid {vehicle.pid} at {ready['mavlink']}, daemon pid {daemon.pid}, "
                 f"start ({start[0]:.2f}, {start[1]:.2f}, {start[2]:.2f})")
        timeout = run_timeout(ctx, faults, on_stale)
        if config.lockstep:
            _follow_lockstep(daemon, vehicle, control, injections, timeout, index, notes)
            if vehicle.running:
                control.request("release")  # the daemon is gone: the vehicle runs on without waiting for it
        else:
            injections = _supervise(daemon, vehicle, control, faults, timeout, ctx, index, notes)
        if faults:
            killed = [i.kill_vehicle_t for i in injections if i.kill_vehicle_t is not None]
            # After kill -9 ArduPilot holds the last command for GUIDED_TIMEOUT s before it stops.
            not_before = killed[0] + GUIDED_TIMEOUT if killed else 0.0
            _wait_for_halt(control, vehicle, not_before, KILL_HALT_LIMIT if killed else HALT_LIMIT)
        exit_code = daemon.wait(STOP_GRACE) if daemon.running else daemon.proc.poll()
        daemon.close()
        if exit_code == 2:  # the bundle was checked already: refused options are the harness's fault
            msg = f"vcrl run refused its configuration (exit 2): {daemon.stderr_tail()}"
            raise HarnessFault(msg)
        vehicle_code = vehicle.stop()
        vehicle.close()
        stopped = [r for r in vehicle.records if r.get("stopped")]
        if not stopped:
            msg = f"sil-vehicle (exit {vehicle_code}) printed no stopped line: {vehicle.stderr_tail()}"
            raise HarnessFault(msg)
        vehicle_summary = stopped[-1]["summary"]
    finally:
        for child in (daemon, vehicle):
            if child is not None:
                child.close()
    run = _Run(index, seed, start, on_stale, paths, exit_code, vehicle_summary, time.monotonic() - began)
    return _assess(ctx, run, daemon.records if daemon else [], [_injected(i) for i in injections], notes)


def _supervise(daemon: Child, vehicle: Child, control: VehicleControl, faults: Sequence[FaultPlan], timeout: float,
               ctx: HarnessContext, index: int, notes: _Supervision) -> list[_Injection]:
    """Follow the daemon's log to its end; inject the faults on time; enforce the hard timeout."""
    injections = [_Injection(plan, math.inf) for plan in faults]
    deadline = time.monotonic() + timeout
    started = False
    while True:
        record = daemon.next_record(0.01)
        if record is not None and not started and record.get("type") == "event" and record.get("to") == "executing":
            started = True
            for injection in injections:  # the event's stamp is on the daemon's wall-aligned clock
                injection.due = float(record["stamp"]) + injection.plan.at
        now = time.time()
        for injection in injections:
            _inject_due(injection, now, daemon, control, ctx)
        if not vehicle.running:
            msg = f"sil-vehicle died during run {index} (exit {vehicle.proc.poll()}): {vehicle.stderr_tail()}"
            raise HarnessFault(msg)
        if time.monotonic() > deadline and daemon.running:
            notes.warnings.append(f"the daemon ran past the hard timeout of {timeout:.0f} s: stopped by the harness")
            daemon.stop()
        if record is None and daemon.output_ended.is_set() and daemon.lines.empty():
            return injections


def _follow_lockstep(daemon: Child, vehicle: Child, control: VehicleControl, injections: Sequence[_Injection],
                    timeout: float, index: int, notes: _Supervision) -> None:
    """Lockstep: follow the daemon's log to its end; kill it while the vehicle holds at a kill's
    pause; enforce the hard timeout (wall clock: it catches a hung harness, not a slow mission)."""
    kills = [i for i in injections if i.plan.kind == "kill" and not i.done]
    deadline = time.monotonic() + LOCKSTEP_WALL_FACTOR * timeout
    while True:
        record = daemon.next_record(0.02)
        if kills and record is None:
            status = control.request("status")
            if status.get("paused"):
                injection = kills.pop(0)
                time.sleep(KILL_FLUSH_WAIT)
                daemon.signal(signal.SIGKILL)
                daemon.wait(STOP_GRACE)
                injection.done = True
                injection.kill_wall, injection.kill_monotonic = time.time(), time.monotonic()
                injection.kill_vehicle_t = float(status["t"])
                control.request("release")
                control.request("resume")
        if not vehicle.running:
            msg = f"sil-vehicle died during run {index} (exit {vehicle.proc.poll()}): {vehicle.stderr_tail()}"
            raise HarnessFault(msg)
        if time.monotonic() > deadline and daemon.running:
            notes.warnings.append(f"the daemon ran past the hard timeout of {timeout:.0f} s: stopped by the harness")
            notes.stalled = True
            daemon.stop()
        if record is None and daemon.output_ended.is_set() and daemon.lines.empty():
            return


def _inject_due(injection: _Injection, now: float, daemon: Child, control: VehicleControl, ctx: HarnessContext) -> None:
    plan = injection.plan
    if not injection.done and now >= injection.due:
        injection.done = True
        if plan.kind == "kill":
            daemon.signal(signal.SIGKILL)
            injection.kill_wall, injection.kill_monotonic = time.time(), time.monotonic()
            injection.kill_vehicle_t = float(control.request("status")["t"])
            return
        reply = control.request("fault", kind=plan.kind, duration=plan.duration if plan.kind != "mode" else None,
                                value=plan.value)
        injection.fault_id = int(reply["fault"]["id"])
        if plan.kind == "mode":
            injection.restore_due = now + plan.duration
    if plan.kind == "mode" and injection.restore_due is not None and not injection.restored and now >= injection.restore_due:
        injection.restored = True
        control.request("fault", kind="mode", value=ctx.expected_mode)


def _wait_for_halt(control: VehicleControl, vehicle: Child, not_before: float, limit: float) -> None:
    """Keep the vehicle running until the true robot has stood still for HALT_HOLD s (vehicle time
    `not_before` at the earliest, `limit` s from now at the latest), so the truth log shows how it stopped."""
    status = control.request("status")
    end = float(status["t"]) + limit
    wall_end = time.monotonic() + 4.0 * limit  # a vehicle that stopped stepping cannot hold the harness
    still_since = None
    while vehicle.running and time.monotonic() < wall_end:
        t, truth = float(status["t"]), status["truth"]
        if t >= end:
            return
        if abs(truth["v"]) < HALT_SPEED and abs(truth["omega"]) < HALT_SPEED:
            still_since = t if still_since is None else still_since
            if t >= max(not_before, still_since + HALT_HOLD):
                return
        else:
            still_since = None
        time.sleep(0.05)
        status = control.request("status")


# --- assessment of one run -------------------------------------------------------------------


def _assess(ctx: HarnessContext, run: _Run, log: list[Json], injections: Sequence[Injected],
            notes: _Supervision) -> RunResult:
    """The run's result, read from its evidence: the daemon's log, the record, the truth log, the vehicle's summary."""
    from vcrl.sil.truth import read_truth_log

    lockstep = ctx.config.lockstep
    warnings = list(notes.warnings)
    stalled = notes.stalled
    summary = next((r for r in reversed(log) if r.get("type") == "summary"), None)
    events = [r for r in log if r.get("type") == "event"]
    killed = any(i.plan.kind == "kill" and i.done for i in injections)
    state = reason = None
    ticks: Json = {}
    if summary is not None:
        state, reason = summary.get("state"), summary.get("reason")
        ticks = {"loop": summary.get("loop"), "timings": summary.get("timings"), "link": summary.get("link")}
    elif killed:
        state, reason = "killed", "SIGKILL by the harness"
    else:
        warnings.append("the daemon printed no summary")
    handshake = run.vehicle.get("lockstep") or {}
    free_runs = ((summary or {}).get("loop") or {}).get("free_runs", 0)
    if (handshake.get("timeouts") and not killed) or free_runs:
        stalled = True
        warnings.append(f"lockstep broke: the vehicle gave up waiting {handshake.get('timeouts')} times, "
                        f"the daemon's clock ran free {free_runs} times")
    started = next((e["stamp"] for e in events if e.get("to") == "executing"), None)
    ended = next((e["stamp"] for e in events if e.get("to") in ("succeeded", "failed", "fault", "aborted")), None)
    truth = read_truth_log(run.paths["truth_log"])
    record, record_info, trace = read_checked_record(Path(run.paths["record"]), killed, summary, events, ctx.course)
    fault_windows = _fault_starts(run.vehicle, injections, lockstep)
    attempts = _attempts(ctx, record, record_info, trace, events, fault_windows, warnings)
    vehicle_faults = run.vehicle.get("faults", [])
    faults = [fault_result(injection, stale_ms=ctx.config.stale_ms, link=ctx.config.link, lockstep=lockstep,
                           vehicle_faults=vehicle_faults, record=record, record_info=record_info, truth=truth,
                           events=events) for injection in injections]
    return RunResult(
        index=run.index, seed=run.seed, start=run.start, on_stale=run.on_stale,
        success=run.exit_code == 0 and state == "succeeded", exit_code=run.exit_code, state=state, reason=reason,
        mission_time=None if started is None or ended is None else ended - started, wall_time=run.wall_time,
        attempts=attempts, ticks=ticks, latency={} if record is None else latency(record, truth, lockstep),
        record=record_info, vehicle=run.vehicle, faults=faults,
        transitions=[f"{e.get('from')} -> {e.get('to')} ({e.get('reason')})" for e in events],
        paths=run.paths, warnings=warnings, stalled=stalled, sim_time=run.vehicle.get("t"),
    )


def _fault_starts(vehicle: Json, injections: Sequence[Injected], lockstep: bool) -> list[float]:
    """Times on the daemon's clock (vehicle time in lockstep, wall time else) at which an injected
    fault began (read from the vehicle's fault records)."""
    starts = []
    records = {r["id"]: r for r in vehicle.get("faults", [])}
    for injection in injections:
        kill = injection.kill_vehicle_t if lockstep else injection.kill_wall
        if kill is not None:
            starts.append(kill)
        elif injection.fault_id in records:
            start = records[injection.fault_id].get("start" if lockstep else "start_wall")
            if start is not None:
                starts.append(float(start))
    return starts


def _attempts(ctx: HarnessContext, record: Any, record_info: Json, trace: Any, events: list[Json],
              fault_starts: Sequence[float], warnings: list[str]) -> list[Json]:
    """The run's subtask attempts (the record's trace via sil.assess, read with the record or now, else
    the daemon's log), marking those a fault cut."""
    from vcrl.sil.assess import assess_record, segment_by_events

    origin: float
    if record is not None and record.odom:
        if trace is None:
            trace = assess_record(record_info["path"], ctx.course)
        attempts = list(trace.attempts)
        origin = min(sample.stamp for sample in record.odom) / 1e9
        if trace.segmented_by != "events":
            warnings.append("the record has no transitions: attempts segmented from the poses")
    else:
        transitions = [(float(e["stamp"]), e) for e in events]
        origin = transitions[0][0] if transitions else 0.0
        end = transitions[-1][0] if transitions else 0.0
        attempts = segment_by_events([(t - origin, e) for t, e in transitions], end - origin)
    out = []
    for attempt in attempts:
        begin, finish = origin + attempt.start, origin + attempt.end
        # A record cut short by kill -9 ends before the kill: such an attempt was running at it.
        cut = any(begin <= s and (s <= finish or attempt.outcome == "record_ended") for s in fault_starts)
        out.append({"subtask": attempt.subtask, "outcome": attempt.outcome, "start": attempt.start, "end": attempt.end,
                    "detail": attempt.detail, "counted": not cut})
    return out


# --- a job -----------------------------------------------------------------------------------


def bundle_info(ctx: HarnessContext) -> Json:
    manifest = ctx.bundle.manifest
    return {
        "path": list(ctx.bundle.path),
        "threshold": manifest.hlm.threshold,
        "predicted_reach": manifest.hlm.predicted_reach,
        "p_hat": {sid: manifest.subtasks[sid].p_hat for sid in ctx.bundle.path},
        "trials": {sid: manifest.subtasks[sid].trials for sid in ctx.bundle.path},
        "max_duration_s": ctx.path_duration,
    }


@dataclass(frozen=True)
class RunJob:
    """One run of a job: its matrix case (None for a plain run), index, faults and stale policy."""

    case: str | None
    index: int
    faults: tuple[FaultPlan, ...]
    on_stale: str | None


def run_harness(config: HarnessConfig, *, matrix: Iterable[MatrixCase] = (),
                progress: Callable[[str], None] = lambda text: None,
                started: Callable[[Child], None] = lambda child: None,
                finished: Callable[[RunResult], None] = lambda run: None, first: int = 1,
                executor: Executor | None = None) -> HarnessReport:
    """`config.runs` runs with `config.faults` each, then one run per matrix case; the report.

    Runs are numbered from `first` (seed `config.seed + index - 1`), so that a job run in
    batches (`sil.certify`) draws each seed once; `finished(run)` hears of each run as it ends.
    With an `executor` (`vcrl.core.executor`, e.g. Ray) each run is one of its jobs (`run_job`),
    its children started in the worker; otherwise `config.jobs` threads here supervise them, the
    children forked from the job's fork servers (`config.fork_server`).
    """
    servers = None
    if executor is None and config.fork_server:
        # A server that fails leaves its children to exec, and they say themselves what is wrong.
        servers = ForkServers(config.python, on_failure=lambda text: progress(f"{text}: children started by exec"))
    try:
        if servers is not None:
            try:
                servers.launch()  # they import while this process loads the bundle and the vehicle starts
            except HarnessFault as exc:
                progress(f"{exc}: children started by exec")
                servers = None
        ctx = load_context(config)
        if servers is not None:
            ctx = replace(ctx, servers=servers)
        return _run_jobs(ctx, config, matrix, progress, started, finished, first, executor)
    finally:
        if servers is not None:
            servers.close()


def _run_jobs(ctx: HarnessContext, config: HarnessConfig, matrix: Iterable[MatrixCase],
              progress: Callable[[str], None], started: Callable[[Child], None],
              finished: Callable[[RunResult], None], first: int, executor: Executor | None) -> HarnessReport:
    report = HarnessReport(config, [], bundle_info=bundle_info(ctx))
    last = first + config.runs - 1
    jobs = [RunJob(None, index, config.faults, None) for index in range(first, last + 1)]
    jobs += [RunJob(case.name, last + k, case.faults, case.on_stale) for k, case in enumerate(matrix, 1)]
    results: dict[int, RunResult] = {}
    live: set[Child] = set()
    lock = threading.Lock()

    def track(child: Child) -> None:
        with lock:
            live.add(child)
        started(child)

    def done(job: RunJob, run: RunResult) -> None:
        progress((f"{job.case}: " if job.case else "") + run_line(run))
        results[job.index] = run
        finished(run)

    def one(job: RunJob) -> None:
        done(job, run_once(ctx, job.index, job.faults, job.on_stale, progress=progress, started=track))

    if executor is not None:
        report.worker_failures += _run_on(executor, config, jobs, done, progress)
    elif config.jobs <= 1:
        for job in jobs:
            one(job)
    else:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=config.jobs, thread_name_prefix="sil-run")
        try:
            for future in [pool.submit(one, job) for job in jobs]:
                future.result()
        except BaseException:
            # Interrupted or a run failed: no new runs, and the children of the others stopped now.
            pool.shutdown(wait=False, cancel_futures=True)
            with lock:
                children = list(live)
            for child in children:
                child.stop(grace=1.0)
            raise
        pool.shutdown()
    for job in jobs:
        if job.case is None:
            report.runs.append(results[job.index])
        else:
            report.matrix.append((job.case, results[job.index]))
    return report


def _run_on(executor: Executor, config: HarnessConfig, jobs: Sequence[RunJob],
            done: Callable[[RunJob, RunResult], None], progress: Callable[[str], None]) -> list[Json]:
    """Every job on the executor, each result taken as it comes (stored by index, so the report does
    not depend on the order); the workers that died under a run, as recorded (each run retried)."""
    from vcrl.core.executor import worker_failures

    failures: list[Json] = []

    def note() -> None:
        for failure in worker_failures(executor):
            failures.append(asdict(failure))
            then = "retrying" if failure.retried else "giving up"
            progress(f"worker lost under {failure.task} (attempt {failure.attempt}): {failure.error}; {then}")

    futures: dict[Future[RunResult], RunJob] = {executor.submit(run_job, config, job): job for job in jobs}
    waiting = set(futures)
    try:
        while waiting:
            finished, waiting = wait(waiting, timeout=0.5, return_when=FIRST_COMPLETED)
            note()
            for future in sorted(finished, key=lambda f: futures[f].index):
                done(futures[future], future.result())
    except BaseException:
        for future in waiting:  # not started yet: never started (the executor's owner stops the running ones)
            future.cancel()
        raise
    note()
    return failures


@functools.lru_cache(maxsize=1)
def _worker_context(config: HarnessConfig) -> HarnessContext:
    """The job's context, loaded once per worker process (its runs share it)."""
    return load_context(config)


def run_job(config: HarnessConfig, job: RunJob) -> RunResult:
    """One run in an executor's worker (a Ray task): what an earlier, lost attempt at it left is set aside first."""
    set_aside(config.record_dir, job.index)
    return run_once(_worker_context(config), job.index, job.faults, job.on_stale)


LOST = "lost"
"""Subdirectory of the record directory where the files of attempts whose worker died are kept."""


def set_aside(record_dir: Path, index: int) -> list[Path]:
    """Move what an attempt at run `index` left (its record, logs, truth log) into `record_dir/lost/run-NNN-K`.

    A worker that died mid-run left them half-written; a retry writes a whole new set, and the
    lost one stays as evidence, out of the way of the report's files. Returns the files moved.
    """
    stem = f"run-{index:03d}"
    left = sorted(p for p in record_dir.glob(f"{stem}*") if p.name == stem or p.name.startswith(f"{stem}-"))
    if not left:
        return []
    k = 1
    while (record_dir / LOST / f"{stem}-{k}").exists():
        k += 1
    into = record_dir / LOST / f"{stem}-{k}"
    into.mkdir(parents=True)
    moved = []
    for path in left:
        shutil.move(str(path), into / path.name)
        moved.append(into / path.name)
    return moved


def matrix_config(config: HarnessConfig) -> HarnessConfig:
    """The matrix's runs start at the centre of the first entry region, so every case sees the same mission."""
    return replace(config, runs=0, faults=(), start="centre")


def plot_report(report: HarnessReport, out: Path) -> Path:
    """Figure 3 (sil.plots) of every run whose record could be read."""
    from vcrl.sil.assess import assess_record
    from vcrl.sil.plots import plot_runs

    ctx_course = load_context(report.config).course
    traces = [assess_record(run.record["path"], ctx_course) for run in report.all_runs if run.record.get("readable")]
    return plot_runs(ctx_course, traces, out)


def find_mission(bundle: Any, given: Path | None, search: Sequence[Path]) -> Path:
    """The mission YAML the bundle was made from: `given` (checked), else `<name>.yaml` in `search`."""
    from vcrl.core.jsonio import file_sha256

    mission = bundle.manifest.mission
    if given is not None:
        if not given.is_file():
            msg = f"--mission {given}: expected a mission YAML file, got none there"
            raise SilError(msg)
        digest = file_sha256(given)
        if digest != mission.source_sha256:
            msg = (f"--mission {given}: sha256: expected the bundle's mission source {mission.source_sha256[:12]}..., "
                   f"got {digest[:12]}... (not the mission this bundle was made from)")
            raise SilError(msg)
        return given
    for directory in search:
        candidate = directory / f"{mission.name}.yaml"
        if candidate.is_file() and file_sha256(candidate) == mission.source_sha256:
            return candidate
    msg = (f"--mission: expected the bundle's mission {mission.name!r} (sha256 {mission.source_sha256[:12]}...) "
           f"in {', '.join(str(d) for d in search)}, got none: pass --mission")
    raise SilError(msg)
