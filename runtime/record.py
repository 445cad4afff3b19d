"""The flight record: a ROS 2 bag (MCAP storage) written by a background thread.

A record is a rosbag2 directory `PATH/` holding `PATH.mcap` and, once closed,
`metadata.yaml`; it opens in Foxglove, PlotJuggler and `ros2 bag`. It is written
by `runtime.bagwriter` (the bytes rosbags would write, without importing it) and
read back with `rosbags` (imported only when a record is read). Stamps passed in are seconds on the loop's
clock (wall-clock aligned, `runtime.telemetry`); the bag stores int nanoseconds.

Topics, and exactly what each message holds:

- `/odom` (nav_msgs/msg/Odometry): one per telemetry sample. Bag time and
  `header.stamp` = the sample's receive time; `header.frame_id` "site",
  `child_frame_id` "base_link"; `pose.pose.position` (x, y, 0) in the site frame;
  `pose.pose.orientation` the yaw psi as a quaternion (0, 0, sin psi/2, cos psi/2);
  `twist.twist.linear.x` = v, `twist.twist.angular.z` = omega; covariances zero.
- `/cmd_vel` (geometry_msgs/msg/Twist): one per tick, the command sent (zero
  when stopped): `linear.x` = v (m/s), `angular.z` = omega (rad/s).
- `/vcrl/events` (std_msgs/msg/String): JSON object per event (state machine
  transitions, safety actions, notices). The fields are the caller's, which the
  daemon fills as `EVENT_FIELDS` says, with `stamp` replaced by the bag time (int ns).
  The recorder adds one event itself when it closes: `{"stamp", "from": null,
  "to": null, "subtask": null, "reason": "record_closed", "detail": {"dropped": N,
  "written": {topic: count}}}`.
- `/vcrl/diagnostics` (vcrl_msgs/msg/TickDiagnostics, defined in
  `runtime.bagwriter.SCHEMAS`): one per tick, the `runtime.loop.TickDiagnostics`
  the loop passed, plus `record_dropped`: the number of messages this recorder
  had dropped when the call was made (queue full), so a gap is visible where it
  happened, not only at the end. A typed
  message, so Foxglove and PlotJuggler plot each field directly (the definition
  is in the bag), and packed with `struct` in a microsecond where a JSON object
  took ten. What does not apply is written as NaN (floats), -1 (indices), an
  empty string or an empty obs, and read back as None. Records written before
  (diagnostics as std_msgs/msg/String JSON) are still read.

Event values should be JSON-able (anything else is written as `str(value)`);
numpy arrays among them, and a tick's obs, are copied when the call is made (so
a reused buffer cannot change what gets written). Non-finite floats are kept, as
the tokens NaN / Infinity / -Infinity (Python's `json` reads them back): the value
that caused a fault is exactly what a record must show.

Never blocking the loop: each call packs its message (a few microseconds),
appends it to a bounded queue and returns; when the queue is full the newest
message is dropped and counted, and a value that cannot be packed is dropped,
counted and stops the record (`error`), never raising into the loop. The writer thread
closes an MCAP chunk and flushes it to disk (fsync) every `flush_interval`
seconds. A killed process therefore leaves a valid MCAP prefix (everything up to
the last flushed chunk) but no footer and no `metadata.yaml`; `recover(path)`
rebuilds a complete bag from the readable chunks and reports how many messages
survived and how many bytes of an unfinished chunk were discarded. Nothing is
skipped silently: the report says what was cut, and `read_record` refuses an
unrecovered record instead of reading part of it.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import json
import math
import os
import shutil
import struct
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from vcrl.core.errors import ConfigError
from vcrl.runtime import mcapio
from vcrl.runtime.bagwriter import SCHEMAS, BagWriter, message_record

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

    from vcrl.runtime.loop import TickDiagnostics

ODOM_TOPIC = "/odom"
CMD_TOPIC = "/cmd_vel"
EVENTS_TOPIC = "/vcrl/events"
DIAGNOSTICS_TOPIC = "/vcrl/diagnostics"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TWIST_TYPE = "geometry_msgs/msg/Twist"
STRING_TYPE = "std_msgs/msg/String"
TICK_TYPE = "vcrl_msgs/msg/TickDiagnostics"
TOPICS = {ODOM_TOPIC: ODOM_TYPE, CMD_TOPIC: TWIST_TYPE, EVENTS_TOPIC: STRING_TYPE, DIAGNOSTICS_TOPIC: TICK_TYPE}
SITE_FRAME = "site"
BODY_FRAME = "base_link"

EVENT_FIELDS = ("stamp", "from", "to", "subtask", "reason", "detail")
"""An event: bag time (int ns), state before and after (or null), active subtask, a reason code, detail."""
DIAGNOSTICS_FIELDS = (
    "stamp", "tick", "lateness", "obs_age", "inference_us", "send_us", "state", "subtask", "obs", "command",
    "odom", "record_dropped",
)
"""A tick read back (`read_record`, `decode_tick`): bag time (int ns), then `TickDiagnostics`' fields
(`runtime.loop.TickDiagnostics`, `command` as [v, omega]) and the recorder's drop count; None where a field does not apply."""
RECORD_CLOSED = "record_closed"


