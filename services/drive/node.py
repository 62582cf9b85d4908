"""One CiA 402 drive as a CANopen node on a python-can bus (no Zenoh here).

``DriveNode`` wires a ``CiA402Drive`` model to a ``canopen.LocalNode`` built from
bus_schemas/cia402_drive.eds on a ``canopen.Network`` attached to the bus handed
in. canopen provides the SDO server, the PDO maps and the EMCY producer; this
glue adds what LocalNode does not do by itself: NMT (boot-up, start, stop,
pre-operational, reset node, reset communication), the heartbeat producer
(0x1017) and consumer (0x1016), the TPDOs on SYNC, RPDO decoding into the model,
and the EMCYs the model reports.

Time is handed in, never read: ``advance_to(t)`` produces heartbeats and runs the
drive's monitors; ``handle(msg, t)`` processes one received frame (``handle_data``
frames given as (COB-ID, data) pairs); ``sync(msg, t)`` is the two for a SYNC at t,
with one step of the model. Two ways to feed frames:

- lockstep (default, ``notifier=False``): the service reads the bus itself and
  calls ``handle(msg, t)`` for every frame in arrival order, then
  ``advance_to(t)``; nothing runs in the background, so a run is a deterministic
  function of the frames and times handed in.
- real time (``notifier=True``): a python-can Notifier thread calls
  ``handle(msg)``; frames are stamped with ``clock()`` if a clock is given,
  else with the time of the last ``advance_to``. The service still calls
  ``advance_to(t)``.

All state is guarded by one lock, so ``handle``, ``advance_to``, ``set_feedback``
and the readers may be called from different threads. The torque callback runs
outside the lock.

Deliberate simplifications: the EMCY COB-ID is fixed at 0x80 + node id (0x1014
writes are stored, not applied); TPDO transmission types 1..240 (every n-th
SYNC) and 0 (on SYNC when changed) are served, 254/255 (event-driven) are not
sent; RTR requests are ignored; PDO configuration written by SDO takes effect at
the next frame or ``advance_to`` (CiA 301 asks masters to change it in
PRE-OPERATIONAL).
"""

from __future__ import annotations

import logging
import operator
import os
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import can
import canopen
from canopen.sdo import SdoAbortedError

from bus_schemas import drive_profile
from bus_schemas.drive_profile import Cia402State
from bus_schemas.pdo import PdoLayoutError, codec_of
from isp_hil.runtime.transport.canopen_glue import (
    CanSender,
    CountingNetwork,
    FrameTime,
    HandleListener,
    count_unconsumed,
    screen,
)
from services.drive.cia402 import CiA402Drive, DriveInputs, DriveOutputs

log = logging.getLogger(__name__)

#: Called with (t, applied torque in N m) on every SYNC and whenever the applied
#: torque changes between SYNCs (a fault, a step of a braking stop).
TorqueCallback = Callable[[float, float], None]

_EPS = 1e-9
_SUPPORTED_MODES = (0, drive_profile.MODE_CST)

#: Where a TPDO takes each object it maps from (``_tpdo_values``); 7, a zero, for
#: an object the node does not produce.
_TPDO_SOURCES = {
    drive_profile.OD_STATUSWORD: 0,
    drive_profile.OD_POSITION_ACTUAL: 1,
    drive_profile.OD_VELOCITY_ACTUAL: 2,
    drive_profile.OD_TORQUE_ACTUAL: 3,
    drive_profile.OD_TORQUE_DEMAND: 3,
    drive_profile.OD_MODES_OF_OPERATION_DISPLAY: 4,
    drive_profile.OD_ERROR_CODE: 5,
    drive_profile.OD_ERROR_REGISTER: 6,
}
_TPDO_ZERO = 7
#: An RPDO mapping controlword and target torque, in that order (RPDO1's default).
_RPDO_COMMAND = (drive_profile.OD_CONTROLWORD, drive_profile.OD_TARGET_TORQUE)


