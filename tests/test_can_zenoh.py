"""The Zenoh CAN channel: wire layout, python-can plugin, tools, bridge, session helper.

Real Zenoh sessions through a router subprocess on a free loopback port; every
child process is killed by PID at teardown.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import pty
import queue
import select
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import can
import pytest
import zenoh

from bus_schemas import can_frame, keys
from isp_hil.launcher import free_port
from isp_hil.runtime.transport import zenoh_session as zs
from isp_hil.runtime.transport.can_bridge import CanBridge
from isp_hil.runtime.transport.can_zenoh import ZenohCanBus

# --- helpers ---------------------------------------------------------------------


class Child:
    """A subprocess whose stdout lines are read on a thread; stderr goes to a file."""

    def __init__(
        self, args: list[str], env: dict[str, str], log_dir: Path, tty: int | None = None
    ) -> None:
        self.stderr_path = log_dir / f"child-{time.monotonic_ns()}.err"
        self._stderr = open(self.stderr_path, "w")  # noqa: SIM115 - closed in stop()
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        if tty is None:
            self.proc = subprocess.Popen(
                args, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env
            )
            threading.Thread(target=self._read, daemon=True).start()
        else:  # a terminal program: stdin and stdout on the pty, stderr to the file
            self.proc = subprocess.Popen(
                args, stdin=tty, stdout=tty, stderr=self._stderr, env=env, close_fds=True
            )

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text()

    def expect(self, text: str, timeout: float = 8.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                line = self.lines.get(timeout=max(left, 0.001))
            except queue.Empty:
                line = ""
                if left <= 0:
                    raise AssertionError(
                        f"no {text!r} from child within {timeout} s; stdout {self.seen}, "
                        f"stderr:\n{self.stderr()}"
                    ) from None
                continue
            if line is None:
                raise AssertionError(
                    f"child exited ({self.proc.wait()}) before {text!r}; stdout {self.seen}, "
                    f"stderr:\n{self.stderr()}"
                )
            self.seen.append(line)
            if text in line:
                return line

    def rest(self, timeout: float = 8.0) -> list[str]:
        """The remaining stdout lines, up to EOF."""
        out = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                continue
            if line is None:
                break
            self.seen.append(line)
            out.append(line)
        return out

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._stderr.close()
        return self.proc.returncode


def start_router(env: dict[str, str], log_dir: Path) -> tuple[Child, str]:
    """A router subprocess on a free loopback port (retried if the port was taken meanwhile)."""
    for _ in range(5):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        child = Child(
            [sys.executable, "-m", "isp_hil.runtime.transport.zenoh_session", "--listen", endpoint],
            env,
            log_dir,
        )
        try:
            child.expect("listening on", timeout=10)
        except AssertionError:
            child.stop(signal.SIGKILL)
            continue
        return child, endpoint
    raise RuntimeError("could not start a Zenoh router")


def msg(arbitration_id: int, data: bytes = b"", **kw) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data, **kw)


def same_frame(a: can.Message, b: can.Message) -> bool:
    return a.equals(b, timestamp_delta=None, check_channel=False, check_direction=False)


def drain(bus: can.BusABC, quiet: float = 0.3) -> list[can.Message]:
    out = []
    while (m := bus.recv(quiet)) is not None:
        out.append(m)
    return out


def settle(*group: can.BusABC, timeout: float = 5.0) -> None:
    """Return once every bus of ``group`` hears every other one, with their queues empty.

    A bus's subscription takes a few ms to reach the other sessions through the
    router; until then frames sent to it are not delivered.
    """

    def heard(bus: can.BusABC, tag: bytes) -> bool:
        while (m := bus.recv(0.02)) is not None:
            if bytes(m.data) == tag:
                return True
        return False

    for i, sender in enumerate(group):
        tag = b"settle" + bytes([i])
        deaf = [bus for bus in group if bus is not sender]
        deadline = time.monotonic() + timeout
        while deaf:
            assert time.monotonic() < deadline, "buses did not hear each other"
            sender.send(msg(0x7F0, tag))
            deaf = [bus for bus in deaf if not heard(bus, tag)]
    time.sleep(0.05)
    for bus in group:
        drain(bus, 0.02)


# --- fixtures ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    """Endpoint of a router subprocess, shared by the module; killed by PID at teardown."""
    log_dir = tmp_path_factory.mktemp("router")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISP_HIL_ZENOH")}
    child, endpoint = start_router(env, log_dir)
    try:
        yield endpoint
    finally:
        child.stop(signal.SIGKILL)


@pytest.fixture
def zenv(router, monkeypatch):
    """Environment (here and for children) that points at the router, in client mode."""
    monkeypatch.setenv(zs.ENV_CONNECT, router)
    monkeypatch.setenv(zs.ENV_MODE, "client")
    return dict(os.environ)


@pytest.fixture
def children(tmp_path):
    """Start children with ``children(args, env)``; all are killed by PID at teardown."""
    started: list[Child] = []

    def start(args: list[str], env: dict[str, str], tty: int | None = None) -> Child:
        child = Child(args, env, tmp_path, tty)
        started.append(child)
        return child

    yield start
    for child in started:
        child.stop(signal.SIGKILL)


@pytest.fixture
def buses():
    """Open buses with ``buses(**kwargs)``; all are shut down at teardown."""
    opened: list[can.BusABC] = []

    def open_bus(**kwargs) -> can.BusABC:
        bus = can.Bus(interface="zenoh", **kwargs)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()


# --- wire layout (no Zenoh) ----------------------------------------------------------


def test_layout_round_trip_is_exact():
    frames = [msg(0x7FF, bytes(range(n))) for n in range(9)]
    frames += [
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\xff" * 8),
        can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x0, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(64)),
        can.Message(
            arbitration_id=0x124,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            data=bytes(range(12)),
        ),
    ]
    for i, m in enumerate(frames):
        m.timestamp = 1.7e9 + i / 7
        payload = can_frame.encode(m, sender=0xDEADBEEF)
        assert len(payload) == can_frame.HEADER_SIZE + (0 if m.is_remote_frame else m.dlc)
        back, sender = can_frame.decode_with_sender(payload, channel="c")
        assert sender == 0xDEADBEEF
        assert back.equals(m, timestamp_delta=0.0, check_channel=False, check_direction=False)
        assert back.channel == "c" and back.is_rx
        assert can_frame.from_json(json.loads(json.dumps(can_frame.to_json(payload)))) == payload
    header = can_frame.HEADER.pack(1, 0, 2, 0x123, 1.5, 7) + b"\x01\x02"
    assert can_frame.encode(msg(0x123, b"\x01\x02", timestamp=1.5), sender=7) == header


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "too short"),
        (b"garbage", "too short"),
        (can_frame.HEADER.pack(2, 0, 0, 1, 0.0, 0), "version"),
        (can_frame.HEADER.pack(1, 0, 9, 1, 0.0, 0) + bytes(9), "dlc"),
        (can_frame.HEADER.pack(1, 0, 3, 1, 0.0, 0) + bytes(2), "needs"),
        (can_frame.HEADER.pack(1, 0, 3, 1, 0.0, 0) + bytes(4), "needs"),
        (can_frame.HEADER.pack(1, 0, 0, 0x800, 0.0, 0), "11-bit"),
        (can_frame.HEADER.pack(1, 0x80, 0, 1, 0.0, 0), "flags"),
        (can_frame.HEADER.pack(1, can_frame.FLAG_FD, 9, 1, 0.0, 0) + bytes(9), "FD data length"),
        (can_frame.HEADER.pack(1, 0, 0, 1, float("nan"), 0), "finite"),
    ],
)
def test_layout_rejects_garbage(payload, reason):
    with pytest.raises(can_frame.CanFrameError, match=reason) as info:
        can_frame.decode(payload)
    assert isinstance(info.value, ValueError)


def test_layout_refuses_impossible_messages():
    with pytest.raises(can_frame.CanFrameError):
        can_frame.encode(msg(0x800))
    with pytest.raises(can_frame.CanFrameError):
        can_frame.encode(can.Message(arbitration_id=1, is_extended_id=False, dlc=3, data=b"\x01"))
    with pytest.raises(can_frame.CanFrameError):
        can_frame.encode(msg(1, bytes(9)))
    for stamp in (float("nan"), float("inf")):
        with pytest.raises(can_frame.CanFrameError, match="finite"):
            can_frame.encode(msg(1), timestamp=stamp)
    with pytest.raises(can_frame.CanFrameError, match="u64"):
        can_frame.encode(msg(1), sender=-1)


def burst_frames() -> list[bytes]:
    """Frame payloads of every kind: classic of each length, extended, remote, FD."""
    frames = [msg(0x100 + n, bytes(range(n)), timestamp=1.7e9 + n) for n in range(9)]
    frames += [
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\xff" * 8),
        can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(64)),
    ]
    return [can_frame.encode(m, sender=i + 1) for i, m in enumerate(frames)]


def test_a_frame_encoded_from_its_fields_is_the_frame_encode_gives():
    """``encode_standard`` (a cycle's frames, sent with no can.Message) writes the
    bytes ``encode`` writes, and refuses what it refuses."""
    cases = ((0x000, b""), (0x080, b""), (0x201, b"\x0f\x00\x10\x00"), (0x7FF, bytes(8)))
    for can_id, data in cases:
        message = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        want = can_frame.encode(message, sender=77, timestamp=12.5)
        assert can_frame.encode_standard(can_id, data, 77, 12.5) == want
    for can_id, data, ts in ((0x800, b"", 0.0), (0x1, bytes(9), 0.0), (0x1, b"", math.nan)):
        with pytest.raises(can_frame.CanFrameError):
            can_frame.encode_standard(can_id, data, 1, ts)


def test_burst_layout_round_trip_is_exact():
    frames = burst_frames()
    payload = can_frame.encode_burst(frames)
    assert payload[:2] == bytes((can_frame.BURST_VERSION, len(frames)))
    assert payload[2:] == b"".join(frames)  # the frames' own bytes, in order
    assert can_frame.split_burst(payload) == frames
    assert can_frame.split_burst(memoryview(payload)) == frames
    for frame in can_frame.split_burst(payload):
        can_frame.decode_with_sender(frame)
    one = can_frame.encode_burst(frames[:1])
    assert can_frame.split_burst(one) == frames[:1]
    most = [frames[i % len(frames)] for i in range(can_frame.MAX_BURST)]
    assert can_frame.split_burst(can_frame.encode_burst(most)) == most
    for bad in ([], most + most[:1]):
        with pytest.raises(can_frame.CanFrameError, match="1..255"):
            can_frame.encode_burst(bad)
    with pytest.raises(can_frame.CanFrameError, match="not a version-1 CAN frame"):
        can_frame.encode_burst([frames[3][:-1]])


def _burst(*frames: bytes, count: int | None = None, version: int = 1) -> bytes:
    return bytes((version, len(frames) if count is None else count)) + b"".join(frames)


_GOOD = can_frame.encode(msg(0x181, b"\x01\x02\x03\x04\x05\x06"))
_RTR = can_frame.encode(
    can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1)
)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "too short: empty"),
        (b"\x01", "too short"),
        (_burst(_GOOD, _GOOD, version=2), "burst layout version 2"),
        (_burst(count=0), "0 frames"),
        (_burst(_GOOD, count=0), "0 frames"),
        (_burst(_GOOD, _GOOD, count=3), "says 3 frames but holds 2"),
        (_burst(_GOOD, _GOOD, count=1), "trailing byte"),
        (_burst(_GOOD, _RTR) + b"\x00", "trailing byte"),
        (_burst(_GOOD, _GOOD[:10]), "frame 2 of 2 cut short"),  # in the header
        (_burst(_GOOD, _GOOD[:-1]), "frame 2 of 2 cut short"),  # in the data
        (_burst(b"\x02" + _GOOD[1:]), "frame 1 of 1: unsupported CAN frame layout version 2"),
        (_burst(can_frame.HEADER.pack(1, 0, 9, 1, 0.0, 0) + bytes(9)), "frame 1 of 1: .*dlc"),
        (_burst(_GOOD, can_frame.HEADER.pack(1, 0x80, 0, 1, 0.0, 0)), "frame 2 of 2: .*flags"),
        (_GOOD, "0 frames"),  # a frame is not a burst (its flags 0 read as the count)
    ],
)
def test_burst_layout_rejects_garbage(payload, reason):
    with pytest.raises(can_frame.CanFrameError, match=reason) as info:
        can_frame.split_burst(payload)
    assert isinstance(info.value, ValueError)


def test_a_burst_of_data_frames_splits_into_their_fields_in_one_pass():
    """``split_burst_data`` reads what ``split_burst`` then ``unpack`` read, for a
    burst of classic 11-bit data frames; any other burst is left to ``split_burst``."""
    classic = burst_frames()[:9]
    payload = can_frame.encode_burst(classic)
    want = [(u[2], u[4], u[5]) for u in map(can_frame.unpack, can_frame.split_burst(payload))]
    assert can_frame.split_burst_data(payload) == want
    assert can_frame.split_burst_data(memoryview(payload)) == want
    for other in burst_frames()[9:]:  # extended, remote, FD: the general path
        assert can_frame.split_burst_data(can_frame.encode_burst([*classic, other])) is None


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x01",
        _burst(_GOOD, _GOOD, version=2),
        _burst(count=0),
        _burst(_GOOD, _GOOD, count=3),
        _burst(_GOOD, _GOOD, count=1),
        _burst(_GOOD, _GOOD[:10]),
        _burst(_GOOD, _GOOD[:-1]),
        _burst(b"\x02" + _GOOD[1:]),
        _burst(can_frame.HEADER.pack(1, 0, 9, 1, 0.0, 0) + bytes(9)),
        _burst(can_frame.HEADER.pack(1, 0, 0, 0x800, 0.0, 0)),
        _burst(can_frame.HEADER.pack(1, 0, 0, 1, math.inf, 0)),
        _GOOD,
    ],
)
def test_a_burst_split_burst_rejects_is_no_burst_of_data_frames(payload):
    assert can_frame.split_burst_data(payload) is None


def test_burst_keys():
    assert keys.can_burst("can0") == "isp/v1/can/can0/burst"
    assert keys.can_burst("can0", keys.TO_DEVICES) == "isp/v1/can/can0/burst-to-devices"
    assert keys.can_burst("can0", keys.FROM_DEVICES) == "isp/v1/can/can0/burst-from-devices"
    for way in (None, keys.TO_DEVICES, keys.FROM_DEVICES):
        assert keys.is_can_burst(keys.can_burst("can0", way))
        assert keys.gathered(keys.can_burst("can0", way)) == keys.can_burst("can0", way)
        assert zenoh.KeyExpr(keys.can_bursts_all("can0")).intersects(
            zenoh.KeyExpr(keys.can_burst("can0", way))
        )
    # CiA 301's predefined connection set: NMT, SYNC, RPDOs, SDO requests to the devices;
    # EMCY, TPDOs, SDO responses from them; heartbeats, TIME, extended frames every way.
    ways = {keys.TO_DEVICES: (0x000, 0x080, 0x201, 0x301, 0x47F, 0x501, 0x601, 0x67F),
            keys.FROM_DEVICES: (0x081, 0x0FF, 0x181, 0x281, 0x3FF, 0x481, 0x581, 0x5FF),
            None: (0x001, 0x100, 0x680, 0x701, 0x77F)}  # fmt: skip
    for way, ids in ways.items():
        assert [keys.frame_way(i) for i in ids] == [way] * len(ids)
    assert keys.frame_way(0x181, extended=True) is None
    for key in (
        keys.can_frame("can0", 0x181),
        keys.can_frame("can0", 0x18FF0001, True),
        keys.can_frames("can0"),
        "isp/v1/can/burst",
        "isp/v1/health/burst",
        "isp/v1/can/can0/burst/x",
        "isp/v1/can/can0/burst-sideways",
    ):
        assert not keys.is_can_burst(key), key
    assert keys.gathered(keys.can_frame("can0", 0x181)) == keys.can_frames("can0")
    assert keys.gathered(keys.can_burst("can0")) == keys.can_burst("can0")  # split, not gathered
    assert keys.can_channel_key(keys.can_burst("can0")) == keys.can_frames("can0")


# --- session helper -------------------------------------------------------------------


def test_configs_disable_scouting_and_list_endpoints(monkeypatch):
    monkeypatch.delenv(zs.ENV_CONNECT, raising=False)
    monkeypatch.delenv(zs.ENV_MODE, raising=False)
    for mode in zs.MODES:
        conf = zs.zenoh_config(mode, listen=None if mode != "peer" else [])
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
        assert json.loads(conf.get_json("mode")) == mode
    client = zs.zenoh_config()
    assert json.loads(client.get_json("connect/endpoints")) == [zs.DEFAULT_ENDPOINT]
    assert json.loads(client.get_json("listen/endpoints")) == []
    peer = zs.zenoh_config("peer")
    assert json.loads(peer.get_json("listen/endpoints")) == []  # not tcp/[::]:0
    router = zs.zenoh_config("router")
    assert json.loads(router.get_json("listen/endpoints")) == [zs.DEFAULT_ENDPOINT]
    assert json.loads(router.get_json("connect/endpoints")) == []
    monkeypatch.setenv(zs.ENV_CONNECT, "tcp/127.0.0.1:1234, tcp/127.0.0.1:1235")
    monkeypatch.setenv(zs.ENV_MODE, "peer")
    env = zs.zenoh_config()
    assert json.loads(env.get_json("mode")) == "peer"
    assert json.loads(env.get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:1234",
        "tcp/127.0.0.1:1235",
    ]
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/localhost:x"):
        with pytest.raises(zs.ZenohConfigError, match="bad Zenoh endpoint"):
            zs.zenoh_config("client", connect=bad)
    with pytest.raises(zs.ZenohConfigError, match="mode"):
        zs.zenoh_config("broker")
    with pytest.raises(zs.ZenohConfigError, match="does not listen"):
        zs.zenoh_config("client", listen="tcp/127.0.0.1:0")


def test_unreachable_router_is_a_clear_error():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(zs.ZenohUnreachableError) as info:
        zs.open_session("client", connect=endpoint)
    assert endpoint in str(info.value) and info.value.endpoints == [endpoint]
    assert ".rs:" not in str(info.value)
    with pytest.raises(can.CanInitializationError, match=endpoint) as info:
        can.Bus(interface="zenoh", channel="x", connect=endpoint)
    assert isinstance(info.value.__cause__, zs.ZenohUnreachableError)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_router_main_stops_cleanly_on_signal(sig, tmp_path):
    child, endpoint = start_router(dict(os.environ), tmp_path)
    try:
        with zs.open_session("client", connect=endpoint) as session:
            assert session.info.routers_zid()
        time.sleep(0.2)
        assert child.stop(sig) == 0
        assert any("stopped" in line for line in child.rest())
    finally:
        child.stop(signal.SIGKILL)


# --- the python-can plugin ----------------------------------------------------------------

ECHO_CHILD = r"""
import sys, can
bus = can.Bus(interface="zenoh", channel=sys.argv[1])
print("ready", bus.channel_info, flush=True)
for _ in range(int(sys.argv[2])):
    m = bus.recv(8.0)
    if m is None:
        break
    fields = (m.arbitration_id, int(m.is_extended_id), int(m.is_remote_frame), m.dlc, m.data.hex())
    print("rx", "|".join(map(str, fields)), flush=True)
    bus.send(m)
bus.shutdown()
print("done", flush=True)
"""


def test_two_processes_exchange_frames_byte_exactly(zenv, children, buses):
    frames = [
        msg(i * 0xE3 % 0x800, bytes((i * 37 + k) % 256 for k in range(i % 9))) for i in range(45)
    ]
    frames += [msg(0x000), msg(0x7FF, b"\xff" * 8)]
    frames.append(
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1)
    )
    child = children([sys.executable, "-c", ECHO_CHILD, "xp", str(len(frames))], zenv)
    bus = buses(channel="xp")
    child.expect("ready")
    assert bus.wait_for_receivers(5.0)
    for f in frames:
        bus.send(f)
    echoed = [bus.recv(5.0) for _ in frames]
    child.expect("done")
    received = [line[3:].split("|") for line in child.seen if line.startswith("rx ")]
    assert received == [
        [str(f.arbitration_id), "0", str(int(f.is_remote_frame)), str(f.dlc), f.data.hex()]
        for f in frames
    ]
    assert all(e is not None for e in echoed)
    for sent, back in zip(frames, echoed, strict=True):
        assert same_frame(sent, back), (sent, back)
        assert back.is_rx and back.channel == "xp"
    assert bus.recv(0.2) is None  # nothing more, and our own frames never came back


def test_channels_are_isolated(zenv, buses):
    a1, a2 = buses(channel="iso_a"), buses(channel="iso_a")
    b1, b2 = buses(channel="iso_b"), buses(channel="iso_b")
    settle(a1, a2)
    settle(b1, b2)
    for i in range(5):
        a1.send(msg(0x100 + i, b"a"))
    b1.send(msg(0x200, b"b"))
    assert [m.arbitration_id for m in drain(a2)] == [0x100, 0x101, 0x102, 0x103, 0x104]
    assert [m.arbitration_id for m in drain(b2, 0.1)] == [0x200]
    assert drain(a1, 0.1) == [] and drain(b1, 0.1) == []
    for bad in ("a/b", "can*", "", "x y"):
        with pytest.raises(ValueError, match="channel"):
            can.Bus(interface="zenoh", channel=bad)


def until_heard(sender: can.BusABC, bus: can.BusABC, cob: int, timeout: float = 5.0) -> bool:
    """Send ``cob`` until ``bus`` receives it; True with ``bus``'s queue empty after."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sender.send(msg(cob, b"hi"))
        if any(m.arbitration_id == cob for m in drain(bus, 0.05)):
            drain(bus, 0.1)
            return True
    return False


def test_exact_filters_subscribe_to_their_identifiers_only(zenv, buses):
    exact = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (0x080, 0x201)]
    drive = buses(channel="flt", can_filters=exact)
    masked = buses(channel="flt", can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    master = buses(channel="flt")
    assert drive.subscribed_keys == [
        keys.can_frame("flt", 0x080),
        keys.can_frame("flt", 0x201),
        keys.can_burst("flt", keys.TO_DEVICES),  # a burst of frames to the devices
        keys.can_burst("flt"),  # and any other: checked per frame
    ]
    assert masked.subscribed_keys == [keys.can_frames_all("flt")]
    for bus in (drive, masked):  # until their subscriptions have reached the router
        assert until_heard(master, bus, 0x201 if bus is drive else 0x181)
    for cob in (0x080, 0x181, 0x201, 0x202, 0x1FF):
        master.send(msg(cob, b"\x01"))
    assert [m.arbitration_id for m in drain(drive)] == [0x080, 0x201]
    assert [m.arbitration_id for m in drain(masked, 0.1)] == [0x181, 0x1FF]
    drive.set_filters(None)  # back to the whole channel
    assert drive.subscribed_keys == [keys.can_frames_all("flt")]
    assert until_heard(master, drive, 0x202)


def test_own_frames_only_on_request(zenv, buses):
    quiet, other = buses(channel="own"), buses(channel="own")
    loud = buses(channel="own", receive_own_messages=True)
    settle(quiet, other, loud)
    quiet.send(msg(0x10, b"q"))
    loud.send(msg(0x11, b"l"))
    assert sorted(m.arbitration_id for m in drain(other)) == [0x10, 0x11]  # two senders
    assert [m.arbitration_id for m in drain(quiet, 0.1)] == [0x11]
    got = drain(loud, 0.1)  # order between senders is not global: own frames come back first
    assert sorted((m.arbitration_id, m.is_rx) for m in got) == [(0x10, True), (0x11, False)]


def test_buses_sharing_a_session_see_each_other_but_not_themselves(zenv, buses):
    with zs.open_session() as session:
        x, y = buses(channel="shared", session=session), buses(channel="shared", session=session)
        seen: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        session.declare_subscriber(
            keys.can_frames_all("shared"), lambda s: seen.put(s.payload.to_bytes())
        )
        x.send(msg(0x1, b"x"))
        assert [m.data for m in drain(y, 0.2)] == [b"x"]
        assert drain(x, 0.1) == []
        with x.burst():  # a burst comes back to its sender's session whole: dropped whole
            x.send(msg(0x2, b"b1"))
            x.send(msg(0x3, b"b2"))
        assert [m.data for m in drain(y, 0.2)] == [b"b1", b"b2"]
        assert drain(x, 0.1) == []
        assert x.rejected_frames == 0
        recorded = can_frame.decode(seen.get(timeout=1.0))  # a co-located recorder sees it
        assert recorded.data == b"x"
        x.shutdown()
        y.shutdown()
        assert not session.is_closed()  # a shared session is the caller's to close


def test_a_bus_alone_on_a_shared_session_publishes_to_other_sessions_only(zenv, buses):
    """``co_located=False`` (a service alone in its process): the frames reach the
    other sessions, not the session's own subscribers, and come back to the bus
    itself only when it asks for its own, as on a session of its own."""
    with zs.open_session() as session:
        remote = buses(channel="solo")
        solo = buses(channel="solo", session=session, co_located=False)
        loud = buses(channel="solo", session=session, co_located=False, receive_own_messages=True)
        local = buses(channel="solo", session=session)
        settle(remote, local)
        time.sleep(0.2)  # the solo buses' publishers: matched with remote's subscriber
        for bus in (solo, loud):
            drain(bus, 0.05)  # what settle sent: they hear the others as any bus does
        solo.send(msg(0x5, b"s"))
        with loud.burst():
            loud.send(msg(0x6, b"l1"))
            loud.send(msg(0x7, b"l2"))
        assert [m.data for m in drain(remote, 0.2)] == [b"s", b"l1", b"l2"]
        assert drain(local, 0.1) == []
        assert drain(solo, 0.1) == []
        assert [(m.data, m.is_rx) for m in drain(loud, 0.1)] == [(b"l1", False), (b"l2", False)]


def test_garbage_payloads_are_counted_not_raised(zenv, buses):
    bus = buses(channel="junk")
    good = msg(0x42, b"ok")
    with zs.open_session() as raw:
        key = keys.can_frame("junk", 0x42)
        for payload in (
            b"",
            b"garbage",
            can_frame.HEADER.pack(9, 0, 0, 1, 0.0, 0),
            can_frame.HEADER.pack(1, 0, 12, 1, 0.0, 0) + bytes(12),
            can_frame.HEADER.pack(1, 0, 4, 1, 0.0, 0) + bytes(3),
            can_frame.encode(good, sender=0),
        ):
            raw.put(key, payload)
        got = bus.recv(3.0)
    assert got is not None and same_frame(got, good)
    assert bus.rejected_frames == 5
    assert bus.recv(0.1) is None
    bus.send(msg(0x43))  # still usable


# --- bursts: several frames in one sample --------------------------------------------


class Tap:
    """Every sample a raw session receives on a channel, as (key, payload)."""

    def __init__(self, session, channel: str) -> None:
        self.samples: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._sub = session.declare_subscriber(
            keys.can_frames_all(channel),
            lambda s: self.samples.put((str(s.key_expr), s.payload.to_bytes())),
        )

    def drain(self, quiet: float = 0.3) -> list[tuple[str, bytes]]:
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self.samples.get(timeout=quiet))
        return out


