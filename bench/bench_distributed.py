"""The distributed loop, every service and a router on this machine: lockstep
real-time factor, CPU per service per simulated second, and the real-time
metrics at 1 kHz and 500 Hz, medians of --repeat runs, in one table.

- lockstep: ``real_time_factor`` of a --duration run (target >= 1.0, goal 2).
- CPU per simulated second, per process, router included (target <= 1.5 s/s in
  all): a long run minus a short one (--short s), from /proc (cpu/NAME.json of
  the run folder), so start-up cancels out.
- real time, --rt-duration s at 1 kHz and 500 Hz: deadline misses (CiA 301: a
  drive without its RPDO at the next SYNC, or with it over a period after SYNC
  was sent; target <= 5 % at 1 kHz, <= 1 % at 500 Hz) and the worst drive's by
  cause (services.drive.service.MISS_CAUSES), SYNC-to-RPDO at the drive p50/p99
  (target p99 <= 2 ms at 1 kHz), SYNC jitter p50/p99 (the period error of the
  SYNC schedule), CPU s per s of all the processes and of the controller (the
  whole run's, start-up included).
- start-up: launch to control on (target <= 5 s warm).

--zenoh-mode peer,client puts the two session layouts side by side (one host:
peer to peer is start_all's default, client goes through the router); --drives
separate,rack a process per drive against one for the three; --sync
controller,cyclic,drive the SYNC producers (the controller's schedule, the bus's
cyclic task, drive node 1's schedule), alternating run by run; --shaft on,off
the plant's and the drives' truth and torques through the shaft (start_all's
default in real time on one host) against over Zenoh (start_all --no-shaft);
--can-interface udp_loopback,zenoh the CAN carriers in real time (start_all's default
on one host, loopback datagrams, against Zenoh); --rates the real-time rates;
--group none,plant+drives+ins a process each against those three in one
(start_all --group).

Usage: python bench/bench_distributed.py [--duration 20] [--short 2] [--rt-duration 30]
       [--repeat 3] [--skip-realtime] [--zenoh-mode peer[,client]] [--drives separate[,rack]]
       [--sync controller[,cyclic][,drive]] [--shaft on[,off]] [--rates 1000,500]
       [--can-interface udp_loopback[,zenoh]] [--group none[,plant+drives+ins]]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile

import launch

from services.drive.service import MISS_CAUSES


def run_start_all(*args: str) -> dict:
    # start_all's sessions come from isp_hil.runtime.transport.zenoh_session: multicast
    # scouting off, explicit loopback endpoints (peers gossip through the router).
    with tempfile.TemporaryDirectory() as tmp:
        p = launch.start_all("--run-dir", tmp, *args, timeout=3600)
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
        "--drives", default="separate", help="separate, rack or separate,rack (start_all --drives)"
    )
    parser.add_argument(
        "--sync",
        default="controller",
        help="real time: who times SYNC, controller, cyclic or drive, or a comma list",
    )
    parser.add_argument("--rates", default="1000,500", help="real-time rates, Hz")
    parser.add_argument(
        "--shaft",
        default="on",
        help="real time: the plant's and the drives' physics through the shaft (on, "
        "start_all's default on one host) or over Zenoh (off: start_all --no-shaft), "
        "or on,off",
    )
    parser.add_argument(
        "--can-interface",
        default="",
        help="real time: the CAN carrier (start_all --can-interface), or a comma list: "
        "udp_loopback,zenoh (default: start_all's choice)",
    )
    parser.add_argument(
        "--group",
        default="none",
        help="services in one process (start_all --group), + between them, none for "
        "a process each: none, plant+drives+ins or none,plant+drives+ins",
    )
    args = parser.parse_args()
    layouts = [
        (m, d, g)
        for m in args.zenoh_mode.split(",")
        for d in args.drives.split(",")
        for g in args.group.split(",")
    ]
    lines = ["| figure | median | runs |", "| --- | --- | --- |"]
    lines += lockstep_rows(args, layouts)
    if not args.skip_realtime:
        lines += realtime_rows(args, layouts)
    print("\n".join(lines))


def start_all(layout: tuple[str, str, str], *more: str) -> dict:
    mode, drives, group = layout
    grouped = [] if group == "none" else ["--group", group.replace("+", ",")]
    return run_start_all("--zenoh-mode", mode, "--drives", drives, *grouped, *more)


def name(layout: tuple[str, str, str]) -> str:
    mode, drives, group = layout
    return f"{mode}, drives {drives}" + ("" if group == "none" else f", group {group}")


def lockstep_rows(args, layouts: list[tuple[str, str, str]]) -> list[str]:
    """Lockstep real-time factor, start-up and CPU per process, the layouts' runs
    alternating so that the machine's swings fall on all of them alike."""
    long_runs = {layout: [] for layout in layouts}
    short_runs = {layout: [] for layout in layouts}
    for _ in range(args.repeat):
        for layout in layouts:
            long_runs[layout].append(start_all(layout, "--duration", str(args.duration)))
            short_runs[layout].append(start_all(layout, "--duration", str(args.short)))
    lines = []
    simulated = args.duration - args.short
    for layout in layouts:
        longs, shorts = long_runs[layout], short_runs[layout]
        lines.append(
            row(
                f"{name(layout)}, lockstep {args.duration:g} s: real_time_factor",
                [m["real_time_factor"] for m in longs],
            )
        )
        lines.append(
            row(
                f"{name(layout)}, lockstep: startup_s (launch to control on)",
                [m["startup_s"] for m in longs],
                "s",
            )
        )
        per_run = [
            {p: (lg["cpu_s"][p] - sh["cpu_s"].get(p, 0.0)) / simulated for p in lg["cpu_s"]}
            for lg, sh in zip(longs, shorts, strict=True)
        ]
        for p in sorted(per_run[0]):
            lines.append(
                row(
                    f"{name(layout)}, lockstep CPU s per simulated s: {p}",
                    [r.get(p) for r in per_run],
                )
            )
        lines.append(
            row(
                f"{name(layout)}, lockstep CPU s per simulated s: all",
                [sum(r.values()) for r in per_run],
            )
        )
    return lines


