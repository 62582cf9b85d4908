"""A service's CAN bus: the run config's python-can interface, whose frames go into
the runtime's event queue; the drives, the INS and the controller open theirs here."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Collection

import can

from bus_schemas import keys
from isp_hil.runtime.service import Runtime, ServiceError
from isp_hil.runtime.transport.socket_reader import bus_fileno, read_can_bus, read_frames, unread


def open_can_bus(
    runtime: Runtime,
    ids: list[int],
    receive_own: bool = False,
    data_events: bool = False,
    stamped_ids: Collection[int] = (),
) -> can.BusABC:
    """The CAN bus of the run config, receiving only the frames with these ids into
    the runtime's event queue (and, with ``receive_own``, the ones it sends itself
    that pass them): any python-can interface; the Zenoh one shares the runtime's
    session and filters in its callback, a kernel socket one (SocketCAN,
    udp_multicast) is read by the process's socket reader
    (``isp_hil.runtime.transport.socket_reader``), others get a reader thread.

    Each frame is a ``("can", "", can.Message)`` event. With ``data_events`` (for
    a service that handles them) a Zenoh burst of classic data frames comes as one
    ``("can_data", "", [(identifier, data), ...])`` event instead, with no
    ``can.Message`` made (``ZenohCanBus``'s ``on_receive_data``), unless it holds a
    frame with one of ``stamped_ids``: a service that reads those frames' timestamps
    (the sender's clock, which pairs do not carry) still gets such a burst's frames
    as messages."""
    c = runtime.config.can
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    kwargs = {"receive_own_messages": True} if receive_own else {}
    if c.interface == "zenoh":
        kwargs |= {
            "session": runtime.session,
            "on_receive": lambda msg: runtime.post(("can", "", msg)),
            # Alone in its process, nobody else on the session listens to the bus.
            "co_located": runtime.shares_session,
            # A burst's frames under one hold of the runtime's lock.
            "on_receive_many": lambda msgs: runtime.post_many([("can", "", m) for m in msgs]),
            "on_receive_data": (
                (lambda frames: runtime.post(("can_data", "", frames))) if data_events else None
            ),
            "stamped_ids": stamped_ids,
            # A secured run's routers allow each service the keys of its own CAN
            # identifiers (isp_hil.runtime.transport.security) and cannot see inside a
            # burst, which carries any: one frame per sample there (the burst key has
            # no rule, so default deny keeps it off the bus anyway).
            "bursts": not runtime.config.zenoh.certs,  # "" unless secured
        }
    try:
        bus = can.Bus(interface=c.interface, channel=c.channel, can_filters=filters, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise ServiceError(f"cannot open CAN bus {c.interface}:{c.channel}: {exc}") from exc
    if c.interface == "udp_loopback":
        read_frames(runtime, bus, data_events, stamped_ids)
    elif c.interface != "zenoh":
        fd = bus_fileno(c.interface, bus)
        if fd is None or not read_can_bus(runtime, bus, fd):
            start_can_reader(runtime, bus)
    return bus


def can_burst(bus) -> contextlib.AbstractContextManager:
    """``with can_burst(bus):`` the frames sent inside go out as one burst when the
    bus packs them (``ZenohCanBus.burst``, ``FaultyBus.burst``), else one by one: for
    buses of other interfaces and wrappers without ``burst``, a context that does
    nothing."""
    burst = getattr(bus, "burst", None)
    return burst() if burst is not None else contextlib.nullcontext()


def close_can_bus(runtime: Runtime, bus: can.BusABC) -> None:
    """Shut the bus down, keeping what it counted: the frames it sent on Zenoh (for
    the recorder's nothing-lost check), the payloads on its keys that were no frame,
    and the datagrams a full socket buffer lost (``udp_loopback``)."""
    sent = getattr(bus, "sent_frames", None)
    if sent is not None and runtime.config.can.interface == "zenoh":  # on Zenoh's keys
        runtime.published[keys.can_frames(runtime.config.can.channel)] = sent
    rejected = getattr(bus, "rejected_frames", 0)
    if rejected:
        runtime.count("rejected_can_payloads", rejected)
    for attr, counter in (
        ("dropped_sends", "can_sends_lost"),
        ("dropped_receives", "can_datagrams_dropped"),
    ):
        lost = getattr(bus, attr, 0)
        if lost:
            runtime.count(counter, lost)
            runtime.warn("CAN frames lost on a full socket buffer", **{counter: lost})
    interface = runtime.config.can.interface
    fd = bus.fileno() if interface == "udp_loopback" else bus_fileno(interface, bus)
    if fd is not None:
        unread(runtime, fd)  # no read of it while it closes
    bus.shutdown()


def start_can_reader(runtime: Runtime, bus: can.BusABC) -> threading.Thread:
    """A thread that moves received frames into the runtime's event queue (for a bus
    the socket reader cannot wait on)."""

    def read() -> None:
        while not runtime.stop.is_set():
            try:
                msg = bus.recv(timeout=0.2)
            except can.CanError as exc:
                if runtime.stop.is_set():
                    return
                runtime.count("can_errors")
                runtime.warn("CAN receive error", error=str(exc))
                continue
            if msg is not None:
                runtime.post(("can", "", msg))

    thread = threading.Thread(target=read, name="can-reader", daemon=True)
    thread.start()
    return thread
