"""`vcrl sil --executor ray` against a real Ray: the session's head node (tests/fixtures/raycluster.py), no mock.

Each run (its vehicle and daemon processes) is one Ray task. Lockstep makes a run a function
of its seed, so the batch on Ray must give the local batch's per-run outcomes and the same
/cmd_vel stream of every run, byte for byte; a Ray worker SIGKILLed under a run is recorded,
the run retried to the same commands, and what the lost attempt left is moved out of the way.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.sil.conftest import ROOT, certified_half_bundle, run_sil_cli

SEED = "11"


def _cmd_vel_sha256(record: Path) -> tuple[int, str]:
    """The record's /cmd_vel as stored (log time and CDR bytes of each message): (count, sha256)."""
    from rosbags.rosbag2 import Reader

    digest = hashlib.sha256()
    count = 0
    with Reader(record) as reader:
        for connection, stamp, raw in reader.messages():
            if connection.topic == "/cmd_vel":
                digest.update(stamp.to_bytes(8, "little") + len(raw).to_bytes(4, "little") + bytes(raw))
                count += 1
    return count, digest.hexdigest()


def _facts(run: dict[str, Any]) -> dict[str, Any]:
    """What a run's outcome is, without what depends on the wall clock or the directory (the vehicle's
    end time, for one: it runs on until the harness stops it after the daemon's end)."""
    return {key: run[key] for key in ("run", "seed", "start", "outcome", "success", "exit_code", "state", "reason",
                                      "mission_time_s", "attempts", "transitions")} | {
        "ticks": run["ticks"]["loop"]["ticks"], "commands": run["vehicle"]["commands"]}


def _same_runs(ours: list[dict[str, Any]], theirs: list[dict[str, Any]]) -> None:
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs, strict=True):
        fa, fb = _facts(a), _facts(b)
        assert fa == fb, {key: (fa[key], fb[key]) for key in fa if fa[key] != fb[key]}


