"""The embedded run: every model in one process, no bus.

The same model, sensor and controller code as the services, with the drives'
torque quantization and their one-SYNC actuation delay, so an embedded run and
a lockstep distributed run of one scenario and seed agree.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from isp_hil import quaternion as quat
from isp_hil.scenario import Scenario, rng_streams
from services.controller.controllers import make_controller
from services.controller.nominal import camera_in_base, camera_kinematics, joints_for_orientation
from services.controller.reference import reference_at
from services.controller.stc import tracking_error
from services.plant.model import Plant, camera_jacobian
from services.sensors.encoder import EncoderModel
from services.sensors.ins import InsModel
from services.vessel.model import VesselModel
from services.vessel.motion import BaseMotion

CHUNK_S = 1.0  # vessel motion is evaluated ahead in chunks of this length


def quantize_torque(tau: np.ndarray, rated_nm: float, limit_nm: float) -> np.ndarray:
    """Target torque as a CiA 402 drive receives it: INTEGER16 per mille of rated torque."""
    permille = np.clip(np.rint(tau / rated_nm * 1000.0), -32768, 32767)
    return np.clip(permille * rated_nm / 1000.0, -limit_nm, limit_nm)


def initial_joints(scenario: Scenario, base: BaseMotion) -> np.ndarray:
    """Joint angles pointing the camera at the target at t = 0, then offset by the
    scenario's pointing error, split equally over pan and tilt."""
    q = np.zeros(3)
    for _ in range(3):  # the camera position depends weakly on q
        R_0c, p_0c = camera_in_base(q)
        ref = reference_at(0.0, scenario.controller.target, base.p + base.R @ p_0c, base.v, base.a)
        q = joints_for_orientation(base.R.T @ ref.R)
    offset = math.radians(scenario.initial.pointing_offset_deg) / math.sqrt(2.0)
    return q + np.array([offset, offset, 0.0])


def read_encoders(encoders: list[EncoderModel], q: np.ndarray, dq: np.ndarray):
    """(q, dq) as the controller converts the drives' counts."""
    readings = [e.to_joint(e.read(q[i : i + 1], dq[i : i + 1])) for i, e in enumerate(encoders)]
    return (np.array([r[0][0] for r in readings]), np.array([r[1][0] for r in readings]))


class VesselFeed:
    """The vessel motion at the step boundaries and midpoints, computed a chunk ahead."""

    def __init__(self, model: VesselModel, h: float):
        self.model = model
        self.h = h
        self._start = 0
        self._motions: list[BaseMotion] = []
        self._per_chunk = max(1, int(round(CHUNK_S / h)))

    def at(self, k: int, half: int) -> BaseMotion:
        """Motion at t = (k + half / 2) h."""
        i = 2 * (k - self._start) + half
        if i >= len(self._motions):
            self._start = k
            times = (k + 0.5 * np.arange(2 * self._per_chunk + 1)) * self.h
            self._motions = self.model.evaluate_many(times)
            i = half
        return self._motions[i]


@dataclass
class RunResult:
    scenario: Scenario
    series: dict[str, np.ndarray]
    metrics: dict
    wall_s: float


class TrueErrors:
    """The errors a user cares about, from the plant's truth."""

    def __init__(self, scenario: Scenario):
        self.target = scenario.controller.target
        self.k_c = scenario.controller.stc.k_c

    def evaluate(self, t: float, q: np.ndarray, dq: np.ndarray, base: BaseMotion):
        R_0c, p_0c, Jv = camera_kinematics(q)
        R_c = base.R @ R_0c
        w_0c = R_0c.T @ base.w
        w_c = camera_jacobian(q) @ dq + w_0c
        v_c = base.v + base.R @ (quat.cross(base.w, p_0c) + Jv @ dq)
        ref = reference_at(t, self.target, base.p + base.R @ p_0c, v_c, base.a)
        q_c = quat.from_matrix(R_c)

        class _Cam:  # the tracking error needs only orientation and rate
            pass

        cam = _Cam()
        cam.q_c, cam.w_c = q_c, w_c
        tr = tracking_error(ref, cam)
        s_y = tr.e_w + self.k_c * tr.e[1:]
        return quat.to_rpy(tr.e), s_y