def settle_bursts(sender, *receivers, taps=(), timeout: float = 5.0) -> None:
    """Until every receiver hears a burst of ``sender`` (and every tap sees one): their
    burst subscriptions have reached the router. Queues empty after."""
    tag = b"settle"
    deaf, blind = list(receivers), list(taps)
    deadline = time.monotonic() + timeout
    while deaf or blind:
        assert time.monotonic() < deadline, "the burst key's subscriptions never arrived"
        with sender.burst():
            sender.send(msg(0x7F0, tag))
            sender.send(msg(0x7F0, tag))
        time.sleep(0.05)
        deaf = [b for b in deaf if not any(bytes(m.data) == tag for m in drain(b, 0.02))]
        blind = [t for t in blind if not any(keys.is_can_burst(k) for k, _ in t.drain(0.02))]
    time.sleep(0.05)
    for bus in receivers:
        drain(bus, 0.02)
    for tap in taps:
        tap.drain(0.02)


def settle_callback(sender, got: list, timeout: float = 5.0) -> None:
    """Send bursts of ``sender`` until a callback has put something in ``got``: its
    bus's burst subscription has reached the router. Then a pause for stragglers."""
    deadline = time.monotonic() + timeout
    while not got:
        assert time.monotonic() < deadline, "the burst key's subscription never arrived"
        with sender.burst():
            sender.send_frame(0x7F0, b"settle")
            sender.send_frame(0x7F0, b"settle")
        time.sleep(0.05)
    time.sleep(0.1)


