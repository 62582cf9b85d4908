"""MAVLink v2 wire format of the INS: the one place its frames are converted.

The project works in NWU world / FLU body frames (``isp_hil.core.ins_sample``);
MAVLink speaks NED / FRD. Both changes of frame are the same flip
F = diag(1, -1, -1), a half turn about x, so

- vectors (rates, specific force, position, velocity): (x, y, z) -> (x, -y, -z);
- the attitude q = world <- body: (w, x, y, z) -> (w, x, -y, -z), since
  R_ned<-frd = F R_nwu<-flu F;
- Euler angles: roll unchanged, pitch and yaw change sign.

No other module converts frames: ``InsEncoder`` takes an ``InsSample`` and
returns bytes, ``InsDecoder`` takes bytes and returns ``InsSample``s.

One sample is three messages of the standard common dialect, sent in this order:
ATTITUDE_QUATERNION (31), HIGHRES_IMU (105), LOCAL_POSITION_NED (32).

Time stamps: ``us = round(sample.t * 1e6)`` is HIGHRES_IMU.time_usec, and
``(us // 1000) mod 2**32`` is time_boot_ms of the other two (uint32, it wraps
after 49.7 days). Sequence numbers count 0, 1, ..., 255, 0, ... per encoder.
The same samples therefore always give the same bytes.

Assembly rule of the decoder: messages belong to one sample when they come
from the same system and component and carry the same stamp in milliseconds
(time_boot_ms, or time_usec // 1000 mod 2**32 for HIGHRES_IMU). A sample is
emitted when its three messages are in, whatever their order; its time is
HIGHRES_IMU.time_usec (microsecond resolution). Samples come out in the order
they complete. When one completes, every partial set first seen before it is
dropped (counted in ``incomplete``), so one lost message costs one sample and
the output never goes back in time; at most ``max_pending`` partial sets are
held. Two samples closer than 1 ms would share a stamp: the encoder is for
rates up to 1 kHz. A device whose HIGHRES_IMU.time_usec is not the same clock
as time_boot_ms (UNIX time, say) never completes a set under this rule.

Fast path: these three messages are packed and unpacked here, with pymavlink's
own payload structs, wire field order and CRC_EXTRA (taken from its message
classes, nothing copied), its v2 truncation of trailing zero bytes, and the
X.25 CRC computed in C (``x25crc``): the bytes are identical to pymavlink's,
and so are the decoded values, counters and rejections. Any other frame (v1,
signed, another message id, a payload longer than the message's) goes through
pymavlink's ``MAVLink.decode``.
"""

from __future__ import annotations

import binascii
import logging
import math
import operator
import struct
from collections import Counter

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from isp_hil.core.ins_sample import InsSample

logger = logging.getLogger(__name__)

#: Component id of an INS: the common dialect's MAV_COMP_ID_IMU (200).
COMPONENT_ID = mavlink.MAV_COMP_ID_IMU

ATTITUDE_QUATERNION = "ATTITUDE_QUATERNION"
HIGHRES_IMU = "HIGHRES_IMU"
LOCAL_POSITION_NED = "LOCAL_POSITION_NED"

#: The messages of one sample, in the order they are sent.
INS_MESSAGES = (ATTITUDE_QUATERNION, HIGHRES_IMU, LOCAL_POSITION_NED)

#: HIGHRES_IMU.fields_updated: accelerometer and gyroscope, x, y, z (0x3F).
IMU_FIELDS_UPDATED = (
    mavlink.HIGHRES_IMU_UPDATED_XACC
    | mavlink.HIGHRES_IMU_UPDATED_YACC
    | mavlink.HIGHRES_IMU_UPDATED_ZACC
    | mavlink.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink.HIGHRES_IMU_UPDATED_ZGYRO
)

#: How far from 1 the norm of a received quaternion may be before it is rejected.
QUATERNION_NORM_TOLERANCE = 1e-3

