"""What the CANopen drive node and master share to run canopen without its threads."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

import can
import canopen

from bus_schemas import drive_profile

log = logging.getLogger(__name__)


class CanSender(Protocol):
    """What a CountingNetwork and canopen use of its bus: a python-can bus, or a
    FaultyBus in front of one (isp_hil.runtime.fault_bus), which only sends."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def send_periodic(
        self, msg: can.Message, period: float, duration: float | None = None
    ) -> can.broadcastmanager.CyclicSendTaskABC: ...


class CountingNetwork(canopen.Network):
    """A canopen Network that never starts a Notifier of its own and counts sends."""

    def __init__(self, bus: CanSender, counters: drive_profile.FrameCounters):
        super().__init__(bus)
        self._counters = counters
        send_frame = getattr(bus, "send_frame", None)
        if send_frame is not None:  # a FaultyBus, a ZenohCanBus: no can.Message made here
            self._send_frame = send_frame
        send_frames = getattr(bus, "send_frames", None)
        if send_frames is not None:
            self._send_frames = send_frames

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        self._counters.sent += 1

    def send_frame(self, can_id: int, data: bytes) -> None:
        """A frame of the cycle (SYNC, a PDO, a heartbeat; an 11-bit id): one
        ``can.Message`` straight to the bus. Without canopen's send lock, which the
        caller's own lock makes redundant (python-can buses take sends from several
        threads), and its check for a Notifier's error, left to the next SDO or NMT."""
        self._send_frame(can_id, data)
        self._counters.sent += 1

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """``send_frame`` of each ``(identifier, data)``, in order, in one call to the
        bus when it takes several (a cycle's RPDOs)."""
        self._send_frames(frames)
        self._counters.sent += len(frames)

    def _send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        for can_id, data in frames:
            self._send_frame(can_id, data)

    def _send_frame(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


class FrameTime:
    """The time a CANopen endpoint stamps on what it does, for the drive node and the
    master: the endpoint sets ``_clock`` (None: none) and ``_now`` (the last time it
    was handed)."""

    _clock: Callable[[], float] | None
    _now: float

    def _time(self, t: float | None) -> float:
        """``t`` if the caller gives it (and kept as the last time), else the clock's
        time, else the last time handed in."""
        if t is not None:
            self._now = t
            return t
        if self._clock is not None:
            return self._clock()
        return self._now


class HandleListener(can.Listener):
    """Hands every received frame to ``endpoint.handle`` (for a python-can Notifier)."""

    def __init__(self, endpoint, name: str):
        self._endpoint = endpoint
        self._name = name

    def on_message_received(self, msg: can.Message) -> None:
        self._endpoint.handle(msg)

    def on_error(self, exc: Exception) -> None:
        log.error("%s: bus receive error: %s", self._name, exc)


def screen(msg: can.Message, counters: drive_profile.FrameCounters) -> tuple[int, bytes] | None:
    """(COB-ID, data) of a frame a CANopen endpoint may consume, counting it as
    received; None, counted as ignored or unknown, for a frame it never consumes."""
    counters.received += 1
    if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
        counters.ignored += 1
        return None
    if msg.is_extended_id:  # CANopen CC here is 11-bit only
        counters.unknown_id += 1
        return None
    return msg.arbitration_id, bytes(msg.data)


def count_unconsumed(cob_id: int, counters: drive_profile.FrameCounters) -> None:
    """Count a frame with no handler: foreign if it is a CANopen object, else unknown."""
    if drive_profile.describe_cob_id(cob_id) is None:
        counters.unknown_id += 1
    else:
        counters.foreign += 1
