"""A CAN channel between the processes of one host over loopback UDP, as the
python-can interface ``udp_loopback``: for the drives and the controller of a
real-time run on one host, where a datagram reaches the other process sooner
than a Zenoh sample does, and the cycle waits for three in a row: SYNC, the
TPDOs, the RPDOs (README, Known limits).

::

    bus = can.Bus(interface="udp_loopback", channel="/dev/shm/isp-hil-can0")

The channel is a directory, the channel's member list. Each bus binds a UDP
socket on 127.0.0.1 and lists itself there as a file, ``<port>.member``, that
holds its process id and its receive filters. A sender reads the list again
whenever the directory changes (one ``stat`` per send), and sends each frame to
every other member whose filters pass it, as SocketCAN applies a socket's
filters in the kernel: a receiver wakes only for its own frames. The frames a
thread sends inside ``with bus.burst():`` go to each member as one datagram, a
burst (``bus_schemas.can_frame.encode_burst``), as CAN-over-Ethernet gateways
pack several frames per datagram; a frame sent alone is a burst of one. A
member whose process is gone is dropped from the list (its file removed) at the
next read of it.

No multicast, no network device, nothing outside loopback; unlike python-can's
``udp_multicast`` each receiver gets only the frames its filters pass, and
unlike a Unix datagram socket (at most ``net.unix.max_dgram_qlen`` datagrams
queued, 10 by default) a UDP socket queues what its receive buffer holds.

Like SocketCAN, a bus does not receive its own frames unless
``receive_own_messages=True``. A datagram that is not a valid burst is counted in
``rejected_frames`` and logged (rate-limited), never raised. A datagram that came
to a full receive buffer is lost, as a frame is to a full CAN controller's FIFO:
the kernel counts it (``dropped_receives``), and a send the sender's kernel
refused is counted in ``dropped_sends`` and logged. ``sent_frames`` counts the
frames sent, once each whatever the number of receivers.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can
from can import CanProtocol

from bus_schemas import can_frame
from isp_hil.runtime.ratelimit import RateLimit
from isp_hil.runtime.transport.held_burst import HeldBurst

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
MEMBER_SUFFIX = ".member"
#: Receive buffer asked for: a few hundred bursts, seconds of a 1 kHz cycle.
RCVBUF_BYTES = 1 << 20
#: How long after its last change the member list is taken as it stands.
SETTLED_NS = 50_000_000


#: Whether a member takes a frame: ``receives(can_id, extended)``.
Receives = Callable[[int, bool], bool]


def _receives(filters: list[dict] | None) -> Receives | None:
    """The test a sender applies to a member's frames, from its python-can filters:
    ``(can_id, extended) -> bool``; None for a member without filters (every frame)."""
    if not filters:
        return None
    if all(_names_one_id(f) for f in filters):  # a set lookup
        ids = frozenset((f["can_id"], f["extended"]) for f in filters)
        return lambda can_id, extended: (can_id, extended) in ids
    masks = [(f["can_id"], f["can_mask"], f.get("extended")) for f in filters]

    def passes(can_id: int, extended: bool) -> bool:  # python-can's own rule
        for want, mask, ext in masks:
            if (ext is None or ext == extended) and (can_id ^ want) & mask == 0:
                return True
        return False

    return passes


def _names_one_id(f: dict) -> bool:
    extended = f.get("extended")
    full = 0x1FFFFFFF if extended else 0x7FF
    return extended is not None and f["can_mask"] & full == full


class _Member:
    __slots__ = ("address", "receives")

    def __init__(self, address: tuple[str, int], receives: Receives | None) -> None:
        self.address = address
        self.receives = receives


class UdpLoopbackBus(can.BusABC):
    """python-can bus on a CAN channel between processes of one host (module docstring)."""

    def __init__(
        self,
        channel: Any = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        if not channel or not os.path.isabs(str(channel)):
            raise can.CanInitializationError(
                f"udp_loopback: the channel is its member directory's absolute path, "
                f"got {channel!r}"
            )
        self._dir = str(channel)
        try:
            os.makedirs(self._dir, mode=0o700, exist_ok=True)
        except OSError as exc:
            raise can.CanInitializationError(f"udp_loopback: {self._dir}: {exc}") from exc
        self.receive_own_messages = bool(receive_own_messages)
        self._can_protocol = CanProtocol.CAN_20
        self._sender = secrets.randbits(64) | 1
        self._local = threading.local()
        self._send_lock = threading.Lock()
        self._bad_log = RateLimit(5.0)
        self._members: list[_Member] = []
        self._members_seen = -1  # the directory's mtime when last read
        self._pending: deque[can.Message] = deque()
        self._closed = False
        self.sent_frames = 0
        self.received_frames = 0
        self.rejected_frames = 0
        self.dropped_sends = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            self._sock.bind((HOST, 0))
            self._sock.setblocking(False)
        except OSError as exc:
            self._sock.close()
            raise can.CanInitializationError(f"udp_loopback: {exc}") from exc
        self.port = self._sock.getsockname()[1]
        self._member_path = os.path.join(self._dir, f"{self.port}{MEMBER_SUFFIX}")
        self.channel_info = f"udp_loopback CAN channel {self._dir} (port {self.port})"
        super().__init__(channel=self._dir, can_filters=can_filters, **kwargs)

    # --- membership ---

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """The filters go in the member file, for the senders to apply (python-can's
        ``set_filters`` lands here too); ``recv`` checks them again."""
        self._filters = filters or None
        _receives(self._filters)  # a bad filter raises here, not at a sender
        record = {"pid": os.getpid(), "filters": self._filters}
        tmp = f"{self._member_path}.tmp"
        with open(tmp, "w") as f:
            json.dump(record, f)
        os.replace(tmp, self._member_path)  # a reader sees the whole file or none

    def _read_members(self) -> list[_Member]:
        """The members to send to: read again when the directory changed."""
        try:
            mtime = os.stat(self._dir).st_mtime_ns
        except OSError as exc:
            raise can.CanOperationError(f"udp_loopback channel {self._dir}: {exc}") from exc
        if mtime == self._members_seen:
            return self._members
        # A directory's time has the kernel's coarse clock: two changes within one tick
        # leave one time. So a list read soon after a change is read again next time.
        settled = time.time_ns() - mtime > SETTLED_NS
        members = []
        for entry in os.scandir(self._dir):
            if not entry.name.endswith(MEMBER_SUFFIX):
                continue
            try:
                port = int(entry.name[: -len(MEMBER_SUFFIX)])
                with open(entry.path) as f:
                    record = json.load(f)
                pid = int(record["pid"])
                receives = _receives(record["filters"])
            except (OSError, ValueError, KeyError, TypeError) as exc:
                self._bad_log.warning(
                    log, "udp_loopback %s: member %s left out: %s", self._dir, entry.name, exc
                )
                continue
            if port == self.port:
                if not self.receive_own_messages:
                    continue
            elif not _alive(pid):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)  # a member that died without leaving
                continue
            members.append(_Member((HOST, port), receives))
        self._members, self._members_seen = members, mtime if settled else -1
        return members

    # --- sending ---

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the channel; ``ValueError`` for a frame no controller would send."""
        self._check_open()
        if msg.is_fd:
            raise can.CanOperationError("CAN FD frame on a classic udp_loopback channel")
        payload = can_frame.encode(msg, sender=self._sender, timestamp=time.time())
        self._hold_or_send([(msg.arbitration_id, msg.is_extended_id, payload)])

    def send_frame(self, can_id: int, data: bytes) -> None:
        """``send`` of a classic data frame with an 11-bit identifier, given as its
        identifier and data, with no ``can.Message`` made."""
        self._check_open()
        payload = can_frame.encode_standard(can_id, data, self._sender, time.time())
        self._hold_or_send([(can_id, False, payload)])

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """``send_frame`` of each ``(identifier, data)``, in order, stamped with one time."""
        self._check_open()
        now, encode, sender = time.time(), can_frame.encode_standard, self._sender
        self._hold_or_send([(i, False, encode(i, data, sender, now)) for i, data in frames])

    def burst(self) -> contextlib.AbstractContextManager[None]:
        """A context in which the frames this thread sends are held, and sent at its end
        in send order, one datagram to each receiver (a burst inside a burst joins it)."""
        return HeldBurst(self)

    def _hold_or_send(self, frames: list[tuple[int, bool, bytes]]) -> None:
        held = getattr(self._local, "held", None)
        if held is not None:  # in a burst: they go out at its end
            held.extend(frames)
        else:
            self._send_held(frames)

    def _send_held(self, held: list[tuple[int, bool, bytes]]) -> None:
        """Each member the frames its filters pass, as bursts of up to 255."""
        self._check_open()
        with self._send_lock:
            sendto = self._sock.sendto
            for member in self._read_members():
                receives = member.receives
                frames = [p for i, x, p in held if receives is None or receives(i, x)]
                for start in range(0, len(frames), can_frame.MAX_BURST):
                    burst = can_frame.encode_burst(frames[start : start + can_frame.MAX_BURST])
                    try:
                        sendto(burst, member.address)
                    except OSError as exc:  # its receive buffer full: lost, as on a bus
                        self.dropped_sends += 1
                        self._bad_log.warning(
                            log,
                            "udp_loopback %s: send to port %d failed: %s",
                            self._dir,
                            member.address[1],
                            exc,
                        )
            self.sent_frames += len(held)

    # --- receiving ---

    def fileno(self) -> int:
        return self._sock.fileno()

    def read_datagrams(self) -> list[bytes]:
        """Every datagram that waits in the socket, in order, without blocking: each a
        burst (:meth:`messages_of` decodes one)."""
        datagrams: list[bytes] = []
        recv = self._sock.recv
        while True:
            try:
                datagrams.append(recv(65535))
            except BlockingIOError:
                return datagrams
            except InterruptedError:
                continue
            except OSError as exc:
                raise can.CanOperationError(f"udp_loopback {self._dir}: {exc}") from exc

    def read_ready(self) -> list[can.Message]:
        """Every frame that waits in the socket, in order, without blocking."""
        msgs: list[can.Message] = []
        for datagram in self.read_datagrams():
            msgs += self.messages_of(datagram)
        return msgs

    def data_of(
        self, datagram: bytes, stamped_ids: frozenset[int]
    ) -> list[tuple[int, bytes]] | None:
        """The ``(identifier, data)`` pairs of a datagram of classic data frames with
        11-bit identifiers, counted, with no ``can.Message`` made; None for any other
        datagram, or one holding a frame of ``stamped_ids`` (its receiver reads their
        timestamps): :meth:`messages_of` takes those."""
        frames = can_frame.split_burst_data(datagram)
        if frames is None or not stamped_ids.isdisjoint([i for i, _, _ in frames]):
            return None
        self.received_frames += len(frames)
        return [(i, data) for i, _, data in frames]

    def messages_of(self, datagram: bytes) -> list[can.Message]:
        """The frames of a datagram, counted; none, counted and logged, if it is not a
        valid burst."""
        try:
            frames = can_frame.split_burst(datagram)
        except can_frame.CanFrameError as exc:
            self.reject(str(exc), datagram)
            return []
        msgs = []
        for frame in frames:
            msg, sender = can_frame.decode_with_sender(frame, channel=self._dir)
            if sender == self._sender:
                msg.is_rx = False
            msgs.append(msg)
        self.received_frames += len(msgs)
        return msgs

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            self._pending.extend(self.read_ready())
            if self._pending:
                break
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return None, False
            select.select([self._sock], [], [], wait)
        return self._pending.popleft(), False  # the filters again: a sender's list may lag

    @property
    def dropped_receives(self) -> int:
        """Datagrams the kernel dropped for this bus, its receive buffer full (the
        ``drops`` column of its socket in /proc/net/udp); 0 where that is not known."""
        local = (
            f"{socket.htonl(0x7F000001):08X}:{self.port:04X}"  # 127.0.0.1, as the kernel prints it
        )
        try:
            with open("/proc/net/udp") as f:
                for line in f:
                    fields = line.split()
                    if len(fields) > 12 and fields[1] == local:
                        return int(fields[12])
        except (OSError, ValueError):
            pass
        return 0

    def reject(self, reason: str, payload: bytes) -> None:
        """Count and log (rate-limited) a datagram that is not a valid burst."""
        self.rejected_frames += 1
        self._bad_log.warning(
            log,
            "udp_loopback %s: rejected datagram (%d so far): %s [%s]",
            self._dir,
            self.rejected_frames,
            reason,
            payload[:32].hex(),
        )

    def _check_open(self) -> None:
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            os.unlink(self._member_path)
        self._sock.close()
        super().shutdown()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
