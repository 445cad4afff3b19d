"""`vcrl train`: the iterative compositional RL loop, into a resumable run directory.

Estimate, plan with the HLM, train the subtask with the largest gap, repeat until the
meta-policy's predicted success meets 1 - delta; then certify: fresh whole-mission
rollouts must give a Clopper-Pearson lower bound >= 1 - delta at the mission's confidence,
each attempt spending part of it, a failed one training the subtask furthest short
(docs/certification.md); then whole-mission rollouts of the composition and the report
(RUNDIR/report.md). Killed at any point, the same command
continues where it stopped. `--reuse RUNDIR` starts from an earlier run's policies of
subtasks with unchanged geometry (re-estimated here before they are trusted).
`--outcomes FILE...` adds successes/trials per subtask measured elsewhere (SIL, hardware;
see `vcrl plan`), pooled with or overriding the low-fidelity estimates of the policies
the run starts from.

Exit codes: 0 done (certified), 1 no meta-policy can reach the threshold or none could be certified,
2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, TextIO

from vcrl.core.extras import needs


@needs("train")
def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train subtask policies until the HLM plan meets the task (resumable run directory)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("mission", type=Path, metavar="MISSION", help="mission YAML (missions/*.yaml)")
    parser.add_argument("--out", type=Path, required=True, metavar="RUNDIR", help="run directory (created, or resumed)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole run (default 0)")
    parser.add_argument(
        "--budget-scale", type=float, default=1.0, metavar="F",
        help="scale every step budget of the mission (initial, per round, max) by F (default 1)",
    )
    parser.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="parallel training/estimation jobs (default: the cores)"
    )
    parser.add_argument(
        "--rollouts", type=int, default=None, metavar="N",
        help="rollouts per subtask estimate (default: the mission's estimation_rollouts)",
    )
    parser.add_argument(
        "--composition-rollouts", type=int, default=100, metavar="N",
        help="whole-mission rollouts of the final composition (default 100)",
    )
    parser.add_argument("--reuse", type=Path, default=None, metavar="RUNDIR", help="start from this run's policies")
    parser.add_argument(
        "--outcomes", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
        help="outcome files (successes/trials per subtask from SIL or hardware)",
    )
    parser.add_argument(
        "--outcomes-mode", choices=("combine", "override"), default="combine",
        help="pool the outcomes with the low-fidelity estimates, or replace them (default combine)",
    )
    parser.add_argument(
        "--confidence", type=float, default=None,
        help="confidence of the guarantee and the certificate (default: the mission's task.confidence, 0.95)",
    )
    parser.add_argument(
        "--no-certify", dest="certify", action="store_false",
        help="stop when the estimates meet the specifications (the paper's rule), without certifying",
    )
    parser.add_argument(
        "--executor", choices=("local", "serial", "ray"), default="local",
        help="where jobs run: a local process pool, in this process (debugging), or on Ray (docs/cluster.md)",
    )
    parser.add_argument(
        "--ray-address", default="none", metavar="auto|HOST:PORT|none",
        help="with --executor ray: the cluster to join (auto: the one this machine is in; HOST:PORT: its head), "
        "or none for a new Ray on this machine (default none)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress output (CI)")
    parser.set_defaults(func=handle)


class TerminalProgress:
    """The loop's `Progress` on stderr: a live bar over the running jobs, and a line per event.

    On a terminal the bar (vcrl.core.progress) shows the steps of the jobs in flight, the rate,
    the ETA and the current estimates, redrawn every second; in a log a plain line of the same
    every 15 s. Jobs, estimates and the per-round table are printed as lines either way.
    """

    def __init__(self, stream: TextIO, *, refresh_s: float = 1.0, every_s: float = 15.0) -> None:
        from vcrl.core.progress import open_meter

        self.meter = open_meter(stream, "steps", refresh_s=refresh_s, every_s=every_s, unit_scale=True)
        self.wants_job_progress = True
        self._jobs: dict[str, tuple[int, int]] = {}
        self._estimates: dict[str, float] = {}
        self._reach = ""

    def _key(self, job: Any) -> str:
        return f"{job.subtask}#{job.index}"

    def _status(self) -> None:
        estimates = " ".join(f"{s} {p:.2f}" for s, p in self._estimates.items())
        self.meter.status(" | ".join(t for t in (f"p_hat {estimates}" if estimates else "", self._reach) if t))

    def close(self) -> None:
        self.meter.close()

    def note(self, text: str) -> None:
        self.meter.write(text)

    def round(self, summary: Any) -> None:
        from vcrl.training.report import route_table

        head = (
            f"solve {summary.solve}: path {' '.join(summary.path)}, predicted {summary.reach_with_estimates:.3f} "
            f"with p_hat (needs {summary.threshold:g})"
        )
        rows = [r for r in summary.rows if r.required is not None or r.steps > 0]
        self.meter.write(f"{head}\n{route_table(rows)}\n  -> {summary.verdict}")
        self._reach = f"reach {summary.reach_with_estimates:.3f}/{summary.threshold:g}"
        self._status()

    def job_started(self, job: Any, start_step: int) -> None:
        if all(done >= total for done, total in self._jobs.values()):
            self._jobs = {}  # a new batch of jobs: the bar starts again
        self._jobs[self._key(job)] = (0, job.steps)
        self.meter.stage(f"train {' '.join(sorted({k.split('#')[0] for k in self._jobs}))}",
                         sum(total for _, total in self._jobs.values()))
        self.meter.write(f"train {job.subtask} job {job.index}: {job.steps:,} steps from {start_step:,} ({job.reason})")

    def job_progress(self, job: Any, done: int, total: int) -> None:
        key = self._key(job)
        if key in self._jobs:
            self._jobs[key] = (min(done, total), total)
            self.meter.advance(sum(d for d, _ in self._jobs.values()))

    def job_finished(self, job: Any, entry: Any) -> None:
        key = self._key(job)
        if key in self._jobs:
            total = self._jobs[key][1]
            self._jobs[key] = (total, total)
            self.meter.advance(sum(d for d, _ in self._jobs.values()))
        self.meter.write(f"trained {job.subtask} job {job.index}: {entry.steps:,} steps in {entry.wall_s:.1f} s")

    def estimated(self, subtask: str, record: Any) -> None:
        f = record.failures
        self._estimates[subtask] = record.p_hat
        self._status()
        self.meter.write(
            f"estimated {subtask} at {record.steps:,} steps: p_hat {record.p_hat:.3f} "
            f"({record.successes}/{record.trials}; timeouts {f.get('timeout', 0)}, collisions {f.get('collision', 0)})"
        )


def handle(args: argparse.Namespace) -> int:
    from vcrl.core.executor import parse_ray_address, require_executor
    from vcrl.training.loop import Silent, TrainConfig, run_training

    ray_address = parse_ray_address(args.ray_address)
    require_executor(args.executor)
    config = TrainConfig(
        mission=args.mission,
        out=args.out,
        seed=args.seed,
        budget_scale=args.budget_scale,
        workers=args.jobs,
        executor=args.executor,
        ray_address=ray_address,
        rollouts=args.rollouts,
        composition_rollouts=args.composition_rollouts,
        reuse=args.reuse,
        outcomes=tuple(args.outcomes),
        outcomes_mode=args.outcomes_mode,
        confidence=args.confidence,
        certify=args.certify,
    )
    if args.quiet:
        result = run_training(config, Silent())
    else:
        progress = TerminalProgress(sys.stderr)
        try:
            result = run_training(config, progress)
        finally:
            progress.close()
    final = result.final or {}
    plan = final.get("plan", {})
    composition = final.get("composition", {})
    lo, hi = composition.get("ci95", (0.0, 0.0))
    print(f"run: {result.rundir} ({result.status})")
    print(f"route: {' '.join(plan.get('path', []))}")
    print(
        f"predicted success {plan.get('predicted_reach', 0.0):.4f}, guarantee from the training estimates >= "
        f"{plan.get('guarantee', {}).get('lower_bound', 0.0):.4f} at "
        f"{plan.get('guarantee', {}).get('confidence', 0.0):.0%}; empirical "
        f"{composition.get('successes', 0)}/{composition.get('rollouts', 0)} (95% CI {lo:.3f}-{hi:.3f})"
    )
    summary = final.get("certification")
    if summary and summary.get("last"):
        from vcrl.core.certificate import Certificate

        last = Certificate.from_json(summary["last"], file=str(result.rundir / "final.json"))
        print(f"certificate: {last.describe()}")
        print(
            f"certification cost: {summary['attempts']} attempt(s), {summary['missions']:,} missions + "
            f"{summary['subtask_rollouts']:,} subtask rollouts, {summary['env_steps']:,} env steps, "
            f"{summary['wall_s']:.1f} s"
        )
    print(f"total steps {final.get('total_steps', 0):,}, wall time {final.get('wall_s', 0.0) / 60:.1f} min")
    print(f"report: {result.rundir / 'report.md'}")
    return 0
