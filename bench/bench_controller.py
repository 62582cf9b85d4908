"""The controller service alone at 1 kHz: CPU per cycle (target <= 250 us), the
figure that says it can drive real hardware.

A lockstep run is recorded first (``--recording FILE`` reuses FILE, or records
it there if it does not exist yet). Then the real controller service runs in
real time over Zenoh (``--zenoh-link``), fed by this script as its drives and
INS would: on each SYNC the controller sends, the drive frames (boot-up,
heartbeats, TPDOs, EMCY) and the MAVLink bytes of the next recorded cycle go
out, and the plant's clock ticks on Zenoh every 10 cycles with the recorded
time of the cycle fed (so the INS samples stay fresh and the law runs:
``active_fraction``). The controller's CPU time from /proc over the fed cycles
from cycle 100 on, divided by the cycles, is the figure; medians of --repeat
runs.

The CAN carrier (``--can-carrier``, a comma list runs each in turn, run by run):

- ``zenoh``: the project's Zenoh CAN carrier (python-can interface ``zenoh``) and
  the Zenoh MAVLink link ``zenoh:ins``, through the router: what an emulated run
  pays. The feeder sends the frames each drive sent in a cycle as one burst (one
  Zenoh sample: ``ZenohCanBus.burst``), as the drive rack will; ``--no-bursts``
  sends one sample per frame, to compare; ``--feed rack`` sends a cycle's frames
  of all three drives as one burst, as one process for the three drives
  (``--drives rack``) sends them.
- ``udp_loopback``: the project's loopback datagram bus (python-can interface
  ``udp_loopback``), a one-host real-time run's CAN carrier; the MAVLink link and
  the ticks stay on Zenoh (``--zenoh-link``), as in such a run. The feeder sends
  each burst as one datagram.
- ``udp_multicast``: python-can's kernel socket bus (one UDP datagram per frame),
  the stand-in for SocketCAN ``can0``, which this kernel lacks. The controller's
  run config says only ``[can] interface = "udp_multicast", channel =
  UDP_GROUP`` and ``[mavlink] url = "udpin:127.0.0.1:INS_PORT"``, as it would
  say ``socketcan``/``can0`` and a UDP INS on real hardware, and takes the same
  path as it would there: python-can reads each frame from a socket (select,
  recvmsg, a ``can.Message``) on the controller's CAN reader thread
  (``isp_hil.runtime.transport.can_bus``), and the INS's datagrams come on its
  MAVLink reader thread; only the plant's ticks and the controller's telemetry
  are still on Zenoh. The router, the controller and the feeding part of this
  script run in a network namespace of their own (``isphil-bc-PID-N``: ``lo`` up
  with multicast on and 224.0.0.0/4 routed to it; removed after the run), this
  script again under ``ip netns exec`` (``--inside``): multicast stays off the
  host's own namespace.

How the zenoh carrier's two sessions meet (``--zenoh-link``, a comma list
alternates run by run): ``router`` (the default, the figure's historic setting),
both clients of a router over loopback TCP, every sample two hops; or ``peer``,
the script and the controller two peers on a Unix stream socket with no router,
as a one-host run links its services (``isp_hil.launcher.peer_listen``).

Who times SYNC (``--sync``, a comma list alternates run by run): ``controller``
(its own absolute schedule, the default) or ``drive``: the controller a SYNC
consumer (``[can] sync = "drive"``) and this script the bus's SYNC producer, on
an absolute 1 kHz schedule from the moment the controller is ready, with each
SYNC sent in one burst with the cycle's frames (of node 1, fed per drive), as the
drive that produces SYNC sends them.

Besides the figure: its kernel part (stime), the controller's context switches
per cycle (all its threads, /proc), the cycles fed per second (fewer than 1000
when the controller skipped SYNCs, being late) and the cycles closed at their
deadline rather than by their last TPDO.

The SocketCAN estimate: udp_multicast costs what SocketCAN would not in two
ways, which are taken out of its figure, per cycle:
``est = udp - tx * (pack - build) - rx * (unpack - capture) - tx * own_rx``.
``tx``/``rx`` are the frames the controller sends/receives per cycle (counted
in the recording's measured window). ``pack``/``unpack`` are python-can's
msgpack encoding and decoding of one frame (``can.interfaces.udp_multicast.
utils``), ``build``/``capture`` its SocketCAN ones (``build_can_frame``, and
``capture_message`` on a stand-in socket that returns a prepared frame, so with
no system call), each timed alone in a loop (thread CPU, best of 5). ``own_rx``
is the CPU one frame costs the bus when it drops it, timed in the namespace:
IP multicast loops every frame the controller sends back to its own socket,
where python-can reads it and filters it out in Python, while a SocketCAN
socket neither gets its own frames (no ``CAN_RAW_RECV_OWN_MSGS``) nor passes
up those its kernel filter rejects. The UDP and CAN_RAW system calls are taken
as equal, and the reader thread's wake-ups for its own frames are left in, so
the estimate errs high.

Usage: python bench/bench_controller.py [--duration 10] [--repeat 3]
    [--recording FILE] [--can-carrier zenoh|udp_loopback|udp_multicast or a comma list]
    [--no-bursts | --feed drives|rack] [--sync controller|drive|controller,drive]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import launch
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bus_schemas import can_frame, keys, messages  # noqa: E402
from isp_hil.launcher import free_port, peer_listen, wait_for_port  # noqa: E402
from isp_hil.runtime.recording import read_samples  # noqa: E402
from isp_hil.runtime.service import process_cpu_s  # noqa: E402
from isp_hil.runtime.transport.can_bus import can_burst  # noqa: E402
from isp_hil.runtime.transport.mavlink_link import open_link  # noqa: E402

# open_session disables multicast scouting and sets every endpoint explicitly.
from isp_hil.runtime.transport.zenoh_session import open_session, service_listen  # noqa: E402

CONTROLLER_IDS = {0x000, 0x080, 0x201, 0x202, 0x203, 0x601, 0x602, 0x603, 0x77F}
CARRIERS = ("zenoh", "udp_multicast", "udp_loopback")
SYNCS = ("controller", "drive")  # who times SYNC: [can] sync
#: How the zenoh carrier's two sessions meet (--zenoh-link).
LINKS = {
    "router": "clients of a router, over loopback TCP",
    "peer": "two peers over a Unix stream socket, as a one-host run's services",
}
#: python-can's default IPv4 group (port 43113), in the bench's own namespace.
UDP_GROUP = "239.74.163.2"
INS_PORT = 14550
SYNC_FILTER = [{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}]
FIRST_MEASURED = 100  # the measured window opens at this cycle


def recorded_cycles(mcap: Path) -> list[tuple[list[can.Message], list[bytes], int]]:
    """Per SYNC interval of a recording: the drives' frames, the MAVLink bytes and
    the number of frames the controller sent (SYNC included)."""
    cycles: list[tuple[list[can.Message], list[bytes], int]] = [([], [], 0)]
    sent = 0
    for sample in read_samples(mcap, include_rejected=False):
        if sample.key == keys.can_frames("can0"):
            msg = can_frame.decode(sample.payload)
            if msg.arbitration_id == 0x080:
                cycles[-1] = (*cycles[-1][:2], sent)
                cycles.append(([], [], 0))
                sent = 1
            elif msg.arbitration_id in CONTROLLER_IDS:
                sent += 1
            else:
                cycles[-1][0].append(msg)
        elif sample.key == keys.mavlink_bytes("ins"):
            cycles[-1][1].append(sample.payload)
    cycles[-1] = (*cycles[-1][:2], sent)
    return cycles[1:]


def by_node(frames: list[can.Message]) -> list[list[can.Message]]:
    """A cycle's drive frames grouped by the node that sent them (the low 7 bits of
    the COB-ID), in send order: what each drive sends in one go."""
    groups: dict[int, list[can.Message]] = {}
    for msg in frames:
        groups.setdefault(msg.arbitration_id & 0x7F, []).append(msg)
    return list(groups.values())


def system_cpu_s(pid: int) -> float:
    """The kernel's part of a process's CPU time (s), from /proc (stime)."""
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rpartition(")")[2].split()[12]) / os.sysconf("SC_CLK_TCK")


def context_switches(pid: int) -> int:
    """Voluntary and involuntary context switches of all of a process's threads,
    from /proc: about how often its threads went to sleep and woke."""
    n = 0
    for status in Path(f"/proc/{pid}/task").glob("*/status"):
        try:
            text = status.read_text()
        except OSError:  # a thread that just ended
            continue
        for line in text.splitlines():
            if "ctxt_switches:" in line:
                n += int(line.split()[1])
    return n


def run_once(
    mcap: Path,
    duration: float,
    workdir: Path,
    carrier: str = "zenoh",
    bursts: bool = True,
    feed: str = "drives",
    sync: str = "controller",
    zenoh_link: str = "router",
) -> dict:
    cycles = recorded_cycles(mcap)
    bursts = bursts and carrier != "udp_multicast"
    # One burst each: a drive's frames of a cycle, or (a rack) all of them.
    groups = [by_node(frames) if feed == "drives" else [frames] for frames, _, _ in cycles]
    isp = [sys.executable, "-m", "isp_hil.cli"]
    router = controller = sockets = None
    closers = []
    try:
        if zenoh_link == "router":
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            router = subprocess.Popen(
                isp + ["router", "--listen", endpoint], stdout=subprocess.DEVNULL
            )
            wait_for_port(endpoint, [], 20.0)
            zenoh = f'connect = ["{endpoint}"]\nmode = "client"\n'
            session = open_session("client", [endpoint], wait=5.0)
        else:  # two peers on Unix stream sockets, as a one-host run's services link
            sockets = Path(tempfile.mkdtemp(prefix="isp-hil-"))
            listen = peer_listen(sockets)  # the controller's, as start_all gives it
            endpoint = service_listen(listen, "feeder")[0]
            session = open_session("peer", connect=[], listen=[endpoint])
            zenoh = f'connect = ["{endpoint}"]\nmode = "peer"\nlisten = {json.dumps(listen)}\n'
        closers.append(session.close)
        config = workdir / "controller.toml"
        text = (
            f'[run]\nclock = "realtime"\nduration_s = {duration}\nrun_dir = "{workdir}"\n'
            f"rpdo_timeout_ms = 50\n[zenoh]\n{zenoh}"
        )
        text += f'[can]\nsync = "{sync}"\n'
        if carrier == "udp_multicast":
            text += (
                f'interface = "udp_multicast"\nchannel = "{UDP_GROUP}"\n'
                f'[mavlink]\nurl = "udpin:127.0.0.1:{INS_PORT}"\n'
            )
        elif carrier == "udp_loopback":
            text += f'interface = "udp_loopback"\nchannel = "{workdir / "can0"}"\n'
        config.write_text(text)
        tick = session.declare_publisher(keys.clock_tick())
        if carrier == "zenoh":
            bus = can.Bus(interface="zenoh", channel="can0", session=session, bursts=bursts)
            mav_put = session.declare_publisher(keys.mavlink_bytes("ins")).put
        elif carrier == "udp_loopback":  # the INS on Zenoh, as in a one-host run
            channel = workdir / "can0"
            bus = can.Bus(interface="udp_loopback", channel=str(channel), can_filters=SYNC_FILTER)
            mav_put = session.declare_publisher(keys.mavlink_bytes("ins")).put
        else:
            bus = can.Bus(interface="udp_multicast", channel=UDP_GROUP, can_filters=SYNC_FILTER)
            link = open_link(f"udpout:127.0.0.1:{INS_PORT}")
            closers.append(link.close)
            mav_put = link.write
        closers.append(bus.shutdown)
        fed = {"cycles": 0, "cpu0": None}
        lock = threading.Lock()

        sync_msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)

        def on_frame(msg: can.Message) -> None:
            if msg.arbitration_id == 0x080:
                feed_cycle(with_sync=False)

        def feed_cycle(with_sync: bool) -> None:
            with lock:
                k = fed["cycles"]
                if k >= len(cycles):
                    return
                if k == FIRST_MEASURED:  # past the start: the measured window opens
                    fed["cpu0"], fed["t0"] = process_cpu_s(controller.pid), time.monotonic()
                    fed["switches0"] = context_switches(controller.pid)
                    fed["sys0"] = system_cpu_s(controller.pid)
                _, mavlink, _ = cycles[k]
                if k % 10 == 0:  # the plant's clock: the recorded time of this cycle
                    tick.put(messages.ClockTick(k, k * 1e-3).encode())
                for j, group in enumerate(groups[k]):  # bursts=False: a sample per frame
                    with can_burst(bus):
                        if with_sync and j == 0:  # the producing drive's, SYNC first
                            bus.send(sync_msg)
                        for frame in group:
                            bus.send(frame)
                for data in mavlink:
                    mav_put(data)
                fed["cycles"] = k + 1

        stop = threading.Event()
        if sync == "drive":

            def produce_sync() -> None:
                """SYNC at 1 kHz on an absolute schedule once the controller is ready."""
                ready = session.liveliness().get(keys.ready("controller"))
                while not stop.is_set() and not any(r.ok for r in ready):
                    time.sleep(0.05)
                    ready = session.liveliness().get(keys.ready("controller"))
                k, t0 = 0, time.monotonic()
                while not stop.is_set() and fed["cycles"] < len(cycles):
                    delay = t0 + k * 1e-3 - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    feed_cycle(with_sync=True)
                    k += 1

            producer = threading.Thread(target=produce_sync, name="sync", daemon=True)
            producer.start()
            closers.insert(0, lambda: (stop.set(), producer.join(5)))
        elif carrier == "zenoh":
            bus_rx = can.Bus(
                interface="zenoh",
                channel="can0",
                session=session,
                can_filters=SYNC_FILTER,
                on_receive=on_frame,
            )
            closers.insert(0, bus_rx.shutdown)
        else:  # a kernel socket: a reader thread, as the controller's own bus has

            def read() -> None:
                while not stop.is_set():
                    msg = bus.recv(timeout=0.2)
                    if msg is not None:
                        on_frame(msg)

            reader = threading.Thread(target=read, name="feeder", daemon=True)
            reader.start()
            closers.insert(0, lambda: (stop.set(), reader.join(5)))
        controller = subprocess.Popen(
            isp + ["service", "controller", "--config", str(config)],
            stdout=open(workdir / "controller.log", "wb"),  # noqa: SIM115
            stderr=subprocess.STDOUT,
        )
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration - 1.0 or fed["cpu0"] is None:
            if controller.poll() is not None or time.monotonic() - t0 > duration + 120:
                raise SystemExit(f"the controller did not run: see {workdir / 'controller.log'}")
            if fed["cycles"] == 0:  # the plant's clock starts the controller's cycles
                tick.put(messages.ClockTick(0, 0.0).encode())
            time.sleep(0.1)
        with lock:
            cpu = process_cpu_s(controller.pid) - fed["cpu0"]
            switches = context_switches(controller.pid) - fed["switches0"]
            sys_cpu = system_cpu_s(controller.pid) - fed["sys0"]
            n = fed["cycles"] - FIRST_MEASURED
            wall = time.monotonic() - fed["t0"]
        controller.terminate()
        try:
            controller.wait(60)  # it saves its series first
        except subprocess.TimeoutExpired:
            log = workdir / "controller.log"
            raise SystemExit(f"the controller did not stop: see {log}") from None
        series = workdir / "controller_series.npz"
        if not series.exists():
            log = (workdir / "controller.log").read_text()[-3000:]
            raise SystemExit(f"the controller saved no series; its log ends:\n{log}")
        active = np.load(series)["active"]
        ctl = json.loads((workdir / "controller_report.json").read_text())
        window = cycles[FIRST_MEASURED : FIRST_MEASURED + n]
        result = {
            "carrier": carrier,
            "bursts": bursts,
            "feed": feed,
            "cpu_us_per_cycle": cpu / n * 1e6,
            "kernel_us_per_cycle": sys_cpu / n * 1e6,
            "cycles": n,
            "cycles_per_s": n / wall,
            "context_switches_per_cycle": switches / n,
            "active_fraction": float(active.mean()) if len(active) else 0.0,
            "deadline_misses": ctl["deadline_misses"],
            "skipped_cycles": ctl["skipped_cycles"],
            "rx_frames_per_cycle": sum(len(c[0]) for c in window) / len(window),
            # The recording's controller sent SYNC: this one does not with sync = drive.
            "tx_frames_per_cycle": sum(c[2] for c in window) / len(window) - (sync == "drive"),
            "sync": sync,
            "zenoh_link": zenoh_link,
        }
        if carrier == "udp_multicast":
            result["own_rx_us_per_frame"] = dropped_frame_cost_us()
        return result
    finally:
        for close in closers:
            try:
                close()
            except Exception as exc:  # noqa: BLE001 - close the rest, and say so
                print(f"closing: {exc}", file=sys.stderr)
        for proc in (controller, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(10)
        if sockets is not None:
            shutil.rmtree(sockets, ignore_errors=True)


# -- what udp_multicast costs beyond SocketCAN -------------------------------------------


def dropped_frame_cost_us(n: int = 100, rounds: int = 20) -> float:
    """CPU one frame costs a udp_multicast bus that drops it (its filter does not
    pass it): what the controller pays for each of its own frames that IP
    multicast loops back. Needs the bench's namespace (a multicast route)."""
    tx = can.Bus(interface="udp_multicast", channel=UDP_GROUP)
    rx = can.Bus(interface="udp_multicast", channel=UDP_GROUP, can_filters=SYNC_FILTER)
    msg = can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)
    try:
        best = float("inf")
        for _ in range(rounds):
            for _ in range(n):
                tx.send(msg)
            time.sleep(0.01)  # all queued on rx's socket
            c0 = time.thread_time()
            for _ in range(n):  # each call reads one frame, drops it, returns None
                rx.recv(timeout=0)
            best = min(best, (time.thread_time() - c0) / n * 1e6)
            if rx._multicast.recv(0) is not None:
                raise RuntimeError("more frames came than were sent")
        return best
    finally:
        tx.shutdown()
        rx.shutdown()


