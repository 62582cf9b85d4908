"""The socket reader (isp_hil.runtime.transport.socket_reader): one thread reads a
process's kernel sockets, a python-can bus's (udp_multicast, in a network
namespace made here, standing in for SocketCAN) and a UDP MAVLink link's, and
hands what each wake read to the runtime at once, in the order it came; a UDP
link reads one datagram per recvfrom; Runtime.post_many is post, event by event,
under one hold of the lock."""

from __future__ import annotations

import ctypes
import json
import os
import select
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime, ServiceError
from isp_hil.runtime.transport import socket_reader as sr
from isp_hil.runtime.transport.can_bus import close_can_bus, open_can_bus
from isp_hil.runtime.transport.mavlink_link import UdpLink, open_link
from services.controller.service import start_mavlink_reader

ROOT = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.2"  # python-can's default IPv4 group, inside the namespace only
CLONE_NEWNET = 0x40000000


def make_runtime(interface: str = "udp_multicast", channel: str = GROUP) -> Runtime:
    config = RunConfig()
    config.can.interface, config.can.channel = interface, channel
    runtime = Runtime("test", config, session=None)
    runtime.health = lambda *a, **k: None  # no session to publish on
    return runtime


def frame(can_id: int, n: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=n.to_bytes(4, "big"), is_extended_id=False)


def udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(cond, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


class Netns:
    """A network namespace: ``name``, and ``run(fn)``, which calls fn on a thread
    inside it and returns what it returns (sockets made there stay in it, whichever
    thread uses them)."""

    def __init__(self, name: str):
        self.name = name
        self._libc = ctypes.CDLL(None, use_errno=True)

    def __call__(self, fn):
        out: list = []

        def inside() -> None:
            fd = os.open(f"/var/run/netns/{self.name}", os.O_RDONLY)
            try:
                if self._libc.setns(fd, CLONE_NEWNET) != 0:
                    out.append(OSError(ctypes.get_errno(), "setns"))
                    return
            finally:
                os.close(fd)
            try:
                out.append(fn())
            except Exception as exc:  # noqa: BLE001 - raised on the test's thread
                out.append(exc)

        t = threading.Thread(target=inside)
        t.start()
        t.join()
        if isinstance(out[0], Exception):
            raise out[0]
        return out[0]


@pytest.fixture
def in_netns():
    """A network namespace with a multicast route on ``lo``, removed after."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for ip netns")
    ns = f"isp-sr-{os.getpid() % 100000}"
    subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
    try:
        for cmd in (
            ["link", "set", "lo", "up"],
            ["link", "set", "lo", "multicast", "on"],
            ["route", "add", "224.0.0.0/4", "dev", "lo"],
        ):
            subprocess.run(["ip", "-n", ns, *cmd], check=True, capture_output=True)
        yield Netns(ns)
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


# -- Runtime.post_many ----------------------------------------------------------------


def test_post_many_queues_in_order_without_a_handler():
    runtime = make_runtime()
    runtime.post_many([("x", "", 0), ("x", "", 1)])
    runtime.post(("x", "", 2))
    assert [runtime.events.get_nowait()[2] for _ in range(3)] == [0, 1, 2]


def test_post_many_is_post_event_by_event():
    """What a handler posts itself (a local delivery of what it publishes) comes after
    the event it handles and before the next of the batch, as with post()."""
    seen: list = []
    for post_all in (
        lambda rt, evs: [rt.post(e) for e in evs],
        lambda rt, evs: rt.post_many(evs),
    ):
        runtime = make_runtime()

        def handler(kind, key, n, runtime=runtime):
            seen.append(n)
            if n < 10:
                runtime.post(("x", "", n + 10))

        runtime.handle_inline(handler)
        post_all(runtime, [("x", "", n) for n in range(3)])
        seen.append("|")
    assert seen == [0, 10, 1, 11, 2, 12, "|"] * 2


def test_post_many_stops_at_a_handler_error_and_drops_the_rest():
    runtime = make_runtime()
    seen = []

    def handler(kind, key, n):
        seen.append(n)
        if n == 1:
            raise ServiceError("bad step")

    runtime.handle_inline(handler)
    runtime.post_many([("x", "", n) for n in range(4)])
    runtime.post_many([("x", "", 9)])
    assert seen == [0, 1]
    assert isinstance(runtime.failure, ServiceError) and runtime.wake.is_set()


# -- the UDP MAVLink link -------------------------------------------------------------


def counting_recv(link: UdpLink) -> list[int]:
    """Count the link's recvfrom calls (mavudp.recv is one each)."""
    calls = [0]
    recv = link._recv

    def counted():
        calls[0] += 1
        return recv()

    link._recv = counted
    return calls


def test_udp_link_reads_one_recvfrom_per_datagram():
    port = udp_port()
    with open_link(f"udpin:127.0.0.1:{port}") as rx, open_link(f"udpout:127.0.0.1:{port}") as tx:
        assert isinstance(rx, UdpLink) and isinstance(tx, UdpLink)
        calls = counting_recv(rx)
        assert rx.read(timeout=0) == b"" and rx.read(timeout=0.01) == b""
        assert calls[0] == 0  # nothing waited: no recvfrom, so no EAGAIN
        tx.write(b"one")
        assert rx.read(timeout=2.0) == b"one"
        assert calls[0] == 1
        for chunk in (b"a", b"bb", b"ccc"):
            tx.write(chunk)
        got = b""
        while len(got) < 6:
            got += rx.read(timeout=2.0)
        assert got == b"abbccc" and calls[0] == 4
        # read_datagram: one datagram as it came; b"" when none waits.
        tx.write(b"x" * 300)
        tx.write(b"y")
        wait_until(lambda: select.select([rx.fileno()], [], [], 0)[0])
        assert rx.read_datagram() == b"x" * 300
        assert rx.read_datagram() == b"y"
        assert rx.read_datagram() == b""  # would block: pymavlink caught the EAGAIN
        rx.write(b"reply")  # udpin still answers the peer it heard from
        assert tx.read(timeout=2.0) == b"reply"


# -- the reader, on a kernel socket CAN bus and a UDP link ----------------------------


def test_frames_and_datagrams_come_in_order_on_one_thread_in_batches(in_netns):
    runtime = make_runtime()
    drive_ids = [0x181, 0x281]
    bus = in_netns(lambda: open_can_bus(runtime, drive_ids))
    sender = in_netns(lambda: can.Bus(interface="udp_multicast", channel=GROUP))
    port = udp_port()
    link = in_netns(lambda: open_link(f"udpin:127.0.0.1:{port}"))
    ins = in_netns(lambda: open_link(f"udpout:127.0.0.1:{port}"))
    batches: list[int] = []
    post_many = runtime.post_many
    runtime.post_many = lambda events: (batches.append(len(events)), post_many(events))
    seen: list = []
    threads: set[str] = set()

    def handler(kind, key, payload):
        threads.add(threading.current_thread().name)
        seen.append((kind, payload))

    try:
        assert start_mavlink_reader(runtime, link) is None  # no thread of its own
        names = {t.name for t in threading.enumerate()}
        assert "socket-reader" in names
        assert not names & {"can-reader", "mavlink-reader"}
        with runtime.exclusive():  # the reader waits: frames pile up in the socket
            runtime.handle_inline(handler)
            for n in range(40):
                sender.send(frame(drive_ids[n % 2], n))
                sender.send(frame(0x201, n))  # not the bus's: its filters drop it
            ins.write(b"mav1")
            ins.write(b"mav2")
            time.sleep(0.2)
        wait_until(lambda: len(seen) == 42)
        frames = [p for k, p in seen if k == "can"]
        assert [int.from_bytes(m.data, "big") for m in frames] == list(range(40))
        assert [m.arbitration_id for m in frames] == [drive_ids[n % 2] for n in range(40)]
        assert [p for k, p in seen if k == "mavlink"] == [b"mav1", b"mav2"]  # a datagram each
        assert threads == {"socket-reader"}
        # Read in few wakes (the first may come before the rest), each handed over at once.
        assert len(batches) < 20 and max(batches) >= 10, batches
        # One by one as they come, too.
        for n in range(40, 45):
            sender.send(frame(drive_ids[0], n))
            wait_until(lambda n=n: seen[-1][0] == "can" and seen[-1][1].data == frame(0, n).data)
        # Closed: read no more (the socket is not read while it closes), the rest goes on.
        close_can_bus(runtime, bus)
        ins.write(b"mav3")
        wait_until(lambda: seen[-1] == ("mavlink", b"mav3"))
    finally:
        runtime.stop.set()
        for closable in (link, ins):
            closable.close()
        sender.shutdown()
        if not bus._is_shutdown:
            bus.shutdown()
    wait_until(lambda: "socket-reader" not in {t.name for t in threading.enumerate()})


def test_frames_queue_for_a_loop_before_inline_handling(in_netns):
    """Without an inline handler the frames go to the event queue, in order (a loop
    that pulls next_event, and what comes before run_inline)."""
    runtime = make_runtime()
    bus = in_netns(lambda: open_can_bus(runtime, [0x181]))
    sender = in_netns(lambda: can.Bus(interface="udp_multicast", channel=GROUP))
    try:
        for n in range(10):
            sender.send(frame(0x181, n))
        got = [runtime.next_event(5.0) for _ in range(10)]
        assert [(k, int.from_bytes(m.data, "big")) for k, _, m in got] == [
            ("can", n) for n in range(10)
        ]
    finally:
        runtime.stop.set()
        close_can_bus(runtime, bus)
        sender.shutdown()


def test_a_socket_closed_under_the_reader_is_read_no_more_and_the_rest_goes_on(in_netns):
    """A UDP link closed without being taken off the reader first (select(2) refuses a
    closed descriptor): the reader drops it and goes on reading the bus."""
    runtime = make_runtime()
    bus = in_netns(lambda: open_can_bus(runtime, [0x181]))
    sender = in_netns(lambda: can.Bus(interface="udp_multicast", channel=GROUP))
    link = in_netns(lambda: open_link(f"udpin:127.0.0.1:{udp_port()}"))
    seen: list = []
    runtime.handle_inline(lambda kind, key, p: seen.append(p))
    try:
        assert start_mavlink_reader(runtime, link) is None
        link.close()
        time.sleep(sr.POLL_S * 1.5)  # the reader's wait comes round to the closed socket
        sender.send(frame(0x181, 3))
        wait_until(lambda: seen and seen[-1].data == frame(0, 3).data)
    finally:
        runtime.stop.set()
        sender.shutdown()
        close_can_bus(runtime, bus)


def readers() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.name == "socket-reader"}


