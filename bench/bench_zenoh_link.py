"""Two Zenoh peers on one host, linked over loopback TCP or over a Unix stream
socket (the link a one-host run's services use, ``isp_hil.launcher.peer_listen``):
round trip and CPU per exchange.

This process pings (a 120-byte sample, about a burst of a cycle's RPDOs) and an
echo process it starts answers each ping from its subscriber callback, as a
service answers on Zenoh's thread; 1 ms between pings, as at 1 kHz. Both
sessions are the project's (``open_session``: multicast scouting off, explicit
endpoints, the one-worker ``ZENOH_RUNTIME``). Per run: round trip p50 and p99,
and process CPU per exchange of the pinging and of the echoing side; the links
alternate run by run, --runs of each, medians printed.

    python bench/bench_zenoh_link.py [--pings 3000] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from isp_hil.launcher import free_port
from isp_hil.runtime.transport.zenoh_session import UNIX_STREAM, on_zenoh_thread, open_session

PING, PONG = "bench/link/ping", "bench/link/pong"
WARMUP = 200


def echo(listen: str, pings: int) -> None:
    """The answering side: until it has echoed every ping, then its CPU per exchange."""
    session = open_session("peer", connect=[], listen=[listen])
    pong = session.declare_publisher(PONG)
    seen = [0, 0.0]

    def answer(sample) -> None:
        pong.put(sample.payload.to_bytes())
        seen[0] += 1
        if seen[0] == WARMUP:
            seen[1] = time.process_time()

    session.declare_subscriber(PING, on_zenoh_thread(answer))
    print("ready", flush=True)
    while seen[0] < WARMUP + pings:
        time.sleep(0.01)
    print(json.dumps({"echo_cpu_us": (time.process_time() - seen[1]) / pings * 1e6}), flush=True)
    session.close()


def ping(endpoint: str, pings: int) -> dict:
    proc = subprocess.Popen(
        [sys.executable, __file__, "--echo", endpoint, "--pings", str(pings)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        session = open_session("peer", connect=[endpoint], listen=[])
        answered = threading.Event()
        session.declare_subscriber(PONG, on_zenoh_thread(lambda sample: answered.set()))
        publisher = session.declare_publisher(PING)
        time.sleep(0.5)  # the subscriptions meet
        payload, rtt = bytes(120), []
        for i in range(WARMUP + pings):
            if i == WARMUP:
                cpu0 = time.process_time()
            answered.clear()
            start = time.perf_counter()
            publisher.put(payload)
            if not answered.wait(1.0):
                raise SystemExit(f"no answer over {endpoint}")
            if i >= WARMUP:
                rtt.append((time.perf_counter() - start) * 1e6)
            time.sleep(0.001)
        cpu = (time.process_time() - cpu0) / pings * 1e6
        echo_cpu = json.loads(proc.stdout.readline())["echo_cpu_us"]
        session.close()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    rtt.sort()
    return {
        "p50": rtt[len(rtt) // 2],
        "p99": rtt[int(len(rtt) * 0.99)],
        "ping_cpu": cpu,
        "echo_cpu": echo_cpu,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pings", type=int, default=3000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--echo", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        echo(args.echo, args.pings)
        return
    runs: dict[str, list[dict]] = {"tcp": [], "unix": []}
    with tempfile.TemporaryDirectory(prefix="isp-hil-") as tmp:
        for i in range(args.runs):
            for link in runs:  # alternating, run by run
                endpoint = (
                    f"tcp/127.0.0.1:{free_port()}"
                    if link == "tcp"
                    else f"{UNIX_STREAM}{Path(tmp) / f'link{i}.sock'}"
                )
                run = ping(endpoint, args.pings)
                print(f"{link}: " + ", ".join(f"{k} {v:.0f} us" for k, v in run.items()))
                runs[link].append(run)
    for link, done in runs.items():
        medians = {k: statistics.median(r[k] for r in done) for k in done[0]}
        print(
            f"{link} link, medians of {len(done)} runs: round trip p50 {medians['p50']:.0f} us, "
            f"p99 {medians['p99']:.0f} us; CPU per exchange: pinging side "
            f"{medians['ping_cpu']:.0f} us, echoing side {medians['echo_cpu']:.0f} us"
        )


if __name__ == "__main__":
    main()
