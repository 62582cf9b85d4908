"""A CAN channel carried over Zenoh, as the python-can interface ``zenoh``.

::

    bus = can.Bus(interface="zenoh", channel="can0")   # ISP_HIL_ZENOH or tcp/127.0.0.1:7447
    bus.send(can.Message(arbitration_id=0x601, is_extended_id=False, data=b"\\x40\\x00\\x10\\x00"))
    msg = bus.recv(1.0)

    python -m can.logger -i zenoh -c can0 -f out.asc
    python -m can.viewer -i zenoh -c can0
    python -m can.player -i zenoh -c can0 file.asc

Every bus on a channel publishes each frame on the key of its identifier,
``bus_schemas.keys.can_frame(channel, id)`` (``isp/v1/can/can0/181``; layout:
``bus_schemas.can_frame``), and receives the frames of every other bus on that
channel that its filters pass, in the order each sender sent them. The frames a
thread sends inside ``with bus.burst():`` go out at its end as one sample, a
burst, on one of the channel's burst keys ``bus_schemas.keys.can_burst(channel,
way)`` (every sender's; layout: ``can_frame.encode_burst``):
``isp/v1/can/can0/burst-to-devices`` when its frames all go to the devices
(NMT, SYNC, RPDOs, SDO requests), ``burst-from-devices`` when they all come from
them (EMCY, TPDOs, SDO responses), else ``isp/v1/can/can0/burst``. So Zenoh
routes a drive's TPDOs to the master and not to the other drives, as
CAN-over-Ethernet gateways pack several frames per datagram: Zenoh's and the
receivers' cost is per sample, not per frame. A receiver takes a burst as its
frames, in order, each as if it had come on its own key (filters included), so
nothing above the python-can interface sees a burst. Like python-can's ``virtual``
bus and SocketCAN, a bus does not receive its own frames unless
``receive_own_messages=True``: each bus stamps its frames with a random
non-zero sender id, so this works even for buses that share one Zenoh session.
A bus on its own session publishes to other sessions only and hands its own
frames back itself; a bus on a shared session publishes to every subscriber
(other buses and recorders in that session too) and drops its own by sender
id. Frames of one sender arrive in order; there is no global order between
senders (a bus's own frames come back before earlier frames of others).

Keyword arguments (besides python-can's ``channel``, ``can_filters``,
``receive_own_messages``):

- ``session``: an open Zenoh session to share (left open at shutdown);
  otherwise the bus opens its own with ``zenoh_session.open_session``.
- ``connect``: endpoint list or comma-separated string (default
  ``ISP_HIL_ZENOH``, else ``tcp/127.0.0.1:7447``); ``mode``: ``client``
  (default ``ISP_HIL_ZENOH_MODE``), ``peer`` or ``router``; ``listen``.
- ``preserve_timestamps``: send ``msg.timestamp`` instead of the time of
  ``send`` (for bridges and replays); received frames carry the sender's timestamp.
- ``fd``: CAN FD channel; a classic bus refuses to send FD frames and drops
  received ones (counted in ``rejected_frames``).
- ``rx_queue_size``: frames held for ``recv`` before new ones are dropped and
  counted in ``overrun_frames`` (0: unbounded).
- ``on_receive``: a callable given each received frame instead of queueing it
  for ``recv`` (as a python-can Listener would be, minus the Notifier thread),
  for services that merge CAN frames into an event loop of their own;
  ``on_receive_many``: with it, a callable given the frames of a burst that pass
  the filters as one list, in order (one call a burst instead of one a frame);
  ``on_receive_data``: with it and exact filters, a callable given such a burst as
  ``(identifier, data)`` pairs when it holds classic data frames with 11-bit
  identifiers only (nearly every burst: PDOs, SYNC, heartbeats), with no
  ``can.Message`` made; other bursts still come as messages, and so does a burst
  holding a frame whose identifier is in ``stamped_ids`` (a receiver that reads
  those frames' timestamps, which pairs do not carry).
- ``co_located`` (default True; with ``session`` only): whether other
  subscribers on the shared session may listen on the channel (a group's other
  services). False: the bus publishes to remote sessions only and loops its own
  frames back itself, as on a session of its own, which spares Zenoh delivering
  each frame it sends back to it (a service alone in its process).
- ``bursts`` (default True): ``burst()`` packs the frames sent inside it into one
  sample, and a bus with exact filters also subscribes to the burst keys that can
  carry its frames: the plain one, and the way's of each way its identifiers go
  (every burst key, one subscription, when they go both). False: ``burst()`` does
  nothing (each frame goes out at once) and a bus with exact filters does not
  subscribe to the burst keys (a secured run's routers check
  each identifier's key, and cannot see inside a burst:
  ``isp_hil.runtime.transport.can_bus``); one on the whole channel still takes
  the bursts that come.

``can_filters`` are applied natively: a bus whose filters each name one
identifier (full mask, ``extended`` given) subscribes to those identifiers'
keys only, so Zenoh never delivers the other frames (and to the burst keys,
whose frames it checks against the filters itself); with any other filter it
subscribes to the whole channel, bursts included, and checks the filters in its
callback.

Other arguments python-can's tools pass (``bitrate``, ``data_bitrate``,
``timing``, ``single_handle``...) mean nothing here and are ignored.
Payloads on the key that are not valid frames, and bursts that are not valid
bursts (a malformed burst is dropped whole), are counted in ``rejected_frames``
and logged (rate-limited), never raised to the user.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import secrets
import struct
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from typing import Any

import can
import zenoh
from can import BusState, CanProtocol

from bus_schemas import can_frame, keys
from isp_hil.runtime.ratelimit import RateLimit
from isp_hil.runtime.transport.held_burst import HeldBurst
from isp_hil.runtime.transport.zenoh_session import (
    EndpointsLike,
    ZenohConfigError,
    ZenohSessionError,
    default_connect,
    default_mode,
    on_zenoh_thread,
    open_session,
    parse_endpoints,
)

log = logging.getLogger(__name__)

DEFAULT_CHANNEL = "can0"
DEFAULT_RX_QUEUE_SIZE = 65536
#: Arguments python-can's tools and config files may pass that have no meaning on Zenoh.
IGNORED_KWARGS = ("bitrate", "data_bitrate", "timing", "single_handle", "app_name", "serial")
_FORBIDDEN_IN_CHANNEL = set("/*$?#") | {" ", "\t", "\n"}
_CLOSED = object()
#: (flags, arbitration_id) of a frame payload's header, to filter a burst's frames.
_FLAGS_ID = struct.Struct("<xBxI")
#: An identifier's bit in ``_exact_ids`` for "extended" (above every 29-bit id): the
#: frame's FLAG_EXTENDED shifted there.
_EXTENDED_SHIFT = 31
_EXTENDED_BIT = can_frame.FLAG_EXTENDED << _EXTENDED_SHIFT
assert _EXTENDED_BIT > can_frame.MAX_EXTENDED_ID
_NO_BURST = contextlib.nullcontext()


def channel_name(channel: Any) -> str:
    """The channel as a Zenoh key chunk (python-can may hand over an int)."""
    if channel is None:
        return DEFAULT_CHANNEL
    if isinstance(channel, bool) or not isinstance(channel, (str, int)):
        raise ValueError(f"Zenoh CAN channel must be a name such as 'can0', got {channel!r}")
    name = str(channel).strip()
    if not name or _FORBIDDEN_IN_CHANNEL & set(name):
        raise ValueError(
            f"bad Zenoh CAN channel {channel!r}: a non-empty name without '/', '*', '$', '?', "
            "'#' or spaces"
        )
    return name


def _filter_keys(channel: str, filters: can.typechecking.CanFilters | None) -> list[str]:
    """The key expressions that carry every frame some filter passes."""
    if not filters:
        return [keys.can_frames_all(channel)]
    out: list[str] = []
    for f in filters:
        extended = f.get("extended")
        full = can_frame.MAX_EXTENDED_ID if extended else can_frame.MAX_STANDARD_ID
        if extended is None or f["can_mask"] & full != full:
            return [keys.can_frames_all(channel)]
        key = keys.can_frame(channel, f["can_id"] & full, bool(extended))
        if key not in out:
            out.append(key)
    return out


def _exact_ids(filters: can.typechecking.CanFilters) -> frozenset[int]:
    """The identifiers exact filters pass, as ``id | _EXTENDED_BIT if extended``: the
    keys ``_filter_keys`` subscribes to, for the frames of a burst."""
    out = set()
    for f in filters:
        full = can_frame.MAX_EXTENDED_ID if f["extended"] else can_frame.MAX_STANDARD_ID
        out.add(f["can_id"] & full | (_EXTENDED_BIT if f["extended"] else 0))
    return frozenset(out)


class ZenohCanBus(can.BusABC):
    """python-can bus on a CAN channel carried over Zenoh (interface name ``zenoh``)."""

    def __init__(
        self,
        channel: Any = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        *,
        session: zenoh.Session | None = None,
        connect: EndpointsLike = None,
        mode: str | None = None,
        listen: EndpointsLike = None,
        preserve_timestamps: bool = False,
        fd: bool = False,
        rx_queue_size: int = DEFAULT_RX_QUEUE_SIZE,
        on_receive: Callable[[can.Message], None] | None = None,
        on_receive_many: Callable[[list[can.Message]], None] | None = None,
        on_receive_data: Callable[[list[tuple[int, bytes]]], None] | None = None,
        stamped_ids: Iterable[int] = (),
        bursts: bool = True,
        co_located: bool = True,
        **kwargs: Any,
    ) -> None:
        self._on_receive = on_receive
        self._on_receive_many = on_receive_many if on_receive is not None else None
        self._on_receive_data = on_receive_data if on_receive is not None else None
        self._stamped_ids = frozenset(stamped_ids)
        #: The last burst this bus sent, to drop it whole when it comes back (a shared
        #: session delivers it to this bus's own subscriber) rather than split it.
        self._last_burst: bytes | None = None
        self._channel = channel_name(channel)
        self._key = keys.can_frames(self._channel)
        self._all_key = keys.can_frames_all(self._channel)
        self._burst_keys = frozenset(
            keys.can_burst(self._channel, way) for way in (None, keys.TO_DEVICES, keys.FROM_DEVICES)
        )
        #: The way of each (identifier, extended) sent in a burst: its burst's key.
        self._ways: dict[tuple[int, bool], str | None] = {}
        self._bursts = bool(bursts)
        #: Per thread: ``held``, the (id, extended, payload) a burst holds (None outside
        #: one), and ``depth``, how many bursts are open.
        self._local = threading.local()
        self.receive_own_messages = bool(receive_own_messages)
        self._preserve_timestamps = bool(preserve_timestamps)
        #: send() may be called from several threads (python-can's cyclic tasks, canopen's
        #: SYNC producer): one at a time declares a publisher and counts. Not held over
        #: the put, which may hand the frame to a subscriber of this session at once.
        self._send_lock = threading.Lock()
        self._fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self._fd else CanProtocol.CAN_20
        self._rx_limit = max(0, int(rx_queue_size))
        self._sender = secrets.randbits(64) | 1  # never 0 (anonymous)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._counter_lock = threading.Lock()
        self._bad_log = RateLimit(5.0)
        self._overrun_log = RateLimit(5.0)
        self._state = BusState.ACTIVE
        self._closed = False
        self._probe: zenoh.Publisher | None = None
        self._exact_keys = False
        self._exact_ids: frozenset[int] = frozenset()
        self.sent_frames = 0
        self.received_frames = 0
        self.rejected_frames = 0
        self.overrun_frames = 0

        ignored = sorted(k for k, v in kwargs.items() if v is not None and k in IGNORED_KWARGS)
        unknown = sorted(k for k in kwargs if k not in IGNORED_KWARGS)
        if ignored:
            log.debug("zenoh CAN bus ignores %s", ", ".join(ignored))
        if unknown:
            log.info("zenoh CAN bus: unknown arguments ignored: %s", ", ".join(unknown))

        if session is not None:
            if connect is not None or mode is not None or listen is not None:
                raise ValueError("give either session or connect/mode/listen, not both")
            self._session = session
            self._own_session = False
            where = "shared session"
        else:
            mode = mode if mode is not None else default_mode()
            if connect is not None:
                endpoints = parse_endpoints(connect)
            else:  # a router connects nowhere unless told to
                endpoints = [] if mode == "router" else default_connect()
            try:  # open_session: multicast scouting off, every endpoint explicit
                self._session = open_session(mode, endpoints, listen)
            except ZenohConfigError:
                raise  # a bad argument: ValueError
            except ZenohSessionError as exc:
                raise can.CanInitializationError(
                    f"zenoh CAN channel {self._channel!r}: {exc}"
                ) from exc
            self._own_session = True
            where = f"{mode} -> {','.join(endpoints)}" if endpoints else mode
        self.channel_info = f"Zenoh CAN channel {self._channel} ({self._key}, {where})"

        ref = weakref.ref(self)

        def on_sample(sample: zenoh.Sample) -> None:  # an identifier's key
            bus = ref()
            if bus is not None:
                bus._on_sample(sample)

        def on_channel_sample(sample: zenoh.Sample) -> None:  # the whole channel
            bus = ref()
            if bus is not None:
                bus._on_channel_sample(sample)

        def on_burst_sample(sample: zenoh.Sample) -> None:  # the burst key
            bus = ref()
            if bus is not None:
                bus._on_burst_sample(sample)

        self._handler = on_sample
        self._channel_handler = on_channel_sample
        self._burst_handler = on_burst_sample
        # On its own session, or a shared one where nobody else listens, publish to
        # remote sessions only (saves a local delivery per frame; its cost:
        # bench/README.md) and loop own frames back in send(). Else co-located
        # subscribers must see the frames.
        self._solo = self._own_session or not co_located
        self._destination = zenoh.Locality.REMOTE if self._solo else zenoh.Locality.ANY
        self._publishers: dict[tuple[int, bool], zenoh.Publisher] = {}
        self._burst_publishers: dict[str | None, zenoh.Publisher] = {}  # by way
        self._subscribers: list[zenoh.Subscriber] = []
        try:
            super().__init__(channel=self._channel, can_filters=can_filters, **kwargs)
        except can.CanInitializationError:
            if self._own_session:
                self._session.close()
            raise

    # --- python-can interface ---

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the channel; ``ValueError`` for a frame no controller would send."""
        self._check_open()
        if msg.is_fd and not self._fd:
            raise can.CanOperationError(
                f"CAN FD frame on the classic channel {self._channel!r} (open it with fd=True)"
            )
        timestamp = msg.timestamp if self._preserve_timestamps else time.time()
        payload = can_frame.encode(msg, sender=self._sender, timestamp=timestamp)
        self._put(msg.arbitration_id, msg.is_extended_id, payload)

    def send_frame(self, can_id: int, data: bytes) -> None:
        """``send`` of a classic data frame with an 11-bit identifier, given as its
        identifier and data, with no ``can.Message`` made (the frames of a cycle:
        PDOs, SYNC, heartbeats): the same bytes on the channel, the same checks."""
        self._check_open()
        timestamp = 0.0 if self._preserve_timestamps else time.time()  # a new Message's
        payload = can_frame.encode_standard(can_id, data, self._sender, timestamp)
        self._put(can_id, False, payload)

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """``send_frame`` of each ``(identifier, data)``, in order, stamped with one time
        (a cycle's RPDOs)."""
        self._check_open()
        timestamp = 0.0 if self._preserve_timestamps else time.time()
        encode, sender = can_frame.encode_standard, self._sender
        held = getattr(self._local, "held", None)
        if held is not None:  # in a burst: they go out at its end
            held.extend((i, False, encode(i, data, sender, timestamp)) for i, data in frames)
            return
        for can_id, data in frames:
            self._put(can_id, False, encode(can_id, data, sender, timestamp))

    def _put(self, can_id: int, extended: bool, payload: bytes) -> None:
        held = getattr(self._local, "held", None)
        if held is not None:  # in a burst: it goes out at the burst's end
            held.append((can_id, extended, payload))
            return
        publisher = self._publishers.get((can_id, extended))
        if publisher is None:
            with self._send_lock:
                publisher = self._publisher_for(can_id, extended)
        try:
            publisher.put(payload)
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"zenoh CAN channel {self._channel!r}: {exc}") from exc
        with self._send_lock:
            self.sent_frames += 1
        if self._solo and self.receive_own_messages:
            self._deliver(payload)

    def burst(self) -> contextlib.AbstractContextManager[None]:
        """A context in which the frames this thread sends are held, and sent at its
        end as one sample on the burst key, in send order (a single frame goes on its
        identifier's key, as without a burst; more than 255 make several bursts).

        ``send`` still checks each frame at once; ``sent_frames`` counts frames when
        they go out. A burst inside a burst joins the outer one; other threads'
        frames are not held. When the block raises, what it held is still sent (as
        a CAN controller's transmit queue would), then the exception goes on. With
        ``bursts=False`` this is a context that does nothing: each frame goes out at
        once.
        """
        return HeldBurst(self) if self._bursts else _NO_BURST

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        if self._on_receive is not None:
            raise can.CanOperationError("this bus hands its frames to on_receive, not to recv")
        try:
            msg = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None, False
        if msg is _CLOSED:
            self._queue.put(_CLOSED)  # wake any other reader too
            raise can.CanOperationError("Cannot operate on a closed bus")
        self.received_frames += 1
        return msg, True  # filtered in _deliver already

    def shutdown(self) -> None:
        super().shutdown()
        if self._closed:
            return
        self._closed = True
        entities = (
            *self._subscribers,
            *self._publishers.values(),
            *self._burst_publishers.values(),
        )
        for entity in (*entities, self._probe):
            if entity is not None:
                # the shared session may be closed already
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()
        self._queue.put(_CLOSED)
        if self._own_session:
            self._session.close()

    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        # no controller to switch: remembered only, so `can.logger --passive` works
        self._state = new_state

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        # A Zenoh CAN channel exists as soon as someone uses it; finding the ones
        # in use would mean opening a session, so only the default is offered.
        return [{"interface": "zenoh", "channel": DEFAULT_CHANNEL}]

    # --- extras ---

    @property
    def key(self) -> str:
        """The Zenoh key of this channel; its frames are on ``key/<id>``
        (``bus_schemas.keys.can_frame``)."""
        return self._key

    @property
    def subscribed_keys(self) -> list[str]:
        """The key expressions this bus receives on, as its filters made them."""
        return [str(sub.key_expr) for sub in self._subscribers]

    @property
    def bursts(self) -> bool:
        """Whether ``burst()`` packs frames (the ``bursts`` argument)."""
        return self._bursts

    @property
    def sender_id(self) -> int:
        """The sender id this bus stamps on its frames."""
        return self._sender

    def wait_for_receivers(self, timeout: float = 5.0) -> bool:
        """Wait until a subscriber in another Zenoh session matches this channel's key.

        True when one does (a bus, a logger, a recorder on ``isp/v1/**``...),
        False after ``timeout`` s. Buses sharing this bus's session do not count.
        """
        self._check_open()
        if self._probe is None:
            self._probe = self._session.declare_publisher(
                keys.can_frames_all(self._channel), allowed_destination=zenoh.Locality.REMOTE
            )
        deadline = time.monotonic() + timeout
        while not self._probe.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    # --- internals ---

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Subscribe to the keys of the identifiers the filters pass: one key per exact
        filter, so Zenoh delivers nothing else, and the burst key, whose frames are
        checked against ``_exact_ids``; any other filter takes the whole channel, and
        every filter is still checked on each frame received."""
        wanted = _filter_keys(self._channel, filters)
        # Keys of single identifiers are the filters: nothing else to check per frame
        # (but the frames of a burst, which carries every identifier).
        exact = self._all_key not in wanted
        self._exact_ids = _exact_ids(filters) if exact else frozenset()
        self._exact_keys = exact
        if exact and self._bursts:
            ways = {keys.frame_way(i & ~_EXTENDED_BIT, bool(i & _EXTENDED_BIT))
                    for i in self._exact_ids} - {None}  # fmt: skip
            if len(ways) > 1:  # both ways: every burst, in one subscription
                wanted.append(keys.can_bursts_all(self._channel))
            else:  # one subscription per burst: the keys are disjoint (the plain key
                # last: once a sender hears it, Zenoh has the others too)
                wanted += [keys.can_burst(self._channel, way) for way in (*ways, None)]
        if wanted == self.subscribed_keys:
            return
        for sub in self._subscribers:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subscribers = []
        try:
            for key in wanted:
                if key == self._all_key:
                    handler = self._channel_handler
                elif keys.is_can_burst(key) or key == keys.can_bursts_all(self._channel):
                    handler = self._burst_handler
                else:
                    handler = self._handler
                self._subscribers.append(
                    self._session.declare_subscriber(key, on_zenoh_thread(handler))
                )
        except zenoh.ZError as exc:
            raise can.CanInitializationError(
                f"zenoh CAN channel {self._channel!r}: cannot subscribe to {key}: {exc}"
            ) from exc

    def _publisher_for(self, can_id: int, extended: bool) -> zenoh.Publisher:
        pub = self._publishers.get((can_id, extended))
        if pub is None:
            pub = self._publishers[(can_id, extended)] = self._session.declare_publisher(
                keys.can_frame(self._channel, can_id, extended),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                allowed_destination=self._destination,
            )
        return pub

    def _burst_publisher_for(self, way: str | None) -> zenoh.Publisher:
        pub = self._burst_publishers.get(way)
        if pub is None:
            pub = self._burst_publishers[way] = self._session.declare_publisher(
                keys.can_burst(self._channel, way),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                allowed_destination=self._destination,
            )
        return pub

    def _way_of(self, can_id: int, extended: bool) -> str | None:
        way = self._ways[can_id, extended] = keys.frame_way(can_id, extended)
        return way

    def _send_held(self, held: list[tuple[int, bool, bytes]]) -> None:
        """Send what a burst held: one sample per up to 255 frames (a lone frame on its
        identifier's key), then count them and loop them back as ``send`` does."""
        self._check_open()
        try:
            for start in range(0, len(held), can_frame.MAX_BURST):
                part = held[start : start + can_frame.MAX_BURST]
                if len(part) == 1:
                    can_id, extended, payload = part[0]
                    publisher = self._publishers.get((can_id, extended))
                    if publisher is None:
                        with self._send_lock:
                            publisher = self._publisher_for(can_id, extended)
                    publisher.put(payload)
                    continue
                ways, way_of = self._ways, self._way_of
                way = {ways.get((i, x)) or way_of(i, x) for i, x, _ in part}
                way = way.pop() if len(way) == 1 else None  # one way, or every way
                publisher = self._burst_publishers.get(way)
                if publisher is None:
                    with self._send_lock:
                        publisher = self._burst_publisher_for(way)
                burst = can_frame.encode_burst([p for _, _, p in part])
                self._last_burst = burst
                publisher.put(burst)
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"zenoh CAN channel {self._channel!r}: {exc}") from exc
        with self._send_lock:
            self.sent_frames += len(held)
        if self._solo and self.receive_own_messages:
            for _, _, payload in held:
                self._deliver(payload)

    def _check_open(self) -> None:
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback of an identifier's key: decode and enqueue, never raise."""
        try:
            if sample.kind == zenoh.SampleKind.PUT and not self._closed:
                self._deliver(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a callback must not raise into Zenoh
            log.exception("zenoh CAN channel %s: error in the subscriber callback", self._channel)

    def _on_channel_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback of the whole channel: a frame, or a burst (told by its key)."""
        try:
            if sample.kind == zenoh.SampleKind.PUT and not self._closed:
                if str(sample.key_expr) in self._burst_keys:
                    self._deliver_burst(sample.payload.to_bytes())
                else:
                    self._deliver(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a callback must not raise into Zenoh
            log.exception("zenoh CAN channel %s: error in the subscriber callback", self._channel)

    def _on_burst_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback of the burst key."""
        try:
            if sample.kind == zenoh.SampleKind.PUT and not self._closed:
                self._deliver_burst(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a callback must not raise into Zenoh
            log.exception("zenoh CAN channel %s: error in the subscriber callback", self._channel)

    def _deliver_burst(self, payload: bytes) -> None:
        """Each frame of a burst through ``_deliver``, in order; a malformed burst is
        rejected whole. With exact filters the subscription did not filter the burst's
        frames: they are checked here, on their headers, before any is decoded."""
        if payload == self._last_burst and not self.receive_own_messages:
            return  # this bus's own burst, back from its session: only its own frames
        if self._on_receive_data is not None and self._exact_keys:
            data_frames = can_frame.split_burst_data(payload)
            stamped = self._stamped_ids
            if data_frames is not None and (
                not stamped or stamped.isdisjoint([i for i, _, _ in data_frames])
            ):
                self._deliver_data(data_frames)
                return
        try:
            frames = can_frame.split_burst(payload)
        except can_frame.CanFrameError as exc:
            self._reject(str(exc), payload)
            return
        if self._exact_keys:
            ids = self._exact_ids
            unpack_id = _FLAGS_ID.unpack_from
            extended = can_frame.FLAG_EXTENDED
            passed = []
            for frame in frames:
                flags, can_id = unpack_id(frame)
                if can_id | (flags & extended) << _EXTENDED_SHIFT in ids:
                    passed.append(frame)
            frames = passed
        many = self._on_receive_many
        if many is None:  # the whole channel: _deliver checks the filters
            for frame in frames:
                self._deliver(frame)
            return
        accept = self._accept
        msgs = [msg for msg in map(accept, frames) if msg is not None]
        if msgs:
            many(msgs)

    def _deliver_data(self, frames: list[tuple[int, int, bytes]]) -> None:
        """A burst's classic data frames to ``on_receive_data``, as ``(identifier, data)``:
        those the exact filters pass, this bus's own left out unless asked for."""
        ids = self._exact_ids
        own = None if self.receive_own_messages else self._sender
        pairs = [(i, data) for i, sender, data in frames if i in ids and sender != own]
        if pairs:
            self._on_receive_data(pairs)

    def _accept(self, payload: bytes) -> can.Message | None:
        """The frame of a payload if this bus takes it (decoded, not its own unless
        asked for, passing the filters); None, counted if rejected, else."""
        try:
            msg, sender = can_frame.decode_with_sender(payload, channel=self._channel)
        except can_frame.CanFrameError as exc:
            self._reject(str(exc), payload)
            return None
        if sender == self._sender:
            if not self.receive_own_messages:
                return None
            msg.is_rx = False
        if msg.is_fd and not self._fd:
            self._reject("CAN FD frame on a classic channel (open it with fd=True)", payload)
            return None
        if self._filters and not self._exact_keys and not self._matches_filters(msg):
            return None
        return msg

    def _deliver(self, payload: bytes) -> None:
        """Decode a frame's payload and put it in the receive queue (or count why not)."""
        msg = self._accept(payload)
        if msg is None:
            return
        if self._on_receive is not None:
            self._on_receive(msg)
            return
        if self._rx_limit and self._queue.qsize() >= self._rx_limit:
            with self._counter_lock:
                self.overrun_frames += 1
            self._overrun_log.warning(
                log,
                "zenoh CAN channel %s: receive queue full (%d frames), frame dropped",
                self._channel,
                self._rx_limit,
            )
            return
        self._queue.put(msg)

    def _reject(self, reason: str, payload: bytes) -> None:
        with self._counter_lock:
            self.rejected_frames += 1
            count = self.rejected_frames
        self._bad_log.warning(
            log,
            "zenoh CAN channel %s: rejected payload (%d so far): %s [%s%s]",
            self._channel,
            count,
            reason,
            payload[:32].hex(),
            "..." if len(payload) > 32 else "",
        )
