"""The harness's one-pass record reader against the two rosbags readers it replaces (same values, same order)."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.sil.recordfactory import fly, with_json_diagnostics
from vcrl.core.errors import ConfigError
from vcrl.runtime import mcapio
from vcrl.runtime.bundle import load_bundle
from vcrl.runtime.record import read_record
from vcrl.sil import flightrecord
from vcrl.sil.assess import Course, RecordTrace, assess_record
from vcrl.sil.flightrecord import read_flight_record, read_record_and_trace


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory, bundle_dir: Path) -> tuple[Path, Course]:
    record = fly(bundle_dir, tmp_path_factory.mktemp("flight") / "record")
    return record, Course.from_bundle(load_bundle(bundle_dir))


def _bits(values: Any) -> bytes:
    return np.asarray(values, dtype=np.float64).tobytes()


def assert_same_trace(fast: RecordTrace, slow: RecordTrace) -> None:
    """Equal to the bit: the poses, the attempts and how they were found."""
    for name in ("t", "x", "y", "psi", "v", "omega"):
        assert _bits(getattr(fast.poses, name)) == _bits(getattr(slow.poses, name)), name
    assert fast.attempts == slow.attempts
    assert (fast.segmented_by, fast.source, fast.warnings) == (slow.segmented_by, slow.source, slow.warnings)


def test_the_record_and_its_trace_are_what_rosbags_reads(flown: tuple[Path, Course]) -> None:
    path, course = flown
    slow = read_record(path)
    assert len(slow.odom) > 100 and len(slow.commands) > 100 and slow.events and slow.diagnostics
    assert flightrecord._decode(path) is not None, "a closed record of the recorder takes the fast path"
    fast, trace = read_record_and_trace(path, course)
    assert fast == slow  # NamedTuples and dicts: every float equal (and NaN-free), every list in order
    assert read_flight_record(path) == slow
    assert trace is not None
    assert_same_trace(trace, assess_record(str(path), course))
    assert trace.segmented_by == "events" and trace.attempts


def test_a_record_with_json_diagnostics_reads_as_before(flown: tuple[Path, Course], tmp_path: Path) -> None:
    """Records written before ticks were TickDiagnostics: the same values from both readers."""
    path, _ = flown
    legacy = with_json_diagnostics(path, tmp_path / "legacy")
    typed = read_record(path)
    slow = read_record(legacy)
    assert slow.diagnostics == typed.diagnostics and slow.events == typed.events
    assert flightrecord._decode(legacy) is not None, "the old layout takes the fast path too"
    assert dataclasses.replace(read_flight_record(legacy), path=path) == typed


def _copy(path: Path, tmp_path: Path) -> Path:
    copy = tmp_path / path.name
    shutil.copytree(path, copy)
    return copy


def test_a_record_the_fast_path_does_not_expect_goes_to_rosbags(flown: tuple[Path, Course], tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    path, course = flown
    copy = _copy(path, tmp_path)
    metadata = copy / "metadata.yaml"
    text = metadata.read_text()
    # A count metadata.yaml disagrees with: not read here (rosbags reads it and its checks apply).
    metadata.write_text(re.sub(r"- message_count: \d+", "- message_count: 1", text, count=1))
    assert flightrecord._decode(copy) is None
    metadata.write_text(text)
    assert flightrecord._decode(copy) is not None
    calls: list[Path] = []
    monkeypatch.setattr(flightrecord, "_decode", lambda p: calls.append(p))  # as if the layout did not fit
    record, trace = read_record_and_trace(copy, course)
    assert calls == [copy] and dataclasses.replace(record, path=path) == read_record(path)
    assert trace is None, "the trace is assess_record's to read, with its own errors"


def test_an_unclosed_record_is_refused_as_before(flown: tuple[Path, Course], tmp_path: Path) -> None:
    path, course = flown
    copy = _copy(path, tmp_path)
    (copy / "metadata.yaml").unlink()
    with pytest.raises(ConfigError, match=r"metadata\.yaml"):
        read_record_and_trace(copy, course)


@pytest.mark.parametrize("topic", ["/odom", "/cmd_vel", "/vcrl/events", "/vcrl/diagnostics"])
def test_a_message_of_another_layout_sends_the_whole_record_to_rosbags(flown: tuple[Path, Course], topic: str,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    path, _ = flown
    scan = mcapio.scan

    def big_endian_once(data: Any, **options: Any) -> mcapio.Scan:
        found = scan(data, **options)
        cid = next(c for c, (name, _, _) in found.channels.items() if name == topic)
        k = next(k for k, (c, _, _) in enumerate(found.messages) if c == cid)
        c, stamp, raw = found.messages[k]
        found.messages[k] = (c, stamp, b"\x00\x00" + raw[2:])  # CDR big-endian: not the recorder's layout
        return found

    assert flightrecord._decode(path) is not None
    monkeypatch.setattr(flightrecord.mcapio, "scan", big_endian_once)
    assert flightrecord._decode(path) is None


def test_a_recovered_record_reads_as_rosbags_reads_it(flown: tuple[Path, Course], tmp_path: Path) -> None:
    """After kill -9 (the MCAP cut mid-chunk, no metadata.yaml) and `recover`, the rebuilt bag takes the fast path."""
    from vcrl.runtime.record import recover

    path, course = flown
    copy = _copy(path, tmp_path)
    (copy / "metadata.yaml").unlink()
    mcap = next(copy.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 2 // 3])
    report = recover(copy)
    assert not report.already_complete and report.total > 0
    assert flightrecord._decode(copy) is not None
    fast, trace = read_record_and_trace(copy, course)
    slow = read_record(copy)
    assert fast == slow and 0 < len(slow.odom) < len(read_record(path).odom)
    assert trace is not None
    assert_same_trace(trace, assess_record(str(copy), course))
