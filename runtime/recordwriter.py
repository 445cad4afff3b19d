"""The flight record's topics and message layouts, and the writer process a replay hands its messages to.

Standard library only (no numpy), so that `python -I -m vcrl.runtime.recordwriter
DIR` starts in a few tens of milliseconds. `runtime.record` documents what each
topic holds; this module packs queued messages into whole MCAP Message records
(`encode`) and writes them with `runtime.bagwriter`.

The writer process: a replay runs far faster than real time and is one Python
thread, so encoding its record (JSON diagnostics, CDR packing) in the same process
nearly halved its speed. `WriterProcess` sends batches of queued messages to a
child over a pipe (pickled: a tenth of the cost of encoding them), and the child
encodes and writes them on the other core. Protocol on the child's stdin: frames
of a u64 little-endian length and a pickle, each either a list of queued messages
`(channel, bag time ns, payload)` or `("close", dropped)`; at close the child
writes the closing event and the bag's summary, and prints one JSON line
`{"written": {topic: n}, "error": null}` (or the error) on stdout. If its stdin
ends without a close (the parent was killed), it puts what it has on disk and
leaves the bag unclosed, for `runtime.record.recover`.
"""

from __future__ import annotations

import contextlib
import json
import math
import pickle
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from vcrl.runtime.bagwriter import BagWriter

ODOM_TOPIC = "/odom"
CMD_TOPIC = "/cmd_vel"
EVENTS_TOPIC = "/vcrl/events"
DIAGNOSTICS_TOPIC = "/vcrl/diagnostics"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TWIST_TYPE = "geometry_msgs/msg/Twist"
STRING_TYPE = "std_msgs/msg/String"
TOPICS = {ODOM_TOPIC: ODOM_TYPE, CMD_TOPIC: TWIST_TYPE, EVENTS_TOPIC: STRING_TYPE, DIAGNOSTICS_TOPIC: STRING_TYPE}
CHANNELS = {topic: n for n, topic in enumerate(TOPICS, 1)}
"""Topic -> its MCAP channel id in every record (the order of `TOPICS`)."""
SITE_FRAME = "site"
BODY_FRAME = "base_link"
RECORD_CLOSED = "record_closed"
"""Reason of the event the recorder adds when it closes the record."""

_ODOM, _CMD, _EVENTS = CHANNELS[ODOM_TOPIC], CHANNELS[CMD_TOPIC], CHANNELS[EVENTS_TOPIC]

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


def encode(channel: int, stamp: int, payload: Any) -> bytes:
    """The MCAP Message record (header and CDR) of a queued message.

    The CDR is packed directly with `struct` (the layouts are fixed): a tenth of the type
    store's generic serializer for Odometry (tests/runtime/test_record_encoding.py checks
    the bytes equal its serialization). /odom payloads are (x, y, psi, v, omega), /cmd_vel
    (v, omega), the two String topics a JSON-able dict.
    """
    if channel == _ODOM:
        x, y, psi, v, omega = payload
        sec, nanosec = divmod(stamp, 1_000_000_000)
        half = psi / 2.0
        return _ODOM_RECORD.pack(
            0x05, 22 + _ODOM_LENGTH, channel, 0, stamp, stamp, _CDR_LE, sec, nanosec, _FRAMES,
            x, y, 0.0, 0.0, 0.0, math.sin(half), math.cos(half), v, 0.0, 0.0, 0.0, 0.0, omega,
        )
    if channel == _CMD:
        v, omega = payload
        return _TWIST_RECORD.pack(0x05, 22 + 52, channel, 0, stamp, stamp, _CDR_LE, v, 0.0, 0.0, 0.0, 0.0, omega)
    text = _JSON.encode(payload).encode("utf-8")
    # std_msgs/String: the CDR header, then the string's length with its NUL, the text, the NUL.
    return _STRING_RECORD.pack(0x05, 22 + 9 + len(text), channel, 0, stamp, stamp, _CDR_LE, len(text) + 1) + text + b"\x00"


def written_by_topic(writer: BagWriter) -> dict[str, int]:
    """Topic -> messages the writer has written."""
    written = writer.written
    return {topic: written[channel.id] for topic, channel in writer.channels.items()}


def close_record(writer: BagWriter, dropped: int) -> None:
    """Write the closing event (what was written and dropped) and finish the bag."""
    last = writer.last_stamp or time.time_ns()
    written = written_by_topic(writer)  # before the closing event itself
    event = {"stamp": last, "from": None, "to": None, "subtask": None, "reason": RECORD_CLOSED,
             "detail": {"dropped": dropped, "written": written}}
    writer.write(_EVENTS, last, encode(_EVENTS, last, event))
    writer.close()


