"""SIL: the shipped bundle on warthog.yaml through `vcrl sil`, beside its low-fidelity estimates.

The bundle is `bundles/warthog` when it exists, else the test fixture bundle (hand-made
go-to-goal controllers on the south detour c0 c6 c7 c8 c9 c5; its manifest's p_hat of
0.995 is a placeholder, not a low-fidelity estimate, so its "gap" says nothing about
training). Each run: the pybullet vehicle (default estimator noise, ArduPilot
personality) and the unmodified daemon as separate processes over UDP on 127.0.0.1,
the start pose uniform over c0's entry region.

Figures: lockstep throughput (simulated seconds per wall second, in all and per core) of one run
at a time (its two batches, the first and the last one-run batch, pooled) and of two at once
(`--jobs 2`), the children forked from the harness's fork servers, beside
the same batches with every child started by exec (`start_up_paths`), and beside a real-time run in the same benchmark (goal >= 10x
real time per core, and 200 missions in <= 10 min: quick runs 2 x 1 + 4 lockstep runs and extrapolates
the 200, full runs 2 x 4 + 200 and measures them), each batch with the CPU seconds per mission of its
child processes (the vehicle's own count beside the rest: daemon, startups) and the load average
around it, since the machine is shared; the
success rate over the two-at-once batch (goal >= 0.95) with its 95%
Clopper-Pearson interval beside the manifest's predicted reach; per subtask the SIL
success ratio beside the manifest's p_hat (the sim-to-sim gap); the vehicle's
real-time margin (physics step cost against its 4.17 ms budget); latency from
telemetry arriving at the daemon to the command arriving back at the vehicle; and the
fault matrix in lockstep: the stop latency per fault class in simulated time (goal <= 100 ms
for freeze, stuck, nan; full also runs it in real time), with freeze and stuck (whose latency the stale limit sets) rerun at a 75 ms stale
limit side by side with the daemon's default 100 ms (ratio reported); and the harness's read-back
of the two-at-once batch's records, the rosbags readers beside the one-pass reader (ratio). Quick runs the matrix's cases that end at
the fault; full runs all eight.
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "sil"
ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "missions" / "warthog.yaml"
SHIPPED = ROOT / "bundles" / "warthog"
QUICK_CASES = ("freeze", "stuck", "nan", "cut", "loss", "kill")
TIGHT_STALE_MS = 75.0
STALE_LIMITED = ("freeze", "stuck")
"""The faults whose stop latency the stale limit sets (NaN is caught at the first NaN sample)."""
GOAL_SUCCESS = 0.95
GOAL_SPEEDUP = 10.0
"""Lockstep goal: simulated seconds per wall second, per core."""
GOAL_200_WALL = 600.0
"""Lockstep goal: 200 missions of the shipped bundle on this 2-core machine within 10 min."""


def _bundle(scratch: Path) -> tuple[Path, str]:
    if (SHIPPED / "manifest.json").is_file():
        return SHIPPED, "bundles/warthog"
    from tests.fixtures.bundles import make_test_bundle

    return make_test_bundle(scratch / "fixture", MISSION), "fixture (tests/fixtures/bundles.py, default route)"


def _pooled(runs: list[Any], key: str) -> dict[str, float] | None:
    """Median of the runs' p50 and the largest p99 of one latency series (ms)."""
    series = [run.latency.get(key) for run in runs if run.latency and run.latency.get(key)]
    if not series:
        return None
    return {"p50": statistics.median(s["p50"] for s in series), "p99_max": max(s["p99"] for s in series)}


def _fault_figures(report: Any) -> dict[str, Any]:
    out = {}
    for row in report.fault_table():
        out[row["case"]] = {
            "stop_latency_ms": row["stop_latency_ms"],
            "stop_bound_ms": row["stop_bound_ms"],
            "meets_100ms_goal": row["meets_100ms_goal"],
            "daemon_reaction_ms": row["daemon_reaction_ms"],
            "halt_s": row["halt_s"],
            "stopped_by": row["stopped_by"],
            "stale_commands": row["stale_commands"] + row["record_stale_ticks"],
            "record_ok": row["checks"].get("record_ok"),
            "daemon_outcome": row["daemon_outcome"],
            "ok": row["ok"],
        }
    return out