def exact(*ids: int) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def test_a_burst_arrives_as_its_frames_in_order_filtered(zenv, buses):
    ch = "bst"
    sender = buses(channel=ch)
    drive = buses(channel=ch, can_filters=exact(0x080, 0x201, 0x202, 0x7F0))
    masked = buses(channel=ch, can_filters=[{"can_id": 0x200, "can_mask": 0x780}, *exact(0x7F0)])
    everything = buses(channel=ch)
    assert keys.can_burst(ch) in drive.subscribed_keys
    assert masked.subscribed_keys == everything.subscribed_keys == [keys.can_frames_all(ch)]
    with zs.open_session() as raw:
        tap = Tap(raw, ch)
        settle_bursts(sender, drive, masked, everything, taps=[tap])
        sent = sender.sent_frames
        frames = [
            msg(0x080),
            msg(0x181, b"\x01"),  # no filter of drive's passes it
            msg(0x201, b"\x0f\x00\x10\x00"),
            msg(0x202, b"\x0f\x00\x20\x00"),
            msg(0x201, b"\x0f\x00\x30\x00"),
            can.Message(arbitration_id=0x201, is_extended_id=True, data=b"x"),  # extended
            msg(0x281, bytes(6)),
        ]
        with sender.burst():
            for f in frames:
                sender.send(f)
            assert sender.sent_frames == sent  # held until the end of the burst
        assert sender.sent_frames == sent + len(frames)
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_burst(ch)]  # one sample for all seven
    assert len(can_frame.split_burst(got[0][1])) == len(frames)
    ids = [(f.arbitration_id, f.is_extended_id, bytes(f.data)) for f in frames]
    for bus, wanted in (
        (drive, [ids[0], ids[2], ids[3], ids[4]]),  # its exact ids, 11-bit only
        (masked, [ids[2], ids[3], ids[4], ids[5]]),  # no "extended" given: both kinds
        (everything, ids),
    ):
        rx = drain(bus, 0.1)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in rx] == wanted
        assert all(m.is_rx and m.channel == ch for m in rx)
        assert bus.rejected_frames == 0


