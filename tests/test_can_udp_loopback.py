"""The ``udp_loopback`` python-can interface: a CAN channel between the processes of
one host as loopback UDP datagrams, the receivers' filters applied by the senders."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest
from e2e import spawn_start_all, stop_start_all, wait_running

from bus_schemas import can_frame
from isp_hil.runtime.runconfig import load_run_config
from isp_hil.runtime.transport.can_udp_loopback import MEMBER_SUFFIX, UdpLoopbackBus


def exact(*ids: int) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def take(bus: UdpLoopbackBus, n: int, timeout: float = 2.0) -> list[can.Message]:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None:
            got.append(msg)
    return got


@pytest.fixture
def channel(tmp_path):
    return str(tmp_path / "can0")


@pytest.fixture
def buses():
    opened: list[UdpLoopbackBus] = []

    def open_bus(channel: str, **kwargs) -> UdpLoopbackBus:
        bus = can.Bus(interface="udp_loopback", channel=channel, **kwargs)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()


class RawMember:
    """A member that is a bare UDP socket: what the senders put on the wire."""

    def __init__(self, channel: str, filters=None, pid: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.path = f"{channel}/{self.port}{MEMBER_SUFFIX}"
        record = {"pid": pid or os.getpid(), "filters": filters}
        with open(self.path, "w") as f:
            json.dump(record, f)

    def datagrams(self) -> list[bytes]:
        got = []
        self.sock.setblocking(False)
        try:
            while True:
                got.append(self.sock.recv(65535))
        except BlockingIOError:
            return got


def test_frames_reach_the_other_members_byte_for_byte_and_in_order(buses, channel):
    a, b = buses(channel), buses(channel)
    sent = [frame(0x181, bytes([i, 2, 3])) for i in range(5)] + [
        can.Message(arbitration_id=0x18FF0001, data=b"\x01", is_extended_id=True),
        can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=4, is_extended_id=False),
    ]
    for msg in sent:
        a.send(msg)
    got = take(b, len(sent))
    assert [
        (m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in got
    ] == [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in sent]
    assert all(m.is_rx and abs(m.timestamp - time.time()) < 5 for m in got)
    assert a.recv(0.1) is None  # its own frames do not come back
    assert a.sent_frames == len(sent) and b.received_frames == len(sent)


def test_own_frames_come_back_when_asked_for(buses, channel):
    a = buses(channel, receive_own_messages=True)
    a.send(frame(0x80, b""))
    (msg,) = take(a, 1)
    assert msg.arbitration_id == 0x80 and not msg.is_rx


def test_the_sender_applies_each_receivers_filters(buses, channel):
    """As SocketCAN filters in the kernel, a receiver is not woken for frames it does not
    take: they never reach its socket."""
    a = buses(channel)
    drive = RawMember(channel, filters=exact(0x80, 0x201))
    masked = RawMember(channel, filters=[{"can_id": 0x180, "can_mask": 0x780}])  # 0x180-0x1FF
    for can_id in (0x80, 0x181, 0x201, 0x202, 0x1FF):
        a.send_frame(can_id, b"\x00")
    time.sleep(0.1)
    ids = [[can_frame.unpack(f)[2] for f in can_frame.split_burst(d)] for d in drive.datagrams()]
    assert ids == [[0x80], [0x201]]
    ids = [[can_frame.unpack(f)[2] for f in can_frame.split_burst(d)] for d in masked.datagrams()]
    assert ids == [[0x181], [0x1FF]]


def test_a_burst_is_one_datagram_per_receiver(buses, channel):
    a = buses(channel)
    raw = RawMember(channel)
    with a.burst():
        a.send_frames([(0x201, b"\x01\x02"), (0x202, b"\x03")])
        a.send_frame(0x80, b"")
    time.sleep(0.1)
    (datagram,) = raw.datagrams()
    frames = [can_frame.unpack(f) for f in can_frame.split_burst(datagram)]
    assert [(f[2], f[5]) for f in frames] == [(0x201, b"\x01\x02"), (0x202, b"\x03"), (0x80, b"")]
    assert a.sent_frames == 3


def test_a_garbage_datagram_is_counted_and_logged_and_the_next_frame_still_comes(
    buses, channel, caplog
):
    b = buses(channel)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"\x01\x05not a burst", ("127.0.0.1", b.port))
        s.sendto(b"", ("127.0.0.1", b.port))
    a = buses(channel)
    with caplog.at_level(logging.WARNING):
        a.send_frame(0x181, b"\x2a")
        (msg,) = take(b, 1)
    assert msg.arbitration_id == 0x181 and bytes(msg.data) == b"\x2a"
    assert b.rejected_frames == 2
    assert "rejected datagram" in caplog.text


def test_a_full_receive_buffer_loses_datagrams_and_says_how_many(buses, channel):
    """As a full CAN controller FIFO loses frames: the kernel's count, not a guess."""
    a, b = buses(channel), buses(channel)
    assert b.dropped_receives == 0
    for _ in range(6000):  # more than its buffer holds, none read meanwhile
        a.send_frame(0x181, bytes(8))
    time.sleep(0.2)
    read = len(b.read_ready())
    assert b.dropped_receives > 0 and read + b.dropped_receives == 6000


