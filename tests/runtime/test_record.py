"""The flight record: real rosbags MCAP files written, read back, overflowed, killed and recovered."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures.bundles import REPO_ROOT
from vcrl.core.errors import ConfigError
from vcrl.runtime.loop import TickDiagnostics
from vcrl.runtime.record import (
    CMD_TOPIC,
    DIAGNOSTICS_TOPIC,
    EVENTS_TOPIC,
    ODOM_TOPIC,
    RECORD_CLOSED,
    FlightRecorder,
    read_record,
    recover,
)

T0 = 1_767_225_600.0  # 2026-01-01 UTC, on the loop's wall-aligned clock


def tick(number: int | None, **fields: object) -> TickDiagnostics:
    """A tick's diagnostics: `fields` over a stopped tick with nothing else known."""
    values: dict[str, object] = {"tick": number, "lateness": None, "obs_age": None, "inference_us": None,
                                 "send_us": 1.5, "state": "ready", "subtask": None, "obs": None,
                                 "command": (0.0, 0.0), "odom": None}
    return TickDiagnostics(**{**values, **fields})  # type: ignore[arg-type]


def _write_ticks(recorder: FlightRecorder, n: int, obs: np.ndarray) -> None:
    """Tick i: odom at x=i, command (i/n, -i/n), diagnostics with the shared (mutated) observation buffer."""
    for i in range(n):
        stamp = T0 + i / 80.0
        psi = math.remainder(0.37 * i, 2 * math.pi)
        recorder.odom(stamp - 0.004, float(i), -0.5 * i, psi, 1.0 + i / n, 0.25)
        recorder.command(stamp, i / n, -i / n)
        obs[:] = i
        recorder.diagnostics(stamp, tick(i, state="executing", subtask="c0", obs=obs, command=(i / n, -i / n),
                                         lateness=None if i == 3 else 1e-5, obs_age=0.004, inference_us=9.5,
                                         odom=i))
        if i % 50 == 0:
            recorder.event(stamp, {"from": "ready", "to": "executing", "subtask": "c0", "reason": "tick50",
                                   "detail": f"tick {i}"})