class Batch:
    """What one `run_harness` job cost: wall seconds, the CPU seconds of its child processes (every
    vehicle and daemon, reaped) and of the harness itself (this process: following the runs, reading
    their records), and the load average around it (the machine is shared)."""

    def __init__(self) -> None:
        self.load_before = os.getloadavg()[0]
        self._children, self._harness = self._cpu(resource.RUSAGE_CHILDREN), self._cpu(resource.RUSAGE_SELF)
        self._began = time.monotonic()
        self.wall = 0.0
        self.children_cpu = 0.0
        self.harness_cpu = 0.0
        self.load_after = 0.0

    @staticmethod
    def _cpu(who: int) -> float:
        usage = resource.getrusage(who)
        return usage.ru_utime + usage.ru_stime

    def end(self) -> Batch:
        self.wall = time.monotonic() - self._began
        self.children_cpu = self._cpu(resource.RUSAGE_CHILDREN) - self._children
        self.harness_cpu = self._cpu(resource.RUSAGE_SELF) - self._harness
        self.load_after = os.getloadavg()[0]
        return self


def _batch(bundle: Path, scratch: Path, name: str, **fields: Any) -> tuple[Any, Batch]:
    """One `run_harness` job in its own record directory: (its report, what it cost)."""
    from vcrl.sil import harness
    from vcrl.sil import runs as sil_runs

    record_dir = scratch / name
    record_dir.mkdir()
    matrix = fields.pop("matrix", ())
    config = sil_runs.HarnessConfig(bundle=bundle, mission=MISSION, record_dir=record_dir, **fields)
    if matrix:
        config = harness.matrix_config(config)
    cost = Batch()
    report = harness.run_harness(config, matrix=matrix)
    return report, cost.end()


def _throughput(reports: list[Any], costs: list[Batch], jobs: int) -> dict[str, Any]:
    """Simulated seconds per wall second of one or more batches of the same kind (pooled: their
    simulated and wall seconds added), in all and per core used, and the CPU they took: per mission,
    the vehicle's share (its own count), the rest of the children (the daemon, and both processes'
    startup) and the harness's."""
    runs = [run for report in reports for run in report.all_runs]
    wall = sum(cost.wall for cost in costs)
    children_cpu = sum(cost.children_cpu for cost in costs)
    harness_cpu = sum(cost.harness_cpu for cost in costs)
    sim = sum(run.sim_time or 0.0 for run in runs)
    cores = min(jobs, os.cpu_count() or 1)
    vehicle_cpu = [run.vehicle["cpu_s"] for run in runs if run.vehicle.get("cpu_s") is not None]
    cpu_per_mission = children_cpu / len(runs) if runs else None
    return {"runs": len(runs), "jobs": jobs, "sim_s": sim, "wall_s": wall,
            "sim_per_wall": sim / wall if wall > 0 else None,
            "sim_per_wall_per_core": sim / wall / cores if wall > 0 else None,
            "wall_per_mission_s": wall / len(runs) if runs else None,
            "cpu_per_mission_s": cpu_per_mission,
            "vehicle_cpu_per_mission_s": statistics.fmean(vehicle_cpu) if vehicle_cpu else None,
            "daemon_and_rest_cpu_per_mission_s": (
                cpu_per_mission - statistics.fmean(vehicle_cpu) if vehicle_cpu and cpu_per_mission else None),
            "harness_cpu_per_mission_s": harness_cpu / len(runs) if runs else None,
            "sim_per_cpu_s": sim / (children_cpu + harness_cpu) if children_cpu > 0 else None,
            "load_average": [min(c.load_before for c in costs), max(c.load_after for c in costs)],
            "batches": len(costs),
            "system_faults": sum(len(report.system_faults()) for report in reports)}