_STX_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_STX_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2_START = bytes([_STX_V2])
_HEADER_V2 = mavlink.HEADER_LEN_V2  # 10 bytes, start byte included
_HEADER_V1 = mavlink.HEADER_LEN_V1  # 6
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_MS_WRAP = 1 << 32

# v2 header after the start byte: length, incompat and compat flags, seq,
# system, component, message id (24 bits, little-endian).
_HEADER_V2_BODY = struct.Struct("<BBBBBBHB")
_CRC = struct.Struct("<H")

_BIT_REVERSED = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def x25crc(data: bytes | bytearray) -> int:
    """MAVLink's X.25 CRC (CRC-16/MCRF4XX) of data, in C.

    It is binascii's CRC-CCITT (same polynomial 0x1021, same start 0xFFFF) with
    reflected bits: run on bit-reversed bytes, its result bit-reversed back.
    pymavlink's own helper is pure Python unless the fastcrc package is installed
    (what it costs: bench/README.md)."""
    crc = binascii.crc_hqx(data.translate(_BIT_REVERSED), 0xFFFF)
    return _BIT_REVERSED[crc >> 8] | _BIT_REVERSED[crc & 0xFF] << 8


class _Layout:
    """Wire layout of one INS message, all of it from pymavlink's message class."""

    def __init__(self, slot: int, cls: type[mavlink.MAVLink_message], names: tuple[str, ...]):
        self.slot = slot
        self.name = cls.msgname
        self.msgid = cls.id
        self.struct = cls.unpacker  # the payload at full length, fields in wire order
        self.size = cls.unpacker.size
        self.crc_extra = bytes([cls.crc_extra])
        index = {}  # field name -> its index in the struct's tuple (arrays are flat)
        k = 0
        for name, length in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
            index[name] = k
            k += length
        picked = [index[name] for name in names]
        #: struct tuple -> values of ``names``; a decoded message -> the same values.
        self.read = operator.itemgetter(*picked)
        self.attrs = operator.attrgetter(*names)
        #: values of ``names`` + (0,) -> struct tuple (the other fields 0).
        where = {i: j for j, i in enumerate(picked)}
        self.write = operator.itemgetter(*(where.get(i, len(names)) for i in range(k)))