def test_a_claimed_reader_reads_on_the_loop_thread_until_each_deadline(in_netns):
    """A real-time loop that claims the sockets reads them itself, between its cycles:
    the reader's thread ends, serve() hands each frame and datagram over on the
    loop's thread as it comes and returns at the deadline it was given, a loop
    that runs late still reads what waits, and the reading ends with the run."""
    wait_until(lambda: not readers())  # an earlier test's, ending
    runtime = make_runtime()
    bus = in_netns(lambda: open_can_bus(runtime, [0x181]))
    sender = in_netns(lambda: can.Bus(interface="udp_multicast", channel=GROUP))
    port = udp_port()
    link = in_netns(lambda: open_link(f"udpin:127.0.0.1:{port}"))
    ins = in_netns(lambda: open_link(f"udpout:127.0.0.1:{port}"))
    seen: list = []
    runtime.handle_inline(lambda kind, key, p: seen.append((kind, p, threading.current_thread())))
    try:
        assert start_mavlink_reader(runtime, link) is None
        reader = sr.claim_socket_reader(runtime)
        assert reader is not None and not readers()
        sender.send(frame(0x181, 1))  # came while nobody read: waits in the socket
        ins.write(b"mav1")
        time.sleep(0.05)
        reader.serve(time.monotonic() - 1.0)  # late: one look, no wait
        # (between two sockets, the order of their reads)
        assert sorted((k, bytes(p if k == "mavlink" else p.data)) for k, p, _ in seen) == [
            ("can", frame(0, 1).data),
            ("mavlink", b"mav1"),
        ]
        assert {t for _, _, t in seen} == {threading.current_thread()}
        threading.Timer(0.05, lambda: sender.send(frame(0x181, 2))).start()
        until = time.monotonic() + 0.3
        reader.serve(until)
        assert 0.0 <= time.monotonic() - until < 0.05  # at its deadline, not at the frame
        assert seen[-1][0] == "can" and seen[-1][1].data == frame(0, 2).data
        runtime.stop.set()
        start = time.monotonic()
        reader.serve(start + 5.0)  # the run is over: returns at once, reading no more
        assert time.monotonic() - start < 0.5
        assert not reader.add(bus.fileno(), lambda events: None)
    finally:
        runtime.stop.set()
        for closable in (link, ins):
            closable.close()
        sender.shutdown()
        bus.shutdown()