def _sil(bundle: Path, mission: Path, out: Path, *extra: str) -> dict[str, Any]:
    done = run_sil_cli(str(bundle), "--mission", str(mission), "--runs", "2", "--seed", SEED, "--speedup", "max",
                       "--out", str(out), "--json", *extra, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    report: dict[str, Any] = done.json()
    report["stderr"] = done.stderr
    return report


@pytest.fixture(scope="module")
def local_batch(short_bundles: dict[str, Path], short_mission: Path, tmp_path_factory: pytest.TempPathFactory
                ) -> tuple[dict[str, Any], Path]:
    """The reference: the same batch on the local pool (two runs at once)."""
    out = tmp_path_factory.mktemp("sil-local")
    return _sil(short_bundles["one"], short_mission, out, "--jobs", "2"), out / "run-1"


@pytest.mark.timeout(900)
def test_a_batch_on_ray_equals_the_local_batch(ray_cluster: str, local_batch: tuple[dict[str, Any], Path],
                                               short_bundles: dict[str, Path], short_mission: Path,
                                               tmp_path: Path) -> None:
    reference, reference_dir = local_batch
    report = _sil(short_bundles["one"], short_mission, tmp_path, "--executor", "ray", "--ray-address", ray_cluster)
    _same_runs(report["runs"], reference["runs"])
    assert [r["outcome"] for r in report["runs"]] == ["success", "success"]
    assert report["outcomes"]["subtasks"] == reference["outcomes"]["subtasks"] == {
        "s0": {"successes": 2, "trials": 2, "failures": {}}}
    assert report["success"] == reference["success"] and report["worker_failures"] == []
    for index in (1, 2):
        ours = _cmd_vel_sha256(tmp_path / "run-1" / f"run-{index:03d}")
        theirs = _cmd_vel_sha256(reference_dir / f"run-{index:03d}")
        assert ours == theirs and ours[0] > 80, f"run {index}: the same seed, the same /cmd_vel stream"
    # The runs went through Ray's workers, not through threads of the driver.
    assert "connecting to Ray" in report["stderr"] and "vehicle pid" not in report["stderr"]
    assert json.loads((tmp_path / "run-1" / "outcomes.json").read_text()) == report["outcomes"]


def _our_vehicle(record_dir: Path) -> int | None:
    """The PID of the SIL vehicle whose truth log is in `record_dir` (ours alone: the path is this test's)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "sil-vehicle" in cmdline and str(record_dir) in cmdline:
            return int(entry.name)
    return None


def _parent(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("PPid:")))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text()


# Two batches, one at real-time pace: ~45 s on a loaded 2-core machine.
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_ray_worker_killed_under_a_run_is_recorded_and_the_run_retried(
        ray_cluster: str, local_batch: tuple[dict[str, Any], Path], short_bundles: dict[str, Path],
        short_mission: Path, tmp_path: Path) -> None:
    reference, reference_dir = local_batch
    out = tmp_path / "out"
    # One run at a time at real-time pace, so there is a mission to kill the worker in the middle of.
    command = [sys.executable, "-m", "vcrl.core.cli", "sil", str(short_bundles["one"]), "--mission", str(short_mission),
               "--runs", "2", "--seed", SEED, "--speedup", "1", "--jobs", "1", "--out", str(out), "--json",
               "--executor", "ray", "--ray-address", ray_cluster]
    driver = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        record_dir = out / "run-1"
        vehicle = None
        while vehicle is None or not (record_dir / "run-001-daemon.jsonl").is_file():
            assert driver.poll() is None and time.monotonic() < deadline, "the first run never started"
            vehicle = _our_vehicle(record_dir)
            time.sleep(0.2)
        time.sleep(3.0)  # into the mission: the daemon is driving and recording
        worker = _parent(vehicle)
        assert "ray" in Path(f"/proc/{worker}/cmdline").read_bytes().decode(errors="replace").lower()
        os.kill(worker, signal.SIGKILL)
        stopped = time.monotonic() + 20
        while _alive(vehicle):  # its children die with the worker: nothing keeps writing into the lost attempt
            assert time.monotonic() < stopped, f"vehicle {vehicle} outlived its SIGKILLed Ray worker"
            time.sleep(0.1)
        stdout, stderr = driver.communicate(timeout=600)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait(10)
    assert driver.returncode == 0, stderr[-3000:]
    report = json.loads(stdout)
    (failure,) = report["worker_failures"]
    assert failure["attempt"] == 1 and failure["retried"] and "run_job" in failure["task"]
    assert "worker lost under" in stderr and "retrying" in stderr
    # The retried run is the one the local batch ran: same outcome, same commands.
    _same_runs(report["runs"], reference["runs"])
    for index in (1, 2):
        assert _cmd_vel_sha256(record_dir / f"run-{index:03d}") == _cmd_vel_sha256(reference_dir / f"run-{index:03d}")
    lost = record_dir / "lost" / "run-001-1"
    assert (lost / "run-001-daemon.jsonl").is_file() and (lost / "run-001-truth.jsonl").is_file()
    assert not (record_dir / "lost" / "run-002-1").exists(), "only the killed run was set aside"


# Two certifications of four missions each.
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_certify_on_ray_draws_the_local_missions_and_verdict(ray_cluster: str, tmp_path: Path) -> None:
    bundle, mission = certified_half_bundle(tmp_path)
    reports = {}
    for name, extra in (("local", ("--jobs", "2")), ("ray", ("--executor", "ray", "--ray-address", ray_cluster))):
        done = run_sil_cli(str(bundle), "--mission", str(mission), "--certify", "--out", str(tmp_path / name),
                           "--json", *extra, timeout=400)
        assert done.returncode == 0, done.stderr[-3000:]
        reports[name] = done.json()
    local, ray = reports["local"], reports["ray"]
    assert (ray["certify"]["verdict"], ray["certify"]["trials"]) == ("confirmed", 4)
    assert {k: v for k, v in ray["certify"].items() if k != "wall_time_s"} == {
        k: v for k, v in local["certify"].items() if k != "wall_time_s"}
    _same_runs(ray["runs"], local["runs"])
    for index in range(1, 5):
        stem = f"run-1/run-{index:03d}"
        assert _cmd_vel_sha256(tmp_path / "ray" / stem) == _cmd_vel_sha256(tmp_path / "local" / stem)


@pytest.mark.parametrize(("extra", "line"), [
    (("--executor", "ray", "--realtime"), "error: --executor ray: expected lockstep runs (runs on the wall clock on "
                                          "shared workers spoil each other's timing), got --realtime"),
    (("--executor", "ray", "--ray-address", "head:port"),
     "error: --ray-address: expected auto, none or HOST:PORT (e.g. 10.0.0.5:6379), got 'head:port'"),
])
@pytest.mark.timeout(120)
def test_bad_ray_options_are_one_line_and_exit_2_before_anything_runs(extra: tuple[str, ...], line: str,
                                                                      short_bundles: dict[str, Path],
                                                                      short_mission: Path, tmp_path: Path) -> None:
    done = run_sil_cli(str(short_bundles["one"]), "--mission", str(short_mission), "--out", str(tmp_path / "out"),
                       *extra, timeout=100)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [line]
    assert not (tmp_path / "out").exists()


WITHOUT_RAY = """
import sys
sys.modules["ray"] = None  # as where the cluster extra is not installed: find_spec('ray') is None
from vcrl.core.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.timeout(120)
def test_ray_not_installed_is_one_line_and_exit_2_before_anything_runs(short_bundles: dict[str, Path],
                                                                       short_mission: Path, tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", WITHOUT_RAY, "sil", str(short_bundles["one"]), "--mission",
                           str(short_mission), "--out", str(tmp_path / "out"), "--executor", "ray"],
                          cwd=ROOT, capture_output=True, text=True, timeout=100)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["error: --executor ray: Ray is not installed (pip install 'vcrl[cluster]')"]
    assert not (tmp_path / "out").exists()
