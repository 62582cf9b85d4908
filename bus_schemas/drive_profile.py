"""The drive profile on the ISP-HIL drive bus: its CANopen (CiA 301) and CiA 402
wire format, the one place that spells it.

Plain constants and helpers, no transport: COB-ID builders, NMT codes, CiA 402
controlword / statusword bits, EMCY codes, unit conversions between SI and the
drive's object dictionary units, frame counters and the bus-load arithmetic.
The object dictionary itself is ``cia402_drive.eds`` next to this file, the
frame database ``isp_can.dbc``; CAN.md explains both.

Unit conversions round half to even (as ``round()`` and ``numpy.rint`` do, so
the embedded run's torque quantization agrees bit for bit) and saturate to the
range of the object's data type. NaN raises ``ValueError``; +/-inf saturates.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from enum import IntEnum
from pathlib import Path

_HERE = Path(__file__).resolve().parent

#: The drive's object dictionary, shared by the drive emulator and the controller.
EDS_PATH = _HERE / "cia402_drive.eds"
#: The frames on the bus for nodes 1..3, for cantools and bus tools.
DBC_PATH = _HERE / "isp_can.dbc"

# --- Node ids and COB-IDs (CiA 301 pre-defined connection set) ---------------------------------

#: Node ids of the three joint drives (pan, tilt, roll joint order of the plant).
DRIVE_NODE_IDS = (1, 2, 3)
#: Node id of the CANopen master (the controller); its heartbeat is 0x77F.
MASTER_NODE_ID = 0x7F

NMT_ID = 0x000
SYNC_ID = 0x080
TIME_ID = 0x100
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)  # TPDO1..4
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)  # RPDO1..4
SDO_TX_BASE = 0x580  # server -> client (drive answers)
SDO_RX_BASE = 0x600  # client -> server (master asks)
HEARTBEAT_BASE = 0x700
LSS_IDS = (0x7E4, 0x7E5)


def _check_node(node_id: int) -> int:
    if not isinstance(node_id, int) or not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node_id!r}")
    return node_id


def emcy_id(node_id: int) -> int:
    return EMCY_BASE + _check_node(node_id)


def tpdo_id(node_id: int, n: int = 1) -> int:
    """COB-ID of TPDO n (1..4) of a node: drive -> master."""
    return TPDO_BASE[n - 1] + _check_node(node_id)


def rpdo_id(node_id: int, n: int = 1) -> int:
    """COB-ID of RPDO n (1..4) of a node: master -> drive."""
    return RPDO_BASE[n - 1] + _check_node(node_id)


def sdo_tx_id(node_id: int) -> int:
    return SDO_TX_BASE + _check_node(node_id)


def sdo_rx_id(node_id: int) -> int:
    return SDO_RX_BASE + _check_node(node_id)


def heartbeat_id(node_id: int) -> int:
    return HEARTBEAT_BASE + _check_node(node_id)


_NODE_OBJECTS = (
    (EMCY_BASE, "EMCY"),
    (TPDO_BASE[0], "TPDO1"),
    (RPDO_BASE[0], "RPDO1"),
    (TPDO_BASE[1], "TPDO2"),
    (RPDO_BASE[1], "RPDO2"),
    (TPDO_BASE[2], "TPDO3"),
    (RPDO_BASE[2], "RPDO3"),
    (TPDO_BASE[3], "TPDO4"),
    (RPDO_BASE[3], "RPDO4"),
    (SDO_TX_BASE, "SDO_TX"),
    (SDO_RX_BASE, "SDO_RX"),
    (HEARTBEAT_BASE, "HEARTBEAT"),
)


def describe_cob_id(cob_id: int) -> tuple[str, int] | None:
    """(communication object, node id) of an 11-bit COB-ID of the pre-defined connection set.

    Node id 0 for the broadcast objects (NMT, SYNC, TIME, LSS); None for an id
    outside the pre-defined connection set.
    """
    if cob_id == NMT_ID:
        return ("NMT", 0)
    if cob_id == SYNC_ID:
        return ("SYNC", 0)
    if cob_id == TIME_ID:
        return ("TIME", 0)
    if cob_id in LSS_IDS:
        return ("LSS", 0)
    for base, name in _NODE_OBJECTS:
        if base < cob_id <= base + 0x7F:
            return (name, cob_id - base)
    return None


# --- NMT ----------------------------------------------------------------------------------------

NMT_START = 0x01
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

#: NMT states as a heartbeat byte carries them (bit 7 is the guarding toggle bit).
NMT_BOOTUP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F

NMT_STATE_NAMES = {
    NMT_BOOTUP: "BOOTUP",
    NMT_STOPPED: "STOPPED",
    NMT_OPERATIONAL: "OPERATIONAL",
    NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL",
}

# --- Frame lengths (DLC) of the bus schedule ----------------------------------------------------

NMT_DLC = 2
SYNC_DLC = 0  # 0x1019 absent: SYNC carries no counter
EMCY_DLC = 8
SDO_DLC = 8
HEARTBEAT_DLC = 1
RPDO1_DLC = 4  # controlword U16 + target torque I16
TPDO1_DLC = 6  # statusword U16 + position actual I32
TPDO2_DLC = 6  # velocity actual I32 + torque actual I16

# --- Drive constants (defaults of cia402_drive.eds; tests pin the two together) ----------------

DEVICE_TYPE = 0x00020192  # CiA 402, servo drive
MODE_CST = 10  # modes of operation: cyclic synchronous torque
SUPPORTED_DRIVE_MODES = 1 << 9  # 0x6502 bit 9: cst
RATED_TORQUE_MNM = 6100  # 0x6076, mN m
RATED_TORQUE_NM = RATED_TORQUE_MNM / 1000.0
MAX_TORQUE_PERMILLE = 2000  # 0x6072: 2000 per mille = 12.2 N m
COUNTS_PER_REV = 2**22  # 0x608F: increments per revolution (direct drive: of the joint)
SYNC_PERIOD_US = 1000  # 0x1006
PRODUCER_HEARTBEAT_MS = 100  # 0x1017
CONSUMER_HEARTBEAT_MS = 250  # 0x1016 sub1: time of the master's heartbeat monitoring
RPDO_TIMEOUT_MS = 3  # 0x1400 sub5 (RPDO event timer = deadline monitoring), 3 SYNC periods

# Object indices the code refers to.
OD_ERROR_REGISTER = 0x1001
OD_PREDEFINED_ERROR_FIELD = 0x1003
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_RPDO1_COMM = 0x1400
OD_TPDO1_COMM = 0x1800
OD_TPDO2_COMM = 0x1801
OD_ABORT_CONNECTION = 0x6007
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_FAULT_REACTION_OPTION = 0x605E
OD_MODES_OF_OPERATION = 0x6060
OD_MODES_OF_OPERATION_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_TORQUE = 0x6071
OD_MAX_TORQUE = 0x6072
OD_TORQUE_DEMAND = 0x6074
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_ENCODER_RESOLUTION = 0x608F


def consumer_heartbeat_entry(node_id: int, time_ms: int) -> int:
    """0x1016 sub-entry: monitored node id in bits 16..23, time in ms in bits 0..15."""
    if not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"heartbeat consumer time must be 0..65535 ms, got {time_ms}")
    return (_check_node(node_id) << 16) | time_ms


def split_consumer_heartbeat_entry(value: int) -> tuple[int, int]:
    """(node id, time ms) of a 0x1016 sub-entry; node id 0 or time 0 means unused."""
    return (value >> 16) & 0xFF, value & 0xFFFF


# --- CiA 402 controlword / statusword -----------------------------------------------------------

CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2  # active low: 0 commands a quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7  # acts on its rising edge
CW_HALT = 1 << 8  # no meaning in CST

#: Controlword commands (bits 7, 3..0; CiA 402 command coding).
CMD_DISABLE_VOLTAGE = 0x0000
CMD_QUICK_STOP = 0x0002
CMD_SHUTDOWN = 0x0006
CMD_SWITCH_ON = 0x0007  # also "disable operation" from Operation enabled
CMD_DISABLE_OPERATION = 0x0007
CMD_ENABLE_OPERATION = 0x000F  # also "switch on + enable operation" from Ready to switch on
CMD_FAULT_RESET = 0x0080

SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active low: 0 while a quick stop is active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_CST_FOLLOWS_COMMAND = 1 << 12  # CST: 1 = target torque is used as input, 0 = ignored
SW_OMS_13 = 1 << 13  # reserved in CST


class Cia402State(IntEnum):
    """The power drive state machine's states (CiA 402 / IEC 61800-7-201)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