CHANNELS = {topic: n for n, topic in enumerate(TOPICS, 1)}
"""Topic -> its MCAP channel id in every record (the order of `TOPICS`)."""
_ODOM, _CMD, _EVENTS, _DIAGNOSTICS = (CHANNELS[t] for t in (ODOM_TOPIC, CMD_TOPIC, EVENTS_TOPIC, DIAGNOSTICS_TOPIC))


def _stamp_ns(stamp: float) -> int:
    return round(stamp * 1e9)


def record_typestore() -> Typestore:
    """A rosbags type store for reading records back (writing needs none: `runtime.bagwriter`), vcrl's types included."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(SCHEMAS[TICK_TYPE].definition, TICK_TYPE))
    return store


def _jsonable(values: Mapping[str, object]) -> dict[str, object]:
    payload = dict(values)
    for key, value in payload.items():
        if type(value) is np.ndarray:
            payload[key] = value.tolist()
    return payload


_Queued = tuple[int, int, bytes]
"""A message waiting to be written: (channel id, bag time ns, its whole MCAP Message record)."""


@dataclass(frozen=True)
class RecordSummary:
    """What `FlightRecorder.close` wrote."""

    path: Path
    written: Mapping[str, int]
    """Topic -> messages written."""
    dropped: int
    """Messages dropped because the queue was full (or after a write error)."""
    error: str | None
    """The write error that stopped the record early, if any (the file is then recoverable)."""


class FlightRecorder:
    """Write a flight record from a background thread; the record calls never block.

    Use as a context manager or `open()` ... `close()`. Calls before `open()`
    raise; calls after `close()` are ignored.
    """

    def __init__(
        self, path: str | Path, queue_size: int = 4096, flush_interval: float = 1.0, *, background: bool = True,
        clock_offset: float = 0.0,
    ) -> None:
        """`background=False` writes in the caller's thread, a batch at a time, with no writer thread:
        for a replay, which has no deadline to protect and where handing the GIL between two threads
        (each hand-off a trip through the OS scheduler) cost more than the writing itself.
        `clock_offset` (s) is added to every stamp passed in: a replay passes seconds from its bag's
        first message and writes them on the bag's own clock."""
        if queue_size < 1:
            msg = f"FlightRecorder: queue_size: expected >= 1, got {queue_size}"
            raise ValueError(msg)
        self.path = Path(path)
        self._directory = staging_directory(self.path)
        """Where the rosbag2 directory is written: the path itself, or beside an `X.mcap` target."""
        self.queue_size = queue_size
        self.flush_interval = flush_interval
        self.background = background
        self.clock_offset = clock_offset
        self._state: _WriteState | None = None
        # A deque with a length check: appending is one atomic operation, no lock on the loop's path.
        self._queue: collections.deque[_Queued] = collections.deque()
        self._dropped = 0
        """Dropped by the loop's calls (queue full, refused, after an error): changed by that thread only."""
        self._lost = 0
        """Dropped by the writer when it failed (what it held): changed by the writer only."""
        self._flushed = 0
        self._wake = threading.Event()
        self._closing = False
        self._accepting = False
        self._thread: threading.Thread | None = None
        self._summary: RecordSummary | None = None
        self._opened = False
        self.error: str | None = None
        """Set by the writer thread the moment a write fails (the record stops; the flight goes on)."""

    # --- the loop's side -----------------------------------------------------------------

    @property
    def dropped(self) -> int:
        """Messages dropped so far."""
        return self._dropped + self._lost

    @property
    def flushed(self) -> int:
        """Messages durably on disk (in closed, fsynced chunks) so far."""
        return self._flushed

    # Each call packs its message into its MCAP record at once (a few microseconds; the writer then
    # only indexes and writes bytes). A message that cannot be packed (a value of the wrong type, a
    # stamp that is not finite) is dropped and stops the record, as a write error does: the calls
    # never raise into the loop.

    def _put(self, channel: int, stamp: int, record: bytes) -> None:
        if not self._accepting:
            if not self._opened:
                msg = f"{self.path}: the flight record is not open"
                raise RuntimeError(msg)
            if not self._closing:
                self._dropped += 1  # offered after a write error: counted, as the record's summary says
            return
        queue = self._queue
        if len(queue) >= self.queue_size:
            self._dropped += 1
            return
        queue.append((channel, stamp, record))
        if not self.background and len(queue) >= _BATCH:
            self._write_now()

    def _refuse(self, topic: str, exc: Exception) -> None:
        """A message that could not be packed: dropped and counted; the record takes no more."""
        if not self._opened:
            msg = f"{self.path}: the flight record is not open"
            raise RuntimeError(msg)
        if self._closing:
            return  # after close: ignored, as `_put` ignores it
        self._dropped += 1
        if self._accepting:
            self._accepting = False
            self.error = f"a {topic} message could not be written: {type(exc).__name__}: {exc}"

    def odom(self, stamp: float, x: float, y: float, psi: float, v: float, omega: float) -> None:
        """A telemetry sample (site frame, psi CCW from east) received at `stamp` (s)."""
        try:
            stamp_ns = round((self.clock_offset + stamp) * 1e9)
            record = _odom_record(stamp_ns, x, y, psi, v, omega)
        except _UNPACKABLE as exc:
            self._refuse(ODOM_TOPIC, exc)
            return
        self._put(_ODOM, stamp_ns, record)

    def command(self, stamp: float, v: float, omega: float) -> None:
        """The command sent at `stamp` (s)."""
        try:
            stamp_ns = round((self.clock_offset + stamp) * 1e9)
            record = _twist_record(stamp_ns, v, omega)
        except _UNPACKABLE as exc:
            self._refuse(CMD_TOPIC, exc)
            return
        self._put(_CMD, stamp_ns, record)

    def event(self, stamp: float, event: Mapping[str, object]) -> None:
        """An event (fields as `EVENT_FIELDS`); `stamp` (s) becomes its bag time."""
        try:
            payload = _jsonable(event)
            payload["stamp"] = stamp_ns = _stamp_ns(self.clock_offset + stamp)
            record = _string_record(_EVENTS, stamp_ns, payload)
        except Exception as exc:  # whatever a value's __str__ raises
            self._refuse(EVENTS_TOPIC, exc)
            return
        self._put(_EVENTS, stamp_ns, record)

    def diagnostics(self, stamp: float, tick: TickDiagnostics) -> None:
        """One tick's diagnostics; `stamp` (s) becomes its bag time.

        The obs is written as the float32 values the policy got (the record's type: a float64
        too large for float32 is written as infinity, as the policy would see it)."""
        try:
            stamp_ns = round((self.clock_offset + stamp) * 1e9)
            obs = tick.obs
            if obs is not None:
                if type(obs) is not np.ndarray or obs.dtype != np.float32:
                    with np.errstate(over="ignore"):
                        obs = np.asarray(obs, dtype=np.float32)
                obs = obs.tolist()
            record = _tick_record(stamp_ns, tick, obs, self._dropped + self._lost)
        except _UNPACKABLE as exc:
            self._refuse(DIAGNOSTICS_TOPIC, exc)
            return
        self._put(_DIAGNOSTICS, stamp_ns, record)

    # --- lifecycle -------------------------------------------------------------------------

    def open(self) -> FlightRecorder:
        """Create the bag (the path must not exist) and start the writer thread."""
        if self._opened:
            msg = f"{self.path}: the flight record is already open"
            raise RuntimeError(msg)
        if self.path.exists() or self._directory.exists():
            where = self.path if self.path.exists() else self._directory
            msg = f"{where}: flight record: expected a path that does not exist yet, got an existing one"
            raise ConfigError(msg)
        if not self.path.parent.is_dir():
            msg = f"{self.path}: flight record: expected an existing parent directory, got {self.path.parent}"
            raise ConfigError(msg)
        writer = BagWriter(self._directory, TOPICS)
        try:
            writer.open()
        except OSError as exc:
            msg = f"{self.path}: flight record: cannot create it: {exc.strerror or exc}"
            raise ConfigError(msg) from exc
        self._opened = True
        self._accepting = True
        self._state = _WriteState(writer, next_flush=time.monotonic() + self.flush_interval)
        if self.background:
            self._thread = threading.Thread(target=self._write_loop, name="flight-record", daemon=True)
            self._thread.start()
        return self

    def close(self) -> RecordSummary:
        """Stop accepting, write everything queued and the closing event, finish the bag. Idempotent."""
        if self._summary is not None:
            if not self._closing:  # it failed before: what was offered since is counted as dropped
                self._closing = True
                self._dropped += self._discard_queue()  # appended while the writer thread failed
                self._summary = dataclasses.replace(self._summary, dropped=self.dropped)
            return self._summary
        if self._state is None:
            msg = f"{self.path}: the flight record was never opened"
            raise RuntimeError(msg)
        self._accepting = False
        self._closing = True
        if self._thread is None:
            self._write_now(finish=True)
        else:
            self._wake.set()
            self._thread.join()
        assert self._summary is not None
        return self._summary

    def __enter__(self) -> FlightRecorder:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the writer thread -------------------------------------------------------------------

    def _write_loop(self) -> None:
        """The writer thread: drain the queue as it fills, flush a chunk every `flush_interval`."""
        state = self._state
        assert state is not None
        try:
            while True:
                closing = self._closing  # read before draining, so nothing queued before close is missed
                self._drain(state)
                if closing:
                    break
                if time.monotonic() >= state.next_flush:
                    state.writer.flush()
                    self._flushed += state.pending
                    state.pending = 0
                    state.next_flush = time.monotonic() + self.flush_interval
                self._wake.wait(min(0.02, self.flush_interval))
                self._wake.clear()
            self._finish(state)
        except Exception as exc:  # disk full, bad value: stop recording, never the mission
            self._fail(state, exc)

    def _write_now(self, *, finish: bool = False) -> None:
        """Without a writer thread: write what is queued (and finish the bag) in the caller's thread."""
        state = self._state
        assert state is not None
        batch = list(self._queue)
        self._queue.clear()
        done = sum(state.writer.written.values())
        try:
            state.writer.write_many(batch)
            state.pending += len(batch)
        except Exception as exc:  # as in the thread: the record stops, the caller goes on
            self._dropped += len(batch) - (sum(state.writer.written.values()) - done)  # what the batch did not write
            self._fail(state, exc)
            return
        if finish:
            try:
                self._finish(state)
            except Exception as exc:
                self._fail(state, exc)

    def _drain(self, state: _WriteState) -> None:
        queue, write_many = self._queue, state.writer.write_many
        while queue:
            # What is queued now, taken one message at a time (the loop may append meanwhile), in
            # bursts of at most _BURST: indexing a message takes about a microsecond, so the loop,
            # waking mid-burst, waits for the GIL no longer than a fraction of a millisecond.
            burst = [queue.popleft() for _ in range(min(len(queue), _BURST))]
            done = sum(state.writer.written.values())
            try:
                write_many(burst)
            except Exception:
                self._lost += len(burst) - (sum(state.writer.written.values()) - done)  # never taken
                raise
            state.pending += len(burst)
            time.sleep(0)

    def _finish(self, state: _WriteState) -> None:
        writer = state.writer
        last = writer.last_stamp or time.time_ns()
        closing_event = {"stamp": last, "from": None, "to": None, "subtask": None, "reason": RECORD_CLOSED,
                         "detail": {"dropped": self.dropped, "written": self._written(writer)}}
        writer.write(_EVENTS, last, _string_record(_EVENTS, last, closing_event))
        writer.close()
        self._flushed += state.pending + 1
        # A call racing close() (past the open check, appended after the last drain) is counted.
        self._lost += len(self._queue)
        if self._directory != self.path:
            finish_single_file(self._directory, self.path)
        self._summary = RecordSummary(self.path, self._written(writer), self.dropped, self.error)

    @staticmethod
    def _written(writer: BagWriter) -> dict[str, int]:
        written = writer.written
        return {topic: written[channel.id] for topic, channel in writer.channels.items()}

    def _discard_queue(self) -> int:
        """Empty the queue one message at a time (the loop may append meanwhile); how many were in it."""
        queue, count = self._queue, 0
        while queue:
            queue.popleft()
            count += 1
        return count

    def _fail(self, state: _WriteState, exc: Exception) -> None:
        error = f"{type(exc).__name__}: {exc}"
        self._accepting = False  # before `error`: a call that sees the error finds the record closed
        self.error = error
        dropped = self._discard_queue()
        with contextlib.suppress(Exception):
            dropped += state.writer.abort()  # what was taken but is not in the file
        self._lost += dropped
        # The directory stays where it is: `recover` rebuilds it from its flushed chunks.
        self._summary = RecordSummary(self._directory, self._written(state.writer), self.dropped, error)