_FRAME = struct.Struct("<Q")


class WriterProcess:
    """The parent's side: a child process writing the record in `directory` (which must not exist yet)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._child: subprocess.Popen[bytes] | None = None
        self.error: str | None = None
        """Why the child stopped writing, once known (the record is then recoverable)."""
        self.written: dict[str, int] = {}
        """Topic -> messages written, as the child reported when it ended."""

    def open(self) -> WriterProcess:
        # -I: the child sees no PYTHON* variables and no user site, only this interpreter's installation.
        self._child = subprocess.Popen(
            [sys.executable, "-I", "-m", "vcrl.runtime.recordwriter", str(self.directory)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )
        return self

    def send(self, messages: Sequence[tuple[int, int, Any]]) -> bool:
        """Hand a batch to the child; False (and `error` set) if it no longer takes any."""
        return self._frame(list(messages))

    def _frame(self, item: list[tuple[int, int, Any]] | tuple[str, int]) -> bool:
        child = self._child
        assert child is not None and child.stdin is not None
        if self.error is not None:
            return False
        try:
            data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # a value pickle cannot take: sent as the JSON it would be written as
            assert isinstance(item, list)
            try:
                data = pickle.dumps([(c, s, p if c in (_ODOM, _CMD) else json.loads(_JSON.encode(p))) for c, s, p in item],
                                    protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:  # not even that: the record stops (the child keeps what it has)
                self._end()
                self.error = f"{type(exc).__name__}: {exc}"
                return False
        try:
            child.stdin.write(_FRAME.pack(len(data)) + data)
            child.stdin.flush()
        except OSError:  # a broken pipe: the child stopped (its reply says why)
            self._end()
            return False
        return True

    def close(self, dropped: int) -> dict[str, int]:
        """Ask the child to close the record; topic -> messages written (`error` says if it failed)."""
        if self._frame(("close", dropped)):
            self._end()
        return self.written

    def _end(self) -> None:
        child = self._child
        assert child is not None and child.stdin is not None and child.stdout is not None
        with contextlib.suppress(OSError):
            child.stdin.close()
        try:
            reply = json.loads(child.stdout.readline() or "{}")
        except ValueError:
            reply = {}
        code = child.wait()
        if not isinstance(reply, dict):
            reply = {}
        written = reply.get("written")
        if isinstance(written, dict):
            self.written = {str(k): int(v) for k, v in written.items()}
        if reply.get("error") is not None or code != 0:
            self.error = str(reply.get("error") or f"the record writer process ended (exit {code})")

    def kill(self) -> None:
        """End the child (the caller is failing): what it flushed stays recoverable."""
        if self._child is not None and self._child.poll() is None:
            self._child.kill()
            self._child.wait()


def _read_frame(stream: IO[bytes]) -> object | None:
    head = stream.read(_FRAME.size)
    if len(head) < _FRAME.size:
        return None
    (length,) = _FRAME.unpack(head)
    data = stream.read(length)
    if len(data) < length:
        return None
    item: object = pickle.loads(data)  # from the parent alone, over its own pipe
    return item


def _serve(directory: Path, stream: IO[bytes]) -> dict[str, object]:
    """Write what arrives on `stream` into a new bag at `directory`; the reply for the parent."""
    try:
        writer = BagWriter(directory, TOPICS).open()
    except Exception as exc:
        return {"written": {}, "error": f"{directory}: cannot create the record: {type(exc).__name__}: {exc}"}
    try:
        while True:
            item = _read_frame(stream)
            if item is None:  # the parent is gone: keep what arrived, leave the bag for recover()
                writer.flush()
                writer.abort()
                return {"written": written_by_topic(writer), "error": "the recorder's stream ended before close"}
            if isinstance(item, tuple):
                close_record(writer, int(item[1]))
                return {"written": written_by_topic(writer), "error": None}
            assert isinstance(item, list)
            writer.write_many([(channel, stamp, encode(channel, stamp, payload)) for channel, stamp, payload in item])
    except Exception as exc:  # disk full, a bad value: the record stops where it is, for recover()
        with contextlib.suppress(Exception):
            writer.flush()
        writer.abort()
        return {"written": written_by_topic(writer), "error": f"{type(exc).__name__}: {exc}"}


def main(argv: Sequence[str]) -> int:
    """The child: `python -I -m vcrl.runtime.recordwriter DIRECTORY`, messages on stdin (see the module)."""
    reply = _serve(Path(argv[0]), sys.stdin.buffer)
    try:
        sys.stdout.write(json.dumps(reply) + "\n")
        sys.stdout.flush()
    except OSError:  # the parent is gone
        return 1
    return 0 if reply["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
