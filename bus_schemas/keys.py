"""Zenoh key expressions of ISP-HIL: the one place that spells a key.

Every key is ``isp/v1/<subject...>``. The version segment changes when a
payload layout changes incompatibly, so old recordings stay decodable.
"""

from __future__ import annotations

PREFIX = "isp"
VERSION = "v1"
ROOT = f"{PREFIX}/{VERSION}"

#: Every key of a run, for recorders and replay.
ALL = f"{ROOT}/**"


def can_frames(channel: str) -> str:
    """One emulated CAN channel: the prefix of its frames' keys, and the key under
    which recordings and published counts gather all its frames."""
    return f"{ROOT}/can/{channel}"


def can_frame(channel: str, can_id: int, extended: bool = False) -> str:
    """The key of the frames with one identifier (payload: bus_schemas.can_frame):
    ``isp/v1/can/can0/181``, ``isp/v1/can/can0/x18ff0001`` if extended. One key per
    identifier lets Zenoh route a frame only to the buses whose filters pass it."""
    return (
        f"{ROOT}/can/{channel}/x{can_id:08x}" if extended else f"{ROOT}/can/{channel}/{can_id:03x}"
    )


def can_frames_all(channel: str) -> str:
    """Every frame of one CAN channel: its identifiers' keys and its burst keys
    (:func:`can_burst`), so a subscriber to it must tell the two apart by key."""
    return f"{ROOT}/can/{channel}/*"


#: The last chunk of a channel's burst keys (no identifier's key spells it: those are hex).
BURST = "burst"
#: The ways a frame goes in CiA 301's predefined connection set: to the devices (NMT,
#: SYNC, RPDOs, SDO requests) or from them (EMCY, TPDOs, SDO responses). A burst whose
#: frames all go one way has that way's key, so Zenoh routes it only to the buses
#: that take some frame going that way; any other burst (with a heartbeat, TIME, an
#: extended frame, or frames of both ways) has the plain burst key.
TO_DEVICES, FROM_DEVICES = "to-devices", "from-devices"
_WAY_OF_FUNCTION = {
    3: FROM_DEVICES, 4: TO_DEVICES, 5: FROM_DEVICES, 6: TO_DEVICES,  # TPDO1, RPDO1, ...
    7: FROM_DEVICES, 8: TO_DEVICES, 9: FROM_DEVICES, 10: TO_DEVICES,  # ... TPDO4, RPDO4
    11: FROM_DEVICES, 12: TO_DEVICES,  # SDO responses, requests
}  # fmt: skip
_CAN_HEAD = f"{ROOT}/can/"
_CAN_SLASHES = ROOT.count("/") + 3  # isp/v1/can/<channel>/<id or burst>
_BURST_TAILS = (f"/{BURST}", f"/{BURST}-{TO_DEVICES}", f"/{BURST}-{FROM_DEVICES}")


def frame_way(can_id: int, extended: bool = False) -> str | None:
    """The way a frame goes (``TO_DEVICES``, ``FROM_DEVICES``), by its COB-ID's function
    code; None for one that goes every way (heartbeats, TIME) or is no CANopen one."""
    if extended:
        return None
    if can_id == 0x000 or can_id == 0x080:  # NMT, SYNC
        return TO_DEVICES
    if 0x080 < can_id < 0x100:  # EMCY
        return FROM_DEVICES
    return _WAY_OF_FUNCTION.get(can_id >> 7)


def can_burst(channel: str, way: str | None = None) -> str:
    """The key of one channel's bursts, every sender's: ``isp/v1/can/can0/burst``, or
    of those whose frames all go ``way``: ``isp/v1/can/can0/burst-to-devices``. A
    burst is several frames a sender sent in one go, in one sample (payload:
    ``bus_schemas.can_frame.encode_burst``); receivers take it as those frames."""
    return f"{ROOT}/can/{channel}/{BURST}" + (f"-{way}" if way else "")


def can_bursts_all(channel: str) -> str:
    """Every burst key of one channel (:func:`can_burst`, any way)."""
    return f"{ROOT}/can/{channel}/{BURST}$*"


def is_can_burst(key: str) -> bool:
    """Whether ``key`` is one of a channel's burst keys (:func:`can_burst`)."""
    return (
        key.endswith(_BURST_TAILS) and key.startswith(_CAN_HEAD) and key.count("/") == _CAN_SLASHES
    )


