"""The record's writer process: what it writes equals the in-process writer's, and every way it can end is reported."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from vcrl.runtime.record import DIAGNOSTICS_TOPIC, FlightRecorder, WriteMode, read_record, recover

T0 = 1_767_225_600.0


class Opaque:
    """A value pickle cannot send (a local class would do too); its text is what a record keeps."""

    def __reduce__(self) -> str:
        raise TypeError("not picklable")

    def __str__(self) -> str:
        return "opaque value"


def _ticks(recorder: FlightRecorder, n: int, extra: object = None) -> None:
    obs = np.zeros(8, dtype=np.float32)
    for i in range(n):
        recorder.odom(T0 + i / 80.0, 0.1 * i, 0.0, 0.3, 1.0, 0.0)
        recorder.command(T0 + i / 80.0, 1.0, -0.1)
        obs[:] = i
        recorder.diagnostics(T0 + i / 80.0, {"tick": i, "obs": obs, "value": extra if i == n // 2 else None})


def _diagnostics_bytes(path: Path) -> list[bytes]:
    from vcrl.runtime.mcapio import scan

    found = scan((path / f"{path.name}.mcap").read_bytes())
    return [bytes(d) for c, _, d in found.messages if found.channels[c][0] == DIAGNOSTICS_TOPIC]


def test_the_writer_process_writes_what_the_caller_would(tmp_path: Path) -> None:
    """Byte for byte, including a value pickle cannot carry (written as its text, as in process)."""
    for mode in (WriteMode.CALLER, WriteMode.PROCESS):
        (tmp_path / mode.value).mkdir()
        with FlightRecorder(tmp_path / mode.value / "flight", mode=mode) as recorder:
            _ticks(recorder, 2500, extra=Opaque())
        assert recorder.close().error is None
    caller, process = (tmp_path / m.value / "flight" for m in (WriteMode.CALLER, WriteMode.PROCESS))
    assert (caller / "flight.mcap").read_bytes() == (process / "flight.mcap").read_bytes()
    assert (caller / "metadata.yaml").read_text() == (process / "metadata.yaml").read_text()
    values = [json.loads(d[8:-1])["value"] for d in _diagnostics_bytes(process)]
    assert values[1250] == "opaque value" and values.count(None) == 2499


def test_a_value_with_no_text_stops_the_record_and_counts_every_message(tmp_path: Path) -> None:
    class Unprintable:
        def __str__(self) -> str:
            raise RuntimeError("no text")

    recorder = FlightRecorder(tmp_path / "flight", mode=WriteMode.PROCESS).open()
    _ticks(recorder, 1000, extra=Unprintable())  # the bad value is in the second batch of 1,024
    summary = recorder.close()
    assert summary.error is not None and "no text" in summary.error
    assert sum(summary.written.values()) + summary.dropped == 3000
    assert summary.written and summary.path == tmp_path / "flight"
    report = recover(tmp_path / "flight")  # the first batch was flushed by the child before it stopped
    assert report.total == sum(summary.written.values())


def test_a_killed_writer_process_fails_the_record_not_the_caller(tmp_path: Path) -> None:
    recorder = FlightRecorder(tmp_path / "flight", mode=WriteMode.PROCESS).open()
    _ticks(recorder, 400)
    child = recorder._state.process._child  # type: ignore[union-attr]
    assert child is not None
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    _ticks(recorder, 400)  # sends fail now; the calls still return
    summary = recorder.close()
    assert summary.error is not None and "exit -9" in summary.error
    assert summary.dropped > 0 and summary.path == tmp_path / "flight"


KILLED_PARENT = """
import os, signal, sys
import numpy as np
from vcrl.runtime.record import FlightRecorder, WriteMode
recorder = FlightRecorder(sys.argv[1], mode=WriteMode.PROCESS).open()
for i in range(3000):
    recorder.command(i / 80.0, 1.0, 0.0)
    recorder.diagnostics(i / 80.0, {{"tick": i, "obs": np.full(8, i, dtype=np.float32)}})
print(recorder._state.process._child.pid, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_replay_leaves_every_message_it_sent_recoverable(tmp_path: Path) -> None:
    """The parent SIGKILLed mid-record: its writer sees the pipe end, puts what arrived on disk and exits."""
    path = tmp_path / "flight"
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(KILLED_PARENT.format()), str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL
    child = int(out.stdout.split()[0])
    deadline = time.monotonic() + 30.0
    while Path(f"/proc/{child}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{child}").exists(), "the writer process outlived its parent"
    report = recover(path)
    assert not report.already_complete
    assert report.total == 5 * 1024  # five full batches sent (6,000 messages; the rest still queued)
    record = read_record(path)
    assert [d["tick"] for d in record.diagnostics] == list(range(len(record.diagnostics)))
