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

from isp_hil.core.ins_sample import InsSample
from services.controller import kernels as K
from services.controller.stc import BASELINE_FIELDS, ControllerBase, ControlOutput


class PpiController(ControllerBase):
    def gains(self) -> tuple[float, ...]:
        g = self.config.ppi
        kv = 2 * math.pi * g.rate_bandwidth_hz
        return (2 * math.pi * g.orientation_bandwidth_hz, kv, kv**2 / 4)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        v = K.ppi_step(float(t), q, dq, self.ins_vector(ins), self.cfg, self.body, self.state)
        return ControlOutput(vector=v, has=BASELINE_FIELDS)


class CtpidController(ControllerBase):
    def gains(self) -> tuple[float, ...]:
        p = self.config.ctpid.pole_rad_s
        return (3 * p, 3 * p * p, p**3)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        v = K.ctpid_step(float(t), q, dq, self.ins_vector(ins), self.cfg, self.body, self.state)
        return ControlOutput(vector=v, has=BASELINE_FIELDS)