_BURST = 256
"""Messages the writer thread indexes before it hands the GIL back."""
_BATCH = 4096
"""Messages queued before a recorder without a writer thread writes them (bounds its memory)."""


@dataclass
class _WriteState:
    """The open bag and what the writer has done with it."""

    writer: BagWriter
    pending: int = 0
    """Written since the last flushed chunk."""
    next_flush: float = 0.0
    """Monotonic time of the next periodic flush (the writer thread's)."""


_JSON = json.JSONEncoder(allow_nan=True, separators=(",", ":"), default=str)
"""What `json.dumps(..., allow_nan=True, separators=(",", ":"), default=str)` builds anew at every call."""

_CDR_LE = b"\x00\x01\x00\x00"
"""Encapsulation header: CDR, little-endian."""


def _cdr_string(text: str) -> bytes:
    """A CDR string field: u32 length with the NUL, the UTF-8 bytes, the NUL."""
    data = text.encode("utf-8")
    return struct.pack("<I", len(data) + 1) + data + b"\x00"


# After the stamp: frame_id (u32 length + "site\0", padded to 4), child_frame_id (padded so the
# doubles start 8-aligned from the payload), then pose, its covariance (zeros), twist, its covariance.
_FRAMES = _cdr_string(SITE_FRAME) + b"\x00" * 3 + _cdr_string(BODY_FRAME) + b"\x00" * 6
_ODOM_LENGTH = len(_CDR_LE) + 8 + len(_FRAMES) + 7 * 8 + 288 + 6 * 8 + 288
_ODOM_RECORD = struct.Struct(f"<BQHIQQ4siI{len(_FRAMES)}s7d288x6d288x")
"""A whole MCAP Message record of /odom: `bagwriter.MESSAGE_HEADER`, then its CDR, in one pack."""
_TWIST_RECORD = struct.Struct("<BQHIQQ4s6d")
_STRING_RECORD = struct.Struct("<BQHIQQ4sI")
_NAN = math.nan