#: (mask, value) of the statusword's state bits, per state.
STATE_PATTERNS: dict[Cia402State, tuple[int, int]] = {
    Cia402State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    Cia402State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    Cia402State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    Cia402State.SWITCHED_ON: (0x6F, 0x23),
    Cia402State.OPERATION_ENABLED: (0x6F, 0x27),
    Cia402State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    Cia402State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    Cia402State.FAULT: (0x4F, 0x08),
}


@functools.cache  # a drive's statusword, every TPDO1, is nearly always the last one
def state_from_statusword(statusword: int) -> Cia402State | None:
    """The CiA 402 state a statusword reports, or None for an invalid bit pattern."""
    for state, (mask, value) in STATE_PATTERNS.items():
        if statusword & mask == value:
            return state
    return None


# --- EMCY ---------------------------------------------------------------------------------------

EMCY_ERROR_RESET = 0x0000
EMCY_GENERIC = 0x1000
EMCY_COMMUNICATION = 0x8100
EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_RPDO_TIMEOUT = 0x8250

EMCY_NAMES = {
    EMCY_ERROR_RESET: "Error reset or no error",
    EMCY_GENERIC: "Generic error",
    EMCY_COMMUNICATION: "Communication",
    EMCY_HEARTBEAT: "Life guard error or heartbeat error",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
}