def test_members_come_and_go(buses, channel, tmp_path):
    a = buses(channel)
    a.send_frame(0x181, b"\x01")  # nobody to hear it
    b = buses(channel)  # joins at once after a read of the list
    a.send_frame(0x181, b"\x02")
    assert [bytes(m.data) for m in take(b, 1)] == [b"\x02"]
    # A member that died without leaving is dropped, its file removed.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    ghost = RawMember(channel, pid=dead.pid)
    time.sleep(0.06)  # past the list's settling time, so the new file is seen by its time
    a.send_frame(0x181, b"\x03")
    assert not os.path.exists(ghost.path)
    assert [bytes(m.data) for m in take(b, 1)] == [b"\x03"]
    b.shutdown()  # leaves: its file goes
    assert sorted(p.name for p in (tmp_path / "can0").glob(f"*{MEMBER_SUFFIX}")) == [
        f"{a.port}{MEMBER_SUFFIX}"
    ]


def test_a_channel_must_be_an_absolute_folder():
    with pytest.raises(can.CanInitializationError, match="absolute path"):
        can.Bus(interface="udp_loopback", channel="can0")


def test_two_processes_exchange_frames(buses, channel):
    """Another process on the channel, as a drive is: it echoes each frame with its
    identifier plus one."""
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(
                f"""
                import can
                bus = can.Bus(interface="udp_loopback", channel={channel!r},
                              can_filters={exact(0x201)!r})
                print("ready", flush=True)
                for _ in range(3):
                    msg = bus.recv(10)
                    bus.send(can.Message(arbitration_id=msg.arbitration_id - 0x201 + 0x181,
                                         data=msg.data, is_extended_id=False))
                bus.shutdown()
                """
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        master = buses(channel, can_filters=exact(0x181))
        time.sleep(0.06)
        for i in range(3):
            master.send_frame(0x202, b"\xff")  # not the child's: never echoed
            master.send_frame(0x201, bytes([i]))
        got = take(master, 3, timeout=10)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (0x181, bytes([i])) for i in range(3)
        ]
        assert child.wait(10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


@pytest.mark.slow
def test_garbage_on_a_real_time_runs_bus_is_counted_and_the_loop_keeps_closing(tmp_path):
    """A run's CAN channel on one host takes datagrams from anyone on the host: every
    member's port gets garbage while the loop runs; each is counted, and the loop
    goes on."""
    run_dir = tmp_path / "rt"
    args = ("--clock", "realtime", "--rate", "250", "--duration", "8", "--run-dir", str(run_dir))
    proc = spawn_start_all("--json", *args)
    try:
        wait_running(run_dir, proc)
        channel = Path(load_run_config(run_dir / "run-local.toml").can.channel)
        ports = [int(p.name.removesuffix(MEMBER_SUFFIX)) for p in channel.glob(f"*{MEMBER_SUFFIX}")]
        assert len(ports) >= 4, ports  # the drives and the controller
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(200):
                for port in ports:
                    s.sendto(os.urandom(i % 40), ("127.0.0.1", port))
                time.sleep(0.005)
        out, err = proc.communicate(timeout=300)
    finally:
        stop_start_all(proc)
    assert proc.returncode == 0, err[-3000:]
    metrics = json.loads(out.strip().splitlines()[-1])
    assert metrics["control_on_at_s"] is not None and metrics["cycles"] > 1000
    counted = {
        name: json.loads((run_dir / "counters" / f"{name}.json").read_text()).get(
            "rejected_can_payloads", 0
        )
        for name in ("drive1", "drive2", "drive3", "controller")
    }
    assert all(n > 0 for n in counted.values()), counted
    assert sum(counted.values()) <= 200 * len(ports)
