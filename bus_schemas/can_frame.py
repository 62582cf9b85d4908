"""Wire layout of one CAN frame on Zenoh (key ``bus_schemas.keys.can_frame(channel, id)``).

One Zenoh sample carries one frame, little-endian, layout version 1::

    offset size type  field
    0      1    u8    version        1
    1      1    u8    flags          bit 0 extended (29-bit) identifier
                                     bit 1 remote frame (RTR)
                                     bit 2 error frame
                                     bit 3 CAN FD frame
                                     bit 4 FD bit-rate switch (BRS)
                                     bit 5 FD error state indicator (ESI)
                                     bits 6-7 zero
    2      1    u8    dlc            data length in bytes, as python-can's
                                     ``Message.dlc``: 0..8, for FD also 12, 16,
                                     20, 24, 32, 48, 64; for a remote frame the
                                     requested length (0..8)
    3      4    u32   arbitration_id 0..0x7FF, or 0..0x1FFFFFFF if extended
    7      8    f64   timestamp      s since the Unix epoch, sender's clock: the
                                     time the frame was put on the emulated bus
    15     8    u64   sender         random non-zero id of the sending bus
                                     instance; 0 = anonymous (never filtered)
    23     n    data                 n = dlc bytes; none for a remote frame

The sender id is how a bus recognises its own frames (``receive_own_messages``)
even when several buses share one Zenoh session, and it survives recording and
replay. A layout change that old readers cannot decode bumps ``VERSION`` (and
the ``v1`` segment of the keys if needed).

A **burst** (key ``bus_schemas.keys.can_burst(channel)``, one per channel for
every sender) is several frames one sender sent in one go, in one Zenoh sample,
as CAN-over-Ethernet gateways pack several frames per datagram; burst layout
version 1::

    offset size type  field
    0      1    u8    burst version  1
    1      1    u8    count          frames in the burst, 1..255
    2      ...        records        count frame records, in send order, each
                                     exactly the bytes of one version-1 frame
                                     above (``encode``): a record's length
                                     follows from its header, 23 + dlc, or 23
                                     for a remote frame

Nothing else: no padding, no trailing bytes. A receiver takes a burst as its
frames, one by one, in order (``split_burst``), exactly as if each had come on
its own identifier's key; a recording holds the frames, never the burst.

``encode`` needs no python-can import (it reads a ``can.Message``'s attributes);
``decode`` imports ``can.Message`` on first use.
"""

from __future__ import annotations

import base64
import functools
import math
import struct
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import can

VERSION = 1

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20
_KNOWN_FLAGS = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR | FLAG_FD | FLAG_BRS | FLAG_ESI

HEADER = struct.Struct("<BBBIdQ")
HEADER_SIZE = HEADER.size  # 23
assert HEADER_SIZE == 23

MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
CLASSIC_MAX_DLC = 8
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
MAX_SIZE = HEADER_SIZE + 64
MAX_SENDER = 2**64 - 1

BURST_VERSION = 1
BURST_HEADER_SIZE = 2
MAX_BURST = 255


class CanFrameError(ValueError):
    """A payload that is not a valid version-1 CAN frame, or a message that cannot be one."""


def encode(msg: can.Message, *, sender: int = 0, timestamp: float | None = None) -> bytes:
    """The wire bytes of ``msg``; ``timestamp`` replaces ``msg.timestamp`` if given.

    Raises :class:`CanFrameError` for a message no CAN controller would send
    (identifier out of range, data length not matching ``dlc``, FD length not
    allowed, remote FD frame).
    """
    ts = msg.timestamp if timestamp is None else timestamp
    if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd):
        # A classic data frame with an 11-bit id, nearly every frame: the same checks, fewer steps.
        data = bytes(msg.data) if msg.data is not None else b""
        dlc = msg.dlc if msg.dlc is not None else len(data)
        arbitration_id = msg.arbitration_id
        if (
            dlc == len(data) <= CLASSIC_MAX_DLC
            and 0 <= arbitration_id <= MAX_STANDARD_ID
            and ts - ts == 0.0  # finite
            and 0 <= sender <= MAX_SENDER
        ):
            return HEADER.pack(VERSION, 0, dlc, arbitration_id, ts, sender) + data
    flags = 0
    if msg.is_extended_id:
        flags |= FLAG_EXTENDED
    if msg.is_remote_frame:
        flags |= FLAG_REMOTE
    if msg.is_error_frame:
        flags |= FLAG_ERROR
    if msg.is_fd:
        flags |= FLAG_FD
        if msg.bitrate_switch:
            flags |= FLAG_BRS
        if msg.error_state_indicator:
            flags |= FLAG_ESI
    data = bytes(msg.data) if msg.data is not None else b""
    dlc = msg.dlc if msg.dlc is not None else len(data)
    if msg.is_remote_frame:
        if data:
            raise CanFrameError("a remote frame carries no data")
    elif dlc != len(data):
        raise CanFrameError(f"dlc {dlc} does not match {len(data)} data bytes")
    _check(flags, dlc, msg.arbitration_id, ts, sender)
    return HEADER.pack(VERSION, flags, dlc, msg.arbitration_id, ts, sender) + data


