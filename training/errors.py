"""Errors of the training stack."""

from __future__ import annotations

from vcrl.core.errors import EXIT_JOB_FAILED, ConfigError


class TrainingError(ConfigError):
    """Base of the training stack's errors (bad input unless a subclass says otherwise)."""


class NoReliablePlan(TrainingError):
    """The loop ran out of options: no meta-policy can reach the task's threshold."""

    exit_code = EXIT_JOB_FAILED
