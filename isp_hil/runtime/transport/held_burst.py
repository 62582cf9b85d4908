"""The context of ``bus.burst()`` for the project's CAN buses that hold a thread's
frames and send them at its end (``ZenohCanBus``, ``UdpLoopbackBus``)."""

from __future__ import annotations

from typing import Protocol


class HoldingBus(Protocol):
    #: Per thread: ``held``, what a burst holds (None outside one), and ``depth``,
    #: how many bursts are open.
    _local: object

    def _send_held(self, held: list) -> None: ...


class HeldBurst:
    """``with bus.burst():`` the frames this thread sends are held (the bus appends
    them to ``bus._local.held``) and sent at the end with ``bus._send_held``; a burst
    inside a burst joins the outer one. When the block raises, what it held is still
    sent (as a CAN controller's transmit queue would), then the exception goes on."""

    __slots__ = ("_bus",)

    def __init__(self, bus: HoldingBus) -> None:
        self._bus = bus

    def __enter__(self) -> None:
        local = self._bus._local
        depth = getattr(local, "depth", 0)
        if not depth:
            local.held = []
        local.depth = depth + 1

    def __exit__(self, *exc: object) -> None:
        local = self._bus._local
        local.depth -= 1
        if local.depth:
            return  # nested: the outer burst sends
        held, local.held = local.held, None
        if held:
            self._bus._send_held(held)
