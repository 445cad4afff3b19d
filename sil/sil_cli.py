"""`vcrl sil`: run a bundle in software-in-the-loop N times, with faults, and assess it.

Imports only the standard library at module level; the harness is imported by the handler.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from vcrl.core.cli import speedup_factor
from vcrl.core.extras import needs

DESCRIPTION = """\
Run the bundle's mission in SIL: for each run, `vcrl sil-vehicle` (pybullet Husky behind an
ArduPilot Rover or PX4 personality) and the unmodified onboard daemon `vcrl run` as separate
processes talking MAVLink over UDP on 127.0.0.1, the start pose sampled uniformly from the
first subtask's entry region. Reports per run and overall: success, time, per-subtask outcomes
(successes/trials, failure causes), tick statistics, latency and the flight records, and writes
D/outcomes.json (the format `vcrl plan --outcomes` / `vcrl train --outcomes` read) and D/sil.json.

Clocks: --lockstep (the default) puts the vehicle and the daemon (`vcrl run --clock vehicle`) on
one simulated clock carried over MAVLink: the vehicle steps no further until the daemon's tick is
done, so a loaded machine slows a run down but cannot change it (same seed, same commands), and
--speedup max runs it as fast as both processes go; --jobs runs several at once. --realtime runs
both on the wall clock, as on the robot: for timing and latency figures, which a busy machine spoils.
Outcome classes: a policy failure (timeout, collision, leaving the site) is a trial and counts;
a system fault (stale telemetry, link loss, a stalled harness) is reported and fails the job.

Certify (--certify, lockstep only, replaces --runs): run as many missions as it takes to confirm or
refute the bundle's low-fidelity certificate (the manifest's `certificate`: P(success) >= required at
its confidence) by a group-sequential rule (vcrl.core.stats.GroupSequential): looks at 72, 144, 288
and 576 missions for 0.95 at 95%, each spending alpha / 2^i a side, the runs of a look in parallel
(--jobs). It reports the SIL lower bound beside the certificate's and the verdict: confirmed (exit
0), refuted or undecided at the last look (exit 1); a system fault stops it and fails the job (exit 1).

Ray (--executor ray, the cluster extra): each run, its vehicle and daemon, is one Ray task of one
CPU, on this machine (--ray-address none) or on a cluster's nodes (auto or HOST:PORT; the bundle,
the mission and --out on storage every node mounts at the same path). Runs come back as they finish
and are stored by number, so the report equals the local one for the same seed; a worker that dies
under a run is recorded in D/sil.json and the run retried, what the lost attempt left moved to D/lost.

Faults (--faults, T s after the mission started executing, D s long): freeze@T+D, stuck@T+D,
nan@T+D, cut@T+D, loss@T+D=P, mode@T[+D]=NAME (switched back after D), kill@T (kill -9 of the
daemon). For each: stop latency (fault to the first zero command at the vehicle), stale commands
(must be 0), whether the record survived. --faults-matrix runs every class once.