def test_a_bus_without_a_socket_keeps_a_reader_thread():
    runtime = make_runtime("virtual", f"sr-{os.getpid()}")
    bus = open_can_bus(runtime, [0x181])
    sender = can.Bus(interface="virtual", channel=runtime.config.can.channel)
    try:
        assert sr.bus_fileno("virtual", bus) is None
        assert "can-reader" in {t.name for t in threading.enumerate()}
        sender.send(frame(0x181, 7))
        kind, _, msg = runtime.next_event(5.0)
        assert kind == "can" and msg.data == frame(0x181, 7).data
    finally:
        runtime.stop.set()
        close_can_bus(runtime, bus)
        sender.shutdown()


def test_only_interfaces_that_read_straight_from_their_socket_are_selected():
    bus = SimpleNamespace(fileno=lambda: 5)  # an interface with a socket, buffering or not
    assert sr.bus_fileno("udp_multicast", bus) == 5
    assert sr.bus_fileno("socketcan", bus) == 5
    assert sr.bus_fileno("slcan", bus) is None  # its serial bytes are buffered
    bus.fileno = lambda: -1
    assert sr.bus_fileno("udp_multicast", bus) is None


@pytest.mark.slow
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_run_on_a_kernel_socket_bus(in_netns, tmp_path, clock):
    """Every service's CAN bus on udp_multicast, in the namespace: the drives', the
    INS's and the controller's frames all come through their socket readers, and
    lockstep holds (the path a SocketCAN vcan0 takes in tests/test_vcan*.py); in
    real time the controller reads its sockets between the SYNCs it times."""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "isp_hil.launcher", "--json", "--clock", clock]
    cmd += ["--duration", "1" if clock == "lockstep" else "3", "--run-dir", str(run_dir)]
    cmd += ["--can-interface", "udp_multicast", "--can-channel", GROUP]
    proc = subprocess.run(
        ["ip", "netns", "exec", in_netns.name, *cmd],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads(proc.stdout.strip().splitlines()[-1])
    assert metrics["clock"] == clock
    assert metrics["control_on_at_s"] is not None
    report = json.loads((run_dir / "controller_report.json").read_text())
    assert report["mavlink"]["samples"] > 0 and report["mavlink"]["rejected"] == 0
    if clock == "lockstep":
        assert metrics["cycles"] == 1000 and metrics["control_on_at_s"] < 0.05
    else:  # SYNC timed on the controller's schedule, the drives' answers read and used
        assert metrics["sync_jitter_p50_us"] is not None and report["cycles"] > 100
        assert report["active_since_s"] is not None and report["can"]["handled"] > 0
