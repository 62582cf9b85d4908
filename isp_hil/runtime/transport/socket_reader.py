"""One reader thread per process for its kernel sockets: the CAN bus (SocketCAN, or
python-can's ``udp_multicast``) and a UDP MAVLink link.

The thread waits on every socket at once (one ``selectors`` call); when woken it
reads what is ready, without blocking, and hands it all to the runtime in one
:meth:`Runtime.post_many`, so under one hold of its lock, in the order read:

- a CAN bus: every frame waiting, read and filtered by python-can's own
  interface class until its socket is empty (``read_can_bus``);
- a UDP link: one datagram (``UdpLink.read_datagram``: one ``recvfrom``), as
  it came; a second one waiting makes the next wait return at once (the
  selector is level-triggered), so no read ends in EAGAIN.

Against a thread per socket, each woken and handed the GIL per frame, that is
one wake per burst, and one thread fewer competing for the GIL: what a
controller pays per cycle on a kernel socket bus (bench/bench_controller.py,
``--can-carrier udp_multicast``). Frames of one socket stay in the order they
came; the order between two sockets is, as it was between two threads, that of
their reads.

A real-time loop that times its own cycles (the controller's SYNC on a kernel
socket bus) reads the sockets itself, between its cycles: :meth:`SocketReader.claim`
ends the thread, and :meth:`SocketReader.serve` reads until the next cycle's
start. The frames are then handled on the thread that sends SYNC and the RPDOs,
with no second Python thread to hand the GIL and the runtime's lock to and back
each cycle.

Only buses known to read each frame straight from the socket their ``fileno()``
is take part (``SELECTABLE_INTERFACES``): a readable socket then means a frame
waits, and an unreadable one that none does. An interface that buffers what it
read (slcan's serial bytes, say) could hold a frame back after its socket went
quiet; it, and any bus or link without a socket, keeps a thread of its own.
"""

from __future__ import annotations

import errno
import os
import selectors
import threading
import time
import weakref
from collections.abc import Callable, Collection
from typing import TYPE_CHECKING

import can

if TYPE_CHECKING:
    from isp_hil.runtime.service import Runtime
    from isp_hil.runtime.transport.mavlink_link import UdpLink

#: python-can interfaces whose ``recv`` reads one frame from the socket ``fileno()`` is.
SELECTABLE_INTERFACES = frozenset({"socketcan", "udp_multicast"})
#: How often the thread looks at ``runtime.stop`` while nothing comes (as the
#: readers of one socket did).
POLL_S = 0.2

#: A source: reads what is ready from its socket and appends the events to the list.
Drain = Callable[[list], None]

#: The runtime's reader while it reads (or is yet to).
_readers: weakref.WeakKeyDictionary[Runtime, SocketReader] = weakref.WeakKeyDictionary()
_readers_lock = threading.Lock()