def _picker(slots: tuple[int, ...]) -> Callable[[tuple], tuple]:
    """The values at ``slots`` of a tuple, as a tuple (an ``itemgetter`` that returns
    a tuple for one slot and for none too)."""
    if len(slots) >= 2:
        return operator.itemgetter(*slots)
    if len(slots) == 1:
        (slot,) = slots
        return lambda values: (values[slot],)
    return lambda values: ()


# SDO abort codes (CiA 301).
_ABORT_VALUE_RANGE = 0x06090030
_ABORT_VALUE_TOO_LOW = 0x06090032


class _Command:
    """The RPDO-mapped (or SDO-written) command values."""

    __slots__ = ("controlword", "target_torque")

    def __init__(self) -> None:
        self.controlword = 0
        self.target_torque = 0

    def take(self, other: _Command) -> None:
        self.controlword = other.controlword
        self.target_torque = other.target_torque


@dataclass(frozen=True)
class _Rx:
    """A COB-ID this node consumes: allowed data lengths and its handler."""

    dlcs: tuple[int, ...]
    handler: Callable[[int, bytes, float], str]


class DriveNode(FrameTime):
    """A CiA 402 drive on a CAN bus: CANopen node around a CiA402Drive model."""

    def __init__(
        self,
        bus: CanSender,  # a can.BusABC where notifier=True: the Notifier reads it
        node_id: int,
        drive: CiA402Drive,
        *,
        eds: str | os.PathLike[str] = drive_profile.EDS_PATH,
        notifier: bool = False,
        on_torque: TorqueCallback | None = None,
        clock: Callable[[], float] | None = None,
    ):
        self.node_id = node_id
        self.drive = drive
        self.counters = drive_profile.FrameCounters()
        self._lock = threading.RLock()
        self._on_torque = on_torque
        self._clock = clock
        self._events: list[tuple[float, float]] = []

        self.network = CountingNetwork(bus, self.counters)
        self.node = canopen.LocalNode(node_id, str(eds))
        self.network.add_node(self.node)
        # This glue owns NMT and the heartbeat: canopen's NmtSlave would start a
        # wall-clock periodic task on writes to 0x1017 and on its own state changes.
        self.network.unsubscribe(0, self.node.nmt.on_command)
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._on_od_read)
        self.node.add_write_callback(self._on_od_write)

        self._now = 0.0
        self._nmt: int | None = None  # None until start(): not booted
        self._position = 0
        self._velocity = 0
        self._received = _Command()
        self._applied = _Command()
        self._last_rpdo_t: float | None = None
        self._last_hb_t: float | None = None
        self._hb_period_s = 0.0
        self._next_hb_t = 0.0
        self._sync_count = 0
        self._tpdo_last: dict[int, bytes] = {}
        self._last_delivered: float | None = None
        self._stepped_t: float | None = None  # the time of the model's last step
        self._rx: dict[int, _Rx] = {}
        self._mode = drive_profile.MODE_CST
        self._monitored_id = 0
        self._rpdo_sync = True
        #: The fast path: RPDO COB-ID -> (codec, mapped indices); TPDOs on SYNC as
        #: (number, COB-ID, transmission type, the codec's pack, the picker of its
        #: values from ``_transmit_tpdos``'s).
        self._rpdo_codecs: dict[int, tuple] = {}
        self._tpdo_codecs: list[tuple] = []
        self._pdo_dirty = False
        self._load_od_settings()
        self._load_pdo_config()

        self._notifier = (
            can.Notifier(bus, [HandleListener(self, f"drive {node_id}")]) if notifier else None
        )

    # --- public API ----------------------------------------------------------------------------

    def start(self, t: float) -> None:
        """Power on: the drive boots, sends its boot-up frame and enters PRE-OPERATIONAL."""
        with self._lock:
            self._now = t
            self._boot(t)
            self._step(t, sync=False)
            events = self._take_events()
        self._deliver(events)

    def handle(self, msg: can.Message, t: float | None = None) -> bool:
        """Process one received frame; True if it was consumed. Never raises on bad input."""
        with self._lock:
            t = self._time(t)
            ok = self._handle(msg, t)
            if not self._events:  # no torque callback, or nothing to tell it
                return ok
            events = self._take_events()
        self._deliver(events)
        return ok

    def handle_data(self, frames: Iterable[tuple[int, bytes]], t: float | None = None) -> None:
        """``handle`` of classic data frames with 11-bit identifiers, given as
        ``(COB-ID, data)`` pairs (a Zenoh burst's, with no ``can.Message`` made): the
        same handlers, checks, counts and torque events, in order, under one hold of
        the lock and at one time."""
        with self._lock:
            t = self._time(t)
            c = self.counters
            consume = self._consume
            for cob_id, data in frames:
                c.received += 1  # what screen counts of a data frame
                consume(cob_id, data, t)
            if not self._events:  # no torque callback, or nothing to tell it
                return
            events = self._take_events()
        self._deliver(events)

    def advance_to(self, t: float) -> None:
        """Advance simulated time: heartbeat when due, the drive's monitors and stops."""
        with self._lock:
            self._advance(t)
            if self._nmt is not None:
                self._step(t, sync=False)
            events = self._take_events()
        self._deliver(events)

    def sync(self, msg: can.Message, t: float) -> bool:
        """``advance_to(t)`` and ``handle(msg, t)`` of the SYNC that comes at t, with one
        step of the drive model at t, not two: the SYNC's (that of ``advance_to`` only if
        the SYNC steps none, a STOPPED node's or a malformed one)."""
        with self._lock:
            self._advance(t)
            self._stepped_t = None
            ok = self._handle(msg, t)
            if self._nmt is not None and self._stepped_t != t:
                self._step(t, sync=False)
            if not self._events:  # no torque callback, or nothing to tell it
                return ok
            events = self._take_events()
        self._deliver(events)
        return ok

    def _advance(self, t: float) -> None:
        """Time is t: the heartbeat when due (lock held)."""
        self._now = t
        if self._nmt is not None:
            if self._pdo_dirty:
                self._load_pdo_config()
            if self._hb_period_s > 0 and t + _EPS >= self._next_hb_t:
                self.network.send_frame(
                    drive_profile.heartbeat_id(self.node_id), bytes((self._nmt,))
                )
                self._next_hb_t += self._hb_period_s
                if self._next_hb_t <= t:
                    self._next_hb_t = t + self._hb_period_s

    def set_feedback(self, position_counts: int, velocity_counts_s: int) -> None:
        """Encoder feedback from the plant/encoder model (0x6064, 0x606C units)."""
        lo, hi = drive_profile.INT32_MIN, drive_profile.INT32_MAX
        with self._lock:
            self._position = drive_profile.saturate(int(position_counts), lo, hi)
            self._velocity = drive_profile.saturate(int(velocity_counts_s), lo, hi)

    def set_encoder_resolution(self, counts_per_rev: int) -> None:
        """The encoder this drive is fitted with (0x608F, read-only on the bus)."""
        with self._lock:
            od = self.node.object_dictionary[drive_profile.OD_ENCODER_RESOLUTION]
            self.node.set_data(
                drive_profile.OD_ENCODER_RESOLUTION, 1, od[1].encode_raw(counts_per_rev), False
            )
            self.node.set_data(drive_profile.OD_ENCODER_RESOLUTION, 2, od[2].encode_raw(1), False)
            self.drive.params.counts_per_rev = counts_per_rev

    def raise_fault(self, code: int, info: int = 0, t: float | None = None) -> None:
        """Inject a drive fault now (EMCY sent, torque off per the fault reaction)."""
        with self._lock:
            t = self._time(t)
            self.drive.raise_fault(code, info)
            if self._nmt is not None:
                self._step(t, sync=False)
            events = self._take_events()
        self._deliver(events)

    @property
    def nmt_state(self) -> int | None:
        """NMT state as the heartbeat byte (drive_profile.NMT_*), None before start()."""
        with self._lock:
            return self._nmt

    @property
    def outputs(self) -> DriveOutputs:
        """The drive model's outputs of its last step."""
        with self._lock:
            return self.drive.outputs

    @property
    def torque_nm(self) -> float:
        with self._lock:
            return self.drive.outputs.torque_nm

    def counters_snapshot(self) -> drive_profile.FrameCounters:
        with self._lock:
            return replace(self.counters)

    def close(self) -> None:
        """Stop the Notifier if this node started one. The bus stays the caller's."""
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None

    # --- frame handling ------------------------------------------------------------------------

    def _handle(self, msg: can.Message, t: float) -> bool:
        frame = screen(msg, self.counters)
        return frame is not None and self._consume(*frame, t)

    def _consume(self, cob_id: int, data: bytes, t: float) -> bool:
        """A received data frame to its handler; True if it was consumed."""
        c = self.counters
        if self._pdo_dirty:
            self._load_pdo_config()
        rx = self._rx.get(cob_id)
        if rx is None:
            count_unconsumed(cob_id, c)
            return False
        if len(data) not in rx.dlcs:
            c.bad_dlc += 1
            log.debug("drive %d: rejected 0x%03X with %d bytes", self.node_id, cob_id, len(data))
            return False
        if self._nmt is None:
            c.ignored += 1
            return False
        try:
            outcome = rx.handler(cob_id, data, t)
        except Exception:  # a handler bug must not stop the bus
            log.exception("drive %d: error handling 0x%03X", self.node_id, cob_id)
            c.errors += 1
            return False
        if outcome == "handled":
            c.handled += 1
            return True
        if outcome == "foreign":
            c.foreign += 1
        else:
            c.ignored += 1
        return False

    def _on_nmt(self, cob_id: int, data: bytes, t: float) -> str:
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return "foreign"
        if command == drive_profile.NMT_START:
            if self._nmt != drive_profile.NMT_OPERATIONAL:
                self._load_pdo_config()
                self._last_rpdo_t = None  # deadline monitoring restarts with the next RPDO
                self._sync_count = 0
                self._tpdo_last.clear()
                self._nmt = drive_profile.NMT_OPERATIONAL
        elif command == drive_profile.NMT_STOP:
            self._abort_connection_if_powered(t)
            self._nmt = drive_profile.NMT_STOPPED
        elif command == drive_profile.NMT_ENTER_PRE_OPERATIONAL:
            self._nmt = drive_profile.NMT_PRE_OPERATIONAL
        elif command == drive_profile.NMT_RESET_NODE:
            self._reset(t, application=True)
        elif command == drive_profile.NMT_RESET_COMMUNICATION:
            self._abort_connection_if_powered(t)
            self._reset(t, application=False)
        else:
            return "ignored"
        return "handled"

    def _on_sync(self, cob_id: int, data: bytes, t: float) -> str:
        if self._nmt == drive_profile.NMT_STOPPED:
            return "ignored"
        if self._rpdo_sync:
            self._applied.take(self._received)  # synchronous RPDO: actuate on SYNC
        out = self._step(t, sync=True)
        if self._nmt == drive_profile.NMT_OPERATIONAL:
            self._sync_count += 1
            self._transmit_tpdos(out)
        return "handled"

    def _on_sdo(self, cob_id: int, data: bytes, t: float) -> str:
        if self._nmt == drive_profile.NMT_STOPPED:
            return "ignored"
        self.network.notify(cob_id, bytearray(data), t)  # canopen's SDO server answers
        return "handled"

    def _on_rpdo_frame(self, cob_id: int, data: bytes, t: float) -> str:
        if self._nmt != drive_profile.NMT_OPERATIONAL:
            return "ignored"
        codec, indices = self._rpdo_codecs[cob_id]
        received = self._received
        if indices == _RPDO_COMMAND:  # RPDO1 as the EDS maps it: the loop below, in short
            received.controlword, received.target_torque = codec.unpack(data)
            self._last_rpdo_t = t
            if not self._rpdo_sync:  # event-driven RPDO: actuate at once
                self._applied.take(received)
                self._step(t, sync=False)
            return "handled"
        for index, value in zip(indices, codec.unpack(data), strict=True):
            if index == drive_profile.OD_CONTROLWORD:
                received.controlword = value
            elif index == drive_profile.OD_TARGET_TORQUE:
                received.target_torque = value
            elif index == drive_profile.OD_MODES_OF_OPERATION and value in _SUPPORTED_MODES:
                self._mode = value
            elif index == drive_profile.OD_MAX_TORQUE:
                self.drive.params.max_torque_permille = value
        self._last_rpdo_t = t
        if not self._rpdo_sync:  # event-driven RPDO: actuate at once
            self._applied.take(received)
            self._step(t, sync=False)
        return "handled"

    def _on_heartbeat(self, cob_id: int, data: bytes, t: float) -> str:
        self._last_hb_t = t  # heartbeat consumption, active from the first heartbeat
        return "handled"

    # --- drive model ---------------------------------------------------------------------------

    def _step(self, t: float, sync: bool) -> DriveOutputs:
        self._stepped_t = t
        applied = self._applied
        out = self.drive.step(
            t,
            DriveInputs(  # controlword, target torque, mode, velocity, RPDO and heartbeat times
                applied.controlword,
                applied.target_torque,
                self._mode,
                self._velocity,
                self._last_rpdo_t,
                self._last_hb_t,
            ),
        )
        if out.emcy and self._nmt in (
            drive_profile.NMT_PRE_OPERATIONAL,
            drive_profile.NMT_OPERATIONAL,
        ):
            for e in out.emcy:  # no EMCY in STOPPED (CiA 301)
                self.node.emcy.send(e.code, e.register, e.data)
        if self._on_torque is not None and (sync or out.torque_nm != self._last_delivered):
            self._events.append((t, out.torque_nm))  # told outside the lock (_deliver)
            self._last_delivered = out.torque_nm
        return out

    def _abort_connection_if_powered(self, t: float) -> None:
        if self.drive.state in (Cia402State.OPERATION_ENABLED, Cia402State.QUICK_STOP_ACTIVE):
            self.drive.abort_connection(drive_profile.EMCY_COMMUNICATION)
            self._step(t, sync=False)

    def _transmit_tpdos(self, out: DriveOutputs) -> None:
        # The objects a TPDO may map, in the order of _TPDO_SOURCES' slots.
        values = (
            out.statusword,
            self._position,
            self._velocity,
            out.torque,
            out.modes_of_operation_display,
            out.error_code,
            out.error_register,
            0,
        )
        frames = []
        sync_count = self._sync_count
        for number, cob_id, tt, pack, pick in self._tpdo_codecs:
            if tt >= 1 and sync_count % tt:
                continue
            data = pack(*pick(values))
            if tt == 0:
                if self._tpdo_last.get(number) == data:
                    continue  # acyclic synchronous: only when changed
                self._tpdo_last[number] = data
            frames.append((cob_id, data))
        if frames:
            self.network.send_frames(frames)

    # --- NMT state and configuration -----------------------------------------------------------

    def _boot(self, t: float) -> None:
        self.network.send_message(
            drive_profile.heartbeat_id(self.node_id), bytes((drive_profile.NMT_BOOTUP,))
        )
        self._nmt = drive_profile.NMT_PRE_OPERATIONAL
        self._next_hb_t = t + self._hb_period_s

    def _reset(self, t: float, application: bool) -> None:
        if application:
            self.node.data_store.clear()  # every object back to its EDS default
            self.drive.reset()
            self._received = _Command()
            self._applied = _Command()
        else:
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
        self._last_rpdo_t = None
        self._last_hb_t = None
        self._sync_count = 0
        self._tpdo_last.clear()
        self._load_od_settings()
        self._load_pdo_config()
        self._boot(t)
        self._step(t, sync=False)

    def _codec(self, pdo_map: canopen.pdo.PdoMap) -> tuple | None:
        """(codec, mapped indices) of a PDO map; None, logged, for one no codec carries."""
        objects = [(v.index, v.subindex, v.length) for v in pdo_map.map]
        try:
            codec = codec_of(self.node.object_dictionary, objects)
        except (PdoLayoutError, KeyError) as exc:
            log.warning("drive %d: %s unusable: %s", self.node_id, pdo_map.name, exc)
            return None
        return codec, tuple(index for index, _, _ in objects)

    def _od_value(self, index: int, subindex: int = 0):
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        return obj.decode_raw(self.node.get_data(index, subindex))

    def _load_od_settings(self) -> None:
        """Object dictionary -> drive parameters, heartbeat and mode (the OD is authoritative)."""
        p = self.drive.params
        p.rated_torque_mnm = self._od_value(drive_profile.OD_RATED_TORQUE)
        p.max_torque_permille = self._od_value(drive_profile.OD_MAX_TORQUE)
        p.quick_stop_option = self._od_value(drive_profile.OD_QUICK_STOP_OPTION)
        p.fault_reaction_option = self._od_value(drive_profile.OD_FAULT_REACTION_OPTION)
        p.abort_connection_option = self._od_value(drive_profile.OD_ABORT_CONNECTION)
        increments = self._od_value(drive_profile.OD_ENCODER_RESOLUTION, 1)
        revolutions = self._od_value(drive_profile.OD_ENCODER_RESOLUTION, 2)
        p.counts_per_rev = max(1, increments // max(1, revolutions))
        p.rpdo_timeout_s = self._od_value(drive_profile.OD_RPDO1_COMM, 5) / 1000.0
        self._set_consumer(self._od_value(drive_profile.OD_CONSUMER_HEARTBEAT, 1))
        self._hb_period_s = self._od_value(drive_profile.OD_PRODUCER_HEARTBEAT) / 1000.0
        mode = self._od_value(drive_profile.OD_MODES_OF_OPERATION)
        self._mode = mode if mode in _SUPPORTED_MODES else drive_profile.MODE_CST
        p.validate()

    def _set_consumer(self, entry: int) -> None:
        node_id, time_ms = drive_profile.split_consumer_heartbeat_entry(entry)
        valid = 1 <= node_id <= 127 and time_ms > 0
        self._monitored_id = node_id if valid else 0
        self.drive.params.heartbeat_consumer_s = time_ms / 1000.0 if valid else 0.0
        self._last_hb_t = None

    def _load_pdo_config(self) -> None:
        """(Re)read the PDO maps from the local object dictionary and rebuild the rx table."""
        self._pdo_dirty = False
        self.node.rpdo.read()
        self.node.tpdo.read()
        sync_id = self._od_value(0x1005) & 0x7FF
        rx = {
            drive_profile.NMT_ID: _Rx((drive_profile.NMT_DLC,), self._on_nmt),
            sync_id: _Rx((0, 1), self._on_sync),
            drive_profile.sdo_rx_id(self.node_id): _Rx((drive_profile.SDO_DLC,), self._on_sdo),
        }
        self._rpdo_sync = True
        self._rpdo_codecs = {}
        for pdo_map in self.node.rpdo.map.values():
            if pdo_map.enabled and pdo_map.cob_id:
                codec = self._codec(pdo_map)
                if codec is None:
                    continue
                self._rpdo_codecs[pdo_map.cob_id] = codec
                rx[pdo_map.cob_id] = _Rx((codec[0].size,), self._on_rpdo_frame)
                if pdo_map.trans_type is not None and pdo_map.trans_type >= 254:
                    self._rpdo_sync = False
        self._tpdo_codecs = []
        for number, pdo_map in self.node.tpdo.map.items():
            tt = pdo_map.trans_type
            if not pdo_map.enabled or not pdo_map.cob_id or tt is None or tt > 240:
                continue
            codec = self._codec(pdo_map)
            if codec is not None:
                slots = tuple(_TPDO_SOURCES.get(index, _TPDO_ZERO) for index in codec[1])
                self._tpdo_codecs.append(
                    (number, pdo_map.cob_id, tt, codec[0].pack, _picker(slots))
                )
        if self._monitored_id:
            rx[drive_profile.heartbeat_id(self._monitored_id)] = _Rx(
                (drive_profile.HEARTBEAT_DLC,), self._on_heartbeat
            )
        self._rx = rx

    # --- object dictionary callbacks (run inside canopen's SDO server, under the lock) -------

    def _on_od_read(self, index: int, subindex: int, od) -> int | None:
        out = self.drive.outputs
        if subindex == 0:
            live = {
                drive_profile.OD_STATUSWORD: out.statusword,
                drive_profile.OD_MODES_OF_OPERATION_DISPLAY: out.modes_of_operation_display,
                drive_profile.OD_POSITION_ACTUAL: self._position,
                drive_profile.OD_VELOCITY_ACTUAL: self._velocity,
                drive_profile.OD_TORQUE_ACTUAL: out.torque,
                drive_profile.OD_TORQUE_DEMAND: out.torque,
                drive_profile.OD_ERROR_CODE: out.error_code,
                drive_profile.OD_ERROR_REGISTER: out.error_register,
                drive_profile.OD_CONTROLWORD: self._applied.controlword,
                drive_profile.OD_TARGET_TORQUE: self._applied.target_torque,
            }
            if index in live:
                return live[index]
        if index == drive_profile.OD_PREDEFINED_ERROR_FIELD:
            history = self.drive.error_history
            if subindex == 0:
                return len(history)
            return history[subindex - 1] if subindex <= len(history) else 0
        return None

    def _on_od_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        p = self.drive.params
        if index == drive_profile.OD_PRODUCER_HEARTBEAT:
            self._hb_period_s = value / 1000.0
            self._next_hb_t = self._now + self._hb_period_s
        elif index == drive_profile.OD_CONSUMER_HEARTBEAT and subindex == 1:
            self._set_consumer(value)
            self._pdo_dirty = True  # the rx table follows the monitored node
        elif index == drive_profile.OD_PREDEFINED_ERROR_FIELD:
            if subindex != 0 or value != 0:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self.drive.error_history.clear()
        elif index == drive_profile.OD_CONTROLWORD:
            self._received.controlword = self._applied.controlword = value
            self._step(self._now, sync=False)  # an SDO write acts at once
        elif index == drive_profile.OD_TARGET_TORQUE:
            self._received.target_torque = self._applied.target_torque = value
        elif index == drive_profile.OD_MODES_OF_OPERATION:
            if value not in _SUPPORTED_MODES:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self._mode = value
        elif index == drive_profile.OD_MAX_TORQUE:
            p.max_torque_permille = value
        elif index == drive_profile.OD_RATED_TORQUE:
            if value <= 0:
                raise SdoAbortedError(_ABORT_VALUE_TOO_LOW)
            p.rated_torque_mnm = value
        elif index in (
            drive_profile.OD_QUICK_STOP_OPTION,
            drive_profile.OD_FAULT_REACTION_OPTION,
            drive_profile.OD_ABORT_CONNECTION,
        ):
            name, top = {
                drive_profile.OD_QUICK_STOP_OPTION: ("quick_stop_option", 8),
                drive_profile.OD_FAULT_REACTION_OPTION: ("fault_reaction_option", 4),
                drive_profile.OD_ABORT_CONNECTION: ("abort_connection_option", 3),
            }[index]
            if not 0 <= value <= top:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            setattr(p, name, value)
        elif index == drive_profile.OD_RPDO1_COMM and subindex == 5:
            p.rpdo_timeout_s = value / 1000.0
        if 0x1400 <= index <= 0x1BFF or index == 0x1005:
            self._pdo_dirty = True

    # --- callbacks -----------------------------------------------------------------------------

    def _take_events(self) -> list[tuple[float, float]]:
        events, self._events = self._events, []
        return events

    def _deliver(self, events: list[tuple[float, float]]) -> None:
        if self._on_torque is None:
            return
        for t, torque_nm in events:
            self._on_torque(t, torque_nm)