def can_channel_key(key: str) -> str:
    """The channel's key (:func:`can_frames`) of a frame's or a burst's key:
    ``isp/v1/can/can0/181`` and ``isp/v1/can/can0/burst`` -> ``isp/v1/can/can0``."""
    return key.rpartition("/")[0]


def gathered(key: str) -> str:
    """The key a sample is counted and recorded under: a CAN frame's key gathers
    into its channel's (``isp/v1/can/can0/181`` -> ``isp/v1/can/can0``). A burst key
    stays as it is: a burst is several frames, which the recorder
    (``isp_hil.runtime.recording``) records one by one under the channel's key."""
    if (
        key.startswith(_CAN_HEAD)
        and key.count("/") == _CAN_SLASHES
        and not key.endswith(_BURST_TAILS)
    ):
        return can_channel_key(key)
    return key


def mavlink_bytes(link: str) -> str:
    """Raw MAVLink v2 bytes of one link, as a serial port would carry them."""
    return f"{ROOT}/mavlink/{link}"


def vessel_motion() -> str:
    """Vessel base motion (pose, twist, acceleration) at the ISP mount."""
    return f"{ROOT}/vessel/motion"


def plant_truth() -> str:
    """Truth state of the ISP plant: for sensors and metrics, never the controller."""
    return f"{ROOT}/plant/truth"


def drive_torque(node_id: int) -> str:
    """Torque applied by one drive to its joint (drive -> plant)."""
    return f"{ROOT}/drive/{node_id}/torque"


def rack_torque(process: str) -> str:
    """The torques of every drive of one process (a rack), in one message a step
    (``messages.RackTorque``; rack -> plant and, in lockstep, controller)."""
    return f"{ROOT}/rack/{process}/torque"


def controller_telemetry() -> str:
    """The controller's internal signals (sliding variables, observer, references)."""
    return f"{ROOT}/controller/telemetry"


def health(service: str) -> str:
    """Periodic health of one service."""
    return f"{ROOT}/health/{service}"


def clock_tick() -> str:
    """The plant's clock: the step it is about to take, every ``TICK_EVERY_STEPS``."""
    return f"{ROOT}/clock/tick"


def clock_done(service: str) -> str:
    """Lockstep clock: a service has finished its work for a step."""
    return f"{ROOT}/clock/done/{service}"


def clock_open(service: str) -> str:
    """Lockstep clock: step k is open for a party that acts on some steps only (the
    INS, on its sampling steps): the controller's word, sent once SYNC k is out."""
    return f"{ROOT}/clock/open/{service}"


def alive(service: str) -> str:
    """A service's Zenoh liveliness token: there while its process runs, gone (a
    DELETE to liveliness subscribers) within milliseconds of its death."""
    return f"{ROOT}/alive/{service}"


def alive_all() -> str:
    return f"{ROOT}/alive/*"


def ready(service: str) -> str:
    """A service's liveliness token from the moment it is ready to run: a service
    that waits for the others sees the tokens already there as it subscribes."""
    return f"{ROOT}/ready/{service}"


def ready_all() -> str:
    return f"{ROOT}/ready/*"


def fault_event() -> str:
    """Injected faults, as they happen."""
    return f"{ROOT}/fault/event"


def subject(key: str) -> str:
    """The subject of a key, without prefix and version: ``can/can0``."""
    head = f"{ROOT}/"
    if not key.startswith(head):
        raise ValueError(f"not an ISP-HIL v1 key: {key!r}")
    return key[len(head) :]


def drive_torque_all() -> str:
    return f"{ROOT}/drive/*/torque"


def rack_torque_all() -> str:
    return f"{ROOT}/rack/*/torque"


def health_all() -> str:
    return f"{ROOT}/health/*"


def clock_done_all() -> str:
    return f"{ROOT}/clock/done/*"


def node_of_drive_key(key: str) -> int:
    """The node id in a drive key: ``isp/v1/drive/2/torque`` -> 2."""
    parts = subject(key).split("/")
    if len(parts) != 3 or parts[0] != "drive" or not parts[1].isdigit():
        raise ValueError(f"not a drive key: {key!r}")
    return int(parts[1])


def process_of_rack_key(key: str) -> str:
    """The drive process of a rack's torque key: ``isp/v1/rack/drives/torque`` -> drives."""
    parts = subject(key).split("/")
    if len(parts) != 3 or parts[0] != "rack" or parts[2] != "torque" or not parts[1]:
        raise ValueError(f"not a rack torque key: {key!r}")
    return parts[1]
