"""Walking an MCAP file record by record: the one reader of MCAP's framing in vcrl.

A record is an opcode byte, a u64 little-endian body length and the body. Chunks
hold more records (schemas, channels, messages), optionally compressed. A file a
writer did not close has no footer and no summary, and its last record may be cut
short. `scan` reads every complete record up to the first one that does not fit,
and can go on into a chunk that was cut short (when it is not compressed: its
records are plain bytes up to the cut), so a killed recording is read as far as
its bytes allow. It says where it stopped and why, so callers can report what was
cut. Only the standard library is used; decompression is the caller's (rosbags').

Used by the flight record's `recover` (runtime.record) and the bag reader's salvage
of truncated MCAP files (sil.bags).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

MAGIC = b"\x89MCAP0\r\n"
FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, DATA_END = 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_RECORD_HEADER = 9
_CHUNK_FIXED = 28
"""Chunk body before its compression string: message start, end, uncompressed size (u64) and crc (u32)."""

Decompress = Callable[[bytes, str, int, int], bytes]
"""(compressed records, compression name, uncompressed size, crc) -> records; raises on damage."""


@dataclass
class Scan:
    """What `scan` found."""

    schemas: dict[int, tuple[str, str, str]] = field(default_factory=dict)
    """id -> (name, encoding, data)."""
    channels: dict[int, tuple[str, int, str]] = field(default_factory=dict)
    """id -> (topic, schema id, message encoding)."""
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    """(channel id, log time ns, data) in file order."""
    valid_end: int = len(MAGIC)
    """Offset just after the last complete top-level record."""
    complete: bool = False
    """The data section ended properly (a DataEnd or Footer record was read)."""
    cut_chunk_messages: int = 0
    """Messages read from a chunk that was cut short (with `read_cut_chunk`)."""
    stopped: str | None = None
    """Why reading stopped before the end of the data, when a record could not be used."""


def records(data: bytes | memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end = record end) of each complete record in data[start:end]."""
    offset = start
    while offset + _RECORD_HEADER <= end:
        opcode = data[offset]
        (length,) = struct.unpack_from("<Q", data, offset + 1)
        body = offset + _RECORD_HEADER
        if body + length > end:
            return
        yield opcode, body, body + length
        offset = body + length


def string(data: bytes | memoryview, offset: int) -> tuple[str, int]:
    """A u32-length-prefixed UTF-8 string at `offset`, and the offset after it."""
    (n,) = struct.unpack_from("<I", data, offset)
    if offset + 4 + n > len(data):
        msg = f"string of {n} bytes at offset {offset} runs past the record"
        raise ValueError(msg)
    return bytes(data[offset + 4 : offset + 4 + n]).decode("utf-8"), offset + 4 + n


def _parse(data: bytes | memoryview, opcode: int, body: int, end: int, found: Scan) -> None:
    if opcode == SCHEMA:  # id u16, name, encoding, data (u32-prefixed)
        (sid,) = struct.unpack_from("<H", data, body)
        name, o = string(data, body + 2)
        encoding, o = string(data, o)
        text, _ = string(data, o)
        found.schemas[sid] = (name, encoding, text)
    elif opcode == CHANNEL:  # id u16, schema id u16, topic, message encoding, metadata
        cid, sid = struct.unpack_from("<HH", data, body)
        topic, o = string(data, body + 4)
        encoding, _ = string(data, o)
        found.channels[cid] = (topic, sid, encoding)
    elif opcode == MESSAGE:  # channel u16, sequence u32, log time u64, publish time u64, data
        cid, _, log_time = struct.unpack_from("<HIQ", data, body)
        found.messages.append((cid, log_time, bytes(data[body + 22 : end])))


_HEADER = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQ")


def _parse_chunk(inner: bytes | memoryview, found: Scan) -> None:
    """`_parse` of each complete record of a chunk; messages (nearly all of them) inline: a chunk
    holds thousands, and a generator step and a call apiece were most of the reading."""
    offset, end = 0, len(inner)
    append, header, message = found.messages.append, _HEADER.unpack_from, _MESSAGE_HEAD.unpack_from
    while offset + _RECORD_HEADER <= end:
        opcode, length = header(inner, offset)
        body = offset + _RECORD_HEADER
        stop = body + length
        if stop > end:
            return
        if opcode == MESSAGE:  # channel u16, sequence u32, log time u64, publish time u64, data
            cid, _, log_time = message(inner, body)
            append((cid, log_time, bytes(inner[body + 22 : stop])))
        else:
            _parse(inner, opcode, body, stop, found)
        offset = stop


def _chunk_records(
    data: bytes | memoryview, body: int, end: int, decompress: Decompress | None
) -> tuple[bytes | memoryview | None, str | None]:
    """The records of the chunk whose body is data[body:end], or None and why not."""
    _, _, size, crc = struct.unpack_from("<QQQI", data, body)
    compression, o = string(data, body + _CHUNK_FIXED)
    (n,) = struct.unpack_from("<Q", data, o)
    if o + 8 + n > end:
        return None, f"chunk at offset {body - _RECORD_HEADER}: its records run past the chunk"
    packed = data[o + 8 : o + 8 + n]
    if compression:
        if decompress is None:
            return None, f"chunk at offset {body - _RECORD_HEADER}: {compression} compression"
        return decompress(bytes(packed), compression, size, crc), None
    if len(packed) != size:
        return None, f"chunk at offset {body - _RECORD_HEADER}: {len(packed)} bytes of records, header says {size}"
    if crc and zlib.crc32(packed) & 0xFFFFFFFF != crc:
        return None, f"chunk at offset {body - _RECORD_HEADER}: CRC mismatch"
    return packed, None


def scan(data: bytes | memoryview, *, decompress: Decompress | None = None, read_cut_chunk: bool = False) -> Scan:
    """Read the complete records of an MCAP file's bytes (after the magic), into chunks.

    Stops at the first record that does not fit, at a chunk it cannot use (compressed
    without `decompress`, bad size or CRC: `stopped` says which), or at the end of the
    data section. With `read_cut_chunk`, the records of an uncompressed chunk that
    was cut short are read up to the cut (no CRC can vouch for them: the cut is
    where the file ends, so a record cut in two is dropped whole).
    """
    found = Scan()
    end = len(data)
    for opcode, body, record_end in records(data, len(MAGIC), end):
        if opcode == CHUNK:
            inner, why = _chunk_records(data, body, record_end, decompress)
            if inner is None:
                found.stopped = why
                return found
            _parse_chunk(inner, found)
        elif opcode in (FOOTER, DATA_END):
            found.valid_end = record_end
            found.complete = True
            return found
        else:
            _parse(data, opcode, body, record_end, found)
        found.valid_end = record_end
    if read_cut_chunk:
        _read_cut_chunk(data, found)
    return found


def _read_cut_chunk(data: bytes | memoryview, found: Scan) -> None:
    at = found.valid_end
    body = at + _RECORD_HEADER
    if at >= len(data) or data[at] != CHUNK or body + _CHUNK_FIXED + 4 > len(data):
        return
    try:
        compression, o = string(data, body + _CHUNK_FIXED)
    except (ValueError, UnicodeDecodeError):
        return
    if compression or o + 8 > len(data):
        return  # a compressed prefix cannot be trusted to decode
    before = len(found.messages)
    try:
        for record in records(data, o + 8, len(data)):
            _parse(data, *record, found)
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        found.stopped = f"chunk at offset {at}, cut short: a damaged record ({exc})"
    found.cut_chunk_messages = len(found.messages) - before
