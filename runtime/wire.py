"""MAVLink 2 on the wire, for the few messages the link accepts and sends.

pymavlink's parser keeps state across reads (a truncated frame swallows the next
one), records a signing timestamp before the signature is checked, and builds a
full message object for every frame. This module does only what the link needs:

- `parse(data)` splits one datagram (or a stream buffer) into `Frame`s. Each
  call starts from a clean state; a frame that fails its CRC is skipped byte by
  byte to the next magic, and a truncated tail is reported, never carried over.
  MAVLink 1 frames and unknown incompatibility flags are rejected (MAVLink 2 is
  the profile, and signing needs it).
- `decode(frame)` turns the payload of an accepted message into a small record
  with pymavlink's field names (MAVLink 2 trailing-zero truncation undone).
- `encode(...)` builds an outgoing frame, signed when a `Signer` is given.

Layouts (field order, struct format, CRC extra) are taken from pymavlink's
`common` dialect once at import, so they cannot drift from the standard
definitions; the decode itself is one `struct.unpack` per frame.
"""

from __future__ import annotations

import functools
import hashlib
import struct
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

from fastcrc import crc16
from pymavlink.dialects.v20 import common as _dialect

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
INCOMPAT_SIGNED = 0x01
_HEADER = struct.Struct("<BBBBBBBHB")
_crc = crc16.mcrf4xx

CRC_EXTRA: dict[int, int] = {msg_id: cls.crc_extra for msg_id, cls in _dialect.mavlink_map.items()}
"""Every message id of the common dialect -> its CRC extra (frames of other ids cannot be checked)."""
_EXTRA_BYTES = {msg_id: bytes((extra,)) for msg_id, extra in CRC_EXTRA.items()}


class Frame(NamedTuple):
    """One CRC-checked MAVLink 2 frame."""

    msg_id: int
    system_id: int
    component_id: int
    seq: int
    payload: bytes
    signed: bool
    raw: bytes
    """The whole frame as received (the signature covers all but its last 6 bytes)."""


class ParseResult(NamedTuple):
    frames: list[Frame]
    bad: int
    """Frames or fragments rejected: CRC, unknown id, MAVLink 1, unknown flags, junk bytes."""
    rest: int
    """Offset of an incomplete frame at the end (len(data) when none); streams keep data[rest:]."""


# NamedTuples built from a tuple, without their generated __new__ (half the cost): the parse of every datagram.
_frame: Callable[[tuple[int, int, int, int, bytes, bool, bytes]], Frame] = functools.partial(tuple.__new__, Frame)
_result: Callable[[tuple[list[Frame], int, int]], ParseResult] = functools.partial(tuple.__new__, ParseResult)


def parse(data: bytes, *, final: bool = True) -> ParseResult:
    """Frames in `data`, from a clean parser state.

    `final` (a datagram): an incomplete tail counts as bad and is dropped. Not
    final (a stream buffer): the tail from `rest` on waits for more bytes.
    """
    end = len(data)
    # The common case first: a datagram holding exactly one well-formed frame.
    if end >= HEADER_LEN + CRC_LEN and data[0] == MAGIC_V2 and not data[2] & ~INCOMPAT_SIGNED:
        length, signed_flag = data[1], data[2] & INCOMPAT_SIGNED
        body_end = HEADER_LEN + length
        if end == body_end + CRC_LEN + (SIGNATURE_LEN if signed_flag else 0):
            msg_id = data[7] | data[8] << 8 | data[9] << 16
            extra = _EXTRA_BYTES.get(msg_id)
            if extra is not None and _crc(data[1:body_end] + extra) == data[body_end] | data[body_end + 1] << 8:
                frame = _frame((msg_id, data[5], data[6], data[4], data[HEADER_LEN:body_end], bool(signed_flag), data))
                return _result(([frame], 0, end))
    frames: list[Frame] = []
    bad = 0
    pos = 0
    while pos < end:
        start = data.find(MAGIC_V2, pos)
        if start < 0:
            bad += 1  # junk, or MAVLink 1 frames: not our profile
            pos = end
            break
        if start > pos:
            bad += 1
        pos = start
        if end - pos < HEADER_LEN:
            break
        _, length, incompat, _, seq, sysid, compid, lo, hi = _HEADER.unpack_from(data, pos)
        if incompat & ~INCOMPAT_SIGNED:
            bad += 1
            pos += 1
            continue
        signed = bool(incompat & INCOMPAT_SIGNED)
        size = HEADER_LEN + length + CRC_LEN + (SIGNATURE_LEN if signed else 0)
        if end - pos < size:
            break
        msg_id = lo | hi << 16
        extra = _EXTRA_BYTES.get(msg_id)
        body_end = pos + HEADER_LEN + length
        if extra is None or _crc(data[pos + 1 : body_end] + extra) != (
            data[body_end] | data[body_end + 1] << 8
        ):
            bad += 1
            pos += 1  # resynchronise on the next magic inside this frame
            continue
        frames.append(_frame((msg_id, sysid, compid, seq, data[pos + HEADER_LEN : body_end], signed, data[pos : pos + size])))
        pos += size
    if pos < end:
        if final:
            bad += 1
            pos = end
        return _result((frames, bad, pos))
    return _result((frames, bad, end))


