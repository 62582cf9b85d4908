"""Carriers of raw MAVLink bytes behind one small interface.

``open_link(url)`` returns a ``MavlinkLink``: ``write(data)`` sends bytes,
``read(timeout)`` returns whatever bytes arrived (b"" if none), ``close()``.
Like python-can's ``BusABC``: the base class does the shared work (closed
checks, argument checks, context manager) and a backend implements ``_write``,
``_read`` and ``_close``; backends are found by URL scheme in one table.

URL forms:

- ``zenoh:<name>``: raw bytes on the Zenoh key ``keys.mavlink_bytes(name)``,
  through a session passed in or one opened here by
  ``zenoh_session.open_session`` (client mode, multicast scouting off, explicit
  endpoints). Both ends publish and subscribe on the
  one key, and a link hears only other sessions (``Locality.REMOTE``), so the
  two ends must be on different sessions, as they are in two processes.
- ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT`` (send to): pymavlink's
  ``mavutil.mavlink_connection``, read one datagram per ``recvfrom``
  (``UdpLink``, which a socket reader can also wait on with other sockets). A
  ``udpin`` link answers the peers it has heard from; until then its writes go
  nowhere.
- serial: ``serial:/dev/ttyS1:57600``, ``/dev/ttyUSB0,115200``, ``/dev/ttyUSB0``
  (115200 baud), ``COM3,57600``: pymavlink's ``mavutil.mavserial`` (the class
  ``mavlink_connection`` would pick, called directly because
  ``mavlink_connection`` takes any device name with a ``:`` for a UDP address,
  and /dev/serial/by-path names have them). Needs pyserial.

A real serial or UDP INS is thus reached by changing the URL only.
"""

from __future__ import annotations

import queue
import re
import select
import socket
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from bus_schemas import keys

if TYPE_CHECKING:
    import zenoh

DEFAULT_ZENOH_CONNECT = ("tcp/127.0.0.1:7447",)
DEFAULT_BAUD = 115200
_MAX_READ_BYTES = 1 << 16  # one read() returns at most about this much
_LINK_NAME = re.compile(r"[A-Za-z0-9_.-]+")
_HOST_PORT = re.compile(r"(?P<host>[^:]+):(?P<port>\d+)")
_SERIAL_DEVICE = re.compile(r"(/dev/|COM\d)")

URL_FORMS = (
    "zenoh:<name>",
    "udpin:HOST:PORT",
    "udpout:HOST:PORT",
    "serial:DEVICE[:BAUD]",
    "/dev/DEVICE[,BAUD]",
    "COMn[,BAUD]",
)


class LinkError(OSError):
    """A link could not be opened (port, device or Zenoh router unreachable)."""


class MavlinkLink(ABC):
    """A carrier of raw MAVLink bytes, in both directions."""

    def __init__(self, url: str):
        self.url = url
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def write(self, data: bytes) -> None:
        """Send bytes (any number of whole or partial packets)."""
        self._check_open()
        if data:
            self._write(bytes(data))

    def read(self, timeout: float | None = 0.0) -> bytes:
        """Bytes that arrived: wait up to ``timeout`` s for the first (None: forever)."""
        self._check_open()
        if timeout is not None and timeout < 0:
            raise ValueError(f"timeout must be >= 0 or None, got {timeout}")
        return self._read(timeout)

    def close(self) -> None:
        """Release the link; closing twice is fine."""
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.url!r} {state}>"

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"link {self.url!r} is closed")

    @abstractmethod
    def _write(self, data: bytes) -> None: ...

    @abstractmethod
    def _read(self, timeout: float | None) -> bytes: ...

    @abstractmethod
    def _close(self) -> None: ...