class SocketReader:
    """The thread that reads a runtime's sockets (module docstring). Sources come and
    go with :meth:`add` and :meth:`remove`; the thread starts with the first and
    ends once ``runtime.stop`` is set, or when a loop claims the sockets."""

    def __init__(self, runtime: Runtime):
        self.runtime = runtime
        # select(2), not epoll: its timeout is in microseconds, epoll's in whole
        # milliseconds, and serve()'s deadline is the start of the next cycle.
        self._selector = selectors.SelectSelector()
        #: Held while sources are read: remove() waits for a read in progress.
        self._lock = threading.Lock()
        self._sources: dict[int, Drain] = {}
        self._thread: threading.Thread | None = None
        self._closed = False
        self._claimed = False  # a loop reads the sockets itself (serve)
        self._wake_read, self._wake_write = os.pipe()  # claim() wakes the thread
        self._selector.register(self._wake_read, selectors.EVENT_READ)

    def add(self, fd: int, drain: Drain) -> bool:
        """Read socket ``fd`` with ``drain`` from now on; False once the reading has
        ended (the runtime stopped)."""
        with self._lock:
            if self._closed:
                return False
            self._selector.register(fd, selectors.EVENT_READ)
            self._sources[fd] = drain
            if self._thread is None and not self._claimed:
                self._thread = threading.Thread(target=self._run, name="socket-reader", daemon=True)
                self._thread.start()
            return True

    def remove(self, fd: int) -> None:
        """Read ``fd`` no more (before its socket closes); waits for a read of it
        in progress."""
        with self._lock:
            self._forget(fd)

    def _forget(self, fd: int) -> None:
        """Read ``fd`` no more (the lock held)."""
        if self._sources.pop(fd, None) is not None:
            self._selector.unregister(fd)

    def claim(self) -> None:
        """From now on the calling thread reads the sockets, in :meth:`serve`: the
        reader's thread, if it runs, ends first (what came meanwhile waits in the
        sockets)."""
        with self._lock:
            self._claimed = True
            thread = self._thread
        if thread is not None:
            os.write(self._wake_write, b"\0")
            thread.join()

    def serve(self, until: float) -> None:
        """Read the sockets and hand what comes to the runtime until ``time.monotonic()``
        reaches ``until``, with at least one look at them (a loop that runs late
        still reads); the reading ends once ``runtime.stop`` is set. After
        :meth:`claim`."""
        stop = self.runtime.stop
        events: list = []
        while not self._closed:
            if stop.is_set():
                self._close()
                return
            self._poll(max(0.0, until - time.monotonic()), events)
            if time.monotonic() >= until:
                return

    def _run(self) -> None:
        runtime = self.runtime
        events: list = []
        try:
            while not runtime.stop.is_set() and not self._claimed:
                self._poll(POLL_S, events)
        finally:
            if not self._claimed:
                self._close()

    def _poll(self, timeout: float, events: list) -> None:
        """One wait on the sockets, what it found read and handed over (``events``
        comes back empty)."""
        try:
            ready = self._selector.select(timeout)
        except OSError as exc:
            if exc.errno != errno.EBADF:
                raise
            self._drop_closed()  # a socket closed without remove(): select(2) refuses it
            return
        if not ready:
            return
        with self._lock:
            for key, _ in ready:
                if key.fd == self._wake_read:
                    os.read(self._wake_read, 64)
                    continue
                drain = self._sources.get(key.fd)
                if drain is not None:
                    self._read(key.fd, drain, events)
        if events:
            self.runtime.post_many(events)
            events.clear()

    def _drop_closed(self) -> None:
        """Read the sources whose sockets closed no more (as a closed socket leaves an
        epoll set by itself)."""
        with self._lock:
            for fd in list(self._sources):
                try:
                    os.fstat(fd)
                except OSError:
                    self._forget(fd)

    def _close(self) -> None:
        with self._lock:
            self._closed = True
            self._sources.clear()
            self._selector.close()
            os.close(self._wake_read)
            os.close(self._wake_write)
        with _readers_lock:
            if _readers.get(self.runtime) is self:
                del _readers[self.runtime]

    def _read(self, fd: int, drain: Drain, events: list) -> None:
        try:
            drain(events)
        except (OSError, ValueError):  # its socket closed under it, or failed
            if not self.runtime.stop.is_set():
                raise
            # The run is over and its buses are closing: read it no more.
            self._forget(fd)


def socket_reader(runtime: Runtime) -> SocketReader:
    """The runtime's socket reader, made on first use: one per process."""
    with _readers_lock:
        reader = _readers.get(runtime)
        if reader is None:
            reader = _readers[runtime] = SocketReader(runtime)
        return reader


def claim_socket_reader(runtime: Runtime) -> SocketReader | None:
    """The runtime's socket reader, claimed by the calling thread (``SocketReader.claim``),
    if the process reads any socket with it; else None."""
    with _readers_lock:
        reader = _readers.get(runtime)
    if reader is None:
        return None
    reader.claim()
    return reader