class _TickLayout(NamedTuple):
    record: struct.Struct
    state: bytes
    subtask: bytes


@functools.lru_cache(maxsize=1024)
def _tick_layout(state: str, subtask: str, observations: int) -> _TickLayout:
    """The MCAP Message record of a TickDiagnostics with these strings and this many obs values.

    CDR aligns each field to its size, counted from after the 4-byte encapsulation
    header; the strings and the obs length fix every offset, so one `struct` packs it all.
    """
    encoded = state.encode("utf-8"), subtask.encode("utf-8")
    offset = 40  # tick and four float64s
    layout = "<BQHIQQ4sq4d"
    for text in encoded:
        offset += 4 + len(text) + 1
        layout += f"I{len(text) + 1}s{-offset % 4}x"  # 's' pads the text with its NUL
        offset += -offset % 4
    offset += 4 + 4 * observations
    layout += f"I{observations}f{-offset % 8}x2dqQ"
    return _TickLayout(struct.Struct(layout), *encoded)


def _tick_record(stamp: int, tick: TickDiagnostics, obs: Sequence[float] | None, dropped: int) -> bytes:
    obs = obs or ()
    layout = _tick_layout(tick.state, tick.subtask or "", len(obs))
    number, lateness, age, inference, odom = tick.tick, tick.lateness, tick.obs_age, tick.inference_us, tick.odom
    v, omega = tick.command
    return layout.record.pack(
        0x05, layout.record.size - 9, _DIAGNOSTICS, 0, stamp, stamp, _CDR_LE, -1 if number is None else number,
        _NAN if lateness is None else lateness, _NAN if age is None else age,
        _NAN if inference is None else inference, tick.send_us, len(layout.state) + 1, layout.state,
        len(layout.subtask) + 1, layout.subtask, len(obs), *obs, v, omega, -1 if odom is None else odom, dropped,
    )


