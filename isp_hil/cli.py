"""The ``isp-hil`` command."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import NoReturn

import numpy as np

from isp_hil.runtime.startup import hold_collection

METRIC_ROWS = [
    ("rpy_err_max_deg", "RPY error max, t>=10 s (deg)", "{:.4f}"),
    ("rpy_err_rms_deg", "RPY error RMS, t>=10 s (deg)", "{:.4f}"),
    ("sosm_time_s", "second-order sliding after (s)", "{:.3f}"),
    ("sliding_accuracy", "sliding accuracy, t>=5 s", "{:.2e}"),
    ("sliding_accuracy_measured", "  as the controller measures it", "{:.2e}"),
    ("hosmo_conv_time_s", "HOSMO converged after (s)", "{:.3f}"),
    ("torque_rms_nm", "torque RMS (N m)", "{:.3f}"),
    ("saturated_fraction", "saturated fraction", "{:.4f}"),
    ("real_time_factor", "real-time factor", "{:.1f}"),
    ("startup_s", "start-up, launch to loop (s)", "{:.2f}"),
]


def _cell(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, list):
        return " ".join(fmt.format(v) for v in value)
    return fmt.format(value)


def format_table(results: dict[str, dict]) -> str:
    names = list(results)
    rows = [
        [label] + [_cell(results[n].get(key), fmt) for n in names]
        for key, label, fmt in METRIC_ROWS
    ]
    header = ["metric"] + names
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _scenario_from_args(args):
    from isp_hil.runtime.scenario import load_scenario

    top = {"duration_s": args.duration, "seed": args.seed}
    controller = {
        "kind": args.controller,
        "parametric_error_pct": args.param_error,
        "misalignment_deg": args.misalignment,
        "rate_hz": args.rate,
    }
    overrides = {k: v for k, v in top.items() if v is not None}
    overrides["controller"] = {k: v for k, v in controller.items() if v is not None}
    return load_scenario(args.scenario, preset=args.preset, overrides=overrides)


def cmd_sim(args) -> int:
    from isp_hil.metrics import process_launch_perf_counter
    from isp_hil.runtime.scenario import ConfigError
    from isp_hil.sim import run

    launched = process_launch_perf_counter()

    try:
        scenario = _scenario_from_args(args)
    except ConfigError as exc:
        print(f"isp-hil sim: {exc}", file=sys.stderr)
        return 2
    from isp_hil.runtime.faults import load_fault_plan

    try:
        plan = load_fault_plan(args.faults)
    except ConfigError as exc:
        print(f"isp-hil sim: {exc}", file=sys.stderr)
        return 2
    from services.controller.config import KINDS

    kinds = list(KINDS) if args.compare else [scenario.controller.kind]
    results = {}
    for kind in kinds:
        scenario.controller.kind = kind
        print(
            f"running {kind}: {scenario.duration_s:g} s, seed {scenario.seed}, "
            f"{scenario.controller.rate_hz:g} Hz",
            file=sys.stderr,
            flush=True,
        )
        recorder = None
        if args.record:
            from isp_hil.runtime.recording import McapRecorder

            path = Path(args.record)
            if args.compare:
                path = path.with_name(f"{path.stem}-{kind}{path.suffix}")
            recorder = McapRecorder(path)
        try:
            # The first run's start-up counts from the launch of the command.
            started = launched if not results else None
            result = run(
                scenario,
                progress=not args.quiet,
                faults=plan,
                recorder=recorder,
                started_at=started,
            )
        finally:
            if recorder is not None:
                recorder.finish()
                print(f"recorded {path}", file=sys.stderr)
        results[kind] = result.metrics
        if args.out:
            _save(result, Path(args.out) / kind if args.compare else Path(args.out))
    if args.json:
        print(json.dumps(results if args.compare else results[kinds[0]]))
    else:
        print(format_table(results))
    return 0


def _save(result, out: Path) -> None:
    from isp_hil.plots import save_plots
    from isp_hil.runtime.scenario import to_dict

    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "timeseries.npz", **result.series)
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
    (out / "scenario.json").write_text(json.dumps(to_dict(result.scenario), indent=2) + "\n")
    paths = save_plots(result.series, result.scenario.controller.kind, out)
    print(
        f"saved {out}: timeseries.npz, metrics.json, " + ", ".join(p.name for p in paths),
        file=sys.stderr,
    )


SERVICE_MAINS = {
    "vessel": "services.vessel.service",
    "plant": "services.plant.service",
    "drive": "services.drive.service",
    "ins": "services.sensors.ins_service",
    "controller": "services.controller.service",
    "recorder": "services.recorder.service",
}
RECORDING_MAINS = {"recover": "recover_main", "report": "report_main", "replay": "replay_main"}


def cmd_sweep(args) -> NoReturn:
    from isp_hil.sweep import main as sweep_main

    code = sweep_main(args)
    # All is written and the cluster closed: end here, not in the interpreter's
    # shutdown, where pyarrow's and dask's native threads once aborted a finished
    # sweep (SIGABRT, "terminate called without an active exception"; apache/arrow
    # #34314, #38352). The services end the same way.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def cmd_summary(args) -> int:
    from isp_hil.summary import summarize

    try:
        metrics = summarize(args.run_dir)
    except FileNotFoundError as exc:
        print(f"isp-hil summary: incomplete run folder {args.run_dir}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(metrics))
    else:
        print(format_table({metrics["controller"]: metrics}))
        extra = {
            k: metrics.get(k)
            for k in (
                "control_on_at_s",
                "cycles",
                "deadline_misses",
                "deadline_miss_rate",
                "deadline_misses_by_cause",
                "cycle_p50_us",
                "cycle_p99_us",
                "sync_to_torque_p50_us",
                "sync_to_torque_p99_us",
            )
            if k in metrics
        }
        for key, value in extra.items():
            print(f"{key:32s} {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    # Imported here, not at the top: `isp-hil router` must start without the
    # numeric kernels (numba's start-up takes seconds in an emulated VM).
    from isp_hil.runtime.scenario import PRESETS
    from services.controller.config import KINDS

    parser = argparse.ArgumentParser(prog="isp-hil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("sim", help="run a scenario embedded in one process")
    sim.add_argument("--controller", choices=KINDS, help="default: the scenario's (stc)")
    sim.add_argument("--duration", type=float, help="simulated seconds (default 60)")
    sim.add_argument("--seed", type=int, help="random seed (default 1)")
    sim.add_argument(
        "--param-error",
        type=float,
        metavar="PCT",
        help="parametric error of the nominal model, %% (default -50)",
    )
    sim.add_argument(
        "--misalignment",
        type=float,
        metavar="DEG",
        help="joint-axis misalignment of the nominal Jacobian (default 5)",
    )
    sim.add_argument("--rate", type=float, metavar="HZ", help="control rate (default 1000)")
    sim.add_argument("--scenario", metavar="FILE", help="scenario TOML for everything else")
    sim.add_argument(
        "--preset",
        choices=PRESETS,
        help="paper: ideal sensors, INS at the control rate, torque applied on reception; "
        "hardware: realistic sensors, synchronous PDOs (default: the scenario file's "
        "preset key, else hardware)",
    )
    sim.add_argument("--compare", action="store_true", help="run all four controllers")
    sim.add_argument(
        "--faults", metavar="FILE", help="fault plan (TOML, see isp_hil/runtime/faults.py)"
    )
    sim.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record the run to MCAP (the same channels and schemas as ops/start_all.sh --record)",
    )
    sim.add_argument("--out", metavar="DIR", help="save time series and PNG plots here")
    sim.add_argument("--json", action="store_true", help="print the metrics as JSON only")
    sim.add_argument("--quiet", action="store_true", help="no progress lines")
    sim.set_defaults(func=cmd_sim)

    service = sub.add_parser("service", help="run one service: isp-hil service NAME --help")
    service.add_argument("name", choices=sorted(SERVICE_MAINS))
    sub.add_parser("group", help="several services in one process: isp-hil group --help")
    sub.add_parser("router", help="a Zenoh router (no zenohd needed): isp-hil router --help")
    sub.add_parser("certs", help="certificates for a secured run: isp-hil certs --help")
    sub.add_parser("recover", help="rewrite an MCAP file cut short: isp-hil recover --help")
    sub.add_parser("report", help="metrics and plots from a recording: isp-hil report --help")
    sub.add_parser("replay", help="re-publish a recording, or replay it into a controller")
    sweep = sub.add_parser(
        "sweep", help="Monte Carlo and parameter sweeps of the embedded run, on Dask"
    )
    sweep.add_argument("plan", nargs="?", metavar="PLAN.toml", help="see isp_hil/sweep.py")
    sweep.add_argument("--out", metavar="DIR", help="results.parquet, summary.md, plots")
    where = sweep.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="N", help="local cluster of N processes (default: cores)"
    )
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:8786", help="a running Dask scheduler instead"
    )
    sweep.add_argument(
        "--resume", action="store_true", help="skip the runs already in DIR/results.parquet"
    )
    sweep.add_argument("--report", metavar="DIR", help="summary and plots again from DIR")
    sweep.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(func=cmd_sweep)
    summary = sub.add_parser("summary", help="the metrics of a distributed run folder")
    summary.add_argument("run_dir")
    summary.add_argument("--json", action="store_true")
    summary.set_defaults(func=cmd_summary)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Services and the router parse their own arguments.
    if argv[:1] == ["router"]:
        from isp_hil.runtime.transport.zenoh_session import router_main

        return router_main(argv[1:])
    if argv[:1] == ["certs"]:
        from isp_hil.runtime.transport.security import certs_main

        return certs_main(argv[1:])
    if argv[:1] and argv[0] in RECORDING_MAINS:
        from isp_hil import recording_cli

        return getattr(recording_cli, RECORDING_MAINS[argv[0]])(argv[1:])
    if argv[:1] == ["group"]:
        from isp_hil import group

        hold_collection()  # group_main ends it
        return group.main(argv[1:])
    if argv[:1] == ["service"] and len(argv) > 1 and argv[1] in SERVICE_MAINS:
        import importlib

        hold_collection()  # service_main ends it

        return importlib.import_module(SERVICE_MAINS[argv[1]]).main(argv[2:])
    if argv[:1] == ["sim"]:
        hold_collection()  # isp_hil.sim.run ends it where its loop starts
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