@pytest.mark.parametrize(("background", "n"), [(True, 400), (False, 3000)])
def test_roundtrip_every_tick_exactly(tmp_path: Path, background: bool, n: int) -> None:
    """With the writer thread, and written in the caller's thread a batch at a time (a replay's):
    3,000 ticks are several batches and several chunks."""
    path = tmp_path / "flight"
    obs = np.zeros(8, dtype=np.float32)
    with FlightRecorder(path, queue_size=1 << 20, background=background) as recorder:
        _write_ticks(recorder, n, obs)
    summary = recorder.close()  # idempotent: the same summary again
    assert summary.dropped == 0 and summary.error is None
    assert dict(summary.written) == {ODOM_TOPIC: n, CMD_TOPIC: n, DIAGNOSTICS_TOPIC: n, EVENTS_TOPIC: n // 50 + 1}

    record = read_record(path)
    assert [o.x for o in record.odom] == [float(i) for i in range(n)]
    assert [o.y for o in record.odom] == [-0.5 * i for i in range(n)]
    assert [o.stamp for o in record.odom] == [round((T0 + i / 80.0 - 0.004) * 1e9) for i in range(n)]
    assert [(o.v, o.omega) for o in record.odom] == [(1.0 + i / n, 0.25) for i in range(n)]
    for i, o in enumerate(record.odom):
        assert abs(o.psi - math.remainder(0.37 * i, 2 * math.pi)) < 1e-14
    assert [(c.stamp, c.v, c.omega) for c in record.commands] == [
        (round((T0 + i / 80.0) * 1e9), i / n, -i / n) for i in range(n)]
    assert [d["tick"] for d in record.diagnostics] == list(range(n))
    # The buffer was copied at each call, not read later by the writer thread.
    assert [d["obs"] for d in record.diagnostics] == [[float(i)] * 8 for i in range(n)]
    assert record.diagnostics[3]["lateness"] is None and record.diagnostics[4]["lateness"] == 1e-5
    assert [d["command"] for d in record.diagnostics] == [[i / n, -i / n] for i in range(n)]
    assert [d["odom"] for d in record.diagnostics] == list(range(n))
    assert {(d["state"], d["subtask"], d["obs_age"], d["inference_us"], d["send_us"]) for d in record.diagnostics} == {
        ("executing", "c0", 0.004, 9.5, 1.5)}
    assert all(d["record_dropped"] == 0 for d in record.diagnostics)
    assert [d["stamp"] for d in record.diagnostics] == [c.stamp for c in record.commands]
    assert [e["detail"] for e in record.events[:-1]] == [f"tick {i}" for i in range(0, n, 50)]
    closing = record.events[-1]
    assert closing["reason"] == RECORD_CLOSED and closing["detail"]["written"][ODOM_TOPIC] == n
    assert record.dropped == 0
    # A complete record needs no recovery.
    assert recover(path).already_complete


def test_other_tools_read_the_ticks_from_the_definition_in_the_bag(tmp_path: Path) -> None:
    """rosbags' AnyReader, like Foxglove or `ros2 bag`, knows no vcrl type: it reads the one the bag embeds."""
    from rosbags.highlevel import AnyReader

    path = tmp_path / "flight"
    with FlightRecorder(path) as recorder:
        _write_ticks(recorder, 120, np.zeros(8, dtype=np.float32))
    with AnyReader([path]) as reader:
        connection = next(c for c in reader.connections if c.topic == DIAGNOSTICS_TOPIC)
        ticks = [reader.deserialize(raw, connection.msgtype) for _, _, raw in reader.messages([connection])]
    assert connection.msgtype == "vcrl_msgs/msg/TickDiagnostics" and len(ticks) == 120
    assert [t.tick for t in ticks] == list(range(120)) and ticks[5].subtask == "c0"
    assert ticks[5].obs.tolist() == [5.0] * 8 and (ticks[5].command_v, ticks[5].command_omega) == (5 / 120, -5 / 120)
    assert math.isnan(ticks[3].lateness) and ticks[4].lateness == 1e-5  # "none" is NaN on the wire


def test_an_obs_is_recorded_as_the_float32_values_the_policy_got(tmp_path: Path) -> None:
    path = tmp_path / "flight"
    with FlightRecorder(path, background=False) as recorder:
        recorder.diagnostics(T0, tick(0, obs=[1e300, 0.1, -1e-50, math.nan, 2.0, 3.0, 4.0, 5.0]))
        recorder.diagnostics(T0 + 0.0125, tick(1, obs=np.full(8, 0.1)))  # float64 array
    assert recorder.close().error is None
    first, second = (d["obs"] for d in read_record(path).diagnostics)
    assert repr(first) == repr([math.inf, float(np.float32(0.1)), -0.0, math.nan, 2.0, 3.0, 4.0, 5.0])
    assert second == [float(np.float32(0.1))] * 8


@pytest.mark.parametrize("background", [True, False])
def test_a_value_that_cannot_be_written_stops_the_record_at_once(tmp_path: Path, background: bool) -> None:
    """Refused at the call (never raised into the loop); what came before is written and the bag closed."""
    class Unprintable:
        def __str__(self) -> str:
            raise RuntimeError("no text")

    recorder = FlightRecorder(tmp_path / "flight", background=background).open()
    for i in range(10):
        recorder.command(T0 + i / 80.0, 0.5, 0.0)
    recorder.event(T0 + 0.2, {"reason": "tick10", "value": Unprintable()})
    assert recorder.error is not None and "/vcrl/events" in recorder.error and "no text" in recorder.error
    recorder.command(T0 + 0.3, 0.5, 0.0)
    recorder.odom(math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)  # refused too (a stamp that is no time): counted
    summary = recorder.close()
    assert summary.error == recorder.error and summary.dropped == 3
    assert summary.written[CMD_TOPIC] == 10  # every message offered is accounted for
    record = read_record(tmp_path / "flight")
    assert len(record.commands) == 10 and record.dropped == 3


@pytest.mark.parametrize("stamp", [math.nan, math.inf])
def test_a_stamp_that_is_no_time_is_refused_not_raised(tmp_path: Path, stamp: float) -> None:
    for call in ("odom", "command", "event", "diagnostics"):
        recorder = FlightRecorder(tmp_path / f"{call}-{stamp}", background=False).open()
        args = {"odom": (0.0,) * 5, "command": (0.0, 0.0), "event": ({"reason": "x"},), "diagnostics": (tick(0),)}[call]
        getattr(recorder, call)(stamp, *args)
        summary = recorder.close()
        assert summary.dropped == 1 and summary.error is not None and "could not be written" in summary.error
        getattr(recorder, call)(stamp, *args)  # after close: ignored, like any call then
        assert recorder.dropped == 1 and recorder.close() == summary


@pytest.mark.parametrize("background", [True, False])
def test_a_write_error_stops_the_record_and_counts_what_it_did_not_write(tmp_path: Path, background: bool) -> None:
    """The disk fills mid-flight (the bag's file descriptor now points at /dev/full: ENOSPC on every write)."""
    recorder = FlightRecorder(tmp_path / "flight", background=background, flush_interval=0.01).open()
    state = recorder._state
    assert state is not None and state.writer._file is not None
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, state.writer._file.fileno())
    finally:
        os.close(full)
    offered = 0
    deadline = time.monotonic() + 30.0
    while recorder.error is None and time.monotonic() < deadline:
        for _ in range(100):  # ~45 kB a burst: a chunk closes (and fails) within a few dozen of them
            recorder.odom(T0 + offered / 80.0, 1.0, 2.0, 0.0, 1.0, 0.0)
            offered += 1
        time.sleep(0.001)
    assert recorder.error is not None and "No space left on device" in recorder.error
    for _ in range(50):
        recorder.command(T0, 0.0, 0.0)
        offered += 1
    summary = recorder.close()
    assert summary.error == recorder.error
    assert sum(summary.written.values()) + summary.dropped == offered
    assert summary.dropped >= 50
    assert summary.path == tmp_path / "flight"  # left in place for recover()


