"""`vcrl run`: fly a bundle on the robot (also `python -m vcrl.runtime`, see `main`).

Imports only the standard library at module level, so `vcrl run --help` works
anywhere; the daemon (numpy, onnxruntime, pymavlink) is imported by the handler.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

DESCRIPTION = """\
Load and verify a bundle, connect to the autopilot over MAVLink as its companion
computer, and run the meta-policy: each subtask's ONNX policy at the bundle's
control rate (80 Hz), velocity commands out, safety checks on every tick.
It arms or changes mode only with --arm / --set-mode, and moves the robot only
while the vehicle reports GUIDED (ArduPilot) or OFFBOARD (PX4) and armed. A second small
process, the guardian, sends zero velocity and HOLD should the daemon die without a word.
Exit codes: 0 goal reached, 1 mission failed, 2 bad config, 3 fault,
128+N stopped by signal N (SIGINT 130, SIGTERM 143)."""

EXAMPLE = """\
example:
  vcrl run bundles/warthog --connect udpin:127.0.0.1:14550 --set-mode --arm --record flight.mcap"""


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m vcrl.runtime`: the run command on its own, without the `vcrl` dispatcher.

    The dispatcher discovers its plugins with importlib.metadata, which costs the
    daemon process about 5 MB of its 80 MB budget; this parser is the same as
    `vcrl run`'s, with the dispatcher's error reporting (one line, exit code).
    """
    parser = argparse.ArgumentParser(
        prog="python -m vcrl.runtime", description=DESCRIPTION, epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="print tracebacks on errors")
    add_arguments(parser)
    args = parser.parse_args(argv)
    from vcrl.core.cli import call_with_flag_names
    from vcrl.core.errors import report_errors

    return report_errors("run", lambda: call_with_flag_names(handle, args), debug=args.debug)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "run",
        help="fly a bundle: the onboard daemon (MAVLink companion computer)",
        description=DESCRIPTION,
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=handle)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", type=Path, metavar="BUNDLE", help="bundle directory or archive (.tar, .tar.gz, .zip)")
    parser.add_argument(
        "--connect",
        required=True,
        metavar="URL",
        help="autopilot link: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE[:BAUD]",
    )
    parser.add_argument(
        "--profile",
        choices=("ardupilot", "px4"),
        default="ardupilot",
        help="autopilot dialect: ardupilot (GUIDED, body-frame velocity + yaw rate) or px4 (OFFBOARD, "
        "local velocity vector) (default: ardupilot)",
    )
    records = parser.add_mutually_exclusive_group()
    records.add_argument("--record", type=Path, metavar="DIR", help="write the flight record (ROS 2 bag, MCAP) here")
    records.add_argument("--record-dir", type=Path, metavar="DIR",
                         help="write the flight record into DIR/flight-YYYYMMDDTHHMMSSZ (a new one each start, "
                         "for a service)")
    parser.add_argument(
        "--frame-offset",
        metavar="X,Y,YAW",
        help="site origin in the autopilot's local frame: east m, north m, rotation rad of site +x from east "
        "(default: the bundle's geodetic anchor via GPS_GLOBAL_ORIGIN, else identity); "
        "write --frame-offset=X,Y,YAW when X is negative",
    )
    parser.add_argument(
        "--place-at-start", action="store_true",
        help="lay the site frame so the mission's initial pose is where the vehicle stands when telemetry "
        "starts (the transform is printed and recorded); instead of --frame-offset",
    )
    parser.add_argument("--signing-key", type=Path, metavar="FILE", help="MAVLink 2 signing secret (32 bytes, or 64 hex digits); unsigned input is then rejected")
    parser.add_argument(
        "--signing-state", type=Path, metavar="FILE",
        help="where the signing timestamps persist across runs, so a replay is refused after a restart "
        "(default: KEY.timestamps beside the --signing-key file; must be writable)",
    )
    parser.add_argument(
        "--trust", type=Path, metavar="PUBKEY",
        help="fly only a bundle whose manifest.sig verifies with this Ed25519 public key (PEM); "
        "unsigned or wrongly signed bundles are refused (exit 2)",
    )
    parser.add_argument("--arm", action="store_true", help="ask the autopilot to arm before the mission starts")
    parser.add_argument("--set-mode", action="store_true", help="ask for GUIDED / OFFBOARD before the mission starts")
    parser.add_argument("--system-id", type=int, default=1, metavar="N", help="the vehicle's MAVLink system id, also used as ours (default: 1)")
    parser.add_argument("--stale-ms", type=float, default=100.0, metavar="MS", help="largest telemetry age for a command (default: 100)")
    parser.add_argument(
        "--heartbeat-timeout", type=float, default=1.5, metavar="S", help="heartbeat age at which the link counts as lost (default: 1.5)"
    )
    parser.add_argument(
        "--on-stale",
        choices=("fault", "pause"),
        default="fault",
        help="stale or non-finite telemetry, or link loss, while executing: end in FAULT, or pause and resume "
        "once fresh and inside the subtask's entry set (default: fault)",
    )
    parser.add_argument(
        "--max-wait", type=float, default=60.0, metavar="S",
        help="longest wait for link, vehicle, start pose or resume before exiting with 3 (default: 60)",
    )
    parser.add_argument(
        "--rt-priority", type=int, default=10, metavar="N",
        help="SCHED_FIFO priority of the control loop when the OS permits (0: normal scheduling) (default: 10)",
    )
    parser.add_argument(
        "--clock", choices=("monotonic", "vehicle"), default="monotonic",
        help="monotonic: the computer's clock paces the loop (the robot); vehicle: the vehicle's TIMESYNC "
        "time beacons do, and each tick is answered (lockstep SIL, see docs/sil-vehicle.md) (default: monotonic)",
    )
    parser.add_argument(
        "--on-finish", choices=("hold", "disarm", "none"), default="hold",
        help="once the mission ends: ask for HOLD (ArduPilot; AUTO.LOITER on PX4), disarm, or nothing; the "
        "autopilot's answer is logged and recorded (default: hold)",
    )
    parser.add_argument(
        "--no-audit", action="store_true",
        help="skip the pre-flight audit of the autopilot's failsafe parameters (by default the daemon refuses "
        "to start when its death would leave the robot driving longer than --audit-limit, or the companion's "
        "death would leave it out of the autopilot's own stop mode longer than --firmware-limit)",
    )
    parser.add_argument("--fix-params", action="store_true",
                        help="set the failsafe parameters the audit asks for (recorded) instead of refusing")
    parser.add_argument("--audit-limit", type=float, default=1.5, metavar="S",
                        help="longest the daemon's death may leave the robot driving (default: 1.5)")
    parser.add_argument("--firmware-limit", type=float, default=3.5, metavar="S",
                        help="longest the companion computer's death (power cut) may leave the robot before the "
                        "autopilot's own failsafe stops it (default: 3.5)")
    parser.add_argument("--no-guardian", action="store_true",
                        help="do not start the dead-man guardian that stops the robot when the daemon dies (the "
                        "autopilot's failsafe is then the only stop, and the audit judges it against --audit-limit)")
    parser.add_argument("--json-log", action="store_true", help="JSON log lines even on a terminal")


