"""``isp-hil recover``, ``isp-hil report`` and ``isp-hil replay``: what to do with a recording.

- ``recover FILE [-o OUT]``: a file cut short (recorder killed) rewritten valid.
- ``report FILE --out DIR [--json]``: the run's metrics (the names of
  ``isp_hil.metrics``) and PNG plots, from the PlantTruth and ControllerTelemetry
  channels (``series_from_recording``).
- ``replay FILE [--speed 1|N|max] [--connect EP] [--can-interface I --can-channel C]``:
  every recorded sample back onto its Zenoh key at the recorded pace (and the CAN
  frames onto a python-can bus too). Meant for a bus with nothing else on it:
  the services' health, clock and torque samples are replayed as well.
- ``replay FILE --controller KIND [--scenario FILE] [--report OUT.json]``: offline, the
  recorded sensor traffic through a fresh controller model, its torque commands
  compared with the recorded RPDOs (``compare_controller``); exit 0 only if every
  compared cycle is identical.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_schemas import can_frame, drive_profile, keys, mcap_channels, messages
from isp_hil.runtime.recording import RecordingError, read_messages, read_samples, recover

NODES = drive_profile.DRIVE_NODE_IDS
#: The frames the offline controller replay reads: COB-ID -> (node, DBC signal).
_PDO_SIGNALS = {
    **{drive_profile.tpdo_id(n, 1): (n, "PositionActual") for n in NODES},
    **{drive_profile.tpdo_id(n, 2): (n, "VelocityActual") for n in NODES},
    **{drive_profile.rpdo_id(n, 1): (n, "TargetTorque") for n in NODES},
}
_SKIP_FLAGS = (
    can_frame.FLAG_EXTENDED | can_frame.FLAG_REMOTE | can_frame.FLAG_ERROR | can_frame.FLAG_FD
)


# --- recover ---------------------------------------------------------------------------------


def recover_main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="isp-hil recover",
        description="Rewrite an MCAP recording cut short (no footer) into a valid file, "
        "keeping every complete chunk.",
    )
    parser.add_argument("file")
    parser.add_argument("-o", "--out", help="default FILE with .recovered.mcap")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    src = Path(args.file)
    out = Path(args.out) if args.out else default_recovered_path(src)
    try:
        report = recover(src, out)
    except (RecordingError, OSError, ValueError) as exc:
        print(f"isp-hil recover: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report))
    else:
        state = "complete" if report["complete"] else f"cut short ({report['stopped_at']})"
        span = ""
        if report["start_ns"] is not None:
            span = f", {(report['end_ns'] - report['start_ns']) / 1e9:.3f} s of log time"
        print(
            f"{src}: {state}\n{out}: {report['messages']} messages in {report['chunks']} "
            f"chunks on {report['channels']} channels{span}; "
            f"{report['chunks_dropped']} incomplete chunk(s) dropped"
        )
    return 0


def default_recovered_path(src: Path) -> Path:
    name = src.name[: -len(".mcap")] if src.name.endswith(".mcap") else src.name
    return src.with_name(name + ".recovered.mcap")


# --- report ----------------------------------------------------------------------------------


def series_from_recording(path: str | Path) -> tuple[dict, dict]:
    """The series ``isp_hil.metrics.compute_metrics`` takes, from a recording's PlantTruth
    and ControllerTelemetry raw channels (their exact payloads), joined by step as
    ``isp_hil.summary.load_run`` joins the run folder's files.

    Row i is plant step k0 + i, for every step whose successor's truth is recorded
    too: PlantTruth of step k carries the torque applied during step k - 1, so
    ``tau`` of step k comes from the truth of step k + 1. Steps missing from the
    recording are NaN (counted in ``info["missing_steps"]``).

    ``s_y``: the plant's true outer sliding variable is not on the bus (the
    plant keeps it in plant_series.npz; computing it needs the vessel motion,
    which travels as query replies, not samples). Here it is the controller's own
    s_y, from its INS-based attitude, so ``sliding_accuracy`` is the max over
    t >= 5 s of |(s_x true, s_y measured)|, with s_x = dq_true - w_int as in
    summary.py; ``sliding_accuracy_measured`` is as in a run folder. ``wall_s`` is
    the log-time span of the PlantTruth samples.
    """
    truth: dict[int, messages.PlantTruth] = {}
    telemetry: dict[int, messages.ControllerTelemetry] = {}
    truth_log: list[int] = []
    for rec in read_messages(path, topics=[keys.plant_truth(), keys.controller_telemetry()]):
        payload = mcap_channels.unb64(rec.message["payload"])
        if rec.topic == keys.plant_truth():
            msg = messages.PlantTruth.decode(payload)
            truth[msg.step] = msg
            truth_log.append(rec.log_time_ns)
        else:
            tel = messages.ControllerTelemetry.decode(payload)
            telemetry[tel.step] = tel
    if len(truth) < 2:
        raise RecordingError(f"{path}: {len(truth)} PlantTruth sample(s), a report needs 2 or more")
    k0, k_last = min(truth), max(truth)
    n = k_last - k0
    h = (truth[k_last].t - truth[k0].t) / n
    nan3 = np.full((n, 3), np.nan)
    t = truth[k0].t + np.arange(n) * h
    series = {name: nan3.copy() for name in ("q", "dq", "tau", "rpy_err")}
    for k, msg in truth.items():
        i = k - k0
        if i < n:
            t[i] = msg.t
            series["q"][i], series["dq"][i], series["rpy_err"][i] = msg.q, msg.dq, msg.rpy_err
        if 0 < i <= n:
            series["tau"][i - 1] = msg.tau
    series["t"] = t
    ctrl = {name: nan3.copy() for name in ("tau_cmd", "s_x", "s_y", "dq_hat", "w_int", "rpy")}
    active_t = []
    for k, tel in telemetry.items():
        if tel.active:
            active_t.append(tel.t)
        i = k - k0
        if 0 <= i < n:
            for name, value in (
                ("tau_cmd", tel.tau_cmd),
                ("s_x", tel.s_x),
                ("s_y", tel.s_y),
                ("dq_hat", tel.dq_hat),
                ("w_int", tel.w_int),
                ("rpy", tel.rpy_err_meas),
            ):
                ctrl[name][i] = value
    series["tau_cmd"] = np.nan_to_num(ctrl["tau_cmd"])
    series["rpy_err_meas"] = ctrl["rpy"]
    series["s_x_meas"] = ctrl["s_x"]
    series["s_y_meas"] = ctrl["s_y"]
    series["s_x"] = series["dq"] - ctrl["w_int"]
    series["s_y"] = ctrl["s_y"].copy()
    series["dq_err"] = series["dq"] - ctrl["dq_hat"]
    info = {
        "wall_s": (max(truth_log) - min(truth_log)) / 1e9,
        "kind": infer_controller_kind(telemetry.values()),
        "first_step": k0,
        "steps": n,
        "missing_steps": int(n - sum(1 for k in truth if k - k0 < n)),
        "cycles": len(telemetry),
        "active_cycles": len(active_t),
        "control_on_at_s": min(active_t) if active_t else None,
    }
    return series, info


def infer_controller_kind(telemetry) -> str | None:
    """stc-hosmo (an observer rate), stc (sliding variables), or None: the baselines
    (ppi, ctpid) publish neither and look alike in their telemetry."""
    sliding = observer = False
    for tel in telemetry:
        if tel.active:
            observer |= bool(np.all(np.isfinite(tel.dq_hat)))
            sliding |= bool(np.all(np.isfinite(tel.s_x)))
    if observer:
        return "stc-hosmo"
    return "stc" if sliding else None


def report_main(argv=None) -> int:
    from services.controller.config import KINDS

    parser = argparse.ArgumentParser(
        prog="isp-hil report",
        description="Metrics and plots of a run from its MCAP recording (PlantTruth and "
        "ControllerTelemetry channels). The true s_y is not recorded: sliding_accuracy "
        "uses the controller's s_y.",
    )
    parser.add_argument("file")
    parser.add_argument("--out", required=True, metavar="DIR", help="metrics.json and PNGs here")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON only")
    parser.add_argument(
        "--controller", choices=KINDS, help="default: from the telemetry (needed for ppi/ctpid)"
    )
    parser.add_argument("--torque-limit", type=float, default=12.2, metavar="NM")
    args = parser.parse_args(argv)
    from isp_hil.metrics import compute_metrics
    from isp_hil.plots import save_plots

    try:
        series, info = series_from_recording(args.file)
    except (RecordingError, OSError) as exc:
        print(f"isp-hil report: {exc}", file=sys.stderr)
        return 2
    kind = args.controller or info["kind"]
    if kind is None:
        print(
            "isp-hil report: the telemetry has no sliding variables (ppi or ctpid): "
            "say which with --controller; reporting as 'baseline'",
            file=sys.stderr,
        )
        kind = "baseline"
    metrics = compute_metrics(series, kind, args.torque_limit, info["wall_s"])
    metrics["sliding_accuracy_source"] = "s_x true (dq - w_int), s_y as the controller measured"
    for name in ("control_on_at_s", "cycles", "active_cycles", "first_step", "missing_steps"):
        metrics[name] = info[name]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    clean = json.loads(mcap_channels.to_json_bytes(metrics))
    (out / "metrics.json").write_text(json.dumps(clean, indent=2) + "\n")
    paths = save_plots(series, kind, out)
    if args.json:
        print(json.dumps(clean))
    else:
        from isp_hil.cli import format_table

        print(format_table({kind: metrics}))
        print(f"saved {out}: metrics.json, " + ", ".join(p.name for p in paths), file=sys.stderr)
    return 0


# --- replay: republish -----------------------------------------------------------------------


def parse_speed(text: str) -> float | None:
    """A replay speed: "max" (None: as fast as possible) or a factor > 0."""
    if text.strip().lower() == "max":
        return None
    try:
        speed = float(text)
    except ValueError:
        speed = float("nan")
    if not (math.isfinite(speed) and speed > 0):
        raise argparse.ArgumentTypeError(f"speed must be a number > 0 or max, got {text!r}")
    return speed


def _can_frame_key(channel_key: str, payload: bytes) -> str:
    """The Zenoh key a recorded frame of the channel ``channel_key`` travels on: its
    identifier's (a payload that does not unpack stays on the channel's key)."""
    try:
        flags, _, can_id, *_ = can_frame.unpack(payload)
    except can_frame.CanFrameError:
        return channel_key
    channel = channel_key.rsplit("/", 1)[-1]
    return keys.can_frame(channel, can_id, bool(flags & can_frame.FLAG_EXTENDED))


def republish(path, speed: float | None, session, can_bus=None) -> dict:
    """Publish every recorded sample on its key at the recorded pace divided by ``speed``
    (None: no waiting); CAN frames also onto ``can_bus``. Returns counts."""
    import zenoh

    publishers: dict[str, object] = {}
    counts: Counter[str] = Counter()
    can_sent = can_errors = 0
    first_log = None
    start = time.monotonic()
    for sample in read_samples(path):
        if speed is not None:
            if first_log is None:
                first_log, start = sample.log_time_ns, time.monotonic()
            delay = start + (sample.log_time_ns - first_log) / 1e9 / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        is_can = mcap_channels.codec_for(sample.key) is mcap_channels.CAN
        key = _can_frame_key(sample.key, sample.payload) if is_can else sample.key
        pub = publishers.get(key)
        if pub is None:
            pub = publishers[key] = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(sample.payload)
        counts[sample.key] += 1
        if can_bus is not None and is_can:
            try:
                can_bus.send(can_frame.decode(sample.payload))
                can_sent += 1
            except Exception:  # noqa: BLE001 (a rejected frame or a full bus: counted)
                can_errors += 1
    for pub in publishers.values():
        pub.undeclare()
    return {
        "samples": sum(counts.values()),
        "keys": dict(counts),
        "can_sent": can_sent,
        "can_errors": can_errors,
        "wall_s": time.monotonic() - start,
    }


# --- replay: the controller offline ----------------------------------------------------------


@dataclass
class _Cycle:
    """One SYNC interval: the recorded controller's telemetry and RPDO1 target torques."""

    step: int | None = None
    t: float | None = None
    expected: list[int] | None = None  # per mille, from the replayed controller
    tau: np.ndarray | None = None
    recorded: dict[int, int] = field(default_factory=dict)  # node -> per mille


