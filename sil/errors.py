"""Errors of the software-in-the-loop harness, the vehicle and the bag tools."""

from __future__ import annotations


class SilError(Exception):
    """Base of the SIL package's errors; `exit_code` is what the CLI exits with."""

    exit_code = 2