def run(scenario: Scenario, progress: bool = True, stream=sys.stderr) -> RunResult:
    from isp_hil.metrics import compute_metrics

    scenario.validate()
    c = scenario.controller
    h = 1.0 / c.rate_hz
    n = int(round(scenario.duration_s / h))
    rngs = rng_streams(scenario.seed)
    vessel = VesselFeed(VesselModel(scenario.vessel, rngs["vessel"]), h)
    ins = InsModel(scenario.ins, rngs["ins"])
    # One encoder per drive, each with its own stream, as the drive services have.
    encoders = [EncoderModel(scenario.encoder, rngs[f"encoder{n}"], joints=1) for n in (1, 2, 3)]
    base0 = vessel.at(0, 0)
    plant = Plant(
        initial_joints(scenario, base0),
        scenario.plant.friction,
        scenario.plant.torque_limit_nm,
        scenario.plant.friction_enabled,
    )
    controller = make_controller(c)
    truth_errors = TrueErrors(scenario)
    rated = scenario.drive.rated_torque_nm
    pending = [np.zeros(3)] * c.actuation_delay_steps
    observer = c.kind == "stc-hosmo"
    sliding = c.kind in ("stc", "stc-hosmo")

    cols = {
        "t": 1,
        "q": 3,
        "dq": 3,
        "tau": 3,
        "tau_cmd": 3,
        "rpy_err": 3,
        "rpy_err_meas": 3,
        "s_x": 3,
        "s_y": 3,
        "s_x_meas": 3,
        "s_y_meas": 3,
        "dq_err": 3,
    }
    series = {k: np.full((n, w), np.nan) if w > 1 else np.zeros(n) for k, w in cols.items()}
    latest_ins = None
    wall0 = time.perf_counter()
    next_report = 5.0
    for k in range(n):
        t = k * h
        base = vessel.at(k, 0)
        state = plant.state
        sample = ins.sample(base)
        if sample is not None:
            latest_ins = sample
        q_m, dq_m = read_encoders(encoders, state.q, state.dq)
        out = controller.step(t, q_m, None if observer else dq_m, latest_ins)
        tau_cmd = quantize_torque(out.tau, rated, scenario.plant.torque_limit_nm)
        pending.append(tau_cmd)
        tau = pending.pop(0)
        rpy_err, s_y_true = truth_errors.evaluate(t, state.q, state.dq, base)
        series["t"][k] = t
        series["q"][k] = state.q
        series["dq"][k] = state.dq
        series["tau"][k] = tau
        series["tau_cmd"][k] = tau_cmd
        series["rpy_err"][k] = rpy_err
        series["rpy_err_meas"][k] = quat.to_rpy(out.e)
        if sliding:
            series["s_x"][k] = state.dq - out.w_int
            series["s_y"][k] = s_y_true
            series["s_x_meas"][k] = out.s_x
            series["s_y_meas"][k] = out.s_y
        if observer:
            series["dq_err"][k] = state.dq - out.dq_hat
        plant.step(h, tau, base, vessel.at(k, 1), vessel.at(k + 1, 0))
        if progress and t >= next_report:
            rate = t / (time.perf_counter() - wall0)
            print(
                f"  t = {t:5.1f} / {scenario.duration_s:g} s  ({rate:.1f}x real time)",
                file=stream,
                flush=True,
            )
            next_report += 5.0
    wall = time.perf_counter() - wall0
    metrics = compute_metrics(series, c.kind, scenario.plant.torque_limit_nm, wall)
    return RunResult(scenario, series, metrics, wall)
