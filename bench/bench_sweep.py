"""Sweep throughput: runs per minute with 1 and with 2 Dask workers, side by side.

Each repeat starts a local cluster of N worker processes, warms every worker (imports
and numba kernels: one 0.01 s run), then times ``isp_hil.sweep.run_sweep`` on the
same plan (--runs runs of --duration simulated seconds, STC and P-PI alternating,
one seed each) from the first submission to the last row written. 1 and 2
workers alternate, and the medians of --repeat are printed with their ratio
(the target on 2 cores is at least 1.7x). Cluster start-up is printed apart.
Usage: python bench/bench_sweep.py [--runs 8] [--duration 3] [--repeat 3]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

from isp_hil.sweep import parse_plan, run_sweep


def warm() -> None:
    from isp_hil.runtime.scenario import Scenario
    from isp_hil.sim import run

    run(Scenario(duration_s=0.01), progress=False)


def one(plan, workers: int) -> tuple[float, float]:
    """(start-up s, runs per minute) of one sweep on a fresh local cluster."""
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    client = Client(cluster)
    client.run(warm)
    startup = time.perf_counter() - t0
    try:
        with tempfile.TemporaryDirectory() as out:
            t1 = time.perf_counter()
            outcome = run_sweep(plan, Path(out), scheduler=cluster.scheduler_address, quiet=True)
            wall = time.perf_counter() - t1
        assert outcome.ran == len(plan.runs) and outcome.failed == 0
    finally:
        client.close()
        cluster.close()
    return startup, 60.0 * len(plan.runs) / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    plan = parse_plan(
        {
            "duration_s": args.duration,
            "controllers": ["stc", "ppi"],
            "seeds": max(1, args.runs // 2),
        }
    )
    print(
        f"sweep of {len(plan.runs)} runs of {args.duration:g} s, local cluster, "
        f"median of {args.repeat}"
    )
    results: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for _ in range(args.repeat):
        for workers in (1, 2):
            results[workers].append(one(plan, workers))
    rate = {w: statistics.median(r for _, r in v) for w, v in results.items()}
    for w, v in results.items():
        print(
            f"{w} worker{'s' if w > 1 else ' '}  {rate[w]:6.1f} runs/min"
            f"  (each: {', '.join(f'{r:.1f}' for _, r in v)};"
            f" cluster start-up and warm-up {statistics.median(s for s, _ in v):.1f} s)"
        )
    print(f"2 workers / 1 worker: {rate[2] / rate[1]:.2f}x")


if __name__ == "__main__":
    main()
