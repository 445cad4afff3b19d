"""Import hygiene: the robot install stays light.

Every module of `core/`, `runtime/` and `hlm/` is imported in a clean interpreter; none of
the heavy stacks may get loaded. A second check blocks the heavy stacks outright
(as on the robot, where they are not installed) and runs `vcrl --help` and
`vcrl run --help`. The import graph itself is checked in tests/test_layers.py.
"""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "stable_baselines3", "gymnasium", "pybullet", "cvxpy", "rosbags", "matplotlib", "ray")


def _modules(package: str) -> list[str]:
    return [f"vcrl.{package}"] + [f"vcrl.{package}.{m.name}" for m in pkgutil.iter_modules([str(ROOT / package)])]


@pytest.mark.parametrize("package", ["core", "runtime", "hlm"])
def test_importing_loads_no_heavy_stack(package: str, tmp_path: Path) -> None:
    modules = [m for m in _modules(package) if not m.endswith(".__main__")]
    code = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout)
    assert loaded == [], f"importing {package} loaded {loaded}"


BLOCKER = """
import sys
HEAVY = {heavy!r}
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in HEAVY:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, Block())
from vcrl.core.cli import main
try:
    main({argv!r})
except SystemExit as exc:
    sys.exit(exc.code)
"""


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"]])
def test_help_works_without_heavy_stacks(argv: list[str]) -> None:
    code = BLOCKER.format(heavy=HEAVY, argv=argv)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "usage: vcrl" in out.stdout


DAEMON_START = """
import json, sys
before = set(sys.modules)
from vcrl.runtime.run_cli import lean_pymavlink
lean_pymavlink()
import vcrl.runtime.daemon
from vcrl.runtime.bundle import load_bundle
load_bundle({bundle!r})
print(json.dumps(sorted(m for m in {unneeded!r} if m in sys.modules and m not in before)))
"""
UNNEEDED_AT_START = ("yaml", "importlib.metadata", "pymavlink.mavutil", "numpy.ma", "ssl", "email")
"""What a daemon's start has no use for, each measured at megabytes or tens of milliseconds."""


def test_the_daemon_starts_without_what_it_does_not_use(tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT))
    from tests.fixtures.bundles import make_test_bundle

    bundle = make_test_bundle(tmp_path / "bundle", subtask_ids=["c0"])
    code = DAEMON_START.format(bundle=str(bundle), unneeded=UNNEEDED_AT_START)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []


RECORDING = """
import json, sys
from vcrl.runtime.loop import TickDiagnostics
from vcrl.runtime.record import FlightRecorder
with FlightRecorder({path!r}) as recorder:
    for i in range(200):
        recorder.odom(i / 80, 0.1 * i, 0.0, 0.0, 1.0, 0.0)
        recorder.command(i / 80, 1.0, 0.0)
        recorder.diagnostics(i / 80, TickDiagnostics(i, 0.0, 0.01, 9.0, 2.0, "executing", "c0", [0.5] * 8, (1.0, 0.0), i))
assert recorder.close().error is None
print(json.dumps(sorted(m for m in ("rosbags", "yaml", "ruamel") if m in sys.modules)))
"""


def test_recording_a_flight_loads_neither_rosbags_nor_a_yaml_library(tmp_path: Path) -> None:
    """The record is written by runtime.bagwriter: its start costs no type store, its close no YAML dumper."""
    out = subprocess.run([sys.executable, "-c", RECORDING.format(path=str(tmp_path / "flight"))], cwd=tmp_path,
                         capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []
    assert (tmp_path / "flight" / "metadata.yaml").is_file()
