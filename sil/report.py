"""The report of a `vcrl sil` job: the batch's statistics and outcome data, as tables, JSON and files.

Exit status (`HarnessReport.passed`): without faults, no system fault, and the success rate
over the runs that were trials of the policy reaches the bundle's threshold (1 - delta, what
the HLM planned for; all N runs succeeding would ask more than the requirement, and a
Clopper-Pearson lower bound >= 0.95 needs 72 of 72). With faults, every fault's safety checks
must hold; the missions are expected to end.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, cast

from vcrl.core.jsonio import json_safe
from vcrl.core.stats import clopper_pearson_interval
from vcrl.sil.runs import CONFIDENCE, POLICY_FAILURES, HarnessConfig, RunOutcome, RunResult

Json = dict[str, Any]


@dataclass
class HarnessReport:
    config: HarnessConfig
    runs: list[RunResult]
    matrix: list[tuple[str, RunResult]] = field(default_factory=list)
    bundle_info: Json = field(default_factory=dict)
    worker_failures: list[Json] = field(default_factory=list)
    """Executor workers that died under a run (`vcrl.core.executor.WorkerFailure`): each run was retried."""

    @property
    def all_runs(self) -> list[RunResult]:
        return self.runs + [run for _, run in self.matrix]

    @property
    def faulted(self) -> bool:
        return any(run.faults for run in self.all_runs) or bool(self.matrix)

    def system_faults(self) -> list[RunResult]:
        """Runs the system spoiled (stale telemetry, link loss, a stall): no trials, and the job fails."""
        return [r for r in self.runs if r.outcome is RunOutcome.SYSTEM_FAULT]

    def success_rate(self) -> Json | None:
        """Mission successes over the runs that were trials of the policy (success or policy failure)."""
        trials = [r for r in self.runs if r.outcome in (RunOutcome.SUCCESS, RunOutcome.POLICY_FAILURE)]
        if not trials:
            return None
        k, n = sum(r.success for r in trials), len(trials)
        lower, upper = clopper_pearson_interval(k, n, CONFIDENCE)
        return {"successes": k, "runs": n, "rate": k / n, "confidence": CONFIDENCE, "interval": [lower, upper],
                "system_faults": len(self.system_faults()), "of_runs": len(self.runs)}

    def outcomes(self) -> Json:
        """Per-subtask successes/trials/failures in `hlm.outcomes` format: the counted attempts of the
        runs from sampled starts that were trials of the policies (the matrix's runs all start at the
        entry centre, and a system fault's run is no trial: no outcome data)."""
        counts: dict[str, Json] = {}
        order = {sid: k for k, sid in enumerate(self.bundle_info.get("path", []))}
        for run in self.runs:
            if run.outcome not in (RunOutcome.SUCCESS, RunOutcome.POLICY_FAILURE):
                continue  # a system fault or a stop spoils the whole run as evidence about the policies
            for attempt in run.attempts:
                # Only the policy's own results are trials: not what a fault cut, nor a system fault.
                if not attempt["counted"] or not (attempt["outcome"] == "success" or attempt["outcome"] in POLICY_FAILURES):
                    continue
                entry = counts.setdefault(attempt["subtask"], {"successes": 0, "trials": 0, "failures": {}})
                entry["trials"] += 1
                if attempt["outcome"] == "success":
                    entry["successes"] += 1
                else:
                    entry["failures"][attempt["outcome"]] = entry["failures"].get(attempt["outcome"], 0) + 1
        c = self.config
        source = f"vcrl sil {c.bundle} on {c.mission.name}, {len(self.runs)} runs, seed {c.seed}, noise {c.noise}"
        return {"source": source,
                "subtasks": {sid: counts[sid] for sid in sorted(counts, key=lambda s: (order.get(s, len(order)), s))}}

    def fault_table(self) -> list[Json]:
        rows = []
        for name, run in [(f"run {r.index}", r) for r in self.runs if r.faults] + self.matrix:
            for fault in run.faults:
                rows.append({"case": name, **fault.as_dict(), "on_stale": run.on_stale,
                             "daemon_outcome": _daemon_outcome(run), "run": run.index})
        return rows

    def passed(self) -> bool:
        """With faults: every fault's safety checks hold. Without: the success rate meets the bundle's threshold."""
        if self.faulted:
            return all(f.ok for run in self.all_runs for f in run.faults)
        rate = self.success_rate()
        return (not self.system_faults() and rate is not None
                and rate["rate"] >= self.bundle_info.get("threshold", 1.0))

    def as_dict(self) -> Json:
        c = self.config
        return {
            "bundle": str(c.bundle),
            "mission": str(c.mission),
            "record_dir": str(c.record_dir),
            "seed": c.seed,
            "noise": c.noise,
            "personality": c.personality,
            "stale_ms": c.stale_ms,
            "on_stale": c.on_stale,
            "clock": "lockstep" if c.lockstep else "realtime",
            "speedup": c.speedup if c.lockstep else 1.0,
            "bundle_info": self.bundle_info,
            "system_faults": [{"run": r.index, "reason": r.reason, "warnings": r.warnings} for r in self.system_faults()],
            "success": self.success_rate(),
            "passed": self.passed(),
            "runs": [r.as_dict() for r in self.runs],
            "matrix": [{"case": name, **run.as_dict()} for name, run in self.matrix],
            "faults": self.fault_table(),
            "outcomes": self.outcomes(),
            "worker_failures": self.worker_failures,
        }


def _daemon_outcome(run: RunResult) -> str:
    if run.state == "killed":
        return "killed (SIGKILL)"
    text = f"{(run.state or '?').upper()} ({run.reason}), exit {run.exit_code}"
    return f"resumed, then {text}" if any("(resumed)" in t for t in run.transitions) else text


def run_line(run: RunResult) -> str:
    time_text = "-" if run.mission_time is None else f"{run.mission_time:.1f} s"
    faults = "".join(f"; {f.plan.spec}: {'ok' if f.ok else 'FAILED ' + str([k for k, v in f.checks.items() if not v])}"
                     for f in run.faults)
    return f"run {run.index}: {run.state} ({run.reason}), exit {run.exit_code}, mission {time_text}{faults}"


def _clock_text(c: HarnessConfig) -> str:
    if not c.lockstep:
        return "real time (wall clock)"
    pace = "as fast as it goes" if math.isinf(c.speedup) else f"at most {c.speedup:g}x real time"
    return f"lockstep {pace}, " + ("one Ray task a run" if c.executor == "ray" else f"{c.jobs} at once")


def _num(value: float | None, fmt: str = ".0f") -> str:
    return "-" if value is None else format(value, fmt)


def format_report(report: HarnessReport) -> str:
    lines = []
    c = report.config
    info = report.bundle_info
    lines.append(f"vcrl sil: {c.bundle} on {c.mission.name} ({' -> '.join(info.get('path', []))}), "
                 f"{c.personality}, noise {c.noise}, stale limit {c.stale_ms:g} ms, {_clock_text(c)}, "
                 f"records in {c.record_dir}")
    if report.runs:
        lines.append("")
        lines.append(f"{'run':>3}  {'start x, y, psi':<22} {'result':<28} {'time s':>6} {'ticks':>6} {'late':>5} "
                     f"{'missed':>6} {'age p99 ms':>10} {'e2e p50 ms':>10}  record")
        for run in report.runs:
            loop = (run.ticks.get("loop") or {}) if run.ticks else {}
            age = (run.latency.get("telemetry_age_ms") or {}) if run.latency else {}
            e2e = (run.latency.get("end_to_end_ms") or {}) if run.latency else {}
            record = "ok" if run.record.get("complete") else ("recovered" if run.record.get("recovered") else "INCOMPLETE")
            start = f"{run.start[0]:.2f}, {run.start[1]:.2f}, {run.start[2]:.2f}"
            result = f"{run.state} ({run.reason})"
            lines.append(f"{run.index:>3}  {start:<22} {result:<28.28} {_num(run.mission_time, '.1f'):>6} "
                         f"{_num(loop.get('ticks'), 'd'):>6} {_num(loop.get('late'), 'd'):>5} "
                         f"{_num(loop.get('missed'), 'd'):>6} {_num(age.get('p99'), '.1f'):>10} "
                         f"{_num(e2e.get('p50'), '.1f'):>10}  {record}")
        rate = report.success_rate()
        threshold = info.get("threshold", 1.0)
        lines.append("")
        if rate is not None:
            lo, hi = rate["interval"]
            lines.append(f"mission success {rate['successes']}/{rate['runs']} = {rate['rate']:.3f} "
                         f"({rate['confidence']:.0%} Clopper-Pearson {lo:.3f}-{hi:.3f}); bundle threshold {threshold:g}: "
                         f"{'met' if rate['rate'] >= threshold else 'NOT met'}")
        faulty = report.system_faults()
        if faulty:
            lines.append(f"SYSTEM FAULTS (no trials of the policy, the job fails): {len(faulty)} of {len(report.runs)} runs: "
                         + ", ".join(f"run {r.index} {r.reason or 'stall'}" for r in faulty))
    outcomes = report.outcomes()["subtasks"]
    if outcomes:
        lines.append("")
        lines.append(f"{'subtask':<8} {'SIL':>9} {'p SIL':>6} {'95% CI':>11} {'p_hat':>6}  failures")
        for sid, o in outcomes.items():
            p_hat = info.get("p_hat", {}).get(sid)
            failures = ", ".join(f"{cause} {n}" for cause, n in sorted(o["failures"].items())) or "-"
            lo, hi = clopper_pearson_interval(o["successes"], o["trials"], CONFIDENCE)
            lines.append(f"{sid:<8} {o['successes']:>4}/{o['trials']:<4} {o['successes'] / o['trials']:>6.2f} "
                         f"{f'{lo:.2f}-{hi:.2f}':>11} {_num(p_hat, '.3f'):>6}  {failures}")
    rows = report.fault_table()
    if rows:
        lines.append("")
        lines.append(f"{'case':<16} {'fault':<18} {'stop ms':>7} {'bound':>6} {'react ms':>8} {'halt s':>6} "
                     f"{'stale':>5} {'flight':>6} {'record':<10} {'daemon outcome':<44} ok")
        for row in rows:
            record = "recovered" if row["kind"] == "kill" and row["checks"].get("record_ok") else (
                "ok" if row["checks"].get("record_ok") else "BAD")
            goal = row["meets_100ms_goal"]
            stop = _num(row["stop_latency_ms"]) + ("*" if goal is False else "")
            lines.append(f"{row['case']:<16.16} {row['fault']:<18.18} {stop:>7} {_num(row['stop_bound_ms']):>6} "
                         f"{_num(row['daemon_reaction_ms']):>8} {_num(row['halt_s'], '.1f'):>6} "
                         f"{row['stale_commands'] + row['record_stale_ticks']:>5} {row['in_flight_commands']:>6} "
                         f"{record:<10} {row['daemon_outcome']:<44.44} {'yes' if row['ok'] else 'NO'}")
        lines.append("(stop: fault to the first zero command at the vehicle; * over the 100 ms goal; react: the daemon's "
                     "hazard event; halt: the true robot still; stale: motion from stale data, must be 0)")
        for row in rows:
            for note in row["notes"]:
                lines.append(f"  {row['case']}: {note}")
    if report.worker_failures:
        lines.append("")
        lines.append(f"worker failures (the runs were retried; what a lost attempt left is in {c.record_dir / 'lost'}):")
        lines += [f"  {f['task']} attempt {f['attempt']}: {f['error']}" for f in report.worker_failures]
    lines.append("")
    lines.append(f"outcomes: {c.record_dir / 'outcomes.json'}   report: {c.record_dir / 'sil.json'}")
    return "\n".join(lines)


def write_report(report: HarnessReport) -> Json:
    """D/outcomes.json (for vcrl plan/train --outcomes) and D/sil.json (everything, non-finite
    numbers as null); returns the latter's tree."""
    tree = cast(Json, json_safe(report.as_dict()))
    directory = report.config.record_dir
    (directory / "outcomes.json").write_text(json.dumps(report.outcomes(), indent=2) + "\n", encoding="utf-8")
    (directory / "sil.json").write_text(json.dumps(tree, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return tree
