"""CPU time of one control step through ControlSupervisor.step, per controller,
and of one TrueErrors.evaluate, called from Python as the services and the
embedded run call them.

The inputs move like a gimbal on a rolling ship (joint angles and rates,
a new INS sample every 5 steps: 200 Hz under 1 kHz control). Prints us of
process CPU time per call, the median of --repeat runs of --steps calls each.
Usage: python bench/bench_controller_law.py [--steps 5000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import BaseMotion
from isp_hil.core.ins_sample import InsSample
from services.controller.config import KINDS, ControllerConfig
from services.controller.controllers import make_controller
from services.controller.supervisor import ControlSupervisor
from services.plant.truth import TrueErrors

H = 1e-3
Q0 = np.array([1.57, -0.09, 0.0])


def inputs(steps: int):
    """Per step: (t, q, dq, ins, base)."""
    out = []
    ins = None
    for k in range(steps):
        t = k * H
        q = Q0 + 0.05 * np.array([math.sin(t), math.sin(0.7 * t), math.cos(0.5 * t)])
        dq = 0.05 * np.array([math.cos(t), 0.7 * math.cos(0.7 * t), -0.5 * math.sin(0.5 * t)])
        roll = 0.06 * math.sin(0.7 * t)
        R = quat.rot_x(roll)
        w = np.array([0.042 * math.cos(0.7 * t), 0.0, 0.0])
        p = np.array([0.0, 0.0, 10.0 + 0.5 * math.sin(0.6 * t)])
        v = np.array([0.0, 0.0, 0.3 * math.cos(0.6 * t)])
        a = np.array([0.0, 0.0, -0.18 * math.sin(0.6 * t)])
        base = BaseMotion(t, R, p, v, a, w, np.zeros(3))
        if k % 5 == 0:
            accel = R.T @ (a - np.array([0.0, 0.0, -9.81]))
            ins = InsSample(t, quat.from_matrix(R), w.copy(), accel, p.copy(), v.copy())
        out.append((t, q, dq, ins, base))
    return out


def cpu_us_per_call(fn, data) -> float:
    t0 = time.process_time()
    for args in data:
        fn(*args)
    return (time.process_time() - t0) / len(data) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    data = inputs(args.steps)
    print(f"CPU us per call, median of {args.repeat} runs of {args.steps} calls")
    for kind in KINDS:
        config = ControllerConfig(kind=kind)
        runs = []
        for _ in range(args.repeat + 1):  # the first run warms up (compiles or loads)
            sup = ControlSupervisor(lambda c=config: make_controller(c), kind == "stc-hosmo")

            def step(t, q, dq, ins, base, sup=sup):
                sup.step(t, True, q, dq, ins, True)

            runs.append(cpu_us_per_call(step, data))
        print(f"ControlSupervisor.step {kind:10s} {statistics.median(runs[1:]):8.1f} us")
    truth = TrueErrors(ControllerConfig())
    runs = [
        cpu_us_per_call(lambda t, q, dq, ins, base: truth.evaluate(t, q, dq, base), data)
        for _ in range(args.repeat + 1)
    ]
    print(f"TrueErrors.evaluate               {statistics.median(runs[1:]):8.1f} us")


if __name__ == "__main__":
    main()