def codec_costs_us(n: int = 20000) -> dict[str, float]:
    """Per frame, us: python-can's udp_multicast msgpack pack and unpack of a TPDO,
    and its SocketCAN build_can_frame and capture_message (on a stand-in socket)."""
    from can.interfaces.socketcan import constants
    from can.interfaces.socketcan.socketcan import build_can_frame, capture_message
    from can.interfaces.udp_multicast.utils import pack_message, unpack_message

    msg = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
    blob = pack_message(msg)
    frame = build_can_frame(msg)
    stamp = [(socket.SOL_SOCKET, constants.SO_TIMESTAMPNS, struct.pack("@ll", 1, 2))]

    class Prepared:  # a CAN_RAW socket that always has this frame waiting
        def recvmsg(self, *_):
            return frame, stamp, 0, ("can0",)

    sock = Prepared()
    cases = {
        "udp_pack": lambda: pack_message(msg),
        "udp_unpack": lambda: unpack_message(blob, replace={"timestamp": 1.0}, check=True),
        "socketcan_build": lambda: build_can_frame(msg),
        "socketcan_capture": lambda: capture_message(sock),
    }
    out = {}
    for name, f in cases.items():
        best = float("inf")
        for _ in range(5):
            c0 = time.thread_time()
            for _ in range(n):
                f()
            best = min(best, (time.thread_time() - c0) / n * 1e6)
        out[name] = best
    return out