def test_send_frame_puts_what_send_puts_and_a_burst_comes_to_on_receive_many_whole(zenv, buses):
    """A cycle's frames sent from their fields (``send_frame``) arrive as those sent
    as messages do; a receiver with ``on_receive_many`` gets a burst's frames that
    pass its filters in one call, in order, and a lone frame through ``on_receive``."""
    ch = "sendframe"
    single, many = [], []
    sender = buses(channel=ch)
    buses(  # a service's bus: its frames to the runtime, a burst's in one call
        channel=ch,
        can_filters=exact(0x080, 0x201, 0x7F0),
        on_receive=single.append,
        on_receive_many=many.append,
    )
    plain = buses(channel=ch, can_filters=exact(0x080, 0x201, 0x7F0))
    settle_bursts(sender, plain)
    settle_callback(sender, many)  # the drive's burst subscription has reached the router
    drain(plain, 0.05)
    single.clear()
    many.clear()
    with sender.burst():
        sender.send_frame(0x201, b"\x0f\x00\x10\x00")
        sender.send_frame(0x181, b"\x01")  # passes no filter of the drive's
        sender.send(msg(0x080))
    sender.send_frame(0x201, b"alone")
    got = drain(plain, 0.2)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (0x201, b"\x0f\x00\x10\x00"),
        (0x080, b""),
        (0x201, b"alone"),
    ]
    assert [[(m.arbitration_id, bytes(m.data)) for m in burst] for burst in many] == [
        [(0x201, b"\x0f\x00\x10\x00"), (0x080, b"")]
    ]
    assert [(m.arbitration_id, bytes(m.data)) for m in single] == [(0x201, b"alone")]
    assert all(m.is_rx and not m.is_extended_id for m in got + single + many[0])