def unread(runtime: Runtime, fd: int) -> None:
    """Stop reading socket ``fd``, if the runtime's socket reader reads it (before
    the socket closes)."""
    with _readers_lock:
        reader = _readers.get(runtime)
    if reader is not None:
        reader.remove(fd)


def bus_fileno(interface: str, bus: can.BusABC) -> int | None:
    """The socket a bus of this interface reads its frames from, if the socket reader
    may wait on it (module docstring), else None."""
    if interface not in SELECTABLE_INTERFACES:
        return None
    try:
        fd = bus.fileno()
    except (NotImplementedError, OSError):
        return None
    return fd if fd >= 0 else None


def read_can_bus(runtime: Runtime, bus: can.BusABC, fd: int) -> bool:
    """Post the frames of ``bus`` (socket ``fd``) from the runtime's socket reader;
    False if it has ended.

    Each wake reads until the socket is empty: ``BusABC.recv``'s own steps, the
    interface's ``_recv_internal`` (one frame from the socket; None once it has
    none, or for a frame it drops itself, after which the socket, still readable,
    wakes the reader again at once) and the bus's filters, without its timeout,
    where ``recv(timeout=0)`` would stop at the first frame the filters drop (on
    udp_multicast, each of the bus's own frames, which IP multicast loops back)."""
    recv = bus._recv_internal
    matches = bus._matches_filters

    def drain(events: list) -> None:
        while True:
            try:
                msg, filtered = recv(timeout=0)
            except can.CanError as exc:
                _receive_error(runtime, exc)
                return
            if msg is None:
                return
            if filtered or matches(msg):
                events.append(("can", "", msg))

    return socket_reader(runtime).add(fd, drain)


def read_frames(
    runtime: Runtime, bus, data_events: bool = False, stamped_ids: Collection[int] = ()
) -> bool:
    """Post the frames of a bus that reads whole datagrams of them (``udp_loopback``:
    ``read_datagrams``) from the runtime's socket reader; False if it has ended.

    As on Zenoh (``isp_hil.runtime.transport.can_bus.open_can_bus``), with
    ``data_events`` a datagram of classic data frames with 11-bit identifiers is one
    ``("can_data", "", [(identifier, data), ...])`` event, with no ``can.Message``
    made, unless it holds a frame with one of ``stamped_ids``; any other datagram
    comes as its frames' ``("can", "", message)`` events. The senders applied this
    bus's filters already."""
    read, data_of, messages_of = bus.read_datagrams, bus.data_of, bus.messages_of
    stamped = frozenset(stamped_ids)

    def drain(events: list) -> None:
        try:
            datagrams = read()
        except can.CanError as exc:
            _receive_error(runtime, exc)
            return
        for datagram in datagrams:
            pairs = data_of(datagram, stamped) if data_events else None
            if pairs is not None:
                events.append(("can_data", "", pairs))
            else:
                events.extend(("can", "", m) for m in messages_of(datagram))

    return socket_reader(runtime).add(bus.fileno(), drain)


def _receive_error(runtime: Runtime, exc: can.CanError) -> None:
    """A bus that failed to read: counted and logged, or, once the run is closing its
    buses, an OSError, on which the reader drops the bus."""
    if runtime.stop.is_set():
        raise OSError(str(exc)) from exc
    runtime.count("can_errors")
    runtime.warn("CAN receive error", error=str(exc))


def read_udp_link(runtime: Runtime, link: UdpLink) -> bool:
    """Post the datagrams of a UDP MAVLink link from the runtime's socket reader, one
    event each; False if it has ended."""
    read = link.read_datagram

    def drain(events: list) -> None:
        try:
            data = read()
        except OSError as exc:
            if runtime.stop.is_set():
                raise
            runtime.count("mavlink_errors")
            runtime.warn("MAVLink read error", error=str(exc))
            return
        if data:
            events.append(("mavlink", "", data))

    return socket_reader(runtime).add(link.fileno(), drain)
