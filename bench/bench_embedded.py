"""Real-time factor of the embedded run at 1 kHz, per controller: of the loop, and
of the whole ``isp-hil sim`` command (interpreter start, imports, set-up and
kernel loading included), median of --repeat runs.

Each run is its own ``isp-hil sim --json`` process, so the command's figure is
what a user waits for; the loop's figure is the run's own ``real_time_factor``.
Usage: python bench/bench_embedded.py [--duration 60] [--repeat 3]
                                      [--controllers stc,stc-hosmo] [--preset hardware]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

from services.controller.config import KINDS


def one_run(kind: str, duration: float, preset: str) -> tuple[float, float, float]:
    """(loop real-time factor, command real-time factor, start-up s) of one command."""
    argv = [sys.executable, "-m", "isp_hil.cli", "sim", "--json", "--quiet"]
    argv += ["--controller", kind, "--duration", str(duration), "--preset", preset]
    t0 = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"isp-hil sim failed ({p.returncode}): {p.stderr[-2000:]}")
    metrics = json.loads(p.stdout)
    return metrics["real_time_factor"], duration / wall, metrics["startup_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--controllers", default="stc,stc-hosmo,ppi,ctpid")
    parser.add_argument("--preset", default="hardware")
    args = parser.parse_args()
    kinds = [k for k in args.controllers.split(",") if k]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        parser.error(f"unknown controller(s): {', '.join(bad)}")
    print(
        f"isp-hil sim, {args.preset} preset, 1 kHz, {args.duration:g} s simulated, "
        f"median of {args.repeat}"
    )
    print(f"{'controller':10s} {'loop':>7s} {'command':>8s} {'start-up':>9s}  us/step")
    for kind in kinds:
        runs = [one_run(kind, args.duration, args.preset) for _ in range(args.repeat)]
        loop, command, startup = (statistics.median(r[i] for r in runs) for i in range(3))
        print(
            f"{kind:10s} {loop:6.2f}x {command:7.2f}x {startup:8.2f}s  {1e3 / loop:7.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
