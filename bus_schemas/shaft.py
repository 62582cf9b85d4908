"""The shaft: the layout of the small shared file through which, in real time on
one host, the plant and the drives pass the physics between them (the truth a
drive's encoder reads, the torque its power stage applies), not over the bus. A
drive's encoder reads its motor's shaft, and its power stage drives it: neither
is a message, and here neither waits for a Zenoh hop.

The file is ``MAGIC``, ``VERSION`` (u32), then one slot for the truth and one for
each drive's torque, each with one writer: the plant writes the truth every step,
a drive its torque whenever it changes. A slot holds two copies of its value, and
a copy is a payload, which starts with the writer's sequence number, and the
payload's CRC-32. The writer overwrites the older copy (value n goes to copy
n mod 2), so the newer stays whole even while a writer that was preempted in the
middle of a copy waits; a reader takes the newer copy whose CRC matches. No lock,
on any CPU. An all-zero copy has never been written. Little-endian.
"""

from __future__ import annotations

import math
import struct
import zlib

from bus_schemas.drive_profile import DRIVE_NODE_IDS
from bus_schemas.messages import DriveTorque, TruthJoints

MAGIC = b"ISPSHAFT"
VERSION = 1
_HEADER = struct.Struct("<8sI")
_TRUTH = struct.Struct("<Qqd3d3d")  # seq, step, t, q, dq
_TORQUE = struct.Struct("<Qqdd")  # seq, step, t, tau (N m)
_CRC = struct.Struct("<I")
#: The bytes of one copy, and where a slot's two copies start (the file's offsets).
TRUTH_COPY = _TRUTH.size + _CRC.size
TORQUE_COPY = _TORQUE.size + _CRC.size
TRUTH_OFFSET = 16
_TRUTH_STRIDE = 80  # a copy, padded
TORQUE_OFFSET = TRUTH_OFFSET + 2 * _TRUTH_STRIDE
_TORQUE_STRIDE = 40
SIZE = TORQUE_OFFSET + 2 * _TORQUE_STRIDE * len(DRIVE_NODE_IDS)


class ShaftError(ValueError):
    """A shaft file or slot that is not a valid one."""


def new_file() -> bytes:
    """The bytes of a shaft file no one has written to yet."""
    return _HEADER.pack(MAGIC, VERSION).ljust(SIZE, b"\0")


def check_header(data: bytes) -> None:
    """Raise ShaftError unless ``data`` (the file's first bytes) is a shaft's header."""
    if len(data) < _HEADER.size:
        raise ShaftError(f"{len(data)} bytes: not a shaft file")
    magic, version = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ShaftError(f"not a shaft file (starts with {magic!r})")
    if version != VERSION:
        raise ShaftError(f"shaft layout version {version}, this build reads {VERSION}")


def truth_copies() -> tuple[int, int]:
    """Where the truth slot's two copies start."""
    return TRUTH_OFFSET, TRUTH_OFFSET + _TRUTH_STRIDE


def torque_copies(node_id: int) -> tuple[int, int]:
    """Where the two copies of a drive's torque slot start."""
    if node_id not in DRIVE_NODE_IDS:
        raise ShaftError(f"no drive {node_id} on the shaft")
    first = TORQUE_OFFSET + 2 * _TORQUE_STRIDE * (node_id - DRIVE_NODE_IDS[0])
    return first, first + _TORQUE_STRIDE


def _sealed(payload: bytes) -> bytes:
    return payload + _CRC.pack(zlib.crc32(payload))


def _opened(name: str, layout: struct.Struct, copy: bytes) -> tuple | None:
    """The values of a copy, None if never written; ShaftError if its CRC or a value
    is bad."""
    payload = copy[: layout.size]
    if not any(copy):
        return None
    if zlib.crc32(payload) != _CRC.unpack_from(copy, layout.size)[0]:
        raise ShaftError(f"{name} slot: CRC mismatch")
    values = layout.unpack(payload)
    if not all(map(math.isfinite, values)):
        raise ShaftError(f"{name} slot: non-finite value")
    return values


def encode_truth(seq: int, step: int, t: float, q, dq) -> bytes:
    return _sealed(_TRUTH.pack(seq, step, t, *q, *dq))


def decode_truth(copy: bytes) -> tuple[int, TruthJoints] | None:
    """(sequence number, truth) of a copy of the truth, None if never written."""
    v = _opened("truth", _TRUTH, copy)
    return None if v is None else (v[0], TruthJoints(v[1], v[2], v[3:6], v[6:9]))


def encode_torque(seq: int, step: int, t: float, tau_nm: float) -> bytes:
    return _sealed(_TORQUE.pack(seq, step, t, tau_nm))


def decode_torque(copy: bytes) -> tuple[int, DriveTorque] | None:
    """(sequence number, torque) of a copy of a torque, None if never written."""
    v = _opened("torque", _TORQUE, copy)
    return None if v is None else (v[0], DriveTorque(v[1], v[2], v[3]))