# --- signing ---------------------------------------------------------------------------------


def signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte MAVLink 2 signature: sha256(key + header + payload + crc + link id + timestamp)[:6]."""
    return hashlib.sha256(key + signed_part).digest()[:6]


class SignatureFields(NamedTuple):
    link_id: int
    timestamp: int
    """10 us units since 2015-01-01 00:00 UTC (48 bits)."""
    valid: bool
    """The signature matches the key."""


def check_signature(key: bytes, frame: Frame) -> SignatureFields:
    """The signature block of a signed frame, and whether it verifies with `key`."""
    raw = frame.raw
    sig_start = len(raw) - SIGNATURE_LEN
    link_id = raw[sig_start]
    timestamp = int.from_bytes(raw[sig_start + 1 : sig_start + 7], "little")
    valid = signature(key, raw[: sig_start + 7]) == raw[sig_start + 7 :]
    return SignatureFields(link_id, timestamp, valid)


class Signer(Protocol):
    """What `encode` needs to sign: the key, our link id, and the next outgoing timestamp."""

    key: bytes
    link_id: int

    def next_timestamp(self) -> int: ...


# --- decoding --------------------------------------------------------------------------------


def _layout(cls: Any) -> tuple[struct.Struct, dict[str, int | slice]]:
    """The payload struct of a pymavlink message class and where each field lands in its unpacked tuple."""
    unpacker = struct.Struct(cls.unpacker.format)
    where: dict[str, int | slice] = {}
    i = 0
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        # char arrays are one 's' item; other arrays are `length` items.
        if length and cls.fieldtypes[cls.fieldnames.index(name)] != "char":
            where[name] = slice(i, i + length)
            i += length
        else:
            where[name] = i
            i += 1
    return unpacker, where


class Heartbeat(NamedTuple):
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @staticmethod
    def get_type() -> str:  # mavutil.mode_string_v10 asks (tests hold link.mode_name to it)
        return "HEARTBEAT"


class LocalPositionNed(NamedTuple):
    time_boot_ms: int
    x: float
    y: float
    vx: float
    vy: float


class Attitude(NamedTuple):
    time_boot_ms: int
    yaw: float
    yawspeed: float


class Odometry(NamedTuple):
    time_usec: int
    frame_id: int
    child_frame_id: int
    x: float
    y: float
    q: tuple[float, float, float, float]
    vx: float
    vy: float
    yawspeed: float


class GpsGlobalOrigin(NamedTuple):
    latitude: int
    longitude: int


class CommandAck(NamedTuple):
    command: int
    result: int


class StatusText(NamedTuple):
    severity: int
    text: bytes


class ParamValue(NamedTuple):
    param_id: bytes
    param_value: float
    param_type: int
    param_count: int
    param_index: int


class Timesync(NamedTuple):
    tc1: int
    ts1: int


Decoded = (
    Heartbeat | LocalPositionNed | Attitude | Odometry | GpsGlobalOrigin | CommandAck | StatusText | ParamValue | Timesync
)


def _decoder(cls: Any, record: Any) -> tuple[int, Callable[[bytes], Any]]:
    unpacker, where = _layout(cls)
    size, unpack = unpacker.size, unpacker.unpack
    picks = [where[name] for name in record._fields]
    make = functools.partial(tuple.__new__, record)  # _make without its length check: the layout fixes it
    if all(isinstance(p, int) for p in picks):
        from operator import itemgetter

        get = itemgetter(*picks)

        def decode_flat(payload: bytes) -> Any:
            if len(payload) < size:
                payload = payload + bytes(size - len(payload))
            return make(get(unpack(payload[:size])))

        return cls.id, decode_flat

    def decode_arrays(payload: bytes) -> Any:
        if len(payload) < size:
            payload = payload + bytes(size - len(payload))
        values = unpack(payload[:size])
        return make(values[p] if isinstance(p, int) else tuple(values[p]) for p in picks)

    return cls.id, decode_arrays


_DECODERS: dict[int, Callable[[bytes], Any]] = dict(
    _decoder(cls, record)
    for cls, record in (
        (_dialect.MAVLink_heartbeat_message, Heartbeat),
        (_dialect.MAVLink_local_position_ned_message, LocalPositionNed),
        (_dialect.MAVLink_attitude_message, Attitude),
        (_dialect.MAVLink_odometry_message, Odometry),
        (_dialect.MAVLink_gps_global_origin_message, GpsGlobalOrigin),
        (_dialect.MAVLink_command_ack_message, CommandAck),
        (_dialect.MAVLink_statustext_message, StatusText),
        (_dialect.MAVLink_param_value_message, ParamValue),
        (_dialect.MAVLink_timesync_message, Timesync),
    )
)
ACCEPTED_IDS = frozenset(_DECODERS)


def decode(frame: Frame) -> Decoded | None:
    """The record of an accepted message, None for any other id."""
    decoder = _DECODERS.get(frame.msg_id)
    return None if decoder is None else decoder(frame.payload)


# --- encoding --------------------------------------------------------------------------------


class _Packer:
    def __init__(self, cls: Any) -> None:
        unpacker, where = _layout(cls)
        self.msg_id: int = cls.id
        self.extra = bytes((cls.crc_extra,))
        self._pack = unpacker.pack
        self._order = [name for name in cls.ordered_fieldnames]
        self._arrays = {name for name, w in where.items() if isinstance(w, slice)}

    def payload(self, fields: dict[str, Any]) -> bytes:
        values: list[Any] = []
        for name in self._order:
            if name in self._arrays:
                values.extend(fields[name])
            else:
                values.append(fields[name])
        return self._pack(*values)


PACKERS = {
    name: _Packer(getattr(_dialect, f"MAVLink_{name}_message"))
    for name in (
        "heartbeat", "set_position_target_local_ned", "command_long", "param_request_read", "param_set", "timesync",
        # What the tests' peers send back; the runtime never sends these.
        "local_position_ned", "attitude", "odometry", "command_ack", "statustext", "param_value", "gps_global_origin",
    )
}  # fmt: skip


def frame_bytes(
    packer: _Packer, payload: bytes, seq: int, system_id: int, component_id: int, signer: Signer | None = None
) -> bytes:
    """One MAVLink 2 frame (trailing zeros of the payload truncated, as the standard asks)."""
    payload = payload.rstrip(b"\x00") or b"\x00"
    msg_id = packer.msg_id
    incompat = INCOMPAT_SIGNED if signer is not None else 0
    header = _HEADER.pack(MAGIC_V2, len(payload), incompat, 0, seq & 0xFF, system_id, component_id,
                          msg_id & 0xFFFF, msg_id >> 16)
    crc = _crc(header[1:] + payload + packer.extra)
    frame = header + payload + bytes((crc & 0xFF, crc >> 8))
    if signer is None:
        return frame
    block = frame + bytes((signer.link_id,)) + signer.next_timestamp().to_bytes(6, "little")
    return block + signature(signer.key, block)


def encode(name: str, seq: int, system_id: int, component_id: int, signer: Signer | None = None,
           **fields: Any) -> bytes:
    """A frame of message `name` (pymavlink's lower-case name) with `fields` by pymavlink's field names."""
    packer = PACKERS[name]
    return frame_bytes(packer, packer.payload(fields), seq, system_id, component_id, signer)

