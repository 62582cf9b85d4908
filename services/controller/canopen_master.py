"""CANopen master of the drive bus: the controller's side of CiA 402.

``CanopenMaster`` sees the drives as a real controller would: through a
``canopen.RemoteNode`` per node id, built from the same EDS the drives load
(bus_schemas/cia402_drive.eds), so the PDO layouts agree by construction. It

- configures the drives by SDO (optional: heartbeat times, modes of operation),
- starts them by NMT and drives each CiA 402 state machine towards the state
  asked for (``enable``/``disable``/``quick_stop``/``fault_reset``) through the
  controlword in RPDO1, watching the statusword of TPDO1,
- produces SYNC and its own heartbeat (node 0x7F) when told to, never from a
  thread of its own,
- encodes RPDO1 (controlword + target torque from N m) and decodes TPDO1/TPDO2
  into statusword, position rad, velocity rad/s and torque N m,
- consumes EMCY and heartbeats, and keeps one ``NodeState`` per drive with the
  time of its last TPDOs.

The cycle's frames (SYNC, RPDO1, the heartbeat) go straight to the bus
(``CountingNetwork.send_frame``); NMT and SDO go through canopen's Network.

One control cycle at time t, in lockstep or real time alike::

    master.sync(t)              # SYNC (+ master heartbeat when due)
    ... feed received frames: master.handle(msg, t) ...  # TPDOs of this SYNC
    master.set_torques(tau)     # from the controller
    master.send_rpdos(t)        # RPDO1 per started node; drives apply it at the next SYNC

Frames are fed explicitly with ``handle(msg, t)`` (default) or by a python-can
Notifier (``notifier=True``). SDO transfers block until the answer arrives, so
``configure`` needs frames to be processed meanwhile: without a Notifier it runs
a temporary one for its duration (``receiving()`` does the same for ad-hoc SDO
access); call them before a lockstep loop starts reading the bus, never during.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace

import can
import canopen

from bus_schemas import drive_profile
from bus_schemas.drive_profile import Cia402State as S
from bus_schemas.pdo import codec_of
from isp_hil.runtime.transport.canopen_glue import (
    CanSender,
    CountingNetwork,
    FrameTime,
    HandleListener,
    count_unconsumed,
    screen,
)

log = logging.getLogger(__name__)

_EPS = 1e-9

ENABLED = "enabled"
DISABLED = "disabled"
QUICK_STOP = "quick_stop"

# The states the cycle's code compares with, as module constants: Python 3.11 finds
# a member on its Enum class much more slowly than a global, several times a cycle.
OPERATION_ENABLED = S.OPERATION_ENABLED
FAULT = S.FAULT
#: The fault states: a fault reset asked for is not done while a drive is in one.
_FAULT_STATES = frozenset((S.FAULT, S.FAULT_REACTION_ACTIVE))
#: The states where a drive takes no command but Disable voltage (None: not heard yet).
_VOLTAGE_OFF_STATES = frozenset((None, S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE))


@dataclass(frozen=True)
class Emergency:
    t: float
    code: int
    register: int
    data: bytes  # 5 manufacturer bytes (bus_schemas.drive_profile.emcy_manufacturer_data)

    @property
    def name(self) -> str:
        return drive_profile.EMCY_NAMES.get(self.code, f"0x{self.code:04X}")


@dataclass
class NodeState:
    """What the master knows about one drive (a copy is handed out)."""

    node_id: int
    # NMT, from heartbeats
    nmt_state: int | None = None  # heartbeat byte without the toggle bit (drive_profile.NMT_*)
    bootups: int = 0
    last_heartbeat_t: float | None = None
    started: bool = False  # NMT start sent since the last boot-up
    # CiA 402, from TPDO1/TPDO2
    statusword: int | None = None
    state: S | None = None
    position_counts: int = 0
    velocity_counts_s: int = 0
    torque_actual: int = 0  # per mille
    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    torque_actual_nm: float = 0.0
    last_tpdo1_t: float | None = None
    last_tpdo2_t: float | None = None
    # EMCY
    emcy_count: int = 0
    last_emcy: Emergency | None = None
    # what the master asks for and last sent
    target: str = DISABLED
    fault_reset: bool = False
    torque_command_nm: float = 0.0
    controlword: int = 0
    target_torque: int = 0  # per mille

    @property
    def enabled(self) -> bool:
        return self.state == OPERATION_ENABLED

    def fresh(self, t: float, max_age_s: float) -> bool:
        """Both TPDOs received within max_age_s before t."""
        return all(
            s is not None and t - s <= max_age_s + _EPS
            for s in (self.last_tpdo1_t, self.last_tpdo2_t)
        )


def _codec(remote: canopen.RemoteNode, pdo_map) -> tuple[struct.Struct, tuple[int, ...]]:
    objects = [(v.index, v.subindex, v.length) for v in pdo_map.map]
    return codec_of(remote.object_dictionary, objects), tuple(i for i, _, _ in objects)


def _rpdo1_packer(codec: struct.Struct, indices: tuple[int, ...]) -> Callable[[int, int], bytes]:
    """``pack(controlword, target_torque)``: RPDO1's data in the EDS's mapping order."""
    fields = (drive_profile.OD_CONTROLWORD, drive_profile.OD_TARGET_TORQUE)
    if sorted(indices) != sorted(fields):
        raise ValueError(f"RPDO1 maps {[hex(i) for i in indices]}, not controlword and torque")
    if indices == fields:
        return codec.pack
    return lambda cw, torque: codec.pack(torque, cw)


#: What the master reads from the TPDOs, wherever the mapping puts it.
_TPDO_FIELDS = (
    drive_profile.OD_STATUSWORD,
    drive_profile.OD_POSITION_ACTUAL,
    drive_profile.OD_VELOCITY_ACTUAL,
    drive_profile.OD_TORQUE_ACTUAL,
)


def next_controlword(state: S | None, target: str, fault_reset: bool, previous: int) -> int:
    """The controlword that moves a drive one step from ``state`` towards ``target``.

    Stepwise (shutdown, switch on, enable operation), as CiA 402 describes it.
    A fault is left only when ``fault_reset`` is asked for: bit 7 is sent on a
    rising edge (0x00 first if the previous controlword had it set).
    """
    if state == FAULT:
        if fault_reset and not previous & drive_profile.CW_FAULT_RESET:
            return drive_profile.CMD_FAULT_RESET
        return drive_profile.CMD_DISABLE_VOLTAGE
    if state in _VOLTAGE_OFF_STATES:
        return drive_profile.CMD_DISABLE_VOLTAGE
    if target == QUICK_STOP:
        return drive_profile.CMD_QUICK_STOP
    if target == DISABLED:
        return drive_profile.CMD_SHUTDOWN
    return _TOWARDS_ENABLED[state]


#: The controlword that moves a drive one step towards Operation enabled.
_TOWARDS_ENABLED = {
    S.SWITCH_ON_DISABLED: drive_profile.CMD_SHUTDOWN,
    S.READY_TO_SWITCH_ON: drive_profile.CMD_SWITCH_ON,
    S.SWITCHED_ON: drive_profile.CMD_ENABLE_OPERATION,
    S.OPERATION_ENABLED: drive_profile.CMD_ENABLE_OPERATION,
    S.QUICK_STOP_ACTIVE: drive_profile.CMD_ENABLE_OPERATION,  # 16 if the drive allows it
}


class CanopenMaster(FrameTime):
    """CANopen master for CiA 402 torque drives on one bus."""

    EMERGENCY_LOG = 256

    def __init__(
        self,
        bus: CanSender,  # a can.BusABC for notifier=True and receiving(): a Notifier reads it
        node_ids: Iterable[int] = drive_profile.DRIVE_NODE_IDS,
        *,
        eds: str | os.PathLike[str] = drive_profile.EDS_PATH,
        node_id: int = drive_profile.MASTER_NODE_ID,
        heartbeat_period_s: float = drive_profile.PRODUCER_HEARTBEAT_MS / 1000.0,
        notifier: bool = False,
        clock: Callable[[], float] | None = None,
    ):
        self.node_id = node_id
        self.node_ids = tuple(sorted(node_ids))
        self.heartbeat_period_s = heartbeat_period_s  # 0 = no master heartbeat
        self.counters = drive_profile.FrameCounters()
        self.emergencies: deque[tuple[int, Emergency]] = deque(maxlen=self.EMERGENCY_LOG)
        self._lock = threading.RLock()
        self._clock = clock
        self._now = 0.0
        self._sync_task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self._next_hb_t: float | None = None

        self.network = CountingNetwork(bus, self.counters)
        self.remotes: dict[int, canopen.RemoteNode] = {}
        self._nodes: dict[int, NodeState] = {}
        self._rx: dict[int, tuple[tuple[int, ...], Callable[[int, bytes, float], None]]] = {}
        #: The fast path, codecs from the EDS's PDO mapping: TPDO COB-ID -> (node state,
        #: TPDO number, codec, where each of _TPDO_FIELDS is in it or None); RPDO1 of
        #: each node in node order: (node state, COB-ID, its packer).
        self._tpdo_codecs: dict[int, tuple[NodeState, int, struct.Struct, tuple]] = {}
        self._rpdo_codecs: list[tuple[NodeState, int, Callable[[int, int], bytes]]] = []
        for n in self.node_ids:
            remote = canopen.RemoteNode(n, str(eds))
            self.network.add_node(remote)
            remote.tpdo.read(from_od=True)
            remote.rpdo.read(from_od=True)
            self.remotes[n] = remote
            self._nodes[n] = st = NodeState(n)
            for number, pdo_map in remote.tpdo.map.items():
                if pdo_map.enabled and pdo_map.cob_id:
                    codec, indices = _codec(remote, pdo_map)
                    fields = tuple(indices.index(i) if i in indices else None for i in _TPDO_FIELDS)
                    self._tpdo_codecs[pdo_map.cob_id] = (st, number, codec, fields)
                    self._rx[pdo_map.cob_id] = ((codec.size,), self._on_tpdo)
            rpdo1 = remote.rpdo[1]
            self._rpdo_codecs.append((st, rpdo1.cob_id, _rpdo1_packer(*_codec(remote, rpdo1))))
            self._rx[drive_profile.emcy_id(n)] = ((drive_profile.EMCY_DLC,), self._on_emcy)
            self._rx[drive_profile.sdo_tx_id(n)] = ((drive_profile.SDO_DLC,), self._notify)
            self._rx[drive_profile.heartbeat_id(n)] = (
                (drive_profile.HEARTBEAT_DLC,),
                self._on_heartbeat,
            )
        od = self.remotes[self.node_ids[0]].object_dictionary
        self.rated_torque_nm = od[drive_profile.OD_RATED_TORQUE].default / 1000.0
        resolution = od[drive_profile.OD_ENCODER_RESOLUTION]
        self.counts_per_rev = resolution[1].default // max(1, resolution[2].default)

        self._notifier = can.Notifier(bus, [HandleListener(self, "master")]) if notifier else None

    # --- frames in -----------------------------------------------------------------------------

    def handle(self, msg: can.Message, t: float | None = None) -> bool:
        """Process one received frame; True if it was consumed. Never raises on bad input."""
        with self._lock:
            t = self._time(t)
            c = self.counters
            frame = screen(msg, c)
            if frame is None:
                return False
            return self._consume(*frame, t)

    def handle_data(self, frames: Iterable[tuple[int, bytes]], t: float | None = None) -> None:
        """``handle`` of classic data frames with 11-bit identifiers, given as
        ``(COB-ID, data)`` pairs (a Zenoh burst's, with no ``can.Message`` made): the
        same handlers, checks and counts, under one hold of the lock."""
        with self._lock:
            t = self._time(t)
            c = self.counters
            consume = self._consume
            for cob_id, data in frames:
                c.received += 1
                consume(cob_id, data, t)

    def _consume(self, cob_id: int, data: bytes, t: float) -> bool:
        """A received data frame to its handler; True if it was consumed."""
        c = self.counters
        rx = self._rx.get(cob_id)
        if rx is None:
            count_unconsumed(cob_id, c)
            return False
        dlcs, handler = rx
        if len(data) not in dlcs:
            c.bad_dlc += 1
            log.debug("master: rejected 0x%03X with %d bytes", cob_id, len(data))
            return False
        try:
            handler(cob_id, data, t)
        except Exception:  # a handler bug must not stop the bus
            log.exception("master: error handling 0x%03X", cob_id)
            c.errors += 1
            return False
        c.handled += 1
        return True

    def _notify(self, cob_id: int, data: bytes, t: float) -> None:
        self.network.notify(cob_id, bytearray(data), t)  # canopen's SDO client, PDO maps

    def _on_tpdo(self, cob_id: int, data: bytes, t: float) -> None:
        st, number, codec, (sw, pos, vel, tq) = self._tpdo_codecs[cob_id]
        values = codec.unpack(data)
        if sw is not None:
            st.statusword = value = values[sw]
            st.state = drive_profile.state_from_statusword(value)
            if st.state not in _FAULT_STATES:
                st.fault_reset = False  # done (or never needed)
        if pos is not None:
            st.position_counts = value = values[pos]
            st.position_rad = drive_profile.counts_to_rad(value, self.counts_per_rev)
        if vel is not None:
            st.velocity_counts_s = value = values[vel]
            st.velocity_rad_s = drive_profile.counts_s_to_rad_s(value, self.counts_per_rev)
        if tq is not None:
            st.torque_actual = value = values[tq]
            st.torque_actual_nm = drive_profile.permille_to_torque_nm(value, self.rated_torque_nm)
        if number == 1:
            st.last_tpdo1_t = t
        else:
            st.last_tpdo2_t = t

    def _on_heartbeat(self, cob_id: int, data: bytes, t: float) -> None:
        st = self._nodes[cob_id - drive_profile.HEARTBEAT_BASE]
        state = data[0] & 0x7F
        st.last_heartbeat_t = t
        if state == drive_profile.NMT_BOOTUP:
            st.bootups += 1
            st.started = False  # a rebooted node waits for NMT start again
            st.nmt_state = drive_profile.NMT_PRE_OPERATIONAL
        else:
            st.nmt_state = state
        self._notify(cob_id, data, t)

    def _on_emcy(self, cob_id: int, data: bytes, t: float) -> None:
        node_id = cob_id - drive_profile.EMCY_BASE
        code, register, extra = struct.unpack("<HB5s", data)
        emcy = Emergency(t, code, register, extra)
        st = self._nodes[node_id]
        st.emcy_count += 1
        st.last_emcy = emcy
        self.emergencies.append((node_id, emcy))
        self._notify(cob_id, data, t)  # canopen's EmcyConsumer keeps log and active list

    # --- frames out ----------------------------------------------------------------------------

    def send_heartbeat_if_due(self, t: float) -> None:
        """Advance time: the master's heartbeat (0x700 + node id) when due."""
        with self._lock:
            self._now = t
            if self.heartbeat_period_s <= 0:
                return
            if self._next_hb_t is None or t + _EPS >= self._next_hb_t:
                self.network.send_frame(
                    drive_profile.heartbeat_id(self.node_id),
                    bytes((drive_profile.NMT_OPERATIONAL,)),
                )
                nxt = (self._next_hb_t or t) + self.heartbeat_period_s
                self._next_hb_t = nxt if nxt > t else t + self.heartbeat_period_s

    def sync(self, t: float) -> None:
        """Send SYNC (drives sample and send TPDOs, apply the last RPDO); heartbeat when due."""
        with self._lock:
            self.send_heartbeat_if_due(t)
            self.network.send_frame(drive_profile.SYNC_ID, b"")

    def start_sync(self, period_s: float) -> can.broadcastmanager.CyclicSendTaskABC:
        """SYNC from the bus's cyclic send task from now on, python-can's
        ``send_periodic``: on SocketCAN a CAN_BCM task, the kernel's broadcast manager
        timing it, elsewhere a thread. The heartbeat stays ``send_heartbeat_if_due``'s.
        Returns the task."""
        sync = can.Message(arbitration_id=drive_profile.SYNC_ID, data=b"", is_extended_id=False)
        self._sync_task = self.network.bus.send_periodic(sync, period_s)
        return self._sync_task

    def stop_sync(self) -> None:
        if self._sync_task is not None:
            self._sync_task.stop()
            self._sync_task = None

    def send_rpdos(self, t: float | None = None) -> None:
        """RPDO1 to every started node: next controlword and the target torque."""
        with self._lock:
            self._time(t)
            rated = self.rated_torque_nm
            frames = []
            for st, cob_id, pack in self._rpdo_codecs:
                if not st.started:
                    continue
                cw = next_controlword(st.state, st.target, st.fault_reset, st.controlword)
                torque = 0
                if st.target == ENABLED and st.state is OPERATION_ENABLED:
                    torque = drive_profile.torque_nm_to_permille(st.torque_command_nm, rated)
                frames.append((cob_id, pack(cw, torque)))
                st.controlword = cw
                st.target_torque = torque
            if frames:
                self.network.send_frames(frames)

    def send_nmt(self, command: int, node_id: int = 0) -> None:
        """An NMT command (drive_profile.NMT_START, ...) to one node, or to all with node_id 0."""
        with self._lock:
            self.network.send_message(drive_profile.NMT_ID, bytes((command, node_id)))
            targets = self.node_ids if node_id == 0 else (node_id,)
            for n in targets:
                if n in self._nodes:
                    self._nodes[n].started = command == drive_profile.NMT_START

    def start_nodes(self, node_ids: Iterable[int] | None = None) -> None:
        """NMT start (to OPERATIONAL): PDOs flow from the next SYNC on."""
        for n in self._select(node_ids):
            self.send_nmt(drive_profile.NMT_START, n)

    # --- commands ------------------------------------------------------------------------------

    def enable(self, node_ids: Iterable[int] | None = None) -> None:
        """Drive the state machines towards Operation enabled."""
        self._set_target(node_ids, ENABLED)

    def disable(self, node_ids: Iterable[int] | None = None) -> None:
        """Shutdown: towards Ready to switch on, torque off."""
        self._set_target(node_ids, DISABLED)

    def quick_stop(self, node_ids: Iterable[int] | None = None) -> None:
        self._set_target(node_ids, QUICK_STOP)

    def fault_reset(self, node_ids: Iterable[int] | None = None) -> None:
        """Acknowledge a fault (rising edge of bit 7); the target stays as it was."""
        with self._lock:
            for n in self._select(node_ids):
                self._nodes[n].fault_reset = True

    def set_torque(self, node_id: int, torque_nm: float) -> None:
        """Torque command in N m, sent with the next RPDO (rounded, INTEGER16 saturating)."""
        self.set_torques({node_id: torque_nm})

    def set_torques(self, torques: Mapping[int, float] | Sequence[float]) -> None:
        """Torques by node id, or a sequence in the order of ``node_ids``; a NaN raises
        ValueError, and the torques before it in the order given are set."""
        # A cycle's list skips the ABC check.
        if type(torques) not in (list, tuple) and isinstance(torques, Mapping):
            items = torques.items()
        else:
            items = zip(self.node_ids, torques, strict=True)
        nodes = self._nodes
        with self._lock:
            for n, tau in items:
                if math.isnan(tau):
                    raise ValueError(f"torque command for node {n} is NaN")
                nodes[n].torque_command_nm = float(tau)

    def _set_target(self, node_ids: Iterable[int] | None, target: str) -> None:
        with self._lock:
            for n in self._select(node_ids):
                self._nodes[n].target = target

    def _select(self, node_ids: Iterable[int] | None) -> tuple[int, ...]:
        if node_ids is None:
            return self.node_ids
        selected = tuple(node_ids)
        unknown = [n for n in selected if n not in self._nodes]
        if unknown:
            raise KeyError(f"unknown node ids {unknown}; this master has {self.node_ids}")
        return selected

    # --- state ---------------------------------------------------------------------------------

    def state(self, node_id: int) -> NodeState:
        with self._lock:
            return replace(self._nodes[node_id])

    def live_state(self, node_id: int) -> NodeState:
        """The master's own state of a drive, not a copy: to read, per cycle, by the
        one thread that also feeds the master its frames (no copy on the cycle's path)."""
        return self._nodes[node_id]

    def states(self) -> dict[int, NodeState]:
        with self._lock:
            return {n: replace(s) for n, s in self._nodes.items()}

    def all_in(self, state: S, node_ids: Iterable[int] | None = None) -> bool:
        with self._lock:
            return all(self._nodes[n].state == state for n in self._select(node_ids))

    def stale(self, t: float, max_age_s: float) -> list[int]:
        """Nodes whose TPDOs are older than max_age_s (or never came)."""
        with self._lock:
            return [n for n, s in self._nodes.items() if not s.fresh(t, max_age_s)]

    def heartbeat_lost(self, t: float, timeout_s: float) -> list[int]:
        """Nodes whose last heartbeat is older than timeout_s (or never came)."""
        with self._lock:
            return [
                n
                for n, s in self._nodes.items()
                if s.last_heartbeat_t is None or t - s.last_heartbeat_t > timeout_s + _EPS
            ]

    # --- SDO configuration (blocking) ---------------------------------------------------------

    def configure(
        self,
        node_ids: Iterable[int] | None = None,
        *,
        producer_heartbeat_ms: int = drive_profile.PRODUCER_HEARTBEAT_MS,
        consumer_heartbeat_ms: int | None = drive_profile.CONSUMER_HEARTBEAT_MS,
        mode: int = drive_profile.MODE_CST,
        rpdo_timeout_ms: int | None = None,
    ) -> None:
        """Configure drives by SDO (in PRE-OPERATIONAL): check the device type, set the
        heartbeat producer time, the consumer of this master's heartbeat (None: leave
        as is, 0: off), the modes of operation and optionally the RPDO deadline (ms).

        Blocks on SDO answers; raises canopen.SdoAbortedError / SdoCommunicationError
        or ValueError for a node that is not a CiA 402 servo drive.
        """
        with self.receiving():
            for n in self._select(node_ids):
                sdo = self.remotes[n].sdo
                device_type = sdo[0x1000].raw
                if device_type != drive_profile.DEVICE_TYPE:
                    raise ValueError(
                        f"node {n}: device type 0x{device_type:08X}, "
                        f"expected 0x{drive_profile.DEVICE_TYPE:08X} (CiA 402 servo)"
                    )
                sdo[drive_profile.OD_PRODUCER_HEARTBEAT].raw = producer_heartbeat_ms
                if consumer_heartbeat_ms is not None:
                    entry = (
                        drive_profile.consumer_heartbeat_entry(self.node_id, consumer_heartbeat_ms)
                        if consumer_heartbeat_ms
                        else 0
                    )
                    sdo[drive_profile.OD_CONSUMER_HEARTBEAT][1].raw = entry
                sdo[drive_profile.OD_MODES_OF_OPERATION].raw = mode
                if rpdo_timeout_ms is not None:
                    sdo[drive_profile.OD_RPDO1_COMM][5].raw = rpdo_timeout_ms

    @contextmanager
    def receiving(self) -> Iterator[None]:
        """For blocking SDO use (``master.remotes[n].sdo[...]``): frames are processed
        meanwhile, by this master's Notifier or by a temporary one. Not during a
        lockstep loop that reads the bus itself."""
        if self._notifier is not None:
            yield
            return
        temporary = can.Notifier(self.network.bus, [HandleListener(self, "master")], timeout=0.05)
        try:
            yield
        finally:
            temporary.stop()

    def close(self) -> None:
        """Stop the Notifier if this master started one. The bus stays the caller's."""
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