# The CDR of each message is packed directly with `struct` (the layouts are fixed): a tenth of the
# type store's generic serializer for Odometry (tests/runtime/test_record_encoding.py checks the
# bytes equal its serialization).


def _odom_record(stamp: int, x: float, y: float, psi: float, v: float, omega: float) -> bytes:
    sec, nanosec = divmod(stamp, 1_000_000_000)
    half = psi / 2.0
    return _ODOM_RECORD.pack(
        0x05, 22 + _ODOM_LENGTH, _ODOM, 0, stamp, stamp, _CDR_LE, sec, nanosec, _FRAMES,
        x, y, 0.0, 0.0, 0.0, math.sin(half), math.cos(half), v, 0.0, 0.0, 0.0, 0.0, omega,
    )


def _twist_record(stamp: int, v: float, omega: float) -> bytes:
    return _TWIST_RECORD.pack(0x05, 22 + 52, _CMD, 0, stamp, stamp, _CDR_LE, v, 0.0, 0.0, 0.0, 0.0, omega)


def _string_record(channel: int, stamp: int, payload: Mapping[str, object]) -> bytes:
    """A std_msgs/String of `payload` as JSON: the CDR header, the length with its NUL, the text, the NUL."""
    text = _JSON.encode(payload).encode("utf-8")
    return _STRING_RECORD.pack(0x05, 22 + 9 + len(text), channel, 0, stamp, stamp, _CDR_LE, len(text) + 1) + text + b"\x00"