def _start_up_paths(pairs: dict[str, tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any]:
    """Each batch with its children forked from the fork servers beside the same batch with every child
    started by exec (4 runs for two at once also in the full benchmark; one run at a time: two batches
    each way, in the order fork, exec, exec, fork, pooled): throughput and CPU per mission."""
    keys = ("runs", "sim_per_wall_per_core", "wall_per_mission_s", "cpu_per_mission_s", "harness_cpu_per_mission_s",
            "load_average", "system_faults")
    out: dict[str, Any] = {}
    for name, (fork, exec_) in pairs.items():
        fork_rate, exec_rate = fork["sim_per_wall_per_core"], exec_["sim_per_wall_per_core"]
        fork_cpu, exec_cpu = fork["cpu_per_mission_s"], exec_["cpu_per_mission_s"]
        out[name] = {
            "fork_server": {k: fork[k] for k in keys},
            "exec": {k: exec_[k] for k in keys},
            "throughput_ratio_fork_to_exec": fork_rate / exec_rate if fork_rate and exec_rate else None,
            "cpu_per_mission_saved_s": exec_cpu - fork_cpu if fork_cpu is not None and exec_cpu is not None else None,
        }
    return out


def _readback(report: Any, rounds: int = 3) -> dict[str, Any] | None:
    """The harness's read-back of a batch's records (the record and its trace, as `sil.harness`
    assesses a run): the two rosbags readers it used before (`runtime.record.read_record`, then
    `sil.assess.assess_record`) beside `sil.flightrecord`'s one pass, CPU seconds per record
    (median, the two alternated record by record, each warmed once first)."""
    from vcrl.runtime.bundle import load_bundle
    from vcrl.runtime.record import read_record
    from vcrl.sil.assess import Course, assess_record
    from vcrl.sil.flightrecord import read_record_and_trace

    records = [Path(run.record["path"]) for run in report.runs if run.record.get("readable")]
    if not records:
        return None
    course = Course.from_bundle(load_bundle(report.config.bundle))
    readers = {
        "rosbags": lambda path: (read_record(path), assess_record(str(path), course)),
        "one_pass": lambda path: read_record_and_trace(path, course),
    }
    for reader in readers.values():
        reader(records[0])
    load_before = os.getloadavg()[0]
    cpu: dict[str, list[float]] = {name: [] for name in readers}
    for k in range(rounds):
        for path in records:
            for name in sorted(readers, reverse=k % 2 == 1):
                began = time.process_time()
                readers[name](path)
                cpu[name].append(time.process_time() - began)
    rosbags, one_pass = statistics.median(cpu["rosbags"]), statistics.median(cpu["one_pass"])
    return {"records": len(records), "samples": len(cpu["rosbags"]), "rosbags_cpu_s": rosbags, "one_pass_cpu_s": one_pass,
            "ratio_one_pass_to_rosbags": one_pass / rosbags if rosbags > 0 else None,
            "load_average": [load_before, os.getloadavg()[0]]}


def run(quick: bool) -> dict[str, Any]:
    from vcrl.sil import faultplan

    with tempfile.TemporaryDirectory(prefix="bench-sil-") as tmp:
        scratch = Path(tmp)
        bundle, bundle_name = _bundle(scratch)
        # Throughput: lockstep as fast as it goes, one run at a time and two at once, and real
        # time (the wall clock, as on the robot) in the same benchmark run, on the same machine state.
        single, single_cost = _batch(bundle, scratch, "lockstep-1", runs=1 if quick else 4, jobs=1)
        report, batch_cost = _batch(bundle, scratch, "lockstep-2", runs=4 if quick else 200, jobs=2)
        # The start-up paths side by side: the same batches with every child a fresh interpreter (fork
        # and exec, as before the fork servers), in this benchmark run, so on the same machine state.
        exec1, exec1_cost = _batch(bundle, scratch, "lockstep-1-exec", runs=1 if quick else 4, jobs=1,
                                   fork_server=False)
        exec2, exec2_cost = _batch(bundle, scratch, "lockstep-2-exec", runs=4, jobs=2, fork_server=False)
        # One run at a time once more each way, in the other order (fork, exec, exec, fork), so that
        # a drift of the machine's speed during the benchmark weighs on both paths alike.
        exec1b, exec1b_cost = _batch(bundle, scratch, "lockstep-1-exec-b", runs=1 if quick else 4, jobs=1,
                                     fork_server=False)
        fork1b, fork1b_cost = _batch(bundle, scratch, "lockstep-1-b", runs=1 if quick else 4, jobs=1)
        readback = _readback(report)
        realtime, realtime_cost = _batch(bundle, scratch, "realtime", runs=1, lockstep=False)

        cases = faultplan.matrix_cases()
        if quick:
            cases = tuple(c for c in cases if c.name in QUICK_CASES)
        matrix, _ = _batch(bundle, scratch, "matrix", matrix=cases)
        tight, _ = _batch(bundle, scratch, "tight", stale_ms=TIGHT_STALE_MS,
                          matrix=[c for c in faultplan.matrix_cases() if c.name in STALE_LIMITED])
        realtime_matrix = None
        if not quick:
            realtime_matrix, _ = _batch(bundle, scratch, "matrix-realtime", matrix=cases, lockstep=False)
    # One run at a time: both of its fork-server batches pooled (the first and the last one-run
    # batch), so one slow moment of this VM does not make the figure alone.
    jobs1 = _throughput([single, fork1b], [single_cost, fork1b_cost], 1)
    jobs2 = _throughput([report], [batch_cost], 2)
    throughput: dict[str, Any] = {
        "lockstep_jobs1": jobs1,
        "lockstep_jobs2": jobs2,
        "start_up_paths": _start_up_paths({
            "jobs1": (jobs1, _throughput([exec1, exec1b], [exec1_cost, exec1b_cost], 1)),
            "jobs2": (jobs2, _throughput([exec2], [exec2_cost], 2)),
        }),
        "realtime": _throughput([realtime], [realtime_cost], 1),
        "goal_per_core": GOAL_SPEEDUP,
        "goal_200_missions_wall_s": GOAL_200_WALL,
        "record_readback": readback,
    }
    # Against real time, measured in this benchmark run: the same mission on the wall clock (no ratio
    # when that run failed, as a loaded machine makes it: its rate would be of a shorter, broken run).
    realtime_rate = None if throughput["realtime"]["system_faults"] else throughput["realtime"]["sim_per_wall"]
    for figures in (jobs1, jobs2):
        rate = figures["sim_per_wall_per_core"]
        figures["x_realtime_per_core"] = rate / realtime_rate if rate and realtime_rate else None
        figures["meets_goal_per_core"] = bool(rate and rate >= GOAL_SPEEDUP)
    per_mission = jobs2["wall_per_mission_s"]
    throughput["missions_200_wall_s"] = {
        "measured": jobs2["wall_s"] if jobs2["runs"] >= 200 else None,
        "extrapolated_from_jobs2": None if per_mission is None else 200 * per_mission,
        # What the two cores could do with nothing else running: the batch's CPU per mission (children
        # and harness) spread over both.
        "cpu_bound_2_cores": None if not jobs2["runs"] else 200 * (
            jobs2["cpu_per_mission_s"] + jobs2["harness_cpu_per_mission_s"]) / 2,
        "load_average": jobs2["load_average"],
    }
    throughput["meets_goal_200"] = bool(per_mission and 200 * per_mission <= GOAL_200_WALL)
    rate = report.success_rate() or {"runs": 0, "successes": 0, "rate": 0.0, "interval": [0.0, 1.0]}
    info = report.bundle_info
    outcomes = report.outcomes()["subtasks"]
    per_subtask = {}
    for sid in info["path"]:
        o = outcomes.get(sid, {"successes": 0, "trials": 0, "failures": {}})
        p_sil = o["successes"] / o["trials"] if o["trials"] else None
        per_subtask[sid] = {
            "sil_successes": o["successes"],
            "sil_trials": o["trials"],
            "p_sil": p_sil,
            "p_hat_lowfi": info["p_hat"][sid],
            "lowfi_trials": info["trials"][sid],
            "gap_lowfi_minus_sil": None if p_sil is None else info["p_hat"][sid] - p_sil,
            "failures": o["failures"],
        }
    runs = report.runs
    margins = [r.vehicle["timing"]["margin"] for r in runs if r.vehicle.get("timing", {}).get("margin") is not None]
    default_rows = _fault_figures(matrix)
    tight_rows = _fault_figures(tight)
    side_by_side = {}
    for kind in STALE_LIMITED:
        default = default_rows.get(kind, {}).get("stop_latency_ms")
        tighter = tight_rows.get(kind, {}).get("stop_latency_ms")
        side_by_side[kind] = {
            "stale_100ms": default,
            f"stale_{TIGHT_STALE_MS:g}ms": tighter,
            "ratio_tight_to_default": None if not default or tighter is None else tighter / default,
        }
    return {
        "bundle": bundle_name,
        "mission": "missions/warthog.yaml",
        "noise": report.config.noise,
        "success": {
            "runs": rate["runs"],
            "successes": rate["successes"],
            "rate": rate["rate"],
            "ci95": rate["interval"],
            "goal": GOAL_SUCCESS,
            "meets_goal": rate["rate"] >= GOAL_SUCCESS,
            "predicted_reach_lowfi": info["predicted_reach"],
            "gap_predicted_minus_sil": info["predicted_reach"] - rate["rate"],
        },
        "mission_time_s": {
            "mean": statistics.fmean(r.mission_time for r in runs if r.mission_time is not None)
            if any(r.mission_time is not None for r in runs) else None,
        },
        "per_subtask": per_subtask,
        "vehicle_realtime": {
            "margin_mean": statistics.fmean(margins) if margins else None,
            "margin_min": min(margins) if margins else None,
            "step_budget_ms": runs[0].vehicle["timing"]["budget_ms"] if runs else None,
            "step_p99_ms_max": max((r.vehicle["timing"].get("work_p99_ms") or 0.0) for r in runs) if runs else None,
            "overruns": sum(r.vehicle["timing"]["overruns"] for r in runs),
            "slips": sum(r.vehicle["timing"]["slips"] for r in runs),
            "steps": sum(r.vehicle["timing"]["steps"] for r in runs),
        },
        "latency_ms": {
            "telemetry_age_at_command": _pooled(runs, "telemetry_age_ms"),
            "command_transit_to_vehicle": _pooled(runs, "command_transit_ms"),
            "end_to_end": _pooled(runs, "end_to_end_ms"),
        },
        "daemon_ticks": {
            "late": sum(r.ticks["loop"]["late"] for r in runs if r.ticks.get("loop")),
            "missed": sum(r.ticks["loop"]["missed"] for r in runs if r.ticks.get("loop")),
            "ticks": sum(r.ticks["loop"]["ticks"] for r in runs if r.ticks.get("loop")),
            "records_complete": sum(bool(r.record.get("complete")) for r in runs),
        },
        "throughput": throughput,
        "faults": default_rows,
        "faults_pass": matrix.passed(),
        "faults_realtime": None if realtime_matrix is None else _fault_figures(realtime_matrix),
        "faults_realtime_pass": None if realtime_matrix is None else realtime_matrix.passed(),
        "stop_latency_by_stale_limit": side_by_side,
    }
