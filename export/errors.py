"""Errors of the exporter and bundle verifier."""

from __future__ import annotations


class ExportError(Exception):
    """Base of the exporter's errors; `exit_code` is what the CLI exits with."""

    exit_code = 2