_UNPACKABLE = (TypeError, ValueError, OverflowError, struct.error, UnicodeError)
"""What packing a message raises on a value it cannot write (round() of NaN, a str for a float...)."""


# --- reading -----------------------------------------------------------------------------------


_TICK_HEAD = struct.Struct("<q4d")
_TICK_TAIL = struct.Struct("<2dqQ")
_U32 = struct.Struct("<I")


def decode_tick(raw: bytes | memoryview) -> dict[str, Any]:
    """A /vcrl/diagnostics message (CDR TickDiagnostics) as a dict of `DIAGNOSTICS_FIELDS` but `stamp`.

    Raises ValueError when the bytes are not one TickDiagnostics (wrong header, a string
    without its NUL or not UTF-8, lengths past the end, bytes left over).
    """
    data = bytes(raw)
    if data[:4] != _CDR_LE:
        msg = f"expected little-endian CDR (header 00 01 00 00), got {data[:4].hex(' ')}"
        raise ValueError(msg)
    try:
        number, lateness, age, inference, send = _TICK_HEAD.unpack_from(data, 4)
        offset = 4 + _TICK_HEAD.size
        texts = []
        for _ in range(2):
            (size,) = _U32.unpack_from(data, offset)
            end = offset + 4 + size
            if size < 1 or end > len(data) or data[end - 1] != 0:
                msg = f"a string of {size} bytes at offset {offset} does not fit the message ({len(data)} bytes)"
                raise ValueError(msg)
            texts.append(data[offset + 4 : end - 1].decode("utf-8"))
            offset = end + (-(end - 4) % 4)
        (count,) = _U32.unpack_from(data, offset)
        offset += 4
        if offset + 4 * count > len(data):
            msg = f"{count} obs values at offset {offset} do not fit the message ({len(data)} bytes)"
            raise ValueError(msg)
        obs = list(struct.unpack_from(f"<{count}f", data, offset))
        offset += 4 * count
        offset += -(offset - 4) % 8
        v, omega, odom, dropped = _TICK_TAIL.unpack_from(data, offset)
    except struct.error as exc:
        msg = f"the message ends early ({len(data)} bytes): {exc}"
        raise ValueError(msg) from exc
    if offset + _TICK_TAIL.size != len(data):
        msg = f"expected {offset + _TICK_TAIL.size} bytes, got {len(data)}"
        raise ValueError(msg)
    state, subtask = texts

    def given(value: float) -> float | None:
        return None if math.isnan(value) else value

    return {
        "tick": None if number < 0 else number, "lateness": given(lateness), "obs_age": given(age),
        "inference_us": given(inference), "send_us": send, "state": state, "subtask": subtask or None,
        "obs": obs or None, "command": [v, omega], "odom": None if odom < 0 else odom, "record_dropped": dropped,
    }


