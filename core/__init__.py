"""The contracts every vcrl package shares: mission, bundle and run-directory schemas, regions,
frames, the observation contract, JSON I/O, statistics, the error tree and the CLI dispatcher.

Imports only the standard library, numpy and PyYAML.
"""

from __future__ import annotations


def __getattr__(name: str) -> str:
    """`__version__`: the installed distribution's version (pyproject.toml is its one source).

    Looked up on first use, not at import: importlib.metadata costs every process that imports
    vcrl.core (the daemon's among them) about 3 MB and tens of milliseconds.
    """
    if name == "__version__":
        from importlib.metadata import version

        return version("vcrl")
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)