@dataclass
class Comparison:
    kind: str
    cycles: int = 0  # telemetry records seen
    active_cycles: int = 0
    compared: int = 0
    identical: int = 0
    missing_rpdo: int = 0  # active cycles without an RPDO1 of every drive (end of file, faults)
    skipped_no_ins: int = 0  # active cycles before any INS sample was recorded
    restarts: int = 0
    max_abs_diff_nm: float = 0.0
    max_abs_diff_permille: int = 0
    telemetry_max_abs_diff_nm: float = 0.0  # replayed torque vs the recorded tau_cmd
    first_difference: dict | None = None

    @property
    def differing(self) -> int:
        return self.compared - self.identical

    @property
    def ok(self) -> bool:
        return self.compared > 0 and self.differing == 0

    def as_dict(self) -> dict:
        out = dict(self.__dict__)
        out["differing"] = self.differing
        out["identical_all"] = self.ok
        return out


def compare_controller(path, controller_config, link: str = "ins") -> Comparison:
    """Replay the recorded sensor traffic through a fresh controller and compare its
    torque commands with the recorded RPDO1s, cycle by cycle.

    In file (= arrival) order: TPDO1/TPDO2 frames update each drive's position
    (counts -> rad) and velocity (counts/s -> rad/s), as the CANopen master does;
    MAVLink bytes of ``link`` go through an InsDecoder (latest sample); at each
    ControllerTelemetry record the law steps with those values and the
    telemetry's t, through the service's ControlSupervisor with ok = the
    recorded ``active`` flag, so the law restarts afresh when control resumes
    after a hold, as in the service. The torque is quantized as the master
    sends it (per mille of rated torque) and compared with the RPDO1 target
    torques of the same SYNC interval. Torque faults injected at the
    controller's CAN sender show up as differences.
    """
    from bus_schemas.mavlink_ins import InsDecoder
    from services.controller.controllers import make_controller
    from services.controller.supervisor import ControlSupervisor

    supervisor = ControlSupervisor(
        lambda: make_controller(controller_config), controller_config.kind == "stc-hosmo"
    )
    result = Comparison(controller_config.kind)
    decoder = InsDecoder()
    ins = None
    position = dict.fromkeys(NODES, 0.0)
    velocity = dict.fromkeys(NODES, 0.0)
    mav_key = keys.mavlink_bytes(link)
    tel_key = keys.controller_telemetry()
    cycle = _Cycle()
    import cantools

    db = cantools.database.load_file(str(drive_profile.DBC_PATH))

    def close(c: _Cycle) -> None:
        if c.expected is None:
            return
        if any(n not in c.recorded for n in NODES):
            result.missing_rpdo += 1
            return
        result.compared += 1
        recorded = [c.recorded[n] for n in NODES]
        diff = max(abs(a - b) for a, b in zip(c.expected, recorded, strict=True))
        if diff == 0:
            result.identical += 1
            return
        if diff > result.max_abs_diff_permille:
            result.max_abs_diff_permille = diff
            result.max_abs_diff_nm = drive_profile.permille_to_torque_nm(diff)
        if result.first_difference is None:
            result.first_difference = {
                "step": c.step,
                "t": c.t,
                "expected_permille": c.expected,
                "recorded_permille": recorded,
                "replayed_tau_nm": [float(x) for x in c.tau],
            }

    for sample in read_samples(path, include_rejected=False):
        key, payload = sample.key, sample.payload
        if key == mav_key:
            for s in decoder.feed(payload, datagram=True):  # one recorded sample, parsed alone
                ins = s
        elif key == tel_key:
            try:
                tel = messages.ControllerTelemetry.decode(payload)
            except messages.MessageError:
                continue
            result.cycles += 1
            if cycle.step is not None:  # two telemetry records in one SYNC interval
                close(cycle)
                cycle = _Cycle()
            cycle.step, cycle.t = tel.step, tel.t
            if not tel.active:
                supervisor.step(tel.t, False, np.zeros(3), np.zeros(3), ins)
                continue
            result.active_cycles += 1
            if ins is None:
                result.skipped_no_ins += 1
                continue
            q = np.array([position[n] for n in NODES])
            dq = np.array([velocity[n] for n in NODES])
            out = supervisor.step(tel.t, True, q, dq, ins)
            cycle.tau = out.tau
            cycle.expected = [drive_profile.torque_nm_to_permille(float(x)) for x in out.tau]
            tel_diff = float(np.max(np.abs(out.tau - tel.tau_cmd)))
            result.telemetry_max_abs_diff_nm = max(result.telemetry_max_abs_diff_nm, tel_diff)
        elif mcap_channels.codec_for(key) is mcap_channels.CAN:
            try:
                flags, _, cob, _, _, data = can_frame.unpack(payload)
            except can_frame.CanFrameError:
                continue
            if flags & _SKIP_FLAGS:
                continue
            if cob == drive_profile.SYNC_ID:
                close(cycle)
                cycle = _Cycle()
                continue
            node, signal = _PDO_SIGNALS.get(cob, (None, None))
            if node is None:
                continue
            try:  # raw object values, laid out as the DBC says
                raw = db.decode_message(cob, data, scaling=False, decode_choices=False)
            except Exception:  # noqa: BLE001 (wrong length: the master rejects it too)
                continue
            if signal == "PositionActual":
                position[node] = drive_profile.counts_to_rad(int(raw[signal]))
            elif signal == "VelocityActual":
                velocity[node] = drive_profile.counts_s_to_rad_s(int(raw[signal]))
            else:
                cycle.recorded.setdefault(node, int(raw[signal]))
    close(cycle)
    result.restarts = max(0, supervisor.holds - (1 if supervisor.holding else 0))
    return result


