"""A python-can bus wrapper that injects a fault plan's CAN faults on the frames a
service sends (drop, duplicate, corrupt, delay by whole cycles)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import can

from isp_hil.runtime.fault_injector import FaultInjector
from isp_hil.runtime.transport.can_bus import can_burst


class FaultyBus:
    """A bus to python-can's and canopen's eyes (``send``, ``send_periodic``) that
    sends through ``bus`` what the injector lets through; ``on_sent`` sees every
    frame actually put on the bus, so lockstep counts stay exact. With no CAN fault
    in the plan a frame goes straight to ``bus`` (or ``on_sent``), untouched."""

    def __init__(
        self,
        bus,
        injector: FaultInjector | None,
        on_sent: Callable[[can.Message], None] | None = None,
    ):
        self.bus = bus
        self.injector = injector
        self.on_sent = on_sent
        self.t = 0.0
        self.cycle = 0
        self._delayed: list[tuple[int, can.Message]] = []
        self.sent = 0  # frames put on the bus
        #: ``send_frame(can_id, data)`` of the wrapped bus, if it has one (no
        #: ``can.Message`` made on the way: ``ZenohCanBus.send_frame``).
        self._bus_send_frame = getattr(bus, "send_frame", None)
        self._bus_send_frames = getattr(bus, "send_frames", None)
        if injector is None or not injector.touches_can:
            self.send = self._put
            if on_sent is None:
                if self._bus_send_frame is not None:
                    self.send_frame = self._put_frame
                    if self._bus_send_frames is not None:
                        self.send_frames = self._put_frames
                else:  # a python-can bus: the frame's can.Message straight to it
                    self.send_frame = self._put_message

    def _put_message(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        self.sent += 1

    def _put_frame(self, can_id: int, data: bytes) -> None:
        self._bus_send_frame(can_id, data)
        self.sent += 1

    def _put_frames(self, frames: list[tuple[int, bytes]]) -> None:
        self._bus_send_frames(frames)
        self.sent += len(frames)

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """``send_frame`` of each ``(identifier, data)``, in order (in one call to the
        bus's ``send_frames`` when ``send_frame`` goes straight to the bus)."""
        for can_id, data in frames:
            self.send_frame(can_id, data)

    def send_frame(self, can_id: int, data: bytes) -> None:
        """``send`` of a classic data frame with an 11-bit identifier, given as its
        identifier and data (straight to the bus, by its ``send_frame`` if it has one,
        when no CAN fault is in the plan and nobody watches the frames sent)."""
        self.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _put(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg)
        self.sent += 1
        if self.on_sent is not None:
            self.on_sent(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """As python-can's ``send``: returns nothing; the frames put on the bus are
        counted in ``sent`` (a delayed one when :meth:`advance` puts it there)."""
        for cob_id, data, delay in self.injector.can_frame(
            self.t, msg.arbitration_id, bytes(msg.data)
        ):
            out = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
            if delay:
                self._delayed.append((self.cycle + delay, out))
            else:
                self._put(out)

    def burst(self) -> contextlib.AbstractContextManager:
        """The wrapped bus's ``burst()`` (``isp_hil.runtime.transport.can_bus.can_burst``):
        the frames the injector lets through inside it, delayed ones that
        :meth:`advance` sends inside it too, go out as one burst; a context that does
        nothing for a bus without bursts."""
        return can_burst(self.bus)

    def send_periodic(self, msg: can.Message, period: float, duration: float | None = None):
        """The bus's own cyclic task (on SocketCAN the kernel's broadcast manager): its
        frames never pass the injector, and are not counted in ``sent``."""
        return self.bus.send_periodic(msg, period, duration)

    def advance(self, cycle: int, t: float) -> None:
        """Enter a cycle: send the delayed frames that are due."""
        self.cycle, self.t = cycle, t
        if not self._delayed:
            return
        due = [m for c, m in self._delayed if c <= cycle]
        self._delayed = [(c, m) for c, m in self._delayed if c > cycle]
        for msg in due:
            self._put(msg)
