"""Errors of the training stack."""

from __future__ import annotations


class TrainingError(Exception):
    """Base of the training stack's errors; `exit_code` is what the CLI exits with."""

    exit_code = 2


class NoReliablePlan(TrainingError):
    """The loop ran out of options: no meta-policy can reach the task's threshold."""

    exit_code = 1
