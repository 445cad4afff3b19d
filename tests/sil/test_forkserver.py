"""The harness's fork servers: children forked from pre-imported processes behave like fresh ones.

Exit codes, stdout and stderr, sessions and signals, the kernel's kill when the harness dies,
and the same /cmd_vel stream byte for byte from one seed whichever way the children start.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.sil.conftest import MISSION, ROOT
from vcrl.sil.children import Child, ForkedProcess, ForkServer, ForkServers


def alive(pid: int) -> bool:
    """Whether `pid` is a process that has not ended (a zombie has)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.fixture(scope="module")
def servers() -> Iterator[ForkServers]:
    with ForkServers() as pair:
        pair.setup()
        yield pair


def _child(server: ForkServer, tmp_path: Path, *args: str) -> Child:
    return Child("test", [sys.executable, "-m", "vcrl.core.cli", *args], tmp_path / "out", tmp_path / "err", server)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["vehicle", "daemon"])
def test_a_server_forks_from_one_thread_and_never_loads_onnxruntime(servers: ForkServers, kind: str,
                                                                   tmp_path: Path) -> None:
    server = getattr(servers, kind)
    assert server.info["ready"] and server.info["threads"] == 1
    assert server.info["modules"] > 200, "the preload imported the child's stack"
    probe = textwrap.dedent(f"""
        import sys
        from vcrl.sil.forkserver import preload
        loaded = preload({kind!r})
        print(loaded.threads, "onnxruntime" in sys.modules, loaded.check())
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, check=True).stdout
    assert out.split()[-3:] == ["1", "False", "None"]


@pytest.mark.timeout(120)
def test_a_forked_child_has_the_exit_code_and_output_of_a_fresh_one(servers: ForkServers, tmp_path: Path) -> None:
    version = _child(servers.daemon, tmp_path, "--version")
    assert version.wait(30) == 0
    assert version.output_ended.wait(5)
    version.close()
    assert (tmp_path / "out").read_text().startswith("vcrl ")
    fresh = subprocess.run([sys.executable, "-m", "vcrl.core.cli", "run", str(tmp_path / "none"), "--connect",
                            "udpout:127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    forked = _child(servers.daemon, tmp_path, "run", str(tmp_path / "none"), "--connect", "udpout:127.0.0.1:9")
    assert forked.wait(30) == fresh.returncode == 2
    forked.close()
    assert (tmp_path / "err").read_text() == fresh.stderr
    assert fresh.stderr.startswith("error: ") and fresh.stderr.count("\n") == 1


@pytest.mark.timeout(120)
def test_a_forked_vehicle_is_in_its_own_session_and_dies_by_the_signal_it_gets(servers: ForkServers,
                                                                                tmp_path: Path) -> None:
    args = ("sil-vehicle", "--mission", str(MISSION), "--listen", "udp:127.0.0.1:0", "--control-port", "0")
    vehicle = _child(servers.vehicle, tmp_path, *args)
    try:
        ready = vehicle.next_record(30)
        assert ready is not None and ready["ready"], vehicle.stderr_tail()
        assert os.getsid(vehicle.pid) == os.getpgid(vehicle.pid) == vehicle.pid
        assert os.getsid(vehicle.pid) != os.getsid(0)
        assert vehicle.stop() == 0, "SIGTERM: the vehicle stops and says so"
        assert vehicle.output_ended.wait(5)
        assert any(r.get("stopped") for r in vehicle.records)
    finally:
        vehicle.close()
    killed = _child(servers.vehicle, tmp_path, *args)
    try:
        assert killed.next_record(30) is not None
        killed.signal(signal.SIGKILL)
        assert killed.wait(10) == -signal.SIGKILL
        assert killed.running is False
        killed.signal(signal.SIGTERM)  # ended: no signal goes anywhere
    finally:
        killed.close()
    deadline = time.monotonic() + 10
    while Path(f"/proc/{killed.pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{killed.pid}").exists(), "released: reaped by the server, no zombie left"


@pytest.mark.timeout(120)
def test_the_server_and_its_children_die_with_the_harness(tmp_path: Path) -> None:
    harness = textwrap.dedent(f"""
        import json, sys, time
        from pathlib import Path
        from vcrl.sil.children import Child, ForkServer
        server = ForkServer("vehicle")
        server.setup()
        out = Path({str(tmp_path)!r})
        child = Child("v", [sys.executable, "-m", "vcrl.core.cli", "sil-vehicle", "--mission", {str(MISSION)!r},
                            "--listen", "udp:127.0.0.1:0"], out / "o", out / "e", server)
        assert child.next_record(30)["ready"]
        print(json.dumps([server.info["pid"], child.pid]), flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", harness], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    pids: list[int] = []
    try:
        assert proc.stdout is not None
        pids = json.loads(proc.stdout.readline())
        assert all(alive(pid) for pid in pids)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(pid) for pid in pids), "the kernel killed the server, then its child"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def _cmd_vel(record: Path) -> list[tuple[int, bytes]]:
    from rosbags.rosbag2 import Reader

    with Reader(record) as reader:
        return [(stamp, bytes(raw)) for connection, stamp, raw in reader.messages() if connection.topic == "/cmd_vel"]


@pytest.mark.timeout(300)
def test_one_seed_gives_the_same_commands_from_the_fork_server_and_from_exec(short_bundles: dict[str, Path],
                                                                            short_mission: Path,
                                                                            tmp_path: Path) -> None:
    from vcrl.sil import harness
    from vcrl.sil.runs import HarnessConfig

    streams, vehicles = [], []
    for fork_server in (True, False):
        record_dir = tmp_path / f"fork-{fork_server}"
        record_dir.mkdir()
        config = HarnessConfig(bundle=short_bundles["one"], mission=short_mission, record_dir=record_dir, seed=3,
                               fork_server=fork_server)
        notes: list[str] = []
        (run,) = harness.run_harness(config, progress=notes.append).runs
        assert run.success and run.record["complete"], (run.warnings, notes)
        assert not any("children started by exec" in note for note in notes)
        streams.append(_cmd_vel(Path(run.paths["record"])))
        vehicles.append(run.vehicle["commands"])
    assert len(streams[0]) > 100
    assert streams[0] == streams[1], "the same seed, the same /cmd_vel stream, byte for byte"
    assert vehicles[0] == vehicles[1]


def test_a_server_that_cannot_start_is_one_clear_fault(tmp_path: Path) -> None:
    from vcrl.sil.children import HarnessFault

    server = ForkServer("vehicle", str(tmp_path / "no-python"))
    with pytest.raises(HarnessFault, match=r"vehicle fork server: cannot start .*no-python"):
        server.setup()
    assert not server.accepts([str(tmp_path / "no-python"), "-m", "vcrl.core.cli", "sil-vehicle"])


@pytest.mark.timeout(120)
def test_children_start_by_exec_when_their_server_fails(tmp_path: Path) -> None:
    python = tmp_path / "python"  # an interpreter whose fork server dies before its ready message
    python.write_text(f'#!/bin/sh\n[ "$2" = vcrl.sil.forkserver ] && exit 1\nexec {sys.executable} "$@"\n')
    python.chmod(0o755)
    failures: list[str] = []
    with ForkServers(str(python), on_failure=failures.append) as pair:
        pair.launch()
        child = Child("test", [str(python), "-m", "vcrl.core.cli", "--version"], tmp_path / "out", tmp_path / "err",
                      pair.daemon)
        assert child.wait(30) == 0
        child.close()
        assert not isinstance(child.proc, ForkedProcess) and (tmp_path / "out").read_text().startswith("vcrl ")
        assert not pair.daemon.accepts([str(python), "-m", "vcrl.core.cli", "run"])
    assert failures == ["daemon fork server: exited before its ready message"], "reported once"