def encode_standard(arbitration_id: int, data: bytes, sender: int, timestamp: float) -> bytes:
    """``encode`` of a classic data frame with an 11-bit identifier, from its fields
    (no ``can.Message``): the same bytes, the same checks."""
    dlc = len(data)
    if (
        dlc <= CLASSIC_MAX_DLC
        and 0 <= arbitration_id <= MAX_STANDARD_ID
        and timestamp - timestamp == 0.0  # finite
        and 0 <= sender <= MAX_SENDER
    ):
        return HEADER.pack(VERSION, 0, dlc, arbitration_id, timestamp, sender) + bytes(data)
    _check(0, dlc, arbitration_id, timestamp, sender)
    raise CanFrameError(f"dlc {dlc} > {CLASSIC_MAX_DLC}")  # pragma: no cover - _check raises


def decode(payload: bytes | bytearray | memoryview, *, channel: Any = None) -> can.Message:
    """The ``can.Message`` of wire bytes (``is_rx`` True); see :func:`decode_with_sender`."""
    return decode_with_sender(payload, channel=channel)[0]


def decode_with_sender(
    payload: bytes | bytearray | memoryview, *, channel: Any = None
) -> tuple[can.Message, int]:
    """``(message, sender)`` of wire bytes; raises :class:`CanFrameError` on anything else."""
    flags, dlc, arbitration_id, timestamp, sender, data = unpack(payload)
    if not flags:  # a classic data frame with an 11-bit id: python-can's defaults for the rest
        return _message_class()(
            timestamp=timestamp,
            arbitration_id=arbitration_id,
            is_extended_id=False,
            channel=channel,
            dlc=dlc,
            data=data,
            is_rx=True,
        ), sender
    msg = _message_class()(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=bool(flags & FLAG_REMOTE),
        is_error_frame=bool(flags & FLAG_ERROR),
        channel=channel,
        dlc=dlc,
        data=data,
        is_fd=bool(flags & FLAG_FD),
        is_rx=True,
        bitrate_switch=bool(flags & FLAG_BRS),
        error_state_indicator=bool(flags & FLAG_ESI),
    )
    return msg, sender


@functools.cache
def _message_class():
    """python-can's Message, imported on first use (so that encoding needs no python-can)."""
    from can import Message

    return Message


def unpack(payload: bytes | bytearray | memoryview) -> tuple[int, int, int, float, int, bytes]:
    """``(flags, dlc, arbitration_id, timestamp, sender, data)`` of wire bytes, checked."""
    raw = bytes(payload)
    if len(raw) < HEADER_SIZE:
        raise CanFrameError(
            f"CAN frame payload too short: {len(raw)} bytes, the header alone is {HEADER_SIZE}"
        )
    if raw[0] != VERSION:
        raise CanFrameError(f"unsupported CAN frame layout version {raw[0]} (expected {VERSION})")
    _, flags, dlc, arbitration_id, timestamp, sender = HEADER.unpack_from(raw)
    if (
        not flags
        and len(raw) == HEADER_SIZE + dlc
        and dlc <= CLASSIC_MAX_DLC
        and arbitration_id <= MAX_STANDARD_ID
        and timestamp - timestamp == 0.0  # finite
    ):  # a classic data frame with an 11-bit id, nearly every frame: the checks in short
        return flags, dlc, arbitration_id, timestamp, sender, raw[HEADER_SIZE:]
    _check(flags, dlc, arbitration_id, timestamp, sender)
    expected = HEADER_SIZE + (0 if flags & FLAG_REMOTE else dlc)
    if len(raw) != expected:
        raise CanFrameError(
            f"CAN frame payload is {len(raw)} bytes, its dlc {dlc} needs {expected}"
        )
    return flags, dlc, arbitration_id, timestamp, sender, raw[HEADER_SIZE:]


