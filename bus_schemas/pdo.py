"""The PDO layouts of the drive bus as ``struct`` codecs, built once from the PDO
mapping of ``cia402_drive.eds`` (the one source of the layouts).

The per-frame path of the drive and the master packs and unpacks PDOs with these
codecs alone: no canopen ``PdoMap`` variable access, no object dictionary copy.
canopen keeps SDO, NMT, EMCY, heartbeat and configuration. A mapping changed by
SDO gets a codec of its own through :func:`codec_of`, from the same table of
types, so a remapped PDO goes through the same path.

``TPDO1``, ``TPDO2`` and ``RPDO1`` are the EDS's default layouts; the DBC and the
embedded run's layouts are checked against them (tests/test_canopen_wire.py)::

    data = TPDO1.codec.pack(statusword, position_counts)
    statusword, position_counts = TPDO1.codec.unpack(data)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cache

import canopen

from bus_schemas.drive_profile import EDS_PATH

#: CiA 301 data types of mappable objects -> struct format characters (little-endian).
_FORMATS = {
    0x0001: "?",  # BOOLEAN
    0x0002: "b",  # INTEGER8
    0x0003: "h",  # INTEGER16
    0x0004: "i",  # INTEGER32
    0x0005: "B",  # UNSIGNED8
    0x0006: "H",  # UNSIGNED16
    0x0007: "I",  # UNSIGNED32
    0x0008: "f",  # REAL32
    0x0011: "d",  # REAL64
    0x0015: "q",  # INTEGER64
    0x001B: "Q",  # UNSIGNED64
}


class PdoLayoutError(ValueError):
    """A PDO mapping that no codec can carry (an object of a type not byte-aligned)."""


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: its name, communication and mapping parameter indices, the COB-ID
    base (plus node id), the mapped objects (index, subindex) in frame order, and
    the codec of its data field."""

    name: str
    comm_index: int
    map_index: int
    cob_base: int
    objects: tuple[tuple[int, int], ...]
    codec: struct.Struct

    @property
    def length(self) -> int:
        """Bytes of the data field."""
        return self.codec.size

    def cob_id(self, node_id: int) -> int:
        return self.cob_base + node_id


@cache
def _eds():
    return canopen.import_od(str(EDS_PATH), 1)


def _entry(od, index: int, subindex: int):
    obj = od[index]
    return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]


def codec_of(od, objects) -> struct.Struct:
    """The codec of a PDO mapping the objects (index, subindex, bits) of ``od``."""
    fmt = "<"
    for index, subindex, bits in objects:
        try:
            char = _FORMATS[_entry(od, index, subindex).data_type]
        except KeyError as exc:
            raise PdoLayoutError(f"0x{index:04X}sub{subindex}: not a mappable type") from exc
        if struct.calcsize("<" + char) * 8 != bits:
            raise PdoLayoutError(
                f"0x{index:04X}sub{subindex}: {bits} bits mapped, its type has "
                f"{struct.calcsize('<' + char) * 8}"
            )
        fmt += char
    return struct.Struct(fmt)


def split_mapping(entry: int) -> tuple[int, int, int]:
    """A mapping entry 0xIIIISSLL -> (index, subindex, bits)."""
    return entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF


def _layout(name: str, comm_index: int, map_index: int) -> PdoLayout:
    od = _eds()
    mapping = od[map_index]
    objects = [split_mapping(mapping[i].default) for i in range(1, mapping[0].default + 1)]
    cob_id = od[comm_index][1].default & 0x7FF
    return PdoLayout(
        name,
        comm_index,
        map_index,
        cob_id - 1,  # the EDS gives node 1's COB-ID ($NODEID + base)
        tuple((index, subindex) for index, subindex, _ in objects),
        codec_of(od, objects),
    )


#: Statusword 0x6041, position actual 0x6064 (counts).
TPDO1 = _layout("TPDO1", 0x1800, 0x1A00)
#: Velocity actual 0x606C (counts/s), torque actual 0x6077 (per mille).
TPDO2 = _layout("TPDO2", 0x1801, 0x1A01)
#: Controlword 0x6040, target torque 0x6071 (per mille).
RPDO1 = _layout("RPDO1", 0x1400, 0x1600)
#: Transmission type of RPDO1 in the EDS: 1 synchronous (applied at the next SYNC),
#: 254/255 event-driven (applied on reception).
RPDO1_TRANSMISSION_TYPE = _eds()[0x1400][2].default
