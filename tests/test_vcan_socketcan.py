"""python-can's socketcan interface on a real SocketCAN ``vcan0``.

These tests need a kernel with SocketCAN and an up ``vcan0``. On a host
without them they are skipped; ``ops/vcan_vm.sh`` boots a VM that has both
and runs them there (``pytest -m vcan``).
"""

from __future__ import annotations

import socket
from pathlib import Path

import can
import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
RECV_TIMEOUT = 5.0  # generous: Python in the emulated (TCG) VM is slow
IFF_UP = 0x1


def vcan0_unavailable_reason() -> str | None:
    """Return why SocketCAN on ``vcan0`` cannot be used here, or None if it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel does not support AF_CAN ({exc})"
    sock.close()
    iface = Path("/sys/class/net") / CHANNEL
    if not iface.exists():
        return f"no {CHANNEL} interface (run via ops/vcan_vm.sh, or create it with ip link)"
    try:
        flags = int((iface / "flags").read_text().strip(), 16)
    except (OSError, ValueError) as exc:
        return f"cannot read {CHANNEL} flags ({exc})"
    if not flags & IFF_UP:
        return f"{CHANNEL} exists but is down (ip link set {CHANNEL} up)"
    return None


@pytest.fixture
def open_bus():
    """Factory that opens socketcan buses on vcan0 and shuts them all down afterwards."""
    reason = vcan0_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    buses: list[can.BusABC] = []

    def _open(**kwargs) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)
        buses.append(bus)
        return bus

    yield _open
    for bus in buses:
        bus.shutdown()


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RECV_TIMEOUT)
    assert msg is not None, f"no frame received on {CHANNEL} within {RECV_TIMEOUT} s"
    return msg


def test_frames_arrive_byte_exact(open_bus):
    tx = open_bus()
    rx = open_bus()
    # 11-bit ids across the range (incl. 0x000 and 0x7FF), DLC 0..8, varied patterns.
    ids = [0x000, 0x001, 0x080, 0x181, 0x2A5, 0x355, 0x580, 0x601, 0x7FF]
    frames = [
        (arb_id, bytes((arb_id + 37 * i + 0x5A * (i & 1)) & 0xFF for i in range(dlc)))
        for dlc, arb_id in enumerate(ids)
    ]
    frames.append((0x123, b"\x00\xff\x00\xff\x80\x7f\x01\xfe"))
    for arb_id, data in frames:
        tx.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    for arb_id, data in frames:
        msg = _recv(rx)
        assert msg.arbitration_id == arb_id
        assert not msg.is_extended_id
        assert not msg.is_fd
        assert not msg.is_remote_frame
        assert not msg.is_error_frame
        assert msg.dlc == len(data)
        assert bytes(msg.data) == data
        assert msg.channel == CHANNEL

    # The sender does not see its own frames (receive_own_messages defaults to False).
    assert tx.recv(timeout=0.2) is None


def test_receive_filters(open_bus):
    tx = open_bus()
    # Exact id 0x123, plus the whole 0x58x range (mask on the upper 7 bits).
    rx = open_bus(
        can_filters=[
            {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},
            {"can_id": 0x580, "can_mask": 0x7F0, "extended": False},
        ]
    )
    unfiltered = open_bus()

    sent = [0x122, 0x123, 0x124, 0x523, 0x57F, 0x580, 0x58F, 0x590, 0x123]
    for n, arb_id in enumerate(sent):
        tx.send(can.Message(arbitration_id=arb_id, data=bytes([n]), is_extended_id=False))
    # Sentinel that passes the filter: once it is in, every earlier frame was either
    # delivered or dropped by the kernel filter (a socket keeps frame order).
    tx.send(can.Message(arbitration_id=0x123, data=b"end", is_extended_id=False))

    expected = [(a, bytes([n])) for n, a in enumerate(sent) if a == 0x123 or a & 0x7F0 == 0x580]
    expected.append((0x123, b"end"))
    got = []
    while not got or got[-1][1] != b"end":
        msg = _recv(rx)
        got.append((msg.arbitration_id, bytes(msg.data)))
    assert got == expected
    assert rx.recv(timeout=0.2) is None

    # A bus without filters sees every frame, in order.
    everything = [_recv(unfiltered).arbitration_id for _ in range(len(sent) + 1)]
    assert everything == sent + [0x123]


def test_the_masters_cyclic_sync_is_timed_by_the_kernels_broadcast_manager(open_bus):
    """``[can] sync = "cyclic"``: on SocketCAN the master's SYNC is a CAN_BCM task, sent
    by the kernel at the period whatever the process does, and it stops when told."""
    from can.interfaces.socketcan.socketcan import CyclicSendTask

    from services.controller.canopen_master import CanopenMaster

    master = CanopenMaster(open_bus(), (1, 2, 3), notifier=False)
    listener = open_bus()
    task = master.start_sync(0.01)
    try:
        assert isinstance(task, CyclicSendTask)  # the BCM's, not python-can's thread
        stamps = []
        while len(stamps) < 50:
            msg = _recv(listener)
            if msg.arbitration_id == 0x080:
                assert msg.dlc == 0
                stamps.append(msg.timestamp)
    finally:
        master.stop_sync()
    period = sorted(b - a for a, b in zip(stamps, stamps[1:], strict=False))[len(stamps) // 2]
    assert 0.008 < period < 0.012, period
    late = 0
    while listener.recv(timeout=0.1) is not None:  # what was sent before the stop
        late += 1
        assert late < 5, "SYNC kept coming after stop_sync"