def lean_pymavlink() -> None:
    """Set up pymavlink for a daemon process, before anything imports it.

    MAVLink 2 framing with only the `common` dialect (every message the runtime
    sends or reads is in it; others parse as unknown and are ignored). The daemon
    itself no longer imports mavutil (runtime.link); should a library it loads do
    so, the MAVLink 1 `all` dialect mavutil imports only to help pyinstaller stays
    out (7 MB of resident memory). Done here, not in `runtime.link`, so a process
    that imports the runtime as a library (tests, SIL) keeps whatever pymavlink
    setup it chose.
    """
    os.environ.setdefault("MAVLINK20", "1")
    os.environ.setdefault("MAVLINK_DIALECT", "common")
    if "pymavlink.mavutil" not in sys.modules:
        # A None entry makes that import fail, which mavutil tolerates (try/except around it).
        sys.modules.setdefault("pymavlink.dialects.v10.all", None)  # type: ignore[arg-type]


def handle(args: argparse.Namespace) -> int:
    lean_pymavlink()
    from vcrl.core.errors import ConfigError
    from vcrl.core.frames import parse_frame_offset
    from vcrl.runtime.daemon import ClockSource, Daemon, DaemonConfig, OnFinish
    from vcrl.runtime.link import Profile
    from vcrl.runtime.safety import StalePolicy

    frame_offset = None if args.frame_offset is None else parse_frame_offset(args.frame_offset)
    for option, value in (("--stale-ms", args.stale_ms), ("--heartbeat-timeout", args.heartbeat_timeout),
                          ("--max-wait", args.max_wait), ("--audit-limit", args.audit_limit),
                          ("--firmware-limit", args.firmware_limit)):
        if not (math.isfinite(value) and value > 0.0):
            msg = f"{option}: expected a finite number > 0, got {value:g}"
            raise ConfigError(msg)
    record = args.record
    if args.record_dir is not None:
        import datetime as dt

        record = args.record_dir / dt.datetime.now(dt.UTC).strftime("flight-%Y%m%dT%H%M%SZ")
    config = DaemonConfig(
        bundle=args.bundle,
        connect=args.connect,
        profile=Profile(args.profile),
        record=record,
        frame_offset=frame_offset,
        place_at_start=args.place_at_start,
        signing_key=args.signing_key,
        signing_state=args.signing_state,
        trust=args.trust,
        arm=args.arm,
        set_mode=args.set_mode,
        system_id=args.system_id,
        stale_after=args.stale_ms / 1000.0,
        heartbeat_timeout=args.heartbeat_timeout,
        on_stale=StalePolicy(args.on_stale),
        max_wait=args.max_wait,
        json_log=args.json_log,
        on_finish=OnFinish(args.on_finish),
        audit=not args.no_audit,
        fix_params=args.fix_params,
        audit_limit=args.audit_limit,
        firmware_limit=args.firmware_limit,
        guardian=not args.no_guardian,
        realtime_priority=args.rt_priority,
        clock=ClockSource(args.clock),
    )
    daemon = Daemon(config)
    daemon.setup()
    return daemon.run()
