"""What the CANopen drive node and master share to run canopen without its threads."""

from __future__ import annotations

import logging

import can
import canopen

from bus_schemas import canopen as wire

log = logging.getLogger(__name__)


class CountingNetwork(canopen.Network):
    """A canopen Network that never starts a Notifier of its own and counts sends."""

    def __init__(self, bus: can.BusABC, counters: wire.FrameCounters):
        super().__init__(bus)
        self._counters = counters

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        self._counters.sent += 1


class HandleListener(can.Listener):
    """Hands every received frame to ``endpoint.handle`` (for a python-can Notifier)."""

    def __init__(self, endpoint, name: str):
        self._endpoint = endpoint
        self._name = name

    def on_message_received(self, msg: can.Message) -> None:
        self._endpoint.handle(msg)

    def on_error(self, exc: Exception) -> None:
        log.error("%s: bus receive error: %s", self._name, exc)
