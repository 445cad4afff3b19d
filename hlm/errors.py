"""Errors of the high-level model planner (exit code 2 for bad input, as the CLI maps it)."""

from __future__ import annotations


class HlmError(Exception):
    """Base of the planner's errors; `exit_code` is what the CLI exits with."""

    exit_code = 2


class CompositionError(HlmError):
    """Subtasks that are not composable: an exit region overlaps an entry region without lying inside it."""


class CompatibilityError(HlmError):
    """Subtasks that are not compatible with the task (paper, Sec. II-A)."""


class ModelError(HlmError):
    """A malformed high-level model: unknown state or subtask, probability outside [0, 1], no goal path."""


class OutcomeError(HlmError):
    """Malformed outcome data (successes/trials per subtask)."""


class VerificationError(HlmError):
    """An answer of the optimizer failed its independent check: a bug, never bad input."""

    exit_code = 3