def realtime_rows(args, layouts: list[tuple[str, str, str]]) -> list[str]:
    """The real-time metrics at each rate, layouts and SYNC producers alternating."""
    lines = []
    for rate in [int(r) for r in args.rates.split(",")]:
        ways = [
            (layout, sync, shaft, carrier)
            for layout in layouts
            for sync in args.sync.split(",")
            for shaft in args.shaft.split(",")
            for carrier in args.can_interface.split(",")
        ]
        runs = {way: [] for way in ways}
        for _ in range(args.repeat):
            for way in ways:
                layout, sync, shaft, carrier = way
                runs[way].append(
                    start_all(
                        layout, "--duration", str(args.rt_duration), "--clock", "realtime",
                        "--rate", str(rate), "--sync", sync,
                        *(["--no-shaft"] if shaft == "off" else []),
                        *(["--can-interface", carrier] if carrier else []),
                    )
                )  # fmt: skip
        for way in ways:
            layout, sync, shaft, carrier = way
            where = f"{name(layout)}, sync {sync}, shaft {shaft}, real time {rate} Hz"
            if carrier:
                where += f", CAN {carrier}"
            for key, unit in (
                ("deadline_miss_rate", ""),
                ("sync_to_torque_p50_us", "us"),
                ("sync_to_torque_p99_us", "us"),
                ("sync_jitter_p50_us", "us"),
                ("sync_jitter_p99_us", "us"),
                ("skipped_cycles", ""),
            ):
                lines.append(row(f"{where}: {key}", [m.get(key) for m in runs[way]], unit))
            for cause in MISS_CAUSES:  # the worst drive's misses (deadline_misses), by cause
                lines.append(
                    row(
                        f"{where}: deadline misses, {cause}",
                        [m.get("deadline_misses_by_cause", {}).get(cause) for m in runs[way]],
                    )
                )
            cpu = [{p: c / args.rt_duration for p, c in m["cpu_s"].items()} for m in runs[way]]
            lines.append(row(f"{where}: CPU s per s, all", [sum(c.values()) for c in cpu]))
            lines.append(row(f"{where}: CPU s per s, controller", [c["controller"] for c in cpu]))
            lines.append(
                row(
                    f"{where}: max rpy_err_max_deg, t in [10, {args.rt_duration:g}] s",
                    [
                        max(m["rpy_err_max_deg"]) if m.get("rpy_err_max_deg") else None
                        for m in runs[way]
                    ],
                )
            )
    return lines


if __name__ == "__main__":
    main()
