"""Soak: a long lockstep run under a fault plan, recorded, watched for leaks.

Runs ops/start_all.sh --record for --duration simulated seconds (default 600)
under a plan of 1 % dropped TPDOs, a gyro bias step and a 2 s INS outage. While
it runs, samples every service's resident memory (VmRSS) and open descriptors
from /proc; at the end prints, per service, RSS and descriptors at the start
(once the run has simulated 10 s, or a fifth of a shorter run) and at the end
of the loop (the last sample before the plant reported its last step),
and, per key, the recorded count against the published count (the target:
nothing lost, no growth beyond start-up).
Usage: python bench/bench_soak.py [--duration 600] [--keep DIR] [--zenoh ENDPOINT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PLAN = """
[[fault]]
kind = "can_drop"
objects = ["TPDO"]
fraction = 0.01
[[fault]]
kind = "gyro_bias"
start_s = {bias_s}
dps = [0.01, 0.0, 0.0]
[[fault]]
kind = "ins_outage"
start_s = {outage_s}
end_s = {outage_end_s}
"""


def proc_sample(pid: int) -> tuple[int, int] | None:
    """(VmRSS in KiB, open descriptors) of a process, or None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    rss = [int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS")]
    return (rss[0], fds) if rss else None  # no VmRSS: exiting, a zombie


def plant_progress(run_dir: Path) -> tuple[float | None, bool]:
    """(the simulated s the plant last reported, None before it runs; whether its
    loop has finished), from its log."""
    try:
        lines = (run_dir / "plant.log").read_text().splitlines()
    except OSError:
        return None, False
    t, finished = None, False
    for line in lines:
        msg = json.loads(line).get("msg")
        if msg == "running":
            t = 0.0
        elif msg == "progress":
            t = float(json.loads(line)["t"])
        finished = finished or msg == "finished"
    return t, finished


def read_pids(run_dir: Path) -> dict[str, int]:
    try:
        lines = (run_dir / "pids").read_text().splitlines()
    except OSError:
        return {}
    return {name: int(pid) for pid, name in (line.split() for line in lines if line.strip())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--keep", metavar="DIR", help="keep the run folder here")
    parser.add_argument("--zenoh", metavar="ENDPOINT", help="the run's router endpoint")
    args = parser.parse_args()
    from isp_hil.runtime.recording import summary_counts

    d = args.duration
    tmp = tempfile.TemporaryDirectory()
    run_dir = Path(args.keep or tmp.name).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    plan = run_dir / "soak-faults.toml"
    plan.write_text(PLAN.format(bias_s=0.3 * d, outage_s=0.6 * d, outage_end_s=0.6 * d + 2.0))
    mcap = run_dir / "soak.mcap"
    cmd = ["bash", str(ROOT / "ops" / "start_all.sh"), "--json", "--duration", str(d)]
    cmd += ["--run-dir", str(run_dir / "run"), "--faults", str(plan), "--record", str(mcap)]
    cmd += ["--zenoh", args.zenoh] if args.zenoh else []
    print(f"soak: lockstep {d:g} s under {plan.name}, recorded to {mcap.name}", flush=True)
    out = open(run_dir / "start_all.out", "w")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    first: dict[str, tuple[int, int]] = {}
    last: dict[str, tuple[int, int]] = {}
    # "start" is once the run has simulated warm_s: the services' memory grows in
    # the first seconds of the loop (kernels, buffers, allocator arenas), then not.
    warm_s = min(10.0, 0.2 * d)
    t0 = time.monotonic()
    while proc.poll() is None:
        time.sleep(2.0)
        pids = read_pids(run_dir / "run")
        samples = {n: s for n, p in pids.items() if (s := proc_sample(p)) is not None}
        t, finished = plant_progress(run_dir / "run")
        if not first and (t or 0.0) >= warm_s:
            first = dict(samples)
        if first and not finished and (t or 0.0) < d:  # saving the series is not the run
            last.update(samples)
        if int(time.monotonic() - t0) % 60 < 2:
            print(f"  {time.monotonic() - t0:5.0f} s wall, {len(samples)} processes", flush=True)
    out.close()
    if proc.returncode != 0:
        sys.exit(f"start_all failed ({proc.returncode}); see {run_dir / 'start_all.out'}")
    header = ("service", "RSS start", "RSS end", "fds start", "fds end")
    print(f"\nstart: at t = {warm_s:g} s simulated; end: the last sample before the loop ended")
    print("{:12s} {:>10s} {:>10s} {:>9s} {:>7s}".format(*header))
    for name in sorted(first):
        (r0, f0), (r1, f1) = first[name], last.get(name, first[name])
        print(f"{name:12s} {r0 / 1024:8.1f} M {r1 / 1024:8.1f} M {f0:9d} {f1:7d}")
    published: dict[str, int] = {}
    for path in (run_dir / "run" / "published").glob("*.json"):
        for key, n in json.loads(path.read_text()).items():
            published[key] = published.get(key, 0) + n
    recorded = summary_counts(mcap)
    # Health is periodic: it goes on after the recorder stops, and the recorder does
    # not record its own. Every other key must be recorded as often as it was put.
    lost = {
        k: (n, recorded.get(k, 0))
        for k, n in published.items()
        if recorded.get(k, 0) != n and "/health/" not in k
    }
    print(f"\n{'key':40s} {'published':>10s} {'recorded':>10s}")
    for key in sorted(published):
        print(f"{key:40s} {published[key]:10d} {recorded.get(key, 0):10d}")
    print("(health keys: periodic, not compared)")
    print("\nnothing lost" if not lost else f"\nLOST on {len(lost)} key(s): {lost}")


if __name__ == "__main__":
    main()