Exit codes: without faults 0 when the success rate meets the bundle's threshold (1 - delta),
with faults 0 when every fault's safety checks hold; 1 otherwise; 2 bad input; 3 the harness
could not run (a child would not start or died); 128+N stopped by signal N."""

EXAMPLE = """\
examples:
  vcrl sil bundles/warthog --runs 200 --jobs 2
  vcrl sil bundles/warthog --certify --jobs 2
  vcrl sil bundles/warthog --runs 200 --executor ray --ray-address auto
  vcrl sil bundles/warthog --realtime --runs 5
  vcrl sil bundles/warthog --faults freeze@2+1,kill@6 --out sil-faults
  vcrl sil bundles/warthog --faults-matrix --json"""


@needs("sil")
def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sil",
        help="run a bundle in software-in-the-loop (pybullet vehicle + onboard daemon), with fault injection",
        description=DESCRIPTION,
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("bundle", type=Path, metavar="BUNDLE", help="bundle directory or archive")
    parser.add_argument("--mission", type=Path, metavar="M",
                        help="the mission YAML the bundle was made from (default: missions/<name>.yaml, checked by sha256)")
    parser.add_argument("--runs", type=int, default=1, metavar="N", help="runs of the mission (default 1)")
    parser.add_argument("--faults", default="", metavar="SPEC[,SPEC...]", help="faults injected into every run")
    parser.add_argument("--faults-matrix", action="store_true",
                        help="one run per fault class (plus a freeze under --on-stale pause), from the entry centre; "
                        "replaces --runs/--faults")
    parser.add_argument("--out", type=Path, default=Path("sil-out"), metavar="DIR",
                        help="records, logs, outcomes.json and sil.json go into a new DIR/run-N, as vcrl demo's "
                        "(default: sil-out)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of tables")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of run 1 (run k uses S + k - 1; default 0)")
    parser.add_argument("--noise", default="default", metavar="SPEC",
                        help="vehicle estimator noise: default, none or key=value,... (see vcrl sil-vehicle)")
    parser.add_argument("--latency-ms", metavar="A[,B]", help="vehicle link latency (see vcrl sil-vehicle)")
    parser.add_argument("--jitter-ms", metavar="A[,B]", help="vehicle link jitter")
    parser.add_argument("--loss", metavar="A[,B]", help="vehicle link loss probability")
    parser.add_argument("--personality", choices=("ardupilot", "px4"), default="ardupilot",
                        help="autopilot of the vehicle and profile of the daemon (default ardupilot)")
    parser.add_argument("--stale-ms", type=float, default=100.0, metavar="MS", help="the daemon's --stale-ms (default 100)")
    parser.add_argument("--on-stale", choices=("fault", "pause"), default="fault", help="the daemon's --on-stale")
    parser.add_argument("--max-wait", type=float, default=20.0, metavar="S", help="the daemon's --max-wait (default 20)")
    parser.add_argument("--start", choices=("sample", "centre"), default="sample",
                        help="start pose: uniform over the first entry region (default) or its centre")
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="one simulated clock for vehicle and daemon (default)")
    clock.add_argument("--realtime", action="store_true", help="vehicle and daemon on the wall clock instead")
    parser.add_argument("--speedup", type=speedup_factor, default=math.inf, metavar="N|max",
                        help="lockstep: at most N times real time, or max (default max)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="runs at once, each its own vehicle and daemon (default 1); with --executor ray the cap on "
                        "runs in flight (default twice the cluster's CPUs)")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="where runs go: supervised by this process (default), or one Ray task each, on this "
                        "machine or a cluster (lockstep only; docs/cluster.md)")
    parser.add_argument("--ray-address", default="none", metavar="auto|HOST:PORT|none",
                        help="with --executor ray: the cluster to join (auto: the one this machine is in; HOST:PORT: "
                        "its head), or none for a new Ray on this machine (default none)")
    parser.add_argument("--physics-hz", type=float, default=240.0, metavar="HZ",
                        help="the vehicle's physics rate (default 240, the fidelity the SIL is measured at; a lower "
                        "rate must be a multiple of the control rate: see docs/sil-vehicle.md for what it changes)")
    parser.add_argument("--certify", action="store_true",
                        help="run missions until the bundle's certificate is confirmed or refuted (sequential; replaces --runs)")
    parser.add_argument("--plot", action="store_true", help="also draw Figure 3 of the runs to D/runs.png")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    from vcrl.sil import children, faultplan, harness
    from vcrl.sil import report as sil_report

    config = _config(args)
    previous = children.install_signal_handlers()
    executor = None
    try:
        executor = _executor(args)
        if args.certify:
            code, output = _certify(args, config, executor)
        else:
            matrix = faultplan.matrix_cases() if args.faults_matrix else ()
            report = harness.run_harness(harness.matrix_config(config) if args.faults_matrix else config,
                                         matrix=matrix, progress=_progress, executor=executor)
            tree = sil_report.write_report(report)
            if args.plot:
                harness.plot_report(report, config.record_dir / "runs.png")
            output = json.dumps(tree, indent=2) if args.json else sil_report.format_report(report)
            code = 0 if report.passed() else 1
    except children.HarnessInterrupted as exc:
        print(f"vcrl sil: {exc} received: children stopped, records in {config.record_dir}", file=sys.stderr)
        return 128 + exc.signum
    finally:
        if executor is not None:  # an interrupted batch: Ray stops the runs in flight (their workers, and so their children)
            executor.shutdown(wait=True, cancel_futures=True)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    # Printed once Ray is gone: while it is connected, the driver's stdout carries Ray's own notes (training.executor_ray).
    print(output)
    return code


def _executor(args: argparse.Namespace) -> Any:
    """None for runs supervised here; for --executor ray, one connected to the cluster (each run a task of one CPU:
    in lockstep the vehicle and the daemon take turns). The seam loads Ray's backend by its kind: vcrl.sil never
    imports it (it lives in vcrl.training)."""
    if args.executor != "ray":
        return None
    from vcrl.core.executor import PLAIN, make_executor, parse_ray_address

    _progress(f"vcrl sil: connecting to Ray ({args.ray_address})")
    return make_executor("ray", args.jobs, parse_ray_address(args.ray_address), PLAIN)


def _certify(args: argparse.Namespace, config: Any, executor: Any) -> tuple[int, str]:
    """The sequential check; its exit code and what to print."""
    import threading
    from dataclasses import replace

    from vcrl.core.progress import Batch
    from vcrl.runtime.bundle import load_bundle
    from vcrl.sil import certify, harness
    from vcrl.sil import report as sil_report
    from vcrl.sil.errors import SilError

    certificate = load_bundle(args.bundle).manifest.certificate
    if certificate is None:
        msg = f"--certify: {args.bundle}: manifest.json: certificate: expected a certified bundle's certificate, got none"
        raise SilError(msg)
    rule = certify.rule_for(certificate)
    schedule = rule.schedule
    runs: list[Any] = []
    failures: list[dict[str, Any]] = []
    info: dict[str, Any] = {}
    lock = threading.Lock()
    began = time.monotonic()

    def source(first: int, count: int) -> list[Any]:
        look = schedule.index(first - 1 + count) + 1
        bar = Batch(sys.stderr, f"certify look {look}/{len(schedule)} (missions {first}-{first + count - 1})", count)

        def finished(run: Any) -> None:
            with lock:
                bar.finished(run.success)

        try:
            part = harness.run_harness(replace(config, runs=count), first=first, progress=bar.say, finished=finished,
                                       executor=executor)
        finally:
            bar.close()
        info.update(part.bundle_info)
        runs.extend(part.runs)
        failures.extend(part.worker_failures)
        return part.runs

    def on_look(look: Any) -> None:
        bounds = "" if look.lower is None else f", {look.lower:.4f} <= p <= {look.upper:.4f} at alpha {look.alpha:.4g} a side"
        _progress(f"certify: look at {look.trials}: {look.successes}/{look.trials}{bounds}: {look.verdict.value}")

    result = certify.certify(certificate, source, on_look=on_look)
    wall = time.monotonic() - began
    report = sil_report.HarnessReport(replace(config, runs=len(runs)), runs, bundle_info=info, worker_failures=failures)
    tree = sil_report.write_report(report)
    tree["certify"] = {**result.as_dict(), "wall_time_s": wall}
    (config.record_dir / "sil.json").write_text(json.dumps(tree, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    code = 0 if result.passed() else 1
    if args.json:
        return code, json.dumps(tree, indent=2)
    return code, sil_report.format_report(report) + "\n" + result.describe() + f"; {len(runs)} missions in {wall:.0f} s wall"


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _config(args: argparse.Namespace) -> Any:
    from vcrl.core.errors import VcrlError
    from vcrl.runtime.bundle import load_bundle
    from vcrl.sil import faultplan, harness, runs
    from vcrl.sil.autopilot import PERSONALITIES
    from vcrl.sil.errors import SilError
    from vcrl.sil.estimator import parse_noise
    from vcrl.sil.netem import parse_pair

    if args.certify and (args.realtime or args.faults or args.faults_matrix):
        given = "--realtime" if args.realtime else ("--faults" if args.faults else "--faults-matrix")
        msg = f"--certify: expected lockstep runs without faults (policy outcomes are the trials), got {given}"
        raise SilError(msg)
    from vcrl.core.executor import parse_ray_address, require_executor

    parse_ray_address(args.ray_address)
    if args.executor == "ray":
        if args.realtime:
            msg = "--executor ray: expected lockstep runs (runs on the wall clock on shared workers spoil each other's timing), got --realtime"
            raise SilError(msg)
        require_executor("ray")
    if args.runs < 1:
        msg = f"--runs: expected a number of runs >= 1, got {args.runs}"
        raise SilError(msg)
    if args.jobs is not None and args.jobs < 1:
        msg = f"--jobs: expected a number of runs at once >= 1, got {args.jobs}"
        raise SilError(msg)
    if args.realtime and (args.jobs or 1) > 1:
        msg = f"--jobs: expected 1 with --realtime (parallel runs on the wall clock disturb each other's timing), got {args.jobs}"
        raise SilError(msg)
    for option, value in (("--stale-ms", args.stale_ms), ("--max-wait", args.max_wait)):
        if not (math.isfinite(value) and value > 0.0):
            msg = f"{option}: expected a finite number > 0, got {value:g}"
            raise SilError(msg)
    parse_noise(args.noise)
    faults = faultplan.parse_fault_plans(args.faults)
    modes = PERSONALITIES[args.personality].modes
    for plan in faults:
        if plan.kind == "mode" and plan.value not in modes:
            msg = f"--faults {plan.spec}: value: expected a {args.personality} mode ({', '.join(modes)}), got {plan.value!r}"
            raise SilError(msg)
    try:
        bundle = load_bundle(args.bundle)
    except VcrlError as exc:
        raise SilError(str(exc)) from exc
    control_hz = bundle.manifest.mission.rates.control_hz
    ratio = args.physics_hz / control_hz if math.isfinite(args.physics_hz) and args.physics_hz > 0.0 else math.nan
    if not (math.isfinite(ratio) and ratio >= 1.0 and abs(ratio - round(ratio)) < 1e-9):
        msg = (f"--physics-hz: expected a whole multiple of the bundle's control rate {control_hz:g} Hz "
               f"(e.g. {2 * control_hz:g} or {3 * control_hz:g}), got {args.physics_hz:g}")
        raise SilError(msg)
    root = Path(harness.__file__).resolve().parents[1]
    mission = harness.find_mission(bundle, args.mission, [Path.cwd() / "missions", root / "missions"])
    record_dir = runs.fresh_directory(args.out)
    link: list[str] = []
    for option, value in (("--latency-ms", args.latency_ms), ("--jitter-ms", args.jitter_ms), ("--loss", args.loss)):
        if value is not None:
            parse_pair(value, option, high=1.0 if option == "--loss" else math.inf)
            link += [option, value]
    return runs.HarnessConfig(
        bundle=args.bundle.resolve(),
        mission=mission.resolve(),
        record_dir=record_dir.resolve(),
        runs=args.runs,
        faults=faults,
        seed=args.seed,
        noise=args.noise,
        personality=args.personality,
        stale_ms=args.stale_ms,
        on_stale=args.on_stale,
        max_wait=args.max_wait,
        start=args.start,
        link=tuple(link),
        lockstep=not args.realtime,
        speedup=args.speedup,
        jobs=args.jobs or 1,
        executor=args.executor,
        physics_hz=args.physics_hz,
    )