def test_a_record_named_x_mcap_is_one_mcap_file(tmp_path: Path) -> None:
    """The naming rule: `X.mcap` is one MCAP file a viewer opens; it is staged as a directory while open."""
    path = tmp_path / "flight.mcap"
    obs = np.zeros(8, dtype=np.float32)
    recorder = FlightRecorder(path).open()
    _write_ticks(recorder, 100, obs)
    assert not path.exists() and (tmp_path / "flight.mcap.recording").is_dir()  # recoverable until closed
    with pytest.raises(ConfigError, match=r"flight\.mcap: the record was not closed .*vcrl record recover"):
        read_record(path)
    summary = recorder.close()
    assert summary.path == path and summary.error is None
    assert path.is_file() and path.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert not (tmp_path / "flight.mcap.recording").exists()
    record = read_record(path)
    assert [o.x for o in record.odom] == [float(i) for i in range(100)] and len(record.commands) == 100
    report = recover(path)
    assert report.already_complete and report.messages[ODOM_TOPIC] == 100
    with pytest.raises(ConfigError, match="expected a path that does not exist yet"):
        FlightRecorder(path).open()


def test_overflow_drops_the_newest_and_records_the_count(tmp_path: Path) -> None:
    path = tmp_path / "flight"
    pushed = 3000
    with FlightRecorder(path, queue_size=8) as recorder:
        start = time.perf_counter()
        for i in range(pushed):
            recorder.diagnostics(T0 + i * 1e-3, tick(i))
        elapsed = time.perf_counter() - start
        time.sleep(0.1)  # let the writer drain, so the last ticks get in and report the count so far
        recorder.diagnostics(T0 + 10.0, tick(pushed))
    summary = recorder.close()
    record = read_record(path)
    ticks = [d["tick"] for d in record.diagnostics]
    assert summary.dropped > 0 and record.dropped == summary.dropped
    assert len(ticks) + summary.dropped == pushed + 1
    # What got in is in order with gaps (newest dropped, older kept); the count is visible as it grows.
    assert ticks == sorted(ticks) and ticks[0] == 0 and ticks[-1] == pushed
    assert record.diagnostics[-1]["record_dropped"] == summary.dropped
    counts = [d["record_dropped"] for d in record.diagnostics]
    assert counts == sorted(counts) and counts[0] == 0
    # Never waited on the writer: thousands of calls in well under a loop period each.
    assert elapsed / pushed < 1e-3


