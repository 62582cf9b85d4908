"""The floor under bench_controller.py: what a process shaped like the controller
costs over zenoh-python at 1 kHz with no model, no CANopen and no law in it.

Three processes of this script, through a router of the project (``isp-hil
router``): a feeder answers each SYNC with six 29-byte samples (the TPDOs) and
one MAVLink-sized sample every fifth cycle; the measured process sends SYNC on
an absolute 1 ms schedule, takes the six samples in a callback on Zenoh's
thread, and sends three RPDO-sized samples and a telemetry-sized one. Its CPU
time from /proc over the cycles is the figure, for four ways of running it:

- ``handover``: the callback wakes the main thread, which sends (the
  controller's loop before this session's change);
- ``inline``: the last sample's callback sends, on Zenoh's thread (the
  controller's loop now);
- ``inline, new thread states``: the same without keeping a Python thread state
  for Zenoh's thread (``isp_hil.runtime.transport.zenoh_session.keep_thread_states``).
- ``inline, bursts``: as ``inline``, with a cycle's frames as one sample each way
  (the six TPDOs in, the three RPDOs out), as the drive rack and the controller
  send them (``ZenohCanBus.burst``): the floor under ``bench_controller.py
  --feed rack``.
- ``inline, bursts, SYNC from the bus``: as ``inline, bursts``, with the feeder
  the bus's SYNC producer, on an absolute 1 ms schedule, sending SYNC and the six
  TPDOs as one sample, and the measured process a SYNC consumer with no timer of
  its own: the floor under ``bench_controller.py --feed rack --sync drive``.

The figures the runtime first chose inline handling and kept thread states on
(an echo and a single stream of samples) are in bench/README.md.

Usage: python bench/bench_controller_floor.py [--cycles 5000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from isp_hil.launcher import free_port, wait_for_port  # noqa: E402
from isp_hil.runtime.transport import zenoh_session  # noqa: E402

# open_session disables multicast scouting and sets every endpoint explicitly.
from isp_hil.runtime.transport.zenoh_session import on_zenoh_thread, open_session  # noqa: E402

TPDOS = 6


RPDOS = 3
FRAME = 29  # bytes of a frame on the bus's key (bus_schemas.can_frame)


def samples(way: str, frames: int) -> list[int]:
    """The frames each sample of a cycle's ``frames`` carries: all in one (a burst),
    or one each."""
    return [frames] if "bursts" in way else [1] * frames


def bus_sync(way: str) -> bool:
    """Whether the feeder produces SYNC (the measured process only answers)."""
    return way.endswith("SYNC from the bus")


def feed(endpoint: str, way: str) -> None:
    zenoh_session.keep_thread_states()
    session = open_session("client", [endpoint], wait=5.0)
    tpdos = [
        (session.declare_publisher(f"floor/tpdo/{i}"), bytes(FRAME * n))
        for i, n in enumerate(samples(way, TPDOS))
    ]
    mavlink = session.declare_publisher("floor/mavlink")
    cycles = [0]

    def on_sync(sample) -> None:
        for pub, payload in tpdos:
            pub.put(payload)
        cycles[0] += 1
        if cycles[0] % 5 == 0:
            mavlink.put(bytes(60))

    if bus_sync(way):  # SYNC with the TPDOs, on the feeder's schedule
        tpdos = [(tpdos[0][0], bytes(FRAME * (TPDOS + 1)))]
        t0 = time.monotonic() + 0.5
        for k in itertools.count():
            delay = t0 + k * 1e-3 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            on_sync(None)
    session.declare_subscriber("floor/sync", on_zenoh_thread(on_sync))
    while True:
        time.sleep(1.0)


def controller(endpoint: str, way: str, cycles: int) -> None:
    if way != "inline, new thread states":
        zenoh_session.keep_thread_states()
    session = open_session("client", [endpoint], wait=5.0)
    sync = session.declare_publisher("floor/sync")
    rpdos = [
        (session.declare_publisher(f"floor/rpdo/{i}"), bytes(FRAME * n))
        for i, n in enumerate(samples(way, RPDOS))
    ]
    tpdo_samples = len(samples(way, TPDOS))
    telemetry = session.declare_publisher("floor/telemetry")
    lock, done = threading.Lock(), threading.Event()
    got = [0]
    inline = way != "handover"
    from_bus = bus_sync(way)

    def send() -> None:
        for pub, payload in rpdos:
            pub.put(payload)
        telemetry.put(bytes(200))

    def on_tpdo(sample) -> None:
        sample.payload.to_bytes()
        with lock:
            got[0] += 1
            if got[0] == tpdo_samples:
                if from_bus:  # no SYNC of this process's resets the count
                    got[0] = 0
                send() if inline else done.set()

    session.declare_subscriber("floor/tpdo/*", on_zenoh_thread(on_tpdo))
    session.declare_subscriber("floor/mavlink", on_zenoh_thread(lambda s: s.payload.to_bytes()))
    time.sleep(1.0)
    warm = cycles // 10
    if from_bus:  # nothing to time: the cycles come with the feeder's SYNC
        time.sleep(warm * 1e-3)
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep((cycles - warm) * 1e-3)
        report(cycles - warm, cpu0, wall0)
    t0 = time.monotonic() + 0.1
    for k in range(cycles):
        if k == warm:
            cpu0, wall0 = time.process_time(), time.monotonic()
        delay = t0 + k * 1e-3 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        with lock:
            got[0] = 0
            done.clear()
        sync.put(bytes(16))
        if not inline:
            done.wait(0.0009)
            send()
    report(cycles - warm, cpu0, wall0)


def report(n: int, cpu0: float, wall0: float) -> None:
    """CPU per cycle (us) and cycles per s over the last n cycles, then exit."""
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    print(f"{cpu / n * 1e6:.1f} {n / wall:.1f}", flush=True)
    os._exit(0)  # kept thread states must not meet the interpreter's finalization


def measure(way: str, cycles: int) -> tuple[float, float]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    me = [sys.executable, __file__]
    procs = [subprocess.Popen([sys.executable, "-m", "isp_hil.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL)]  # fmt: skip
    try:
        wait_for_port(endpoint, [], 20.0)
        procs.append(
            subprocess.Popen([*me, "--role", "feed", "--endpoint", endpoint, "--way", way])
        )
        out = subprocess.run(
            [*me, "--role", "controller", "--endpoint", endpoint, "--way", way,
             "--cycles", str(cycles)],
            capture_output=True, text=True, timeout=300, check=True,
        ).stdout.split()  # fmt: skip
        return float(out[0]), float(out[1])
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--role", choices=("feed", "controller"), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--way", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "feed":
        feed(args.endpoint, args.way)
    elif args.role == "controller":
        controller(args.endpoint, args.way, args.cycles)
    else:
        ways = (
            "handover",
            "inline",
            "inline, new thread states",
            "inline, bursts",
            "inline, bursts, SYNC from the bus",
        )
        print("| way | CPU per cycle, median | runs | cycles/s |")
        print("| --- | --- | --- | --- |")
        for way in ways:
            runs = [measure(way, args.cycles) for _ in range(args.repeat)]
            cpu = [c for c, _ in runs]
            print(
                f"| {way} | {statistics.median(cpu):.0f} us | "
                f"{', '.join(f'{c:.0f}' for c in cpu)} | "
                f"{statistics.median(r for _, r in runs):.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
