"""A bridge between a python-can bus (SocketCAN ``vcan0``/``can0``, or any interface) and a
Zenoh CAN channel, both ways.

::

    python -m isp_hil.runtime.transport.can_bridge --can-interface socketcan --can-channel vcan0 \\
        --zenoh-channel can0 --connect tcp/127.0.0.1:7447

No echo loop: a frame forwarded one way never comes back the other way, because
neither side receives its own transmissions. The CAN-side bus is opened with
``receive_own_messages=False`` (SocketCAN's and ``virtual``'s default), and the
Zenoh side drops the frames stamped with its own sender id. Two bridges between
the same CAN bus and the same Zenoh channel would still loop: run one.

Frames keep the CAN side's receive timestamps on Zenoh (``preserve_timestamps``).
"""

from __future__ import annotations

import argparse
import errno
import logging
import signal
import sys
import threading
from collections.abc import Sequence

import can

from isp_hil.runtime.ratelimit import RateLimit
from isp_hil.runtime.transport.can_zenoh import DEFAULT_CHANNEL, ZenohCanBus
from isp_hil.runtime.transport.zenoh_session import DEFAULT_ENDPOINT, ENV_CONNECT, ENV_MODE

log = logging.getLogger(__name__)

POLL_S = 0.1


class CanBridge:
    """Forwards frames between ``can_bus`` and ``zenoh_bus`` on two threads.

    ``can_bus`` must not receive its own frames (python-can's default). Counters:
    ``to_zenoh``, ``from_zenoh`` (frames forwarded), ``send_errors``.
    """

    def __init__(self, can_bus: can.BusABC, zenoh_bus: can.BusABC) -> None:
        for side, bus in (("CAN", can_bus), ("Zenoh", zenoh_bus)):
            if getattr(bus, "receive_own_messages", False):
                raise ValueError(f"the {side}-side bus receives its own frames: that would loop")
        self.can_bus = can_bus
        self.zenoh_bus = zenoh_bus
        self.to_zenoh = 0
        self.from_zenoh = 0
        self.send_errors = 0
        self._send_error_log = RateLimit(1.0)  # per direction
        self.failed: BaseException | None = None
        self.stopped = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        self._threads = [
            threading.Thread(
                target=self._pump,
                args=(self.can_bus, self.zenoh_bus, "to_zenoh"),
                name="can->zenoh",
                daemon=True,
            ),
            threading.Thread(
                target=self._pump,
                args=(self.zenoh_bus, self.can_bus, "from_zenoh"),
                name="zenoh->can",
                daemon=True,
            ),
        ]
        for t in self._threads:
            t.start()

    def stop(self, timeout: float = 2.0) -> None:
        self.stopped.set()
        for t in self._threads:
            t.join(timeout)

    def summary(self) -> str:
        return (
            f"forwarded {self.to_zenoh} frames CAN->Zenoh and {self.from_zenoh} Zenoh->CAN, "
            f"{self.send_errors} send errors"
        )

    def _pump(self, src: can.BusABC, dst: can.BusABC, counter: str) -> None:
        direction = threading.current_thread().name
        while not self.stopped.is_set():
            try:
                msg = src.recv(POLL_S)
            except Exception as exc:  # noqa: BLE001 - any receive failure ends the bridge
                if not self.stopped.is_set():
                    log.error("%s: receive failed, stopping: %s", direction, exc)
                    self.failed = exc
                    self.stopped.set()
                return
            if msg is None:
                continue
            msg.channel = None  # let the destination bus route it to its own channel
            try:
                dst.send(msg)
            except (can.CanError, ValueError, OSError) as exc:
                self.send_errors += 1
                if self._send_error_log.admit(direction) is not None:
                    log.warning("%s: send failed (%d so far): %s", direction, self.send_errors, exc)
                continue
            setattr(self, counter, getattr(self, counter) + 1)


def open_can_bus(interface: str, channel: str, fd: bool = False) -> can.BusABC:
    """The CAN-side bus, with a clear error instead of a bare OSError."""
    try:
        return can.Bus(interface=interface, channel=channel, fd=fd, receive_own_messages=False)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT and interface == "socketcan":
            raise BridgeError(
                f"SocketCAN not available on this kernel: {exc} (no AF_CAN; use a kernel "
                "with CAN, e.g. the vcan VM of ops/, or another --can-interface)"
            ) from exc
        raise BridgeError(
            f"cannot open CAN interface {interface} channel {channel}: {exc}"
        ) from exc
    except (can.CanError, ValueError, ImportError) as exc:
        raise BridgeError(
            f"cannot open CAN interface {interface} channel {channel}: {exc}"
        ) from exc


class BridgeError(RuntimeError):
    """The bridge could not start."""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="can-bridge",
        description="Bridge a python-can bus (SocketCAN...) and a Zenoh CAN channel, both ways.",
    )
    parser.add_argument("--can-interface", default="socketcan", help="python-can interface")
    parser.add_argument("--can-channel", default="vcan0", help="channel of the CAN interface")
    parser.add_argument(
        "--zenoh-channel", default=DEFAULT_CHANNEL, help="Zenoh CAN channel (default can0)"
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint(s), repeatable or comma-separated "
        f"(default {ENV_CONNECT} or {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--mode", choices=("client", "peer"), help=f"default {ENV_MODE} or client")
    parser.add_argument("--fd", action="store_true", help="CAN FD on both sides")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s can-bridge %(levelname)s %(message)s",
    )

    stop_signal = threading.Event()
    previous = {
        sig: signal.signal(sig, lambda *_: stop_signal.set())
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        try:
            can_bus = open_can_bus(args.can_interface, args.can_channel, args.fd)
        except BridgeError as exc:
            log.error("%s", exc)
            return 2
        try:
            try:  # its session: multicast scouting off, every endpoint explicit
                zenoh_bus = ZenohCanBus(
                    args.zenoh_channel,
                    connect=args.connect,
                    mode=args.mode,
                    preserve_timestamps=True,
                    fd=args.fd,
                )
            except (can.CanError, ValueError) as exc:
                log.error("%s", exc)
                return 2
            try:
                bridge = CanBridge(can_bus, zenoh_bus)
                bridge.start()
                log.info("bridging %s %s <-> %s", args.can_interface, args.can_channel, zenoh_bus)
                while not (stop_signal.wait(0.2) or bridge.stopped.is_set()):
                    pass
                bridge.stop()
                log.info("%s", bridge.summary())
                return 1 if bridge.failed else 0
            finally:
                zenoh_bus.shutdown()
        finally:
            can_bus.shutdown()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