def test_a_burst_of_data_frames_comes_to_on_receive_data_as_pairs(zenv, buses):
    """With ``on_receive_data`` a burst of classic data frames comes as one list of
    (identifier, data) pairs, filtered and in order, with no message made; a burst
    holding another kind of frame still comes to ``on_receive_many`` as messages."""
    ch = "recvdata"
    single, many, pairs = [], [], []
    sender = buses(channel=ch)
    receiver = buses(
        channel=ch,
        can_filters=exact(0x080, 0x201, 0x7F0)
        + [{"can_id": 0x1ABC, "can_mask": 0x1FFFFFFF, "extended": True}],
        on_receive=single.append,
        on_receive_many=many.append,
        on_receive_data=pairs.append,
    )
    settle_callback(sender, pairs)  # the burst subscription has reached the router
    single.clear(), many.clear(), pairs.clear()
    with sender.burst():
        sender.send_frame(0x201, b"\x0f\x00\x10\x00")
        sender.send_frame(0x181, b"\x01")  # passes no filter
        sender.send_frame(0x080, b"")
    with sender.burst():
        sender.send_frame(0x201, b"mixed")
        sender.send(can.Message(arbitration_id=0x1ABC, data=b"x", is_extended_id=True))
    deadline = time.monotonic() + 5.0
    while not many:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert pairs == [[(0x201, b"\x0f\x00\x10\x00"), (0x080, b"")]]
    assert [[(m.arbitration_id, bytes(m.data)) for m in b] for b in many] == [
        [(0x201, b"mixed"), (0x1ABC, b"x")]
    ]
    assert single == [] and receiver.rejected_frames == 0
    pairs.clear()  # its own frames (a burst back from a shared session) are left out
    receiver._deliver_data([(0x201, receiver.sender_id, b"own"), (0x201, 5, b"other")])
    assert pairs == [[(0x201, b"other")]]


