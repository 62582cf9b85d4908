"""The distributed loop, every service and a router on this machine: lockstep
real-time factor, CPU per service per simulated second, and the real-time
metrics at 1 kHz and 500 Hz, medians of --repeat runs, in one table.

- lockstep: ``real_time_factor`` of a --duration run (target >= 1.0, goal 2).
- CPU per simulated second, per process, router included (target <= 1.5 s/s in
  all): a long run minus a short one (--short s), from /proc (cpu/NAME.json of
  the run folder), so start-up cancels out.
- real time, --rt-duration s at 1 kHz and 500 Hz: deadline misses (CiA 301: a
  drive without its RPDO at the next SYNC; target <= 5 % at 1 kHz, <= 1 % at
  500 Hz), SYNC-to-RPDO at the drive p50/p99 (target p99 <= 2 ms at 1 kHz), SYNC
  jitter p50/p99 (the period error of the SYNC schedule).
- start-up: launch to control on (target <= 5 s warm).

--zenoh-mode peer,client puts the two session layouts side by side (one host:
peer to peer is start_all's default, client goes through the router); --sync
controller,cyclic the two SYNC producers (the controller's schedule, the bus's
cyclic task); --rates the real-time rates.

Usage: python bench/bench_distributed.py [--duration 20] [--short 2] [--rt-duration 30]
       [--repeat 3] [--skip-realtime] [--zenoh-mode peer[,client]]
       [--sync controller[,cyclic]] [--rates 1000,500]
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


def run_start_all(*args: str) -> dict:
    # start_all's sessions come from isp_hil.transport.zenoh_session: multicast
    # scouting off, explicit loopback endpoints (peers gossip through the router).
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.run(
            ["bash", str(ROOT / "ops" / "start_all.sh"), "--json", "--run-dir", tmp, *args],
            capture_output=True,
            text=True,
            timeout=3600,
        )
    if p.returncode != 0:
        sys.exit(f"start_all {' '.join(args)} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout)


def median(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def row(name: str, values, unit: str = "", fmt: str = ".3g") -> str:
    m = median(values)
    runs = ", ".join("-" if v is None else format(v, fmt) for v in values)
    shown = "-" if m is None else format(m, fmt)
    return f"| {name} | {shown} {unit} | {runs} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--short", type=float, default=2.0)
    parser.add_argument("--rt-duration", type=float, default=30.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-realtime", action="store_true")
    parser.add_argument("--zenoh-mode", default="peer", help="peer, client or peer,client")
    parser.add_argument(
        "--sync",
        default="controller",
        help="real time: who times SYNC, controller, cyclic or controller,cyclic",
    )
    parser.add_argument("--rates", default="1000,500", help="real-time rates, Hz")
    args = parser.parse_args()
    lines = ["| figure | median | runs |", "| --- | --- | --- |"]
    for mode in args.zenoh_mode.split(","):
        lines += measure(args, mode)
    print("\n".join(lines))


def measure(args, mode: str) -> list[str]:
    """The table's rows for one session layout (start_all --zenoh-mode)."""

    def start_all(*more: str) -> dict:
        return run_start_all("--zenoh-mode", mode, *more)

    lines = []
    long_runs, short_runs = [], []
    for _ in range(args.repeat):
        long_runs.append(start_all("--duration", str(args.duration)))
        short_runs.append(start_all("--duration", str(args.short)))
    lines.append(
        row(
            f"{mode}, lockstep {args.duration:g} s: real_time_factor",
            [m["real_time_factor"] for m in long_runs],
        )
    )
    lines.append(
        row(
            f"{mode}, lockstep: startup_s (launch to control on)",
            [m["startup_s"] for m in long_runs],
            "s",
        )
    )
    simulated = args.duration - args.short
    per_run = [
        {p: (lg["cpu_s"][p] - sh["cpu_s"].get(p, 0.0)) / simulated for p in lg["cpu_s"]}
        for lg, sh in zip(long_runs, short_runs, strict=True)
    ]
    for p in sorted(per_run[0]):
        lines.append(
            row(f"{mode}, lockstep CPU s per simulated s: {p}", [r.get(p) for r in per_run])
        )
    lines.append(
        row(f"{mode}, lockstep CPU s per simulated s: all", [sum(r.values()) for r in per_run])
    )
    if not args.skip_realtime:
        for sync, rate in [
            (s, int(r)) for s in args.sync.split(",") for r in args.rates.split(",")
        ]:
            runs = [
                start_all(
                    "--duration", str(args.rt_duration), "--clock", "realtime",
                    "--rate", str(rate), "--sync", sync,
                )
                for _ in range(args.repeat)
            ]  # fmt: skip
            for key, unit in (
                ("deadline_miss_rate", ""),
                ("sync_to_torque_p50_us", "us"),
                ("sync_to_torque_p99_us", "us"),
                ("sync_jitter_p50_us", "us"),
                ("sync_jitter_p99_us", "us"),
                ("skipped_cycles", ""),
            ):
                lines.append(
                    row(
                        f"{mode}, sync {sync}, real time {rate} Hz: {key}",
                        [m.get(key) for m in runs],
                        unit,
                    )
                )
            lines.append(
                row(
                    f"{mode}, sync {sync}, real time {rate} Hz: "
                    f"max rpy_err_max_deg, t in [10, {args.rt_duration:g}] s",
                    [max(m["rpy_err_max_deg"]) if m.get("rpy_err_max_deg") else None for m in runs],
                )
            )
    return lines


if __name__ == "__main__":
    main()