class OdomSample(NamedTuple):
    stamp: int
    """header.stamp (ns)."""
    x: float
    y: float
    psi: float
    """Yaw recovered from the quaternion (equal to what was written to within 1e-15 rad)."""
    v: float
    omega: float


class CommandSample(NamedTuple):
    stamp: int
    """Bag time (ns)."""
    v: float
    omega: float


@dataclass(frozen=True)
class FlightRecord:
    """A record read back, each topic in bag-time order."""

    path: Path
    odom: list[OdomSample] = field(default_factory=list)
    commands: list[CommandSample] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    diagnostics: list[dict[str, Any]] = field(default_factory=list)

    @property
    def dropped(self) -> int | None:
        """Messages the recorder dropped: from its closing event, else the last diagnostics; None if neither."""
        for event in reversed(self.events):
            if event.get("reason") == RECORD_CLOSED:
                return int(event["detail"]["dropped"])
        if self.diagnostics:
            return int(self.diagnostics[-1]["record_dropped"])
        return None


SINGLE_FILE_SUFFIX = ".mcap"
STAGING_SUFFIX = ".recording"


def staging_directory(path: Path) -> Path:
    """Where a record for `path` is written while it is open.

    The one naming rule of vcrl's records (`vcrl run --record`, `vcrl replay --out`,
    SIL and demo): `X.mcap` becomes one MCAP file at exactly that path, which
    Foxglove and PlotJuggler open; it is written as the rosbag2 directory
    `X.mcap.recording/` and its MCAP moved to `X.mcap` when the record closes, so a
    record killed mid-flight is still a recoverable directory. Any other name is
    the rosbag2 directory `X/` itself, for `ros2 bag`.
    """
    return path.with_name(path.name + STAGING_SUFFIX) if path.suffix == SINGLE_FILE_SUFFIX else path


def finish_single_file(directory: Path, path: Path) -> None:
    """Move a closed (or recovered) record's MCAP from its staging directory to `path`."""
    os.replace(directory / f"{directory.name}.mcap", path)
    shutil.rmtree(directory)


def _mcap_file(path: Path) -> Path:
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if len(files) != 1:
        msg = f"{path}: flight record: expected a rosbag2 directory with one .mcap file, got {[f.name for f in files]}"
        raise ConfigError(msg)
    return files[0]