def encode_burst(frames: list[bytes]) -> bytes:
    """The burst of 1..255 frame payloads (each as ``encode`` made it), in their order.

    Raises :class:`CanFrameError` for no frame, more than ``MAX_BURST``, or a
    payload whose length does not follow from its header (it could not be split).
    """
    count = len(frames)
    if not 1 <= count <= MAX_BURST:
        raise CanFrameError(f"a CAN burst holds 1..{MAX_BURST} frames, not {count}")
    for frame in frames:
        if (
            len(frame) < HEADER_SIZE
            or frame[0] != VERSION
            or len(frame) != HEADER_SIZE + (0 if frame[1] & FLAG_REMOTE else frame[2])
        ):
            raise CanFrameError(
                f"not a version-{VERSION} CAN frame payload: {bytes(frame[:8])!r}..."
            )
    return bytes((BURST_VERSION, count)) + b"".join(frames)


def split_burst(payload: bytes | bytearray | memoryview) -> list[bytes]:
    """The frame payloads of a burst, in order (each one ``unpack`` and
    ``decode_with_sender`` accept); raises :class:`CanFrameError` for anything but
    a whole version-1 burst of valid frames."""
    raw = bytes(payload)
    size = len(raw)
    if size < BURST_HEADER_SIZE:
        what = "empty" if not size else f"{size} byte(s), the header alone is {BURST_HEADER_SIZE}"
        raise CanFrameError(f"CAN burst too short: {what}")
    if raw[0] != BURST_VERSION:
        raise CanFrameError(
            f"unsupported CAN burst layout version {raw[0]} (expected {BURST_VERSION})"
        )
    count = raw[1]
    if not count:
        raise CanFrameError("CAN burst of 0 frames")
    frames: list[bytes] = []
    pos = BURST_HEADER_SIZE
    header = HEADER.unpack_from
    for i in range(count):
        if pos == size:
            raise CanFrameError(f"CAN burst says {count} frames but holds {i}")
        if pos + HEADER_SIZE > size:
            raise CanFrameError(
                f"CAN burst frame {i + 1} of {count} cut short: {size - pos} byte(s) left "
                f"at offset {pos}, its header alone is {HEADER_SIZE}"
            )
        version, flags, dlc, arbitration_id, timestamp, _ = header(raw, pos)
        end = pos + HEADER_SIZE + (0 if flags & FLAG_REMOTE else dlc)
        if end > size:
            raise CanFrameError(
                f"CAN burst frame {i + 1} of {count} cut short: {size - pos} byte(s) left "
                f"at offset {pos}, its dlc {dlc} needs {end - pos}"
            )
        frame = raw[pos:end]
        if not (
            version == VERSION
            and not flags
            and dlc <= CLASSIC_MAX_DLC
            and arbitration_id <= MAX_STANDARD_ID
            and timestamp - timestamp == 0.0  # finite
        ):  # the checks in short passed a classic data frame with an 11-bit id; else all
            try:
                unpack(frame)
            except CanFrameError as exc:
                raise CanFrameError(f"CAN burst frame {i + 1} of {count}: {exc}") from exc
        frames.append(frame)
        pos = end
    if pos != size:
        raise CanFrameError(
            f"CAN burst of {count} frames has {size - pos} trailing byte(s) at offset {pos}"
        )
    return frames


def split_burst_data(
    payload: bytes | bytearray | memoryview,
) -> list[tuple[int, int, bytes]] | None:
    """``(arbitration_id, sender, data)`` of each frame of a burst, in order, when
    it is a whole version-1 burst of classic data frames with 11-bit identifiers
    that pass ``split_burst``'s checks: nearly every burst, its fields read in one
    pass with no frame payload or message made. None for any other payload (a
    frame of another kind in it, or not a valid burst): ``split_burst`` then
    takes it, or says what is wrong with it."""
    raw = bytes(payload)
    size = len(raw)
    if size < BURST_HEADER_SIZE or raw[0] != BURST_VERSION or not raw[1]:
        return None
    frames = []
    pos = BURST_HEADER_SIZE
    header = HEADER.unpack_from
    for _ in range(raw[1]):
        start = pos + HEADER_SIZE
        if start > size:
            return None
        version, flags, dlc, arbitration_id, timestamp, sender = header(raw, pos)
        pos = start + dlc
        if (
            pos > size
            or version != VERSION
            or flags
            or dlc > CLASSIC_MAX_DLC
            or arbitration_id > MAX_STANDARD_ID
            or timestamp - timestamp != 0.0  # not finite
        ):
            return None
        frames.append((arbitration_id, sender, raw[start:pos]))
    return frames if pos == size else None


