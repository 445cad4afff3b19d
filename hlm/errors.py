"""Errors of the high-level model planner (exit code 2 for bad input, as the CLI maps it)."""

from __future__ import annotations


class HlmError(Exception):
    """Base of the planner's errors; `exit_code` is what the CLI exits with."""

    exit_code = 2
