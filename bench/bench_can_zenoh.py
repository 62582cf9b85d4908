"""Round-trip latency of one CAN frame over the ``zenoh`` python-can interface.

Two processes, one router, all on loopback: this process sends an 8-byte frame
with ``can.Bus(interface="zenoh")``, an echo process answers it with the next
identifier, and the time until the answer arrives is one round trip (two
router hops each way). p50/p99/max over ``--rounds`` round trips per run, the
median of ``--runs`` runs. A baseline does the same with bare Zenoh
publishers and subscribers (same payload bytes, same callback -> queue -> loop
hand-off, no python-can), to show what the plugin adds.

``--pause`` waits that long (ms) before each round trip, one table row per
pause: a loop that cycles at 100 Hz leaves both processes idle between frames,
and on a VM waking an idle CPU costs more than a hop (README.md, "Known limits").

    python bench/bench_can_zenoh.py [--rounds 2000] [--runs 3] [--pause 0,1,10]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import signal
import socket
import statistics
import subprocess
import sys
import time

PING_ID = 0x100
PONG_ID = 0x101
CHANNEL = "bench"
RAW_PING = "bench_raw_ping"
RAW_PONG = "bench_raw_pong"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- echo side (a child process) -------------------------------------------------------


def echo_plugin(connect: str) -> None:
    import can

    bus = can.Bus(interface="zenoh", channel=CHANNEL, connect=connect)
    print("ready", flush=True)
    pong = can.Message(arbitration_id=PONG_ID, is_extended_id=False, data=bytes(8))
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            msg = bus.recv()
            if msg is not None and msg.arbitration_id == PING_ID:
                pong.data = msg.data
                bus.send(pong)
    bus.shutdown()


def echo_raw(connect: str) -> None:
    from bus_schemas import keys
    from isp_hil.runtime.transport.zenoh_session import open_session

    session = open_session("client", connect)
    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    pub = session.declare_publisher(keys.can_frames(RAW_PONG))
    session.declare_subscriber(keys.can_frames(RAW_PING), lambda s: inbox.put(s.payload.to_bytes()))
    print("ready", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            pub.put(inbox.get())
    session.close()


# --- ping side ---------------------------------------------------------------------------


def ping_plugin(connect: str, rounds: int, warmup: int, pause_s: float) -> list[float]:
    import can

    bus = can.Bus(interface="zenoh", channel=CHANNEL, connect=connect)
    try:
        if not bus.wait_for_receivers(10.0):
            raise RuntimeError("the echo process never subscribed")
        ping = can.Message(arbitration_id=PING_ID, is_extended_id=False, data=bytes(8))
        out = []
        for i in range(warmup + rounds):
            ping.data = i.to_bytes(8, "little")
            if pause_s:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            bus.send(ping)
            while True:
                msg = bus.recv(2.0)
                if msg is None:
                    raise RuntimeError(f"no answer to round trip {i}")
                if msg.arbitration_id == PONG_ID and msg.data == ping.data:
                    break
            if i >= warmup:
                out.append(time.perf_counter() - t0)
        return out
    finally:
        bus.shutdown()


def ping_raw(connect: str, rounds: int, warmup: int, pause_s: float) -> list[float]:
    import can

    from bus_schemas import can_frame, keys
    from isp_hil.runtime.transport.zenoh_session import open_session

    session = open_session("client", connect)
    try:
        inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        pub = session.declare_publisher(keys.can_frames(RAW_PING))
        session.declare_subscriber(
            keys.can_frames(RAW_PONG), lambda s: inbox.put(s.payload.to_bytes())
        )
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError("the echo process never subscribed")
            time.sleep(0.01)
        ping = can.Message(arbitration_id=PING_ID, is_extended_id=False, data=bytes(8))
        out = []
        for i in range(warmup + rounds):
            ping.data = i.to_bytes(8, "little")
            payload = can_frame.encode(ping, timestamp=0.0)
            if pause_s:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            pub.put(payload)
            while inbox.get(timeout=2.0) != payload:
                pass
            if i >= warmup:
                out.append(time.perf_counter() - t0)
        return out
    finally:
        session.close()


def percentile(sorted_values: list[float], q: float) -> float:
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[k]


def start(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        raise RuntimeError(f"{args} exited with {proc.wait()} before it was ready")
    return proc


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000, help="round trips per run")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument(
        "--pause", default="0", help="ms before each round trip; several: 0,1,10 (default 0)"
    )
    parser.add_argument("--echo", choices=("plugin", "raw"), help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        (echo_plugin if args.echo == "plugin" else echo_raw)(args.connect)
        return 0

    try:
        pauses = [float(p) for p in args.pause.split(",")]
    except ValueError:
        parser.error(f"--pause: comma-separated milliseconds, got {args.pause!r}")
    if any(p < 0 or p != p for p in pauses):
        parser.error("--pause: milliseconds >= 0")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ)
    router = start(
        [sys.executable, "-m", "isp_hil.runtime.transport.zenoh_session", "--listen", endpoint], env
    )
    try:
        print(f"router {endpoint}; {args.runs} runs x {args.rounds} round trips, 8-byte frame")
        table = []
        for mode, ping in (("zenoh plugin", ping_plugin), ("bare zenoh", ping_raw)):
            echo_mode = "plugin" if ping is ping_plugin else "raw"
            echo = start(
                [sys.executable, __file__, "--echo", echo_mode, "--connect", endpoint], env
            )
            try:
                for pause_ms in pauses:
                    stats = []
                    for run in range(args.runs):
                        rtt = ping(endpoint, args.rounds, args.warmup, pause_ms / 1000.0)
                        rtt.sort()
                        p50, p99 = percentile(rtt, 0.50), percentile(rtt, 0.99)
                        stats.append((p50, p99, rtt[-1]))
                        print(
                            f"  {mode:12s} pause {pause_ms:g} ms run {run + 1}: "
                            f"p50 {p50 * 1e6:7.1f} us  p99 {p99 * 1e6:7.1f} us  "
                            f"max {rtt[-1] * 1e6:8.1f} us"
                        )
                    med = [statistics.median(s[k] for s in stats) for k in range(3)]
                    table.append((mode, pause_ms, med))
            finally:
                stop(echo)
    finally:
        stop(router)
    print(f"\nround trip, median of {args.runs} runs")
    print(f"{'link':12s}  {'pause':>8s}  {'p50':>9s}  {'p99':>9s}  {'max':>9s}")
    for mode, pause_ms, med in table:
        p50, p99, top = (f"{v * 1e6:.0f} us" for v in med)
        print(f"{mode:12s}  {pause_ms:>5g} ms  {p50:>9s}  {p99:>9s}  {top:>9s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
