"""The distributed loop: lockstep real-time factor and real-time latency.

Runs ops/start_all.sh (seven services and a router on this machine) --repeat
times per clock and prints the medians: the lockstep real-time factor at 1 kHz
(target >= 1.0), and in real time the SYNC-to-torque-applied latency p50/p99
(target p99 <= 1 ms) and the deadline-miss rate (target < 0.1 %).
Usage: python bench/bench_distributed.py [--duration 5] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_all(*args: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.run(
            ["bash", str(ROOT / "ops" / "start_all.sh"), "--json", "--run-dir", tmp, *args],
            capture_output=True,
            text=True,
            timeout=3600,
        )
    if p.returncode != 0:
        sys.exit(f"start_all failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    d = str(args.duration)
    lock = [start_all("--duration", d)["real_time_factor"] for _ in range(args.repeat)]
    print(
        f"lockstep, 1 kHz, {d} s, 7 processes: real-time factor median "
        f"{statistics.median(lock):.3f} (runs {', '.join(f'{x:.3f}' for x in lock)})"
    )
    rt = [start_all("--duration", d, "--clock", "realtime") for _ in range(args.repeat)]
    for key, unit in (
        ("sync_to_torque_p50_us", "us"),
        ("sync_to_torque_p99_us", "us"),
        ("deadline_miss_rate", ""),
        ("cycle_p50_us", "us"),
        ("cycle_p99_us", "us"),
        ("real_time_factor", ""),
    ):
        values = [m.get(key) for m in rt if m.get(key) is not None]
        if values:
            print(
                f"real time, 1 kHz: {key} median {statistics.median(values):.4g} {unit} "
                f"(runs {', '.join(f'{x:.4g}' for x in values)})"
            )


if __name__ == "__main__":
    main()