def replay_main(argv=None) -> int:
    from services.controller.config import KINDS

    parser = argparse.ArgumentParser(
        prog="isp-hil replay",
        description="Put a recording back on the buses, or (--controller) replay it "
        "through a controller model offline and compare the torque commands.",
    )
    parser.add_argument("file")
    parser.add_argument("--speed", type=parse_speed, default=1.0, help="1, N or max (default 1)")
    parser.add_argument(
        "--connect", metavar="ENDPOINT", help="Zenoh router (default $ISP_HIL_ZENOH)"
    )
    parser.add_argument("--can-interface", metavar="IFACE", help="also send CAN frames here")
    parser.add_argument("--can-channel", metavar="CH", default="can0")
    parser.add_argument("--controller", choices=KINDS, help="offline comparison with this law")
    parser.add_argument("--scenario", metavar="FILE", help="the controller's scenario (gains...)")
    parser.add_argument("--link", default="ins", help="MAVLink link of the INS (default ins)")
    parser.add_argument("--report", metavar="FILE", help="write the result as JSON here")
    args = parser.parse_args(argv)
    try:
        if args.controller:
            from isp_hil.runtime.scenario import ConfigError, load_scenario

            try:
                scenario = load_scenario(args.scenario)
            except ConfigError as exc:
                print(f"isp-hil replay: {exc}", file=sys.stderr)
                return 2
            config = scenario.controller
            config.kind = args.controller
            result = compare_controller(args.file, config, args.link)
            report = result.as_dict()
            _print_comparison(report)
            code = 0 if result.ok else 1
        else:
            report = _republish_main(args)
            print(
                f"replayed {report['samples']} samples on {len(report['keys'])} keys "
                f"in {report['wall_s']:.2f} s"
                + (f"; {report['can_sent']} CAN frames sent" if args.can_interface else ""),
                file=sys.stderr,
            )
            code = 0
    except (RecordingError, OSError) as exc:
        print(f"isp-hil replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return code


def _republish_main(args) -> dict:
    from isp_hil.runtime.transport.zenoh_session import default_connect, open_session

    connect = [args.connect] if args.connect else default_connect()
    session = open_session("client", connect)
    bus = None
    try:
        if args.can_interface:
            import can

            bus = can.Bus(interface=args.can_interface, channel=args.can_channel)
        return republish(args.file, args.speed, session, bus)
    finally:
        if bus is not None:
            bus.shutdown()
        session.close()


def _print_comparison(r: dict) -> None:
    verdict = "identical" if r["identical_all"] else "DIFFERENT"
    print(
        f"{r['kind']}: {r['compared']} cycles compared, {r['identical']} identical, "
        f"{r['differing']} different: {verdict}\n"
        f"  max |torque difference| {r['max_abs_diff_nm']:.4f} N m "
        f"({r['max_abs_diff_permille']} per mille); vs recorded telemetry "
        f"{r['telemetry_max_abs_diff_nm']:.3g} N m\n"
        f"  telemetry records {r['cycles']}, active {r['active_cycles']}, restarts "
        f"{r['restarts']}, without RPDOs {r['missing_rpdo']}, before any INS sample "
        f"{r['skipped_no_ins']}"
    )
    if r["first_difference"]:
        print(f"  first difference: {json.dumps(r['first_difference'])}")


if __name__ == "__main__":
    sys.exit(replay_main())
