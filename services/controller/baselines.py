"""The linear baselines users compare STC with, on the same measurements and
nominal model.

Tuning (the paper gives none): P-PI gets a 5 Hz rate loop (PI critically
damped, Kv = 2 pi 5, Ki = Kv^2 / 4, gain-scheduled by the nominal M_qq) under a
1 Hz orientation loop, five times slower; CTPID places a triple pole at -8 rad/s
on the camera orientation error (Kd = 3 p, Kp = 3 p^2, Ki = p^3) and
compensates the nominal tau_d for the INS-measured base motion.
"""

from __future__ import annotations

import math

import numpy as np

from isp_hil import quaternion as quat
from services.controller.config import ControllerConfig
from services.controller.stc import ControllerBase, ControlOutput, tracking_error
from services.sensors.ins import InsSample


class PpiController(ControllerBase):
    def __init__(self, config: ControllerConfig):
        super().__init__(config)
        g = config.ppi
        self.kp = 2 * math.pi * g.orientation_bandwidth_hz
        self.kv = 2 * math.pi * g.rate_bandwidth_hz
        self.ki = self.kv**2 / 4
        self.integral = np.zeros(3)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        cam = self.camera(t, q, dq, ins)
        tr = tracking_error(self.reference(t, cam), cam)
        rate_error = tr.e_w + self.kp * 2 * tr.e[1:]
        joint_rate_error = quat.solve3(cam.J_hat, rate_error)
        u = self.nominal.mass_matrix(q) @ (self.kv * joint_rate_error + self.ki * self.integral)
        tau = self.clip(u)
        if np.array_equal(tau, u):  # no integration while saturated (anti-windup)
            self.integral += self.h * joint_rate_error
        return ControlOutput(tau, e=tr.e)


class CtpidController(ControllerBase):
    def __init__(self, config: ControllerConfig):
        super().__init__(config)
        p = config.ctpid.pole_rad_s
        self.kd, self.kp, self.ki = 3 * p, 3 * p * p, p**3
        self.integral = np.zeros(3)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        cam = self.camera(t, q, dq, ins)
        tr = tracking_error(self.reference(t, cam), cam)
        rot_error = 2 * tr.e[1:]
        accel = tr.dw_ff + self.kd * tr.e_w + self.kp * rot_error + self.ki * self.integral
        ddq = quat.solve3(cam.J_hat, accel)
        M, tau_d = self.nominal.dynamics.terms(q, dq, cam.base)
        u = M @ ddq + tau_d
        tau = self.clip(u)
        if np.array_equal(tau, u):
            self.integral += self.h * rot_error
        return ControlOutput(tau, e=tr.e)