def test_send_frames_puts_what_send_frame_puts_one_by_one(zenv, buses):
    """``send_frames`` (a cycle's RPDOs): each frame as ``send_frame`` would put it,
    in order, through a FaultyBus and CountingNetwork too; inside a burst, in it."""
    from bus_schemas.drive_profile import FrameCounters
    from isp_hil.runtime.fault_bus import FaultyBus
    from isp_hil.runtime.transport.canopen_glue import CountingNetwork

    ch = "sendframes"
    sender = buses(channel=ch)
    rx = buses(channel=ch)
    settle_bursts(sender, rx)
    drain(rx, 0.1)
    counters = FrameCounters()
    network = CountingNetwork(FaultyBus(sender, None), counters)
    frames = [(0x201, b"\x0f\x00\x10\x00"), (0x202, b""), (0x203, bytes(8))]
    sent = sender.sent_frames
    network.send_frames(frames)  # outside a burst: one sample each
    assert [(m.arbitration_id, bytes(m.data)) for m in drain(rx, 0.2)] == frames
    with zs.open_session() as raw:
        tap = Tap(raw, ch)
        settle_bursts(sender, rx, taps=[tap])
        drain(rx, 0.1)
        tap.drain(0.1)
        with sender.burst():
            network.send_frames(frames)
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_burst(ch, keys.TO_DEVICES)]  # RPDOs only
    assert [can_frame.unpack(f)[2:6:3] for f in can_frame.split_burst(got[0][1])] == frames
    assert counters.sent == 6 and sender.sent_frames >= sent + 6
    with pytest.raises(can_frame.CanFrameError):
        sender.send_frames([(0x800, b"")])


def test_a_burst_holding_a_stamped_identifier_comes_as_messages(zenv, buses):
    """With ``stamped_ids`` a burst holding a frame with one of them comes to
    ``on_receive_many`` as messages, with the sender's timestamps (a drive reads
    SYNC's in real time), which pairs do not carry; any other burst still as pairs."""
    many, pairs = [], []
    receiver = buses(
        channel="stamped",
        can_filters=exact(0x080, 0x201),
        on_receive=lambda msg: None,
        on_receive_many=many.append,
        on_receive_data=pairs.append,
        stamped_ids=[0x080],
    )
    encode = can_frame.encode_standard
    rpdos = [encode(0x201, b"\x01", 5, 1.5), encode(0x201, b"\x02", 5, 2.5)]
    receiver._deliver_burst(can_frame.encode_burst(rpdos))
    receiver._deliver_burst(can_frame.encode_burst([rpdos[0], encode(0x080, b"", 5, 4.5)]))
    assert pairs == [[(0x201, b"\x01"), (0x201, b"\x02")]]
    assert [[(m.arbitration_id, bytes(m.data), m.timestamp) for m in b] for b in many] == [
        [(0x201, b"\x01", 1.5), (0x080, b"", 4.5)]
    ]


def test_a_burst_of_one_frame_goes_on_its_identifiers_key(zenv, buses):
    ch = "bst1"
    sender, drive = buses(channel=ch), buses(channel=ch, can_filters=exact(0x201, 0x7F0))
    with zs.open_session() as raw:
        tap = Tap(raw, ch)
        settle_bursts(sender, drive, taps=[tap])
        with sender.burst():
            sender.send(msg(0x201, b"one"))
        with sender.burst():
            pass  # nothing held: nothing sent
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_frame(ch, 0x201)]
    assert [bytes(m.data) for m in drain(drive, 0.1)] == [b"one"]


def test_nested_bursts_join_the_outer_one_and_other_threads_are_not_held(zenv, buses):
    ch = "bstn"
    sender, rx = buses(channel=ch), buses(channel=ch)
    with zs.open_session() as raw:
        tap = Tap(raw, ch)
        settle_bursts(sender, rx, taps=[tap])
        with sender.burst():
            sender.send(msg(0x101, b"a"))
            with sender.burst():
                sender.send(msg(0x102, b"b"))
            sender.send(msg(0x103, b"c"))
            other = threading.Thread(target=sender.send, args=(msg(0x200, b"other"),))
            other.start()
            other.join()
            assert [k for k, _ in tap.drain(0.5)] == [keys.can_frame(ch, 0x200)]
            with sender.burst():
                sender.send(msg(0x104, b"d"))
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_burst(ch)]
    assert [bytes(m.data) for m in drain(rx, 0.1)] == [b"other", b"a", b"b", b"c", b"d"]


def test_a_burst_of_one_way_reaches_only_the_buses_taking_frames_that_go_that_way(zenv, buses):
    """A drive's TPDOs in a burst go to the master's bus and not to another drive's,
    whose filters pass frames to the devices only; the master's RPDOs and SYNC the
    other way round; a burst with a heartbeat goes to both; and a bus taking frames
    of both ways gets each burst once, in one subscription."""
    ch = "way"
    drive2 = buses(channel=ch, can_filters=exact(0x000, 0x080, 0x202, 0x602, 0x77F, 0x7F0))
    master = buses(channel=ch, can_filters=exact(0x181, 0x281, 0x581, 0x701, 0x7F0))
    both = buses(channel=ch, can_filters=exact(0x080, 0x181, 0x7F0))  # 0x7F0: settling
    drive1 = buses(channel=ch)
    assert both.subscribed_keys[-1] == keys.can_bursts_all(ch)
    with zs.open_session() as raw:
        seen = {}  # what each bus's burst subscriptions are given, by key
        for name, bus in (("drive2", drive2), ("master", master), ("both", both)):
            got = seen[name] = []
            for key in (k for k in bus.subscribed_keys if "burst" in k):  # plain key last
                raw.declare_subscriber(key, lambda s, got=got: got.append(str(s.key_expr)))
        settle_bursts(drive1, drive2, master, both)
        deadline = time.monotonic() + 5.0
        while not all(seen.values()):  # the raw subscriptions' plain keys, settled too
            assert time.monotonic() < deadline, "the raw burst subscriptions never arrived"
            with drive1.burst():
                drive1.send(msg(0x7F0, b"settle"))
                drive1.send(msg(0x7F0, b"settle"))
            time.sleep(0.05)
        time.sleep(0.2)
        for bus in (drive2, master, both):
            drain(bus, 0.02)
        for got in seen.values():
            got.clear()
        with drive1.burst():  # TPDO1, TPDO2 of node 1
            drive1.send(msg(0x181, b"\x01"))
            drive1.send(msg(0x281, b"\x02"))
        with drive1.burst():  # RPDO2, SYNC
            drive1.send(msg(0x202, b"\x03"))
            drive1.send(msg(0x080))
        with drive1.burst():  # a TPDO and a heartbeat: every way
            drive1.send(msg(0x181, b"\x04"))
            drive1.send(msg(0x701, b"\x05"))
        time.sleep(0.3)
    # Each burst once, in order within it (Zenoh orders samples per key, not across keys).
    from_key, to_key = keys.can_burst(ch, keys.FROM_DEVICES), keys.can_burst(ch, keys.TO_DEVICES)
    plain = keys.can_burst(ch)
    assert {name: sorted(got) for name, got in seen.items()} == {
        "drive2": sorted([to_key, plain]),
        "master": sorted([from_key, plain]),
        "both": sorted([from_key, to_key, plain]),
    }
    rx = {name: [bytes(m.data) for m in drain(bus, 0.1)]
          for name, bus in (("drive2", drive2), ("master", master), ("both", both))}  # fmt: skip
    assert sorted(rx["drive2"]) == [b"", b"\x03"] and rx["drive2"].index(b"\x03") == 0
    assert sorted(rx["master"]) == [b"\x01", b"\x02", b"\x04", b"\x05"]
    assert rx["master"].index(b"\x01") + 1 == rx["master"].index(b"\x02")
    assert rx["master"].index(b"\x04") + 1 == rx["master"].index(b"\x05")
    assert sorted(rx["both"]) == [b"", b"\x01", b"\x04"]