class ZenohLink(MavlinkLink):
    """Raw MAVLink bytes on one Zenoh key. The subscriber callback queues them for
    ``read``, or, after :meth:`deliver_to`, hands them over directly."""

    def __init__(self, url: str, name: str, session: zenoh.Session, owns_session: bool):
        import zenoh

        from isp_hil.runtime.transport.zenoh_session import on_zenoh_thread

        super().__init__(url)
        self.name = name
        self.key = keys.mavlink_bytes(name)
        self._session = session
        self._owns_session = owns_session
        self._queue: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._on_receive: Callable[[bytes], None] | None = None
        # BLOCK: a MAVLink stream has no retransmission, so a dropped chunk is a
        # lost sample; at INS rates the link is far from full.
        self._pub = session.declare_publisher(
            self.key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        self._sub = session.declare_subscriber(
            self.key, on_zenoh_thread(self._on_sample), allowed_origin=zenoh.Locality.REMOTE
        )

    def deliver_to(self, on_receive: Callable[[bytes], None]) -> None:
        """Give every chunk received from now on to ``on_receive``, on Zenoh's thread,
        instead of queueing it for ``read`` (for an event loop of one's own, as the
        ``zenoh`` CAN bus's ``on_receive``); what is queued goes first."""
        while True:
            try:
                on_receive(self._queue.get_nowait())
            except queue.Empty:
                break
        self._on_receive = on_receive

    def _on_sample(self, sample: zenoh.Sample) -> None:
        on_receive = self._on_receive
        if on_receive is not None:
            on_receive(sample.payload.to_bytes())
        else:
            self._queue.put(sample.payload.to_bytes())

    def _write(self, data: bytes) -> None:
        self._pub.put(data)

    def _read(self, timeout: float | None) -> bytes:
        try:
            first = self._queue.get(block=timeout != 0, timeout=timeout or None)
        except queue.Empty:
            return b""
        chunks = [first]
        size = len(first)
        while size < _MAX_READ_BYTES:
            try:
                chunk = self._queue.get_nowait()
            except queue.Empty:
                break
            chunks.append(chunk)
            size += len(chunk)
        return b"".join(chunks)

    def _close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()
        if self._owns_session:
            self._session.close()


class PymavlinkLink(MavlinkLink):
    """A pymavlink ``mavfile`` (UDP socket or serial port), used for its raw write/recv."""

    def __init__(self, url: str, conn):
        super().__init__(url)
        self._conn = conn

    def _write(self, data: bytes) -> None:
        self._conn.write(data)

    def _read(self, timeout: float | None) -> bytes:
        data = self._drain()
        if data or timeout == 0:
            return data
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = 1.0 if deadline is None else max(0.0, deadline - time.monotonic())
            self._conn.select(wait)
            data = self._drain()
            if data or (deadline is not None and time.monotonic() >= deadline):
                return data

    def _drain(self) -> bytes:
        chunks = []
        size = 0
        while size < _MAX_READ_BYTES:
            chunk = self._conn.recv(_MAX_READ_BYTES - size)
            if not chunk:  # mavudp returns "" (a str) when nothing is waiting
                break
            chunks.append(bytes(chunk))
            size += len(chunk)
        return b"".join(chunks)

    def _close(self) -> None:
        self._conn.close()


class UdpLink(PymavlinkLink):
    """A pymavlink ``mavudp`` (``udpin``/``udpout``) read one datagram per
    ``recvfrom``: its socket is waited on first, so no read ends in EAGAIN, and
    ``fileno``/``read_datagram`` let a process's socket reader
    (``isp_hil.runtime.transport.socket_reader``) wait on it with its others.
    pymavlink still opens, writes and keeps the peers (its ``recv``)."""

    def __init__(self, url: str, conn):
        super().__init__(url, conn)
        self._sock = conn.port
        self._recv = conn.recv  # one recvfrom; records the peer a udpin link answers

    def fileno(self) -> int:
        """The UDP socket, for a selector."""
        return self._sock.fileno()

    def read_datagram(self) -> bytes:
        """One datagram, for a socket a selector found readable (else b""): one
        ``recvfrom``, b"" too if what was ready was an ICMP error, not a datagram."""
        return self._recv() or b""  # mavudp gives "" for no datagram

    def _read(self, timeout: float | None) -> bytes:
        deadline = None if timeout is None else time.monotonic() + timeout
        chunks = []
        size = 0
        wait = timeout
        while size < _MAX_READ_BYTES and select.select((self._sock,), (), (), wait)[0]:
            chunk = self._recv()
            if chunk:
                chunks.append(chunk)
                size += len(chunk)
            if chunks:  # the first came: take what else waits, without waiting
                wait = 0.0
            elif deadline is not None:  # an ICMP error, no datagram: wait on
                wait = max(0.0, deadline - time.monotonic())
        return b"".join(chunks)


def open_link(
    url: str,
    *,
    session: zenoh.Session | None = None,
    zenoh_connect: Sequence[str] = DEFAULT_ZENOH_CONNECT,
    zenoh_mode: str = "client",
) -> MavlinkLink:
    """Open the MAVLink link that ``url`` names (forms in the module docstring).

    ``session``: an open Zenoh session for ``zenoh:`` links (it stays open on
    close); without one, the link opens its own with ``zenoh_mode`` and
    ``zenoh_connect`` endpoints and closes it on close. Raises ValueError for a
    malformed or unknown URL, LinkError if the port, device or router cannot be
    reached.
    """
    if not isinstance(url, str) or not url:
        raise ValueError(f"MAVLink link URL must be a non-empty string, got {url!r}")
    if _SERIAL_DEVICE.match(url):
        return _open_serial(url, url)
    scheme, sep, rest = url.partition(":")
    opener = _OPENERS.get(scheme) if sep else None
    if opener is None:
        raise ValueError(
            f"unknown MAVLink link URL {url!r}: expected one of {', '.join(URL_FORMS)}"
        )
    return opener(url, rest, session=session, zenoh_connect=zenoh_connect, zenoh_mode=zenoh_mode)


def _open_zenoh(url: str, name: str, *, session, zenoh_connect, zenoh_mode, **_) -> ZenohLink:
    if not _LINK_NAME.fullmatch(name):
        raise ValueError(f"bad Zenoh link name in {url!r}: use letters, digits, '_', '.', '-'")
    if session is not None:
        return ZenohLink(url, name, session, owns_session=False)
    from isp_hil.runtime.transport.zenoh_session import (
        ZenohConfigError,
        ZenohSessionError,
        open_session,
    )

    if zenoh_mode not in ("client", "peer"):
        raise ValueError(f"zenoh mode must be client or peer, got {zenoh_mode!r}")
    try:
        own = open_session(zenoh_mode, zenoh_connect, [])
    except ZenohConfigError:
        raise  # a bad endpoint: a ValueError, as a bad URL is
    except ZenohSessionError as exc:
        raise LinkError(
            f"cannot open Zenoh session for {url!r} ({zenoh_mode} mode, "
            f"connect {list(zenoh_connect)}): {exc}"
        ) from exc
    try:
        return ZenohLink(url, name, own, owns_session=True)
    except Exception:
        own.close()
        raise


def _open_udp(url: str, rest: str, **_) -> UdpLink:
    m = _HOST_PORT.fullmatch(rest)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"bad UDP address in {url!r}: expected HOST:PORT, PORT in 1..65535")
    from pymavlink import mavutil

    try:
        if url.startswith("udpin:"):
            _check_udp_port_free(m["host"], int(m["port"]))
        conn = mavutil.mavlink_connection(url, autoreconnect=False)
    except OSError as exc:
        raise LinkError(f"cannot open {url!r}: {exc}") from exc
    return UdpLink(url, conn)


