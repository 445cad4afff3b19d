"""The README's examples, run in order as a newcomer would, in a scratch copy of the repository.

Every command line in the README's shell blocks is run as written, except where the table below
names an equivalent: a smaller budget of the same command where the real one trains or flies for
long, the test that exercises it where it needs what a test machine lacks (a robot, an internet
index), or a server started in the background for the commands after it. The table is held to the
README: a line it names must still be there, so README and test cannot drift apart.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
COPIED = ("missions", "bundles", "docs")
"""What the scratch copy holds: the commands read missions, bundles and docs/examples."""


@dataclass(frozen=True)
class Instead:
    """Run `command` in its place (the same command with a smaller budget)."""

    command: str


@dataclass(frozen=True)
class CoveredBy:
    """Not runnable here; the named test runs its equivalent (it must exist)."""

    test: str


@dataclass(frozen=True)
class Background:
    """A server the following commands talk to: started, then stopped once the walk ends."""


SETUP = {
    "python3 -m venv .venv && . .venv/bin/activate && pip install -c constraints.txt -e '.[all]' && vcrl demo":
        CoveredBy("tests/test_project.py::test_readme_demo_command_installs_and_runs_the_demo"),
    "python3 -m venv .venv && . .venv/bin/activate && pip install -c constraints.txt -e '.[dev]' && ruff check . "
    "&& mypy && python -m pytest": CoveredBy("tests/test_project.py::test_ci_runs_the_readme_test_command"),
    "pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0":
        CoveredBy("tests/test_project.py::test_readme_installs_the_pinned_torch_from_the_cpu_index"),
    "pip install -c constraints.txt .": CoveredBy("tests/test_robot_install.py"),
}
"""Installs: CI itself runs the test command on a fresh clone; the robot install has its own test."""

EXAMPLES: dict[str, Instead | CoveredBy | Background] = {
    **SETUP,
    "vcrl run bundles/warthog --connect udpin:0.0.0.0:14550 --profile ardupilot --record flight.mcap":
        CoveredBy("tests/test_robot_install.py::test_pip_install_gives_a_daemon_that_flies_and_records"),
    "vcrl train missions/warthog.yaml --out runs/warthog --seed 0    # the shipped bundle's run":
        Instead("vcrl train missions/fork.yaml --out runs/warthog --seed 0 --quiet"),
    "vcrl train missions/warthog-barricade.yaml --out runs/barricade --reuse runs/warthog":
        Instead("vcrl train missions/fork.yaml --out runs/barricade --reuse runs/warthog --quiet"),
    "pip install -c constraints.txt -e '.[cluster]'": CoveredBy("tests/training/test_loop_ray.py"),
    "vcrl train missions/warthog.yaml --out runs/warthog --seed 0 --executor ray                      "
    "# a private Ray on this machine": CoveredBy("tests/training/test_loop_ray.py"),
    "vcrl train missions/warthog.yaml --out /shared/runs/warthog --executor ray --ray-address auto    "
    "# the cluster this node is in": CoveredBy("tests/training/test_loop_ray.py"),
    "vcrl sil bundles/warthog --runs 2 --executor ray --out sil-ray                     # each run one Ray task here":
        CoveredBy("tests/sil/test_sil_ray.py::test_a_batch_on_ray_equals_the_local_batch"),
    "vcrl sil bundles/warthog --certify --executor ray --ray-address auto --out /shared/sil   # on the cluster":
        CoveredBy("tests/sil/test_sil_ray.py::test_certify_on_ray_draws_the_local_missions_and_verdict"),
    "vcrl run bundles/fork-signed --trust bundle-signing.pub --connect udpin:0.0.0.0:14550":
        CoveredBy("tests/export/test_signing.py"),
    "vcrl sil-vehicle --mission missions/warthog.yaml --listen udp:127.0.0.1:14550 --lockstep-hz 80 --speedup max":
        Background(),
    "vcrl sil bundles/warthog --runs 200 --jobs 2 --out sil-runs":
        Instead("vcrl sil bundles/warthog --runs 2 --jobs 2 --out sil-runs"),
    "vcrl sil bundles/warthog --certify --jobs 2": CoveredBy("tests/sil/test_certify.py"),
    "vcrl sil bundles/warthog --faults-matrix": CoveredBy("tests/sil/test_faults_matrix.py"),
    "vcrl sil bundles/warthog --realtime --runs 5": CoveredBy("tests/sil/test_faults_matrix.py"),
}


def readme_commands() -> list[str]:
    """The command lines of the README's shell blocks, in order (a comment-only line is not one)."""
    text = README.read_text(encoding="utf-8")
    lines = []
    for block in re.findall(r"```(?:sh|bash|console)\n(.*?)```", text, re.S):
        lines += [line.strip() for line in block.splitlines() if line.strip() and not line.strip().startswith("#")]
    return lines


def test_the_table_names_only_lines_the_readme_has() -> None:
    stale = sorted(set(EXAMPLES) - set(readme_commands()))
    assert stale == [], f"README no longer shows: {stale}"


def test_each_covering_test_exists() -> None:
    for entry in EXAMPLES.values():
        if isinstance(entry, CoveredBy):
            path, _, name = entry.test.partition("::")
            assert (ROOT / path).is_file(), entry.test
            assert not name or f"def {name}(" in (ROOT / path).read_text(encoding="utf-8"), entry.test


def _run(command: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.timeout(1800)
def test_every_readme_example_works_as_written(tmp_path: Path) -> None:
    work = tmp_path / "clone"
    for name in COPIED:
        shutil.copytree(ROOT / name, work / name, ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    servers: list[subprocess.Popen[bytes]] = []
    ran = []
    try:
        for command in readme_commands():
            entry = EXAMPLES.get(command)
            if isinstance(entry, CoveredBy):
                continue
            if isinstance(entry, Background):
                servers.append(subprocess.Popen(["bash", "-c", f"exec {command}"], cwd=work, env=env,
                                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                time.sleep(0.5)  # pacing only: the daemon that connects next waits for the vehicle itself
                continue
            actual = entry.command if isinstance(entry, Instead) else command
            done = _run(actual, work, env)
            assert done.returncode == 0, f"README example failed (exit {done.returncode}): {actual}\n{done.stderr[-3000:]}"
            ran.append(actual)
    finally:
        for server in servers:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
    assert len(ran) >= 15, ran
    # What the examples promise to leave behind.
    assert (work / "flight.mcap").is_file(), "vcrl run --record flight.mcap writes one MCAP file"
    assert (work / "replayed.mcap").is_file()
    for produced in ("training.png", "figure3.png", "outcomes.json", "warthog.pm", "warthog.props"):
        assert (work / produced).stat().st_size > 0, produced
