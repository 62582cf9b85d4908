"""Behaviour under faults, in figures: RPY error with a share of the TPDOs dropped,
after a gyro-bias step, during and after an INS outage (embedded run: the same
models, fault plan and random streams as the distributed one), and the time
from a controller kill to torque off at the drives (distributed, real time).
Usage: python bench/bench_faults.py [--duration 40] [--skip-kill]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import launch
import numpy as np

from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.scenario import Scenario
from isp_hil.sim import run


def run_with_faults(duration: float, plan: str, tmp: Path):
    """The embedded run of the default scenario under the fault plan ``plan`` (TOML)."""
    path = tmp / f"plan{abs(hash(plan))}.toml"
    path.write_text(plan)
    return run(Scenario(duration_s=duration), progress=False, faults=load_fault_plan(path))


def window_max(series, t0, t1) -> list[float]:
    t = series["t"]
    w = (t >= t0) & (t < t1)
    return [round(float(v), 4) for v in np.rad2deg(np.abs(series["rpy_err"][w])).max(axis=0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--skip-kill", action="store_true")
    args = parser.parse_args()
    d = args.duration
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = run(Scenario(duration_s=d), progress=False)
        print(f"no fault: RPY max t>=10 s {base.metrics['rpy_err_max_deg']}")
        for frac in (0.01, 0.05, 0.20):
            r = run_with_faults(
                d, f'[[fault]]\nkind = "can_drop"\nobjects = ["TPDO"]\nfraction = {frac}\n', tmp
            )
            print(
                f"{frac:.0%} of TPDOs dropped: RPY max t>=10 s {r.metrics['rpy_err_max_deg']}, "
                f"RMS {[round(x, 4) for x in r.metrics['rpy_err_rms_deg']]}, "
                f"sliding accuracy {r.metrics['sliding_accuracy']:.2e}, holds {r.metrics['holds']}"
            )
        t_step = d / 2
        r = run_with_faults(
            d, f'[[fault]]\nkind = "gyro_bias"\ndps = [0.05, 0.05, 0.0]\nstart_s = {t_step}\n', tmp
        )
        print(
            f"gyro bias step 0.05 deg/s (roll, pitch axes) at {t_step:g} s: RPY max "
            f"before {window_max(r.series, 10, t_step)}, after {window_max(r.series, t_step, d)}"
        )
        t0, t1 = d / 2, d / 2 + 2.0
        r = run_with_faults(
            d, f'[[fault]]\nkind = "ins_outage"\nstart_s = {t0}\nend_s = {t1}\n', tmp
        )
        print(
            f"INS outage {t0:g}-{t1:g} s: holds {r.metrics['holds']}, RPY max during "
            f"{window_max(r.series, t0, t1)}, in the 5 s after {window_max(r.series, t1, t1 + 5)}, "
            f"from 10 s after {window_max(r.series, t1 + 10, d)}"
        )
        if not args.skip_kill:
            kill_to_torque_off(tmp)


def kill_to_torque_off(tmp: Path) -> None:
    """Real time at 250 Hz (what this 2-core machine sustains), controller killed at 4 s."""
    scen = tmp / "rt250.toml"
    scen.write_text("[controller]\nrate_hz = 250.0\n")
    faults = tmp / "kill.toml"
    faults.write_text('[[fault]]\nkind = "kill"\nservice = "controller"\nstart_s = 4.0\n')
    run_dir = tmp / "kill"
    p = launch.start_all(
        "--duration",
        "7",
        "--clock",
        "realtime",
        "--scenario",
        str(scen),
        "--faults",
        str(faults),
        "--run-dir",
        str(run_dir),
        timeout=900,
    )
    if p.returncode != 0:
        print(f"kill run failed:\n{p.stderr[-1500:]}")
        return
    kill_t = json.loads((run_dir / "fault_events.jsonl").read_text().splitlines()[0])["t"]
    plant = np.load(run_dir / "plant_series.npz")
    t, tau = plant["t"], plant["tau"]
    after = t > kill_t
    nonzero = t[after & np.any(tau != 0, axis=1)]
    off = (nonzero[-1] if nonzero.size else kill_t) - kill_t
    print(
        f"controller killed at {kill_t:.3f} s: torque off at every drive {off * 1000:.0f} ms "
        f"later (RPDO watchdog 50 ms in real time)"
    )


if __name__ == "__main__":
    main()