def test_what_a_burst_held_is_sent_when_it_raises(zenv, buses):
    ch = "bste"
    sender, rx = buses(channel=ch), buses(channel=ch)
    settle_bursts(sender, rx)
    with pytest.raises(RuntimeError, match="boom"), sender.burst():
        sender.send(msg(0x101, b"a"))
        sender.send(msg(0x102, b"b"))
        raise RuntimeError("boom")
    assert [bytes(m.data) for m in drain(rx, 0.2)] == [b"a", b"b"]
    with sender.burst():  # the next burst starts afresh
        sender.send(msg(0x103, b"c"))
        sender.send(msg(0x104, b"d"))
    assert [bytes(m.data) for m in drain(rx, 0.2)] == [b"c", b"d"]
    with pytest.raises(can_frame.CanFrameError), sender.burst():  # checked at send()
        sender.send(msg(0x105, b"e"))
        sender.send(msg(0x800))
    assert [bytes(m.data) for m in drain(rx, 0.2)] == [b"e"]


def test_own_frames_of_a_burst_come_back_in_order(zenv, buses):
    ch = "bsto"
    loud, other = buses(channel=ch, receive_own_messages=True), buses(channel=ch)
    settle_bursts(loud, other)
    drain(loud, 0.1)
    with loud.burst():
        for i in range(4):
            loud.send(msg(0x300 + i, bytes([i])))
    own = drain(loud, 0.1)
    assert [(m.arbitration_id, m.is_rx) for m in own] == [(0x300 + i, False) for i in range(4)]
    assert [m.arbitration_id for m in drain(other, 0.1)] == [0x300 + i for i in range(4)]


def test_bursts_false_sends_one_sample_per_frame(zenv, buses):
    ch = "bstf"
    sender = buses(channel=ch, bursts=False)
    drive = buses(channel=ch, can_filters=exact(0x201, 0x202, 0x7F0), bursts=False)
    assert not sender.bursts and drive.subscribed_keys == [
        keys.can_frame(ch, 0x201),
        keys.can_frame(ch, 0x202),
        keys.can_frame(ch, 0x7F0),
    ]
    with zs.open_session() as raw:
        tap = Tap(raw, ch)
        settle(sender, drive)
        deadline = time.monotonic() + 5
        while not tap.drain(0.05):
            assert time.monotonic() < deadline
            sender.send(msg(0x7F0))
        drain(drive)
        with sender.burst():
            sender.send(msg(0x201, b"a"))
            assert [k for k, _ in tap.drain(0.5)] == [keys.can_frame(ch, 0x201)]  # at once
            sender.send(msg(0x202, b"b"))
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_frame(ch, 0x202)]
    assert [bytes(m.data) for m in drain(drive, 0.1)] == [b"a", b"b"]
    assert sender.sent_frames >= 3


def test_malformed_bursts_are_counted_not_raised(zenv, buses):
    ch = "bstj"
    drive = buses(channel=ch, can_filters=exact(0x181, 0x7F0))
    whole = buses(channel=ch)
    sender = buses(channel=ch)
    settle_bursts(sender, drive, whole)
    good = [can_frame.encode(msg(0x181, b"ok"), sender=0), can_frame.encode(msg(0x182, b"x"))]
    garbage = [
        b"",
        b"\x01",
        _burst(_GOOD, version=9),
        _burst(count=0),
        _burst(_GOOD, _GOOD, count=3),
        _burst(_GOOD) + b"\x00",
        _burst(_GOOD, _GOOD[:-2]),
        _burst(can_frame.HEADER.pack(1, 0, 9, 1, 0.0, 0) + bytes(9)),
    ]
    with zs.open_session() as raw:
        for payload in [*garbage, can_frame.encode_burst(good)]:
            raw.put(keys.can_burst(ch), payload)
        got = drive.recv(3.0)
        assert got is not None and bytes(got.data) == b"ok"
        assert [bytes(m.data) for m in drain(whole, 0.5)] == [b"ok", b"x"]
    assert drive.rejected_frames == whole.rejected_frames == len(garbage)
    assert drive.recv(0.1) is None
    with sender.burst():  # still receiving
        sender.send(msg(0x181, b"again"))
        sender.send(msg(0x7F0))
    assert [bytes(m.data) for m in drain(drive, 0.2)] == [b"again", b""]


def test_services_burst_through_can_burst_a_faulty_bus_and_open_can_bus(zenv, buses):
    from isp_hil.runtime.fault_bus import FaultyBus
    from isp_hil.runtime.runconfig import RunConfig
    from isp_hil.runtime.service import Runtime
    from isp_hil.runtime.transport.can_bus import can_burst, close_can_bus, open_can_bus

    virtual = can.Bus(interface="virtual", channel=f"cb-{os.getpid()}")
    try:  # buses without bursts, and wrappers of them: a context that does nothing
        for bus in (virtual, FaultyBus(virtual, None)):
            with can_burst(bus):
                bus.send(msg(0x101))
    finally:
        virtual.shutdown()
    ch = "bstw"
    rx = buses(channel=ch)
    with zs.open_session() as session:
        config = RunConfig()
        config.can.interface, config.can.channel = "zenoh", ch
        runtime = Runtime("test", config, session)
        opened = open_can_bus(runtime, [0x7F0])
        assert opened.bursts and keys.can_burst(ch) in opened.subscribed_keys
        close_can_bus(runtime, opened)
        config.zenoh.certs = "/a/secured/run"  # its routers check each identifier's key
        secured = open_can_bus(runtime, [0x7F0])
        assert not secured.bursts and keys.can_burst(ch) not in secured.subscribed_keys
        close_can_bus(runtime, secured)
        tap = Tap(session, ch)
        sender = buses(channel=ch)
        settle_bursts(sender, rx, taps=[tap])
        sent: list[int] = []
        faulty = FaultyBus(sender, None, on_sent=lambda m: sent.append(m.arbitration_id))
        with can_burst(faulty):
            for cob in (0x181, 0x281):
                faulty.send(msg(cob, b"t"))
        got = tap.drain()
    assert [k for k, _ in got] == [keys.can_burst(ch, keys.FROM_DEVICES)]  # TPDOs only
    assert sent == [0x181, 0x281]
    assert [m.arbitration_id for m in drain(rx, 0.1)] == [0x181, 0x281]