def socketcan_estimate_us(run: dict, codec: dict[str, float]) -> float:
    """A udp_multicast run's figure less what SocketCAN would not cost (docstring)."""
    tx, rx = run["tx_frames_per_cycle"], run["rx_frames_per_cycle"]
    return (
        run["cpu_us_per_cycle"]
        - tx * (codec["udp_pack"] - codec["socketcan_build"])
        - rx * (codec["udp_unpack"] - codec["socketcan_capture"])
        - tx * run["own_rx_us_per_frame"]
    )


# -- the udp_multicast carrier's network namespace ---------------------------------------


def run_in_namespace(
    mcap: Path, duration: float, workdir: Path, n: int, sync: str = "controller"
) -> dict:
    """One udp_multicast run in a network namespace made for it and removed after:
    this script again, ``--inside``, under ``ip netns exec``; its JSON comes back."""
    ns = f"isphil-bc-{os.getpid()}-{n}"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    proc = None
    try:
        for cmd in (
            ["ip", "link", "set", "lo", "up"],
            ["ip", "link", "set", "lo", "multicast", "on"],
            ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"],
        ):
            subprocess.run(["ip", "netns", "exec", ns, *cmd], check=True)
        argv = [sys.executable, str(Path(__file__).resolve()), "--inside", "--recording"]
        argv += [str(mcap), "--duration", str(duration), "--workdir", str(workdir)]
        argv += ["--sync", sync]
        proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, *argv],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its router and controller in its process group
        )
        out, _ = proc.communicate(timeout=duration + 300)
        if proc.returncode != 0:
            raise SystemExit(f"the udp_multicast run failed (exit {proc.returncode})")
        return json.loads(out.strip().splitlines()[-1])
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # its finally blocks stop what it started
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        subprocess.run(["ip", "netns", "del", ns], check=False)


