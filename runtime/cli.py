"""The `vcrl` command line.

Subcommands are plugins registered under the entry-point group `vcrl.commands`
(see pyproject.toml): each value is a function `register(subparsers)` that adds
its parser and sets `func`, a handler `(args) -> int`. Plugin modules import only
the standard library at module level, so `vcrl --help` and `vcrl run --help` work
on the robot install; heavy stacks are imported inside the handlers.

Exit codes: 0 ok, 1 the job failed, 2 bad input or config, 3 a fault at run time.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points

from runtime.errors import EXIT_BAD_INPUT, EXIT_FAULT

# Order in `vcrl --help`: the pipeline from planning to the robot and back.
COMMAND_ORDER = (
    "demo", "plan", "train", "export", "verify", "run",
    "sil", "sil-vehicle", "replay", "assess", "plot",
)

# Which extra provides a module, for the message when it is not installed.
EXTRA_OF_MODULE = {
    "torch": "train", "stable_baselines3": "train", "gymnasium": "train", "onnx": "train",
    "cvxpy": "plan", "scipy": "plan",
    "pybullet": "sil", "pybullet_data": "sil", "rosbags": "sil", "matplotlib": "sil",
}


def _order(name: str) -> tuple[int, str]:
    return (COMMAND_ORDER.index(name) if name in COMMAND_ORDER else len(COMMAND_ORDER), name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vcrl",
        description="Verifiable, compositional RL controllers for real robots.",
    )
    parser.add_argument("--debug", action="store_true", help="print tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="vcrl.commands"), key=lambda e: _order(e.name)):
        register: Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None] = ep.load()
        register(subparsers)
    return parser


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int | None] = args.func
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except ModuleNotFoundError as exc:
        if args.debug:
            traceback.print_exc()
        top = (exc.name or "").split(".")[0]
        extra = EXTRA_OF_MODULE.get(top)
        if extra is None:
            print(f"error: internal: {_one_line(exc)} (run with --debug for the traceback)", file=sys.stderr)
            return EXIT_FAULT
        print(
            f"error: vcrl {args.command} needs the '{extra}' extra, not installed here "
            f"(no module {top!r}): pip install 'vcrl[{extra}]'",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    except Exception as exc:
        if args.debug:
            traceback.print_exc()
        code = getattr(exc, "exit_code", None)
        if isinstance(code, int):
            print(f"error: {_one_line(exc)}", file=sys.stderr)
            return code
        print(
            f"error: internal: {type(exc).__name__}: {_one_line(exc)} (run with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_FAULT


if __name__ == "__main__":
    sys.exit(main())