def test_tool_arguments_are_accepted(zenv, buses):
    bus = buses(channel=0, bitrate=500000, data_bitrate=None, single_handle=True, timing=None)
    assert bus.channel_info.startswith("Zenoh CAN channel 0 ")
    bus.state = can.BusState.PASSIVE
    assert bus.state is can.BusState.PASSIVE
    with pytest.raises(can.CanOperationError, match="FD"):
        bus.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(12)))
    assert can.detect_available_configs(interfaces=["zenoh"]) == [
        {"interface": "zenoh", "channel": "can0"}
    ]


# --- python-can's tools --------------------------------------------------------------------


def test_can_logger_records_frames_of_another_process(zenv, children, buses, tmp_path):
    out = tmp_path / "out.asc"
    logger = children(
        [
            sys.executable,
            "-m",
            "can.logger",
            "-i",
            "zenoh",
            "-c",
            "lg",
            "-b",
            "500000",
            "-f",
            str(out),
        ],
        zenv,
    )
    assert "ZenohCanBus" in logger.expect("Connected to")
    logger.expect("Can Logger")
    bus = buses(channel="lg")
    assert bus.wait_for_receivers(5.0)
    sent = [msg(0x180 + i, bytes([i] * (i % 9))) for i in range(20)]
    for m in sent:
        bus.send(m)
    time.sleep(0.8)  # let the logger take them off its queue
    assert logger.stop(signal.SIGINT) == 0, logger.stderr()  # SIGINT: the file is flushed
    logged = list(can.ASCReader(str(out)))
    assert [(m.arbitration_id, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]


def test_can_player_replays_a_file(zenv, children, buses, tmp_path):
    path = tmp_path / "in.asc"
    frames = [msg(0x300 + i, bytes([i, i])) for i in range(10)]
    with can.ASCWriter(str(path)) as writer:
        for i, m in enumerate(frames):
            m.timestamp = 100.0 + i * 0.001
            writer(m)
    bus = buses(channel="pl")
    player = children(
        [sys.executable, "-m", "can.player", "-i", "zenoh", "-c", "pl", str(path)], zenv
    )
    got = [bus.recv(8.0) for _ in frames]
    assert player.proc.wait(10) == 0, player.stderr()
    assert all(g is not None for g in got)
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames
    ]


def test_can_viewer_shows_frames(zenv, children, buses):
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = dict(zenv, TERM="xterm")
    viewer = children(
        [sys.executable, "-m", "can.viewer", "-i", "zenoh", "-c", "vw"],
        env,
        tty=slave,
    )
    os.close(slave)
    try:
        bus = buses(channel="vw")
        assert bus.wait_for_receivers(8.0), viewer.stderr()
        for i in range(3):
            bus.send(msg(0x1A0 + i, bytes([i] * 4)))
        screen = b""
        deadline = time.monotonic() + 5
        while b"0x1A2" not in screen and time.monotonic() < deadline:
            if select.select([master], [], [], 0.1)[0]:
                with contextlib.suppress(OSError):
                    screen += os.read(master, 65536)
        assert b"0x1A2" in screen
        os.write(master, b"q")
        assert viewer.proc.wait(5) == 0
    finally:
        os.close(master)


# --- bridge ----------------------------------------------------------------------------------


def test_bridge_virtual_zenoh_both_ways_without_loops(zenv, buses):
    device = can.Bus(interface="virtual", channel="vbridge")
    bridge = CanBridge(
        can.Bus(interface="virtual", channel="vbridge"),
        ZenohCanBus("br", preserve_timestamps=True),
    )
    bridge.start()
    try:
        remote = buses(channel="br")
        assert remote.wait_for_receivers(5.0) and bridge.zenoh_bus.wait_for_receivers(5.0)
        to_zenoh = [msg(0x180 + i, bytes([i] * 6)) for i in range(10)]
        from_zenoh = [msg(0x200 + i, bytes([i, 0x0F, 0, 0])) for i in range(10)]
        for m in to_zenoh:
            device.send(m)
        for m in from_zenoh:
            remote.send(m)
        on_zenoh = [remote.recv(3.0) for _ in to_zenoh]
        on_can = [device.recv(3.0) for _ in from_zenoh]
        assert all(m is not None for m in on_zenoh + on_can)
        assert all(same_frame(a, b) for a, b in zip(to_zenoh, on_zenoh, strict=True))
        assert all(same_frame(a, b) for a, b in zip(from_zenoh, on_can, strict=True))
        time.sleep(0.3)  # an echo would have come back by now
        assert drain(remote, 0.1) == [] and drain(device, 0.1) == []
        assert (bridge.to_zenoh, bridge.from_zenoh, bridge.send_errors) == (10, 10, 0)
        with pytest.raises(ValueError, match="loop"):
            CanBridge(can.Bus(interface="virtual", channel="v2", receive_own_messages=True), remote)
    finally:
        bridge.stop()
        bridge.can_bus.shutdown()
        bridge.zenoh_bus.shutdown()
        device.shutdown()


def test_bridge_main_counts_and_exits_on_signal(zenv, children, buses):
    bridge = children(
        [
            sys.executable,
            "-m",
            "isp_hil.runtime.transport.can_bridge",
            "--can-interface",
            "virtual",
            "--can-channel",
            "vb",
            "--zenoh-channel",
            "bm",
        ],
        zenv,
    )
    bus = buses(channel="bm")
    assert bus.wait_for_receivers(8.0), bridge.stderr()
    for i in range(7):
        bus.send(msg(0x600 + i, bytes(8)))
    time.sleep(0.5)
    assert bridge.stop(signal.SIGTERM) == 0, bridge.stderr()
    assert "forwarded 0 frames CAN->Zenoh and 7 Zenoh->CAN, 0 send errors" in bridge.stderr()


def _kernel_has_socketcan() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return True


@pytest.mark.skipif(_kernel_has_socketcan(), reason="this kernel has SocketCAN")
def test_bridge_without_socketcan_is_a_clear_error(zenv):
    result = subprocess.run(
        [sys.executable, "-m", "isp_hil.runtime.transport.can_bridge", "--can-channel", "vcan0"],
        capture_output=True,
        text=True,
        env=zenv,
        timeout=20,
    )
    assert result.returncode == 2
    assert "SocketCAN not available on this kernel" in result.stderr
    assert f"[Errno {errno.EAFNOSUPPORT}]" in result.stderr
