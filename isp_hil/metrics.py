"""The metrics of a run, with the names users' scripts rely on."""

from __future__ import annotations

import os
import time

import numpy as np

SETTLED_S = 10.0  # RPY error window starts here
SLIDING_WINDOW_S = 5.0
SOSM_THRESHOLD = 1e-3
HOSMO_THRESHOLD = 1e-3  # rad/s


def time_after_which_below(t: np.ndarray, x: np.ndarray, threshold: float) -> float | None:
    """The earliest time after which every |x| stays below threshold; None if never."""
    above = np.any(~(np.abs(x) < threshold), axis=1) if x.ndim > 1 else ~(np.abs(x) < threshold)
    if above[-1]:
        return None
    idx = np.flatnonzero(above)
    return 0.0 if idx.size == 0 else float(t[idx[-1] + 1])


def compute_metrics(series: dict, kind: str, torque_limit: float, wall_s: float) -> dict:
    t = series["t"]
    settled = t >= SETTLED_S
    rpy = np.rad2deg(series["rpy_err"])
    sliding = kind in ("stc", "stc-hosmo")
    metrics = {
        "controller": kind,
        "duration_s": float(t[-1] + (t[1] - t[0])) if t.size > 1 else 0.0,
        "rpy_err_max_deg": _per_axis(np.max(np.abs(rpy[settled]), axis=0))
        if settled.any()
        else None,
        "rpy_err_rms_deg": _per_axis(np.sqrt(np.mean(rpy[settled] ** 2, axis=0)))
        if settled.any()
        else None,
        "sosm_time_s": None,
        "sliding_accuracy": None,
        "sliding_accuracy_measured": None,
        "hosmo_conv_time_s": None,
        "torque_rms_nm": _per_axis(np.sqrt(np.mean(series["tau"] ** 2, axis=0))),
        "saturated_fraction": float(np.mean(np.abs(series["tau_cmd"]) >= torque_limit - 1e-9)),
        "real_time_factor": float(t[-1] / wall_s) if wall_s > 0 else None,
    }
    if sliding:
        s = np.hstack((series["s_x"], series["s_y"]))
        s_meas = np.hstack((series["s_x_meas"], series["s_y_meas"]))
        window = t >= SLIDING_WINDOW_S
        metrics["sosm_time_s"] = time_after_which_below(t, s, SOSM_THRESHOLD)
        if window.any():
            metrics["sliding_accuracy"] = float(np.max(np.abs(s[window])))
            metrics["sliding_accuracy_measured"] = float(np.max(np.abs(s_meas[window])))
    if kind == "stc-hosmo":
        metrics["hosmo_conv_time_s"] = time_after_which_below(t, series["dq_err"], HOSMO_THRESHOLD)
    return metrics


def _per_axis(values: np.ndarray) -> list[float]:
    return [float(v) for v in values]


def process_launch_perf_counter() -> float:
    """When this process was launched, on the time.perf_counter clock (Linux: from
    /proc; elsewhere, now)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime_s = float(f.read().split()[0])
        age_s = uptime_s - int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: starttime
    except (OSError, ValueError, IndexError):
        return time.perf_counter()
    return time.perf_counter() - max(0.0, age_s)