def _record_messages(path: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, message type, log time ns, CDR bytes) of a closed record: one MCAP file, or a rosbag2 directory."""
    from rosbags.rosbag2 import Reader

    if path.is_file():
        scanned = _scan(path)
        for cid, stamp, raw in scanned.messages:
            topic, schema, _ = scanned.channels[cid]
            yield topic, scanned.schemas[schema][0] if schema in scanned.schemas else "", stamp, bytes(raw)
        return
    if not path.exists() and staging_directory(path).is_dir():
        msg = f"{path}: the record was not closed (killed while recording?): run `vcrl record recover {path}`"
        raise ConfigError(msg)
    _mcap_file(path)
    if not (path / "metadata.yaml").is_file():
        msg = f"{path}: metadata.yaml: expected a closed record, got none (killed while recording? run recover())"
        raise ConfigError(msg)
    with Reader(path) as reader:
        for connection, stamp, raw in reader.messages():
            yield connection.topic, connection.msgtype, stamp, raw


def read_record(path: str | Path) -> FlightRecord:
    """Read a closed (or recovered) flight record back into lists."""

    path = Path(path)
    store = record_typestore()
    record = FlightRecord(path)
    for topic, msgtype, stamp, raw in _record_messages(path):
        if topic == ODOM_TOPIC:
            m: Any = store.deserialize_cdr(raw, ODOM_TYPE)
            q, twist = m.pose.pose.orientation, m.twist.twist
            header_ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            psi = 2.0 * math.atan2(q.z, q.w)
            psi = psi - 2.0 * math.pi if psi > math.pi else psi
            record.odom.append(
                OdomSample(header_ns, m.pose.pose.position.x, m.pose.pose.position.y, psi, twist.linear.x,
                           twist.angular.z)
            )
        elif topic == CMD_TOPIC:
            t: Any = store.deserialize_cdr(raw, TWIST_TYPE)
            record.commands.append(CommandSample(stamp, t.linear.x, t.angular.z))
        elif topic == DIAGNOSTICS_TOPIC and msgtype == TICK_TYPE:
            try:
                values = decode_tick(raw)
            except ValueError as exc:
                msg = f"{path}: {DIAGNOSTICS_TOPIC} message {len(record.diagnostics)}: {exc}"
                raise ConfigError(msg) from exc
            record.diagnostics.append({"stamp": stamp, **values})
        elif topic in (EVENTS_TOPIC, DIAGNOSTICS_TOPIC):  # diagnostics as JSON: a record from before TICK_TYPE
            text: Any = store.deserialize_cdr(raw, STRING_TYPE)
            values = json.loads(text.data)
            (record.events if topic == EVENTS_TOPIC else record.diagnostics).append(values)
    return record


# --- recovering a killed record ------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryReport:
    path: Path
    already_complete: bool
    """The record was closed properly; nothing was changed."""
    messages: Mapping[str, int]
    """Topic -> messages readable (and now in the rebuilt bag)."""
    discarded_bytes: int
    """Bytes after the last complete MCAP record (an unfinished chunk), cut off."""

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def _scan(mcap: Path) -> mcapio.Scan:
    data = memoryview(mcap.read_bytes())
    if bytes(data[:8]) != mcapio.MAGIC:
        msg = f"{mcap}: expected an MCAP file (magic), got {bytes(data[:8])!r}"
        raise ConfigError(msg)
    # Only the complete chunks this recorder writes (uncompressed, CRC checked): a cut one is discarded.
    return mcapio.scan(data)


def recover(path: str | Path) -> RecoveryReport:
    """Make a killed record readable: rebuild the bag from its complete chunks; report what survived.

    A record that was closed properly is left alone (`already_complete`). The
    rebuilt MCAP replaces the damaged one atomically, then `metadata.yaml` is
    put in place, so running `recover` again after an interruption is safe.
    """
    path = Path(path)
    staging = staging_directory(path)
    if staging != path:
        if path.is_file():  # moved into place only after a clean close
            counts = dict.fromkeys(TOPICS, 0)
            for topic, _, _, _ in _record_messages(path):
                counts[topic] = counts.get(topic, 0) + 1
            return RecoveryReport(path, True, counts, 0)
        report = recover(staging)
        finish_single_file(staging, path)
        return RecoveryReport(path, report.already_complete, report.messages, report.discarded_bytes)
    mcap = _mcap_file(path)
    scanned = _scan(mcap)
    size = mcap.stat().st_size
    counts = dict.fromkeys(TOPICS, 0)
    for cid, _, _ in scanned.messages:
        topic = scanned.channels[cid][0] if cid in scanned.channels else f"<channel {cid}>"
        counts[topic] = counts.get(topic, 0) + 1
    if (path / "metadata.yaml").is_file():
        return RecoveryReport(path, True, counts, 0)

    rebuilding = path.with_name(path.name + ".recovering")
    if rebuilding.exists():
        shutil.rmtree(rebuilding)
    rebuilding.mkdir()
    rebuilt_dir = rebuilding / path.name
    channels = sorted(scanned.channels.items())
    for cid, (topic, _, encoding) in channels:
        if encoding != "cdr":
            msg = f"{mcap}: channel {cid} ({topic}): expected message encoding cdr, got {encoding!r}"
            raise ConfigError(msg)
    writer = BagWriter(rebuilt_dir, {topic: scanned.schemas[sid][0] for _, (topic, sid, _) in channels}).open()
    renumbered = {cid: writer.channels[topic].id for cid, (topic, _, _) in channels}
    writer.write_many((renumbered[cid], stamp, message_record(renumbered[cid], stamp, bytes(raw)))
                      for cid, stamp, raw in scanned.messages)
    writer.close()

    os.replace(rebuilt_dir / mcap.name, mcap)
    os.replace(rebuilt_dir / "metadata.yaml", path / "metadata.yaml")
    shutil.rmtree(rebuilding)
    return RecoveryReport(path, False, counts, size - scanned.valid_end)
