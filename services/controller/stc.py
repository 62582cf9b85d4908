"""Cascade super-twisting control with quaternion feedback (eqs. 29-32) and its
output-feedback variant with the high-order sliding-mode observer (eqs. 44-46).

Plain code: ``step(t, q, dq, ins) -> ControlOutput``; integrals by explicit
Euler at the control rate (shared paper notes: it reaches ~1e-5 sliding accuracy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isp_hil import quaternion as quat
from services.controller.config import ControllerConfig
from services.controller.nominal import (
    BaseEstimator,
    CameraEstimate,
    NominalModel,
    estimate_camera,
)
from services.controller.reference import Reference, reference_at
from services.sensors.ins import InsSample


def sig(s: np.ndarray, alpha: float) -> np.ndarray:
    """|s|^alpha sgn(s), elementwise."""
    return np.abs(s) ** alpha * np.sign(s)


@dataclass(frozen=True)
class ControlOutput:
    tau: np.ndarray  # commanded joint torque, N m (within the torque limit)
    s_x: np.ndarray | None = None
    s_y: np.ndarray | None = None
    dq_hat: np.ndarray | None = None  # observer's joint-rate estimate
    e: np.ndarray | None = None  # quaternion error as the controller sees it
    w_int: np.ndarray | None = None  # int w dt (the inner surface's reference rate)


@dataclass(frozen=True)
class Tracking:
    e: np.ndarray  # r_c* o r_cd
    R_e: np.ndarray
    e_w: np.ndarray  # R(e) w_cd - w_c, camera frame
    dw_ff: np.ndarray  # d/dt of R(e) w_cd in the camera frame
    ref: Reference


def tracking_error(ref: Reference, cam: CameraEstimate) -> Tracking:
    q_d = ref.q if ref.q @ cam.q_c >= 0 else -ref.q  # the shorter rotation
    e = quat.multiply(quat.conjugate(cam.q_c), q_d)
    R_e = quat.to_matrix(e)
    w_d = R_e @ ref.w
    return Tracking(e, R_e, w_d - cam.w_c, R_e @ ref.dw - quat.cross(cam.w_c, w_d), ref)


def psi(e: np.ndarray, e_w: np.ndarray) -> np.ndarray:
    """d/dt Im(e) = 1/2 (eta_e I - S(eps_e)) e_w: eq. (39) as corrected."""
    return 0.5 * (e[0] * e_w - quat.cross(e[1:], e_w))


class ControllerBase:
    """Shared plumbing: config, nominal model, INS hold and the camera estimate."""

    def __init__(self, config: ControllerConfig):
        config.validate()
        self.config = config
        self.h = 1.0 / config.rate_hz
        self.nominal = NominalModel(config.parametric_error_pct, config.misalignment_deg)
        self.limit = config.torque_limit_nm
        self.base_estimator = BaseEstimator(config.attitude_filter_tau_s)

    def camera(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> CameraEstimate:
        return estimate_camera(self.nominal, q, dq, self.base_estimator.update(t, ins))

    def reference(self, t: float, cam: CameraEstimate) -> Reference:
        return reference_at(t, self.config.target, cam.p_c, cam.v_c, cam.a_c)

    def clip(self, tau: np.ndarray) -> np.ndarray:
        return np.clip(tau, -self.limit, self.limit)


class StcController(ControllerBase):
    """Cascade STC with full state feedback (Theorem 1)."""

    def __init__(self, config: ControllerConfig):
        super().__init__(config)
        self.z_y = np.zeros(3)  # int sgn(s_y)
        self.z_x = np.zeros(3)  # int sgn(s_x)
        self.w_int = np.zeros(3)  # int w

    def outer(self, t, q, dq, ins) -> tuple[np.ndarray, np.ndarray, Tracking]:
        """Eqs. (29)-(30): the joint acceleration w the outer loop asks for."""
        g = self.config.stc
        cam = self.camera(t, q, dq, ins)
        tr = tracking_error(self.reference(t, cam), cam)
        s_y = tr.e_w + g.k_c * tr.e[1:]
        rhs = (
            tr.dw_ff + g.k_c * psi(tr.e, tr.e_w) + g.lambda3 * sig(s_y, 0.5) + g.lambda4 * self.z_y
        )
        w = quat.solve3(cam.J_hat, rhs)
        self.z_y += self.h * np.sign(s_y)
        return w, s_y, tr

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        g = self.config.stc
        w, s_y, tr = self.outer(t, q, dq, ins)
        s_x = dq - self.w_int
        u = self.nominal.mass_matrix(q) @ (w - g.lambda1 * sig(s_x, 0.5) - g.lambda2 * self.z_x)
        self.z_x += self.h * np.sign(s_x)
        w_int = self.w_int.copy()
        self.w_int += self.h * w
        return ControlOutput(self.clip(u), s_x, s_y, None, tr.e, w_int)


class StcHosmoController(StcController):
    """Cascade STC with the HOSM observer of joint rates (Theorem 2): encoders only."""

    def __init__(self, config: ControllerConfig, q0: np.ndarray | None = None):
        super().__init__(config)
        self.x1 = None if q0 is None else np.array(q0, dtype=float)
        self.x2 = np.zeros(3)
        self.x3 = np.zeros(3)
        # Torques already commanded but not yet applied by the drives.
        self._pending = [np.zeros(3)] * config.actuation_delay_steps

    def step(self, t: float, q: np.ndarray, dq: np.ndarray | None, ins: InsSample) -> ControlOutput:
        g = self.config.stc
        if self.x1 is None:
            self.x1 = np.array(q, dtype=float)  # observer starts at (q, 0, 0)
        e1 = q - self.x1
        x2 = self.x2
        w, s_y, tr = self.outer(t, q, x2, ins)
        s_x = x2 - self.w_int
        M = self.nominal.mass_matrix(q)
        k2_term = g.k2 * sig(e1, 1.0 / 3.0)
        u = self.clip(M @ (w - k2_term - g.lambda1 * sig(s_x, 0.5) - g.lambda2 * self.z_x))
        self.z_x += self.h * np.sign(s_x)
        w_int = self.w_int.copy()
        self.w_int += self.h * w
        # Eq. (44) with the torque that acts during this step.
        self._pending.append(u)
        u_applied = self._pending.pop(0)
        h = self.h
        self.x1 = self.x1 + h * (g.k1 * sig(e1, 2.0 / 3.0) + x2)
        self.x2 = x2 + h * (k2_term + self.x3 + quat.solve3(M, u_applied))
        self.x3 = self.x3 + h * g.k3 * np.sign(e1)
        return ControlOutput(u, s_x, s_y, x2.copy(), tr.e, w_int)
