"""Real-time factor of the embedded loop at 1 kHz, per controller.

Runs each controller for --duration simulated seconds, --repeat times, and
prints the median real-time factor (simulated seconds per wall second).
Usage: python bench/bench_embedded.py [--duration 10] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics

from isp_hil.scenario import Scenario
from isp_hil.sim import run
from services.controller.config import KINDS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"embedded loop, 1 kHz, {args.duration:g} s simulated, median of {args.repeat}")
    for kind in KINDS:
        factors = []
        for _ in range(args.repeat):
            scenario = Scenario(duration_s=args.duration)
            scenario.controller.kind = kind
            factors.append(run(scenario, progress=False).metrics["real_time_factor"])
        step_us = 1e3 / statistics.median(factors)
        print(
            f"{kind:10s} real-time factor {statistics.median(factors):6.2f}  "
            f"(min {min(factors):.2f}, max {max(factors):.2f}; {step_us:.0f} us per step)"
        )


if __name__ == "__main__":
    main()