ERR_REG_GENERIC = 1 << 0
ERR_REG_CURRENT = 1 << 1
ERR_REG_VOLTAGE = 1 << 2
ERR_REG_TEMPERATURE = 1 << 3
ERR_REG_COMMUNICATION = 1 << 4
ERR_REG_MANUFACTURER = 1 << 7


def error_register_for(code: int) -> int:
    """Error register (0x1001) bits for an active error code (CiA 301 table)."""
    if code == EMCY_ERROR_RESET:
        return 0
    reg = ERR_REG_GENERIC
    group = code & 0xF000
    if group == 0x2000:
        reg |= ERR_REG_CURRENT
    elif group == 0x3000:
        reg |= ERR_REG_VOLTAGE
    elif group == 0x4000:
        reg |= ERR_REG_TEMPERATURE
    elif group == 0x8000:
        reg |= ERR_REG_COMMUNICATION
    elif code & 0xFF00 == 0xFF00:
        reg |= ERR_REG_MANUFACTURER
    return reg


def emcy_manufacturer_data(state: int, info: int = 0) -> bytes:
    """The 5 manufacturer-specific EMCY bytes of this drive.

    Byte 0: CiA 402 state (Cia402State value) when the error occurred; bytes 1-2:
    additional information, UNSIGNED16 little-endian (for 0x8250 the RPDO age in
    ms, for 0x8130 the heartbeat age in ms; saturated at 65535); bytes 3-4: 0.
    """
    info = max(0, min(0xFFFF, int(info)))
    return bytes((state & 0xFF, info & 0xFF, info >> 8, 0, 0))


# --- Unit conversions ---------------------------------------------------------------------------

INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
UINT16_MAX = 2**16 - 1


def saturate(value: int, lo: int, hi: int) -> int:
    return lo if value < lo else hi if value > hi else value


def round_saturate(x: float, lo: int, hi: int) -> int:
    """Nearest integer (ties to even), saturated to [lo, hi]; inf saturates, NaN raises."""
    if math.isnan(x):
        raise ValueError("cannot convert NaN to an integer object value")
    if x >= hi:
        return hi
    if x <= lo:
        return lo
    return saturate(round(x), lo, hi)


