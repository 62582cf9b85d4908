"""The metrics of a distributed run, from the files its services leave in the run folder.

The plant saves its truth (plant_series.npz), the controller what it computed
(controller_series.npz); joined by step they give the same series, and so the
same metrics, as an embedded run.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from isp_hil.metrics import compute_metrics

# What the controller computed, per step (services.controller.service.SERIES_COLUMNS).
_CTRL_SERIES = ("tau_cmd", "s_x", "s_y", "dq_hat", "w_int", "rpy_err_meas")


def load_run(run_dir: Path) -> tuple[dict, dict]:
    plant = np.load(run_dir / "plant_series.npz")
    ctrl_path = run_dir / "controller_series.npz"  # absent if the controller was killed
    n = int(plant["steps"])
    series = {name: plant[name][:n] for name in ("t", "q", "dq", "tau", "rpy_err")}
    ctrl = {name: np.full((n, 3), np.nan) for name in _CTRL_SERIES}
    if ctrl_path.exists():
        computed = np.load(ctrl_path)
        steps = computed["k"].astype(int)
        keep = (steps >= 0) & (steps < n)
        for name in ctrl:
            ctrl[name][steps[keep]] = computed[name][keep]
    series["tau_cmd"] = np.nan_to_num(ctrl["tau_cmd"])
    series["rpy_err_meas"] = ctrl["rpy_err_meas"]
    series["s_x_meas"] = ctrl["s_x"]
    series["s_y_meas"] = ctrl["s_y"]
    series["s_x"] = series["dq"] - ctrl["w_int"]
    active = np.isfinite(ctrl["s_x"][:, 0])
    series["s_y"] = np.where(active[:, None], plant["s_y"][:n], np.nan)
    series["dq_err"] = series["dq"] - ctrl["dq_hat"]
    report_path = run_dir / "controller_report.json"
    report = (
        json.loads(report_path.read_text())
        if report_path.exists()
        else {
            "kind": "unknown",
            "active_since_s": None,
            "deadline_misses": 0,
            "cycles": 0,
            "cycle_p50_us": None,
            "cycle_p99_us": None,
        }
    )
    return series, {"wall_s": float(plant["wall_s"]), "controller": report}


def summarize(run_dir: str | Path, torque_limit: float = 12.2) -> dict:
    run_dir = Path(run_dir)
    series, info = load_run(run_dir)
    kind = info["controller"]["kind"]
    metrics = compute_metrics(series, kind, torque_limit, info["wall_s"])
    metrics["control_on_at_s"] = info["controller"]["active_since_s"]
    metrics["deadline_misses"] = info["controller"]["deadline_misses"]
    metrics["cycles"] = info["controller"]["cycles"]
    for key in ("cycle_p50_us", "cycle_p99_us"):
        metrics[key] = info["controller"][key]
    lat = []
    for path in sorted(run_dir.glob("drive*_report.json")):
        lat.append(json.loads(path.read_text()))
    p99 = [d["sync_to_torque_p99_us"] for d in lat if d.get("samples")]
    p50 = [d["sync_to_torque_p50_us"] for d in lat if d.get("samples")]
    if p99:
        metrics["sync_to_torque_p50_us"] = float(np.median(p50))
        metrics["sync_to_torque_p99_us"] = float(max(p99))
    if metrics["cycles"]:
        metrics["deadline_miss_rate"] = metrics["deadline_misses"] / metrics["cycles"]
    # Real time: a cycle is missed (CiA 301) when a drive lacks its RPDO at the next SYNC.
    counted = [d for d in lat if d.get("cycles")]
    if counted:
        worst = max(counted, key=lambda d: d["missed_cycles"] / d["cycles"])
        metrics["deadline_misses"] = worst["missed_cycles"]
        metrics["deadline_miss_rate"] = worst["missed_cycles"] / worst["cycles"]
        if "missed_by_cause" in worst:  # not in the reports of runs before it came
            metrics["deadline_misses_by_cause"] = worst["missed_by_cause"]
        metrics["tpdo_late_cycles"] = info["controller"]["deadline_misses"]
    for key in ("sync_jitter_p50_us", "sync_jitter_p99_us", "skipped_cycles"):
        if key in info["controller"]:
            metrics[key] = info["controller"][key]
    # A producing drive's SYNC jitter is its schedule's, not as SYNC came to the controller.
    for d in lat:
        if d.get("sync_producer"):
            metrics["sync_jitter_p50_us"] = d["sync_jitter_p50_us"]
            metrics["sync_jitter_p99_us"] = d["sync_jitter_p99_us"]
    return metrics