def record(mcap: Path, duration: float, tmp: Path) -> None:
    p = launch.start_all(
        "--duration",
        str(duration + 1),
        "--record",
        str(mcap),
        "--run-dir",
        str(tmp / "rec"),
        timeout=3600,
    )
    if p.returncode != 0:
        sys.exit(f"recording failed:\n{p.stderr[-2000:]}")


def comma_list(what: str, choices: tuple[str, ...]):
    """An argparse type: a comma list of some of ``choices``."""

    def parse(text: str) -> list[str]:
        names = [c.strip() for c in text.split(",") if c.strip()]
        if not names or any(c not in choices for c in names):
            raise argparse.ArgumentTypeError(f"{what} are {', '.join(choices)}, got {text!r}")
        return names

    return parse


def feeding(bursts: bool, feed: str = "drives") -> str:
    if not bursts:
        return "one sample per frame"
    return "one burst per drive per cycle" if feed == "drives" else "one burst per cycle (a rack)"


def report(carrier: str, runs: list[dict]) -> str:
    per_cycle = [r["cpu_us_per_cycle"] for r in runs]
    active = [r["active_fraction"] for r in runs]
    late = [r["deadline_misses"] / r["cycles"] for r in runs]
    rate = [r["cycles_per_s"] for r in runs]
    switches = [r["context_switches_per_cycle"] for r in runs]
    kernel = [r["kernel_us_per_cycle"] for r in runs]
    over = f" ({LINKS[runs[0]['zenoh_link']]})" if carrier == "zenoh" else ""
    fed = feeding(runs[0]["bursts"], runs[0]["feed"])
    return (
        f"controller alone, fed at 1 kHz, CAN on {carrier}{over}, SYNC from the "
        f"{runs[0]['sync']} (drive frames fed {fed}): CPU per cycle median "
        f"{statistics.median(per_cycle):.0f} us "
        f"(runs {', '.join(f'{x:.0f}' for x in per_cycle)}; target <= 250 us), "
        f"of it in the kernel {', '.join(f'{x:.0f}' for x in kernel)} us; "
        f"active_fraction {', '.join(f'{x:.3f}' for x in active)}; "
        f"cycles per s {', '.join(f'{x:.0f}' for x in rate)}; "
        f"deadline misses per cycle {', '.join(f'{x:.2f}' for x in late)}; "
        f"context switches per cycle {', '.join(f'{x:.1f}' for x in switches)}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--recording", type=Path, help="the lockstep recording; made there if missing"
    )
    parser.add_argument(
        "--can-carrier", type=comma_list("carriers", CARRIERS), default=["zenoh"], metavar="C[,C]"
    )
    parser.add_argument(
        "--no-bursts",
        action="store_true",
        help="zenoh carrier: feed one Zenoh sample per drive frame (default: each drive's "
        "frames of a cycle as one burst)",
    )
    parser.add_argument(
        "--feed",
        choices=("drives", "rack"),
        default="drives",
        help="zenoh carrier with bursts: a burst per drive per cycle, as a process per "
        "drive sends them (default), or one per cycle, as a rack of the three sends them",
    )
    parser.add_argument(
        "--sync",
        type=comma_list("SYNC producers", SYNCS),
        default=["controller"],
        metavar="S[,S]",
        help="who times SYNC: controller (its schedule, default) or drive (this script, "
        "as the drive that produces SYNC); a comma list alternates run by run",
    )
    parser.add_argument(
        "--zenoh-link",
        type=comma_list("Zenoh links", tuple(LINKS)),
        default=["router"],
        metavar="L[,L]",
        help="zenoh carrier: router (the script and the controller clients of a router, "
        "over loopback TCP, default) or peer (two peers on a Unix stream socket, as a "
        "one-host run links its services); a comma list alternates run by run",
    )
    # One udp_multicast run, in the namespace run_in_namespace made: its JSON on stdout.
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    # SIGTERM unwinds (finally: processes stopped, namespace removed), as Ctrl-C does.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(f"{Path(__file__).name}: terminated"))
    if args.inside:
        run = run_once(
            args.recording, args.duration, args.workdir, "udp_multicast", sync=args.sync[0]
        )
        print(json.dumps(run))
        return
    ways = [
        (c, y, z)
        for c in args.can_carrier
        for y in args.sync
        for z in (args.zenoh_link if c != "udp_multicast" else ["router"])
    ]
    runs: dict[tuple[str, str, str], list[dict]] = {w: [] for w in ways}
    if "zenoh" in args.can_carrier:
        print(
            f"zenoh carrier: drive frames fed {feeding(not args.no_bursts, args.feed)}", flush=True
        )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mcap = args.recording or tmp / "lockstep.mcap"
        if not mcap.exists():
            mcap.parent.mkdir(parents=True, exist_ok=True)
            record(mcap, args.duration, tmp)
        if args.repeat < 1:
            return
        for i in range(args.repeat):
            for carrier, sync, link in ways:  # alternating, run by run
                workdir = tmp / f"ctl{i}-{carrier}-{sync}-{link}"
                workdir.mkdir()
                if carrier != "udp_multicast":
                    run = run_once(
                        mcap,
                        args.duration,
                        workdir,
                        carrier,
                        bursts=not args.no_bursts,
                        feed=args.feed,
                        sync=sync,
                        zenoh_link=link,
                    )
                else:
                    run = run_in_namespace(mcap, args.duration, workdir, i, sync)
                print(json.dumps(run), flush=True)
                runs[carrier, sync, link].append(run)
    for (carrier, _, _), done in runs.items():
        print(report(carrier, done))
    if len(runs) > 1:
        print(
            "side by side, median us per cycle: "
            + " | ".join(
                f"{c}{f' ({z})' if c != 'udp_multicast' else ''}, SYNC from the {y} "
                f"{statistics.median(r['cpu_us_per_cycle'] for r in done):.0f}"
                for (c, y, z), done in runs.items()
            )
        )
    for (carrier, sync, _), done in runs.items():
        if carrier != "udp_multicast":
            continue
        codec = codec_costs_us()
        est = [socketcan_estimate_us(r, codec) for r in done]
        r0 = done[0]
        print(
            "per frame, us: "
            + ", ".join(f"{k} {v:.2f}" for k, v in codec.items())
            + ", udp_multicast own frame dropped "
            + ", ".join(f"{r['own_rx_us_per_frame']:.2f}" for r in done)
            + f"; per cycle the controller sends {r0['tx_frames_per_cycle']:.2f} frames"
            f" and receives {r0['rx_frames_per_cycle']:.2f}"
        )
        print(
            f"SocketCAN estimate, SYNC from the {sync} (udp_multicast less msgpack and its "
            f"own frames): median "
            f"{statistics.median(est):.0f} us (runs {', '.join(f'{x:.0f}' for x in est)})"
        )


if __name__ == "__main__":
    main()