def torque_nm_to_permille(torque_nm: float, rated_torque_nm: float = RATED_TORQUE_NM) -> int:
    """N m -> per mille of rated torque (0x6071/0x6077 units), INTEGER16 saturating."""
    # tau / rated * 1000: the operation order of isp_hil.sim.quantize_torque, so both agree.
    return round_saturate(torque_nm / rated_torque_nm * 1000.0, INT16_MIN, INT16_MAX)


def permille_to_torque_nm(permille: int, rated_torque_nm: float = RATED_TORQUE_NM) -> float:
    return permille * rated_torque_nm / 1000.0


def rad_to_counts(angle_rad: float, counts_per_rev: int = COUNTS_PER_REV) -> int:
    """rad -> encoder increments (0x6064 units), INTEGER32 saturating (no wrap)."""
    return round_saturate(angle_rad * counts_per_rev / (2.0 * math.pi), INT32_MIN, INT32_MAX)


def counts_to_rad(counts: int, counts_per_rev: int = COUNTS_PER_REV) -> float:
    return counts * (2.0 * math.pi) / counts_per_rev


def rad_s_to_counts_s(rate_rad_s: float, counts_per_rev: int = COUNTS_PER_REV) -> int:
    """rad/s -> increments per second (0x606C units), INTEGER32 saturating."""
    return round_saturate(rate_rad_s * counts_per_rev / (2.0 * math.pi), INT32_MIN, INT32_MAX)


def counts_s_to_rad_s(counts_s: int, counts_per_rev: int = COUNTS_PER_REV) -> float:
    return counts_s * (2.0 * math.pi) / counts_per_rev


#: DBC scale factors (physical = raw * factor), matching the conversions above.
TORQUE_FACTOR_NM = RATED_TORQUE_NM / 1000.0  # 0.0061 N m per unit
POSITION_FACTOR_RAD = 2.0 * math.pi / COUNTS_PER_REV  # rad per count
VELOCITY_FACTOR_RAD_S = 2.0 * math.pi / COUNTS_PER_REV  # rad/s per count/s


# --- Frame counters -----------------------------------------------------------------------------


@dataclass
class FrameCounters:
    """What one CANopen endpoint did with the frames it saw.

    received = handled + foreign + unknown_id + bad_dlc + ignored + errors.
    """

    received: int = 0
    handled: int = 0  # consumed and processed
    foreign: int = 0  # a pre-defined-connection-set id this endpoint does not consume
    unknown_id: int = 0  # outside the pre-defined connection set (or 29-bit)
    bad_dlc: int = 0  # a consumed id with the wrong data length: rejected
    ignored: int = 0  # remote/error/FD frames, or not processed in the current NMT state
    errors: int = 0  # a handler raised (logged, never propagated)
    sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


# --- Bus load -----------------------------------------------------------------------------------


def frame_bits(dlc: int, stuffing: str = "worst") -> int:
    """Bits on the wire of a classic CAN 2.0A (11-bit id) data frame, incl. 3-bit IFS.

    44 + 8n frame bits + 3 interframe bits; the 34 + 8n bits from SOF to the end
    of the CRC are subject to bit stuffing, at worst one stuff bit per 4 bits
    after the first: floor((34 + 8n - 1) / 4) (Davis et al. 2007).
    ``stuffing``: "worst" or "none".
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN dlc must be 0..8, got {dlc}")
    bits = 47 + 8 * dlc
    if stuffing == "worst":
        bits += (34 + 8 * dlc - 1) // 4
    elif stuffing != "none":
        raise ValueError(f"stuffing must be 'worst' or 'none', got {stuffing!r}")
    return bits


def bus_load(
    dlcs: list[int], cycle_s: float, bitrate: int = 1_000_000, stuffing: str = "worst"
) -> float:
    """Fraction of the bus one cycle's frames occupy (1.0 = 100 %)."""
    return sum(frame_bits(d, stuffing) for d in dlcs) / (bitrate * cycle_s)


def cycle_dlcs(n_drives: int = 3) -> list[int]:
    """One control cycle of this bus: SYNC, one RPDO1 and TPDO1 + TPDO2 per drive."""
    return [SYNC_DLC] + [RPDO1_DLC] * n_drives + [TPDO1_DLC, TPDO2_DLC] * n_drives
