"""Errors of the onboard runtime.

Every vcrl error carries the process exit code the CLI returns for it:
0 ok, 1 the job failed (e.g. the mission failed), 2 bad input or config,
3 a fault at run time. Messages name the file, the field, what was expected
and what was found.
"""

from __future__ import annotations

from pathlib import Path

EXIT_OK = 0
EXIT_JOB_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_FAULT = 3


class VcrlError(Exception):
    """Base of the runtime's errors; `exit_code` is what the CLI exits with."""

    exit_code = EXIT_BAD_INPUT


class ConfigError(VcrlError):
    """Bad input: a mission file, bundle, command-line value or key file."""

    exit_code = EXIT_BAD_INPUT


class BundleError(ConfigError):
    """A bundle that fails its schema or integrity checks; the runtime refuses to start."""


class MissionFailed(VcrlError):
    """The mission ran but did not reach its goal."""

    exit_code = EXIT_JOB_FAILED


class RuntimeFault(VcrlError):
    """A fault at run time (link loss, stale or non-finite telemetry, a bad model)."""

    exit_code = EXIT_FAULT


def field_error(path: str | Path, field: str, expected: str, got: object) -> ConfigError:
    """Build the one-line error `<file>: <field>: expected X, got Y`."""
    msg = f"{path}: {field}: expected {expected}, got {got!r}"
    return ConfigError(msg)