def _check_udp_port_free(host: str, port: int) -> None:
    """Raise OSError if the port is taken, even by a socket with SO_REUSEADDR.

    pymavlink binds udpin sockets with SO_REUSEADDR, so on Linux a second udpin
    on the same port opens without error and silently takes the datagrams from
    the first. A probe bound without the option fails instead.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((host, port))


def _open_serial_url(url: str, rest: str, **_) -> PymavlinkLink:
    return _open_serial(url, rest, sep=":")


def _open_serial(url: str, spec: str, sep: str = ",") -> PymavlinkLink:
    device, baud = spec, DEFAULT_BAUD
    head, found, tail = spec.rpartition(sep)
    if found and tail.isdigit():
        device, baud = head, int(tail)
    elif found and sep == ",":
        raise ValueError(f"bad baud rate in {url!r}: {tail!r}")
    if not device or baud <= 0:
        raise ValueError(f"bad serial link {url!r}: expected DEVICE and a baud rate > 0")
    from pymavlink import mavutil

    try:
        import serial  # noqa: F401 - pyserial, which mavserial needs
    except ImportError as exc:
        raise LinkError(f"serial link {url!r} needs pyserial: pip install pyserial") from exc
    try:
        conn = mavutil.mavserial(device, baud=baud, autoreconnect=False)
    except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
        raise LinkError(f"cannot open serial port {device!r} for {url!r}: {exc}") from exc
    return PymavlinkLink(url, conn)


#: URL scheme -> opener(url, rest_of_url, **options).
_OPENERS: dict[str, Callable[..., MavlinkLink]] = {
    "zenoh": _open_zenoh,
    "udpin": _open_udp,
    "udpout": _open_udp,
    "serial": _open_serial_url,
}