def _check(flags: int, dlc: int, arbitration_id: int, timestamp: float, sender: int) -> None:
    if flags & ~_KNOWN_FLAGS:
        raise CanFrameError(f"unknown CAN frame flags 0x{flags:02x}")
    fd = bool(flags & FLAG_FD)
    if not fd and flags & (FLAG_BRS | FLAG_ESI):
        raise CanFrameError("BRS/ESI flags on a classic (non-FD) CAN frame")
    if fd and flags & FLAG_REMOTE:
        raise CanFrameError("CAN FD has no remote frames")
    if fd:
        if dlc not in FD_LENGTHS:
            raise CanFrameError(f"CAN FD data length {dlc} is not one of {sorted(FD_LENGTHS)}")
    elif not 0 <= dlc <= CLASSIC_MAX_DLC:
        raise CanFrameError(f"classic CAN dlc {dlc} > {CLASSIC_MAX_DLC}")
    limit = MAX_EXTENDED_ID if flags & (FLAG_EXTENDED | FLAG_ERROR) else MAX_STANDARD_ID
    if not 0 <= arbitration_id <= limit:
        kind = "29-bit" if limit == MAX_EXTENDED_ID else "11-bit"
        raise CanFrameError(f"arbitration id 0x{arbitration_id:x} out of the {kind} range")
    if not math.isfinite(timestamp):
        raise CanFrameError(f"CAN frame timestamp {timestamp!r} is not finite")
    if not 0 <= sender <= MAX_SENDER:
        raise CanFrameError(f"sender id {sender} is not a u64")


# --- JSON form, for MCAP recording (message_encoding "json", schema encoding "jsonschema") ---

SCHEMA_NAME = "isp_hil.can_frame.v1"

JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_NAME,
    "description": "One CAN frame of an ISP-HIL CAN channel (the fields of bus_schemas.can_frame).",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "number",
            "description": "s since the Unix epoch, sender's clock, when the frame was sent",
        },
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": MAX_EXTENDED_ID},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data bytes"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "sender": {
            "type": "string",
            "pattern": "^[0-9a-f]{16}$",
            "description": "sending bus instance, u64 as 16 hex digits; 0 = anonymous",
        },
    },
    "required": ["timestamp", "arbitration_id", "is_extended_id", "dlc", "data"],
    "additionalProperties": False,
}


def to_json(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The JSON-schema form of wire bytes (raises :class:`CanFrameError` like ``unpack``)."""
    flags, dlc, arbitration_id, timestamp, sender, data = unpack(payload)
    return {
        "timestamp": timestamp,
        "arbitration_id": arbitration_id,
        "is_extended_id": bool(flags & FLAG_EXTENDED),
        "is_remote_frame": bool(flags & FLAG_REMOTE),
        "is_error_frame": bool(flags & FLAG_ERROR),
        "is_fd": bool(flags & FLAG_FD),
        "bitrate_switch": bool(flags & FLAG_BRS),
        "error_state_indicator": bool(flags & FLAG_ESI),
        "dlc": dlc,
        "data": base64.b64encode(data).decode("ascii"),
        "sender": f"{sender:016x}",
    }


def from_json(obj: dict[str, Any]) -> bytes:
    """Wire bytes of a JSON-schema form (for replaying a recording)."""
    try:
        flags = 0
        for name, bit in (
            ("is_extended_id", FLAG_EXTENDED),
            ("is_remote_frame", FLAG_REMOTE),
            ("is_error_frame", FLAG_ERROR),
            ("is_fd", FLAG_FD),
            ("bitrate_switch", FLAG_BRS),
            ("error_state_indicator", FLAG_ESI),
        ):
            if obj.get(name, False):
                flags |= bit
        data = base64.b64decode(obj["data"], validate=True)
        dlc = int(obj["dlc"])
        arbitration_id = int(obj["arbitration_id"])
        timestamp = float(obj["timestamp"])
        sender = int(obj.get("sender", "0"), 16)
    except (KeyError, TypeError, ValueError) as exc:
        raise CanFrameError(f"not a CAN frame JSON object: {exc}") from exc
    _check(flags, dlc, arbitration_id, timestamp, sender)
    payload = HEADER.pack(VERSION, flags, dlc, arbitration_id, timestamp, sender) + data
    unpack(payload)  # length rules
    return payload