#: The messages of a sample (INS_MESSAGES order), each with the fields the codec
#: writes and reads, the time stamp first; the encoder leaves the others 0.
_LAYOUTS = (
    _Layout(
        0,
        mavlink.MAVLink_attitude_quaternion_message,
        ("time_boot_ms", "q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed"),
    ),
    _Layout(
        1,
        mavlink.MAVLink_highres_imu_message,
        ("time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "fields_updated"),
    ),
    _Layout(
        2,
        mavlink.MAVLink_local_position_ned_message,
        ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"),
    ),
)
_BY_ID = {layout.msgid: layout for layout in _LAYOUTS}  # raw frames of the fast path
_BY_NAME = {layout.name: layout for layout in _LAYOUTS}  # messages pymavlink decoded


def time_stamps(t: float) -> tuple[int, int]:
    """(time_usec, time_boot_ms) of a sample time in seconds, as the encoder writes them."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"sample time must be a finite value >= 0 s, got {t}")
    usec = round(t * 1e6)
    return usec, (usec // 1000) % _MS_WRAP


class InsEncoder:
    """InsSample (NWU/FLU) -> MAVLink v2 bytes (NED/FRD), three messages per sample.

    Values are sent as they are, NaN included (fault injection may want that);
    only the time must be finite and >= 0. Magnetometer, pressure and
    temperature fields of HIGHRES_IMU are 0 and not flagged in fields_updated.
    """

    def __init__(self, system_id: int = 1, component_id: int = COMPONENT_ID, seq: int = 0):
        for name, value in (("system_id", system_id), ("component_id", component_id)):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} must be in 0..255, got {value}")
        self._system = system_id
        self._component = component_id
        self._seq = seq % 256

    @property
    def seq(self) -> int:
        """Sequence number of the next packet."""
        return self._seq

    def encode(self, sample: InsSample) -> bytes:
        """The sample as MAVLink v2 bytes; advances the sequence number by 3 (if it succeeds)."""
        frames = []
        seq = self._seq
        for layout, values in zip(_LAYOUTS, _wire_values(sample), strict=True):
            try:
                payload = layout.struct.pack(*layout.write((*values, 0)))
            except (OverflowError, ValueError) as exc:  # e.g. |value| > float32 max
                raise ValueError(f"cannot encode {layout.name} at t={sample.t}: {exc}") from exc
            # v2 truncation as pymavlink does it: trailing zeros go, one byte stays.
            payload = payload.rstrip(b"\0") or b"\0"
            body = (
                _HEADER_V2_BODY.pack(
                    len(payload),
                    0,
                    0,
                    seq,
                    self._system,
                    self._component,
                    layout.msgid & 0xFFFF,
                    layout.msgid >> 16,
                )
                + payload
            )
            frames += (_V2_START, body, _CRC.pack(x25crc(body + layout.crc_extra)))
            seq = (seq + 1) % 256
        self._seq = seq
        return b"".join(frames)


def _wire_values(sample: InsSample) -> tuple[tuple, tuple, tuple]:
    """The values of the _LAYOUTS' fields of a sample's three messages, NED/FRD."""
    usec, ms = time_stamps(sample.t)
    w, qx, qy, qz = _floats(sample.q)
    gx, gy, gz = _floats(sample.gyro)
    ax, ay, az = _floats(sample.accel)
    px, py, pz = _floats(sample.position)
    vx, vy, vz = _floats(sample.velocity)
    return (
        (ms, w, qx, -qy, -qz, gx, -gy, -gz),
        (usec, ax, -ay, -az, gx, -gy, -gz, IMU_FIELDS_UPDATED),
        (ms, px, -py, -pz, vx, -vy, -vz),
    )


def _floats(vector) -> list[float]:
    return np.asarray(vector, dtype=np.float64).tolist()


class InsDecoder:
    """MAVLink v2 byte stream -> InsSamples (NWU/FLU), robust to anything on the wire.

    ``feed(data)`` takes whatever bytes arrived (packets may be cut anywhere)
    and returns the samples completed by them; it never raises on bad input.
    The assembly rule is in the module docstring.

    Framing is done here, not by pymavlink's parser: after a frame fails (bad
    CRC, bad header, unknown message id) the decoder skips only its start byte
    and searches again, so good packets swallowed by a corrupted length byte
    are still found (pymavlink's robust parser drops the whole wrong-length
    frame). An unsigned v2 frame of an INS message is checked and unpacked
    here (the module's fast path); pymavlink's ``MAVLink.decode`` checks and
    unpacks any other frame.

    Counters: ``rejected`` (total) and ``reasons`` (per reason) count bad
    input: ``garbage`` (a run of bytes with no start byte), ``bad_crc``,
    ``bad_header``, ``bad_frame``, ``unknown_msgid`` (its CRC cannot be
    checked), ``non_finite`` (a NaN or infinite value in a used field: the
    whole sample is dropped), ``bad_quaternion`` (norm off by more than
    QUATERNION_NORM_TOLERANCE), ``imu_fields_missing`` (HIGHRES_IMU without
    the accelerometer and gyroscope flags). Bytes inside a frame already
    counted as bad are not counted again. ``incomplete`` counts partial sets
    dropped, ``ignored`` valid messages that are not INS messages or come from
    another source, ``samples`` the samples emitted, ``bytes_discarded`` the
    bytes skipped, ``packets`` the frames that checked (CRC and a known
    message id). A datagram that ends inside a frame is rejected as
    ``truncated``. Each reason is logged at its 1st, 2nd, 4th, 8th, ...
    occurrence: a bounded, clock-free rate limit.
    """

    def __init__(
        self,
        system_id: int | None = None,
        component_id: int | None = None,
        max_pending: int = 8,
    ):
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.system_id = system_id
        self.component_id = component_id
        self.max_pending = max_pending
        self._mav = mavlink.MAVLink(None)  # used for decode() only
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._suspect_end = 0  # stream offset up to which a counted bad frame reaches
        self._in_garbage = False  # a garbage run is open (it may go on in the next feed)
        # (system, component, stamp_ms) -> [att, imu, pos, poisoned], in order first seen
        self._pending: dict[tuple[int, int, int], list] = {}
        self.rejected = 0
        self.reasons: Counter[str] = Counter()
        self.incomplete = 0
        self.ignored = 0
        self.samples = 0
        self.bytes_discarded = 0
        self.packets = 0

    def feed(self, data: bytes | bytearray | memoryview, datagram: bool = False) -> list[InsSample]:
        """Add received bytes; return the samples they complete, oldest first.

        ``datagram``: ``data`` is one unit of a datagram link (a Zenoh sample),
        whole packets parsed on their own: a frame it leaves incomplete is dropped
        (``rejected_truncated``), not completed by the next datagram."""
        buf = self._buf
        buf += data
        out: list[InsSample] = []
        n = len(buf)
        pos = 0
        while pos < n:
            stx = buf[pos]
            if stx != _STX_V2 and stx != _STX_V1:
                end = _find_stx(buf, pos, n)
                self._discard(pos, end)
                pos = end
                continue
            self._in_garbage = False
            if n - pos < 3:
                break
            if stx == _STX_V2:
                flags = buf[pos + 2]
                if flags & ~_IFLAG_SIGNED:
                    self._bad_frame(
                        pos,
                        _HEADER_V2 + buf[pos + 1] + 2,
                        "bad_header",
                        f"incompat_flags 0x{flags:02x}",
                    )
                    pos += 1
                    continue
                size = _HEADER_V2 + buf[pos + 1] + 2 + (_SIGNATURE_LEN if flags else 0)
            else:
                size = _HEADER_V1 + buf[pos + 1] + 2
            if n - pos < size:
                break  # wait for the rest of the frame
            layout = None
            if stx == _STX_V2 and not flags:
                layout = _BY_ID.get(buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16)
                if layout is not None and buf[pos + 1] > layout.size:
                    layout = None  # pymavlink cuts it; a rare frame, left to pymavlink
            if layout is not None:
                end = pos + size
                crc = buf[end - 2] | buf[end - 1] << 8
                expected = x25crc(buf[pos + 1 : end - 2] + layout.crc_extra)
                if crc != expected:
                    detail = (
                        f"invalid MAVLink CRC in msgID {layout.msgid} 0x{crc:04x} "
                        f"should be 0x{expected:04x}"
                    )  # pymavlink's words
                    self._bad_frame(pos, size, "bad_crc", detail)
                    pos += 1
                    continue
                payload = buf[pos + _HEADER_V2 : end - 2]
                if len(payload) < layout.size:  # v2 truncated trailing zeros: put them back
                    payload += bytes(layout.size - len(payload))
                system, component = buf[pos + 5], buf[pos + 6]
                pos = end
                self.packets += 1
                values = layout.read(layout.struct.unpack(payload))
                sample = self._on_values(layout, system, component, values)
                if sample is not None:
                    out.append(sample)
                continue
            try:
                msg = self._mav.decode(buf[pos : pos + size])
            except mavlink.MAVError as exc:
                reason = "bad_crc" if "CRC" in exc.message else "bad_frame"
                self._bad_frame(pos, size, reason, exc.message)
                pos += 1
                continue
            except Exception as exc:  # a bug in decode() must not stop the stream
                self._bad_frame(pos, size, "bad_frame", repr(exc))
                pos += 1
                continue
            if isinstance(msg, mavlink.MAVLink_unknown):
                self._bad_frame(pos, size, "unknown_msgid", msg.get_type())
                pos += 1
                continue
            pos += size
            self.packets += 1
            sample = self._on_message(msg)
            if sample is not None:
                out.append(sample)
        if datagram and pos < n:
            self.bytes_discarded += n - pos
            if self._base + pos >= self._suspect_end:
                self._reject("truncated", f"{n - pos} byte(s) left at the end of a datagram")
            pos = n
        if datagram:
            self._in_garbage = False  # the next datagram's garbage is a new run
        del buf[:pos]
        self._base += pos
        return out

    def counters(self) -> dict[str, int]:
        """All counters, flat, for health reports."""
        flat = {
            "samples": self.samples,
            "rejected": self.rejected,
            "incomplete": self.incomplete,
            "ignored": self.ignored,
            "bytes_discarded": self.bytes_discarded,
            "packets": self.packets,
        }
        flat.update({f"rejected_{k}": v for k, v in sorted(self.reasons.items())})
        return flat

    # -- bad input -----------------------------------------------------------

    def _reject(self, reason: str, detail: object) -> None:
        self.rejected += 1
        self.reasons[reason] += 1
        count = self.reasons[reason]
        if count & (count - 1) == 0:
            logger.warning(
                "MAVLink INS: rejected (%s, %d so far, %d in all): %s",
                reason,
                count,
                self.rejected,
                detail,
            )

    def _discard(self, start: int, end: int) -> None:
        """Skip buf[start:end], bytes that start no frame."""
        self.bytes_discarded += end - start
        at = self._base + start
        if not self._in_garbage and at >= self._suspect_end:
            self._reject("garbage", f"{end - start} byte(s) at stream offset {at}")
        self._in_garbage = True

    def _bad_frame(self, start: int, size: int, reason: str, detail: object) -> None:
        """A frame at buf[start] failed; its start byte is skipped by the caller."""
        self.bytes_discarded += 1
        at = self._base + start
        if at >= self._suspect_end:
            self._reject(reason, f"{detail} (stream offset {at})")
        self._suspect_end = max(self._suspect_end, at + size)

    # -- assembly ------------------------------------------------------------

    def _on_message(self, msg: mavlink.MAVLink_message) -> InsSample | None:
        """A message that pymavlink decoded: any frame the fast path leaves to it."""
        layout = _BY_NAME.get(msg.get_type())
        if layout is None:
            self.ignored += 1
            return None
        header = msg.get_header()
        return self._on_values(layout, header.srcSystem, header.srcComponent, layout.attrs(msg))

    def _on_values(
        self, layout: _Layout, system: int, component: int, values: tuple
    ) -> InsSample | None:
        """One INS message, as the values of its layout's fields."""
        if (self.system_id is not None and system != self.system_id) or (
            self.component_id is not None and component != self.component_id
        ):
            self.ignored += 1
            return None
        slot = layout.slot
        if slot == 1:
            stamp = (values[0] // 1000) % _MS_WRAP
            used = values[1:7]  # not fields_updated
        else:
            stamp = values[0]
            used = values[1:]
        key = (system, component, stamp)
        entry = self._pending.get(key)
        if entry is None:
            entry = self._pending[key] = [None, None, None, False]
            if len(self._pending) > self.max_pending:
                oldest = next(iter(self._pending))
                self._drop(oldest)
        if entry[3]:
            return None  # this sample is already rejected
        # Exact test: float32 values cannot add up to an overflow in float64,
        # and NaN or +-inf anywhere makes the sum non-finite.
        if not math.isfinite(sum(used)):
            self._reject("non_finite", f"{layout.name} at stamp {stamp} ms: {used}")
            entry[3] = True
            return None
        if slot == 1 and values[7] & IMU_FIELDS_UPDATED != IMU_FIELDS_UPDATED:
            self._reject("imu_fields_missing", f"fields_updated=0x{values[7]:x}")
            entry[3] = True
            return None
        entry[slot] = values  # a repeated message replaces the earlier one
        if entry[0] is None or entry[1] is None or entry[2] is None:
            return None
        for older in list(self._pending):
            if older == key:
                break
            self._drop(older)
        del self._pending[key]
        return self._sample(entry[0], entry[1], entry[2])

    def _drop(self, key: tuple[int, int, int]) -> None:
        entry = self._pending.pop(key)
        if not entry[3]:
            self.incomplete += 1

    def _sample(self, att: tuple, imu: tuple, pos: tuple) -> InsSample | None:
        ms, q1, q2, q3, q4 = att[:5]
        q = np.array([q1, q2, -q3, -q4])
        norm = math.sqrt(float(q @ q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            self._reject("bad_quaternion", f"norm {norm} at stamp {ms} ms")
            return None
        usec, ax, ay, az, gx, gy, gz, _ = imu
        _, px, py, pz, vx, vy, vz = pos
        self.samples += 1
        return InsSample(
            t=usec / 1e6,
            q=q,
            gyro=np.array([gx, -gy, -gz]),
            accel=np.array([ax, -ay, -az]),
            position=np.array([px, -py, -pz]),
            velocity=np.array([vx, -vy, -vz]),
        )


def _find_stx(buf: bytearray, start: int, end: int) -> int:
    """Index of the first MAVLink start byte (v2 or v1) in buf[start:end], else end."""
    a = buf.find(_STX_V2, start, end)
    b = buf.find(_STX_V1, start, end)
    if a < 0:
        return end if b < 0 else b
    return a if b < 0 else min(a, b)


# -- JSON schemas for MCAP recording ------------------------------------------

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _field_schema(ftype: str, unit: str | None, length: int) -> dict:
    if ftype in ("float", "double"):
        item: dict = {"type": ["number", "null"]}  # null stands for NaN/inf, which JSON lacks
    else:
        lo, hi = _INT_RANGES[ftype]
        item = {"type": "integer", "minimum": lo, "maximum": hi}
    desc = f"MAVLink {ftype}" + (f", {unit}" if unit else "")
    if length:
        return {
            "type": "array",
            "items": item,
            "minItems": length,
            "maxItems": length,
            "description": desc + f", [{length}]",
        }
    item["description"] = desc
    return item


def _message_schema(cls: type[mavlink.MAVLink_message]) -> dict:
    units = cls.fieldunits_by_name
    props: dict = {"mavpackettype": {"const": cls.msgname}}
    for fname, ftype, length in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=True):
        props[fname] = _field_schema(ftype, units.get(fname), length)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavlink.common.{cls.msgname}",
        "description": f"MAVLink v2 common message {cls.msgname} (id {cls.id}), NED/FRD frames "
        "as on the wire; the record of bus_schemas.mavlink_ins.message_to_json.",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


ATTITUDE_QUATERNION_SCHEMA = _message_schema(mavlink.MAVLink_attitude_quaternion_message)
HIGHRES_IMU_SCHEMA = _message_schema(mavlink.MAVLink_highres_imu_message)
LOCAL_POSITION_NED_SCHEMA = _message_schema(mavlink.MAVLink_local_position_ned_message)

#: Message name -> JSON schema (encoding "jsonschema", messages "json").
SCHEMAS = {
    ATTITUDE_QUATERNION: ATTITUDE_QUATERNION_SCHEMA,
    HIGHRES_IMU: HIGHRES_IMU_SCHEMA,
    LOCAL_POSITION_NED: LOCAL_POSITION_NED_SCHEMA,
}

#: The raw bytes of a link (key ``keys.mavlink_bytes``), recorded as they travel.
MAVLINK_BYTES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "isp_hil.mavlink_bytes",
    "description": "Raw MAVLink v2 bytes of one link, as received in one chunk.",
    "type": "object",
    "properties": {"data": {"type": "string", "contentEncoding": "base64"}},
    "required": ["data"],
    "additionalProperties": False,
}


def message_to_json(msg: mavlink.MAVLink_message) -> dict:
    """A decoded or encoded INS message as a record of its schema in SCHEMAS."""
    record = {}
    for name, value in msg.to_dict().items():
        if isinstance(value, (list, tuple)):
            record[name] = [_json_number(v) for v in value]
        else:
            record[name] = _json_number(value)
    return record


def _json_number(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