def test_lifecycle_errors(tmp_path: Path) -> None:
    recorder = FlightRecorder(tmp_path / "flight")
    with pytest.raises(RuntimeError, match="not open"):
        recorder.command(T0, 0.0, 0.0)
    recorder.open()
    recorder.command(T0, 0.5, 0.0)
    recorder.close()
    recorder.command(T0 + 1, 0.5, 0.0)  # after close: ignored, not an error on the shutdown path
    assert len(read_record(tmp_path / "flight").commands) == 1
    with pytest.raises(ConfigError, match="expected a path that does not exist yet"):
        FlightRecorder(tmp_path / "flight").open()
    with pytest.raises(ConfigError, match="expected an existing parent directory"):
        FlightRecorder(tmp_path / "no" / "such" / "flight").open()


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from vcrl.runtime.loop import TickDiagnostics
    from vcrl.runtime.record import FlightRecorder
    recorder = FlightRecorder(sys.argv[1], flush_interval=0.05).open()
    i, reported = 0, -1
    while True:
        stamp = 1767225600.0 + i / 400.0
        recorder.odom(stamp, float(i), 0.0, 0.0, 1.0, 0.0)
        recorder.command(stamp, 1.0, 0.0)
        recorder.diagnostics(stamp, TickDiagnostics(i, None, None, None, 1.0, "executing", "c0", None, (1.0, 0.0), i))
        i += 1
        if recorder.flushed != reported:
            reported = recorder.flushed
            print(reported, flush=True)
        time.sleep(1 / 400.0)
    """
)


def test_sigkill_mid_recording_then_recover(tmp_path: Path) -> None:
    path = tmp_path / "killed"
    child = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], cwd=REPO_ROOT,
                             stdout=subprocess.PIPE, text=True)
    flushed = 0
    try:
        assert child.stdout is not None
        deadline = time.monotonic() + 30.0
        while flushed < 600 and time.monotonic() < deadline:
            line = child.stdout.readline()
            assert line, "the recording process ended early"
            flushed = int(line)
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL and flushed >= 600

    assert not (path / "metadata.yaml").exists()
    with pytest.raises(ConfigError, match=r"metadata\.yaml: expected a closed record.*recover"):
        read_record(path)
    report = recover(path)
    assert not report.already_complete
    assert report.total >= flushed and report.discarded_bytes >= 0

    record = read_record(path)
    n = len(record.odom)
    assert n + len(record.commands) + len(record.diagnostics) == report.total and n >= flushed // 3
    # Each topic survives as a clean prefix of what was written (a chunk may end mid-tick).
    assert [o.x for o in record.odom] == [float(i) for i in range(n)]
    assert [d["tick"] for d in record.diagnostics] == list(range(len(record.diagnostics)))
    assert n - 1 <= len(record.diagnostics) <= n and n - 1 <= len(record.commands) <= n
    assert record.dropped == 0
    assert recover(path).already_complete


def test_torn_chunk_is_cut_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "torn"
    with FlightRecorder(path, flush_interval=0.02) as recorder:
        for i in range(600):
            recorder.odom(T0 + i / 80.0, float(i), 0.0, 0.0, 0.0, 0.0)
            if i % 100 == 99:
                time.sleep(0.1)  # several chunks get flushed
    mcap = next(path.glob("*.mcap"))
    complete = len(read_record(path).odom)
    # As if the process died while writing a chunk: no metadata, file cut inside the data.
    (path / "metadata.yaml").unlink()
    data = mcap.read_bytes()
    cut = int(len(data) * 0.6)
    mcap.write_bytes(data[:cut])

    report = recover(path)
    record = read_record(path)
    assert report.discarded_bytes > 0 and 0 < report.total == len(record.odom) < complete
    assert [o.x for o in record.odom] == [float(i) for i in range(report.total)]
