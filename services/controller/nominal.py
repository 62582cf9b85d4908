"""What the controller believes about the ISP: a nominal model with parametric
error and misaligned joint axes, and the camera state it infers from encoder
and INS measurements. Plain code, no transport.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from isp_hil import quaternion as quat
from services.plant.model import IspDynamics, build_model, camera_jacobian
from services.sensors.ins import GRAVITY, InsSample
from services.vessel.motion import BaseMotion

# Joint placements and camera offset of the paper (Table 1 and p_3c).
P01 = np.array([0.3, 0.0, 0.0])
P12 = np.array([0.0, 0.0, 0.436])
P23 = np.array([-0.254, 0.0, 0.0])
P3C = np.array([0.555, 0.0, 0.014])


def misaligned_axes(tilt_deg: float) -> np.ndarray:
    """Joint axes z, y, x (columns), each tilted by tilt_deg towards the next axis:
    z about x, y about z, x about y."""
    d = math.radians(tilt_deg)
    return np.column_stack(
        (
            quat.rot_x(d) @ [0.0, 0.0, 1.0],
            quat.rot_z(d) @ [0.0, 1.0, 0.0],
            quat.rot_y(d) @ [1.0, 0.0, 0.0],
        )
    )


def camera_in_base(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_0c, p_0c) of the camera in the ISP base frame (forward kinematics)."""
    R_0c, p_0c, _ = camera_kinematics(q)
    return R_0c, p_0c


def camera_kinematics(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R_0c, p_0c, Jv): the camera pose in the base frame and the Jacobian of its
    position, d p_0c / dt = Jv dq. The joints move the camera by several cm/s when
    panning, which matters for the line of sight's rate (~1e-3 rad/s at 100 m)."""
    R1 = quat.rot_z(q[0])
    R2 = R1 @ quat.rot_y(q[1])
    R3 = R2 @ quat.rot_x(q[2])
    o2 = P01 + R1 @ P12
    o3 = o2 + R2 @ P23
    p_c = o3 + R3 @ P3C
    jv = (
        quat.cross(R1[:, 2], p_c - P01),
        quat.cross(R2[:, 1], p_c - o2),
        quat.cross(R3[:, 0], p_c - o3),
    )
    return R3, p_c, np.array(jv).T


def joints_for_orientation(R_0c: np.ndarray) -> np.ndarray:
    """Inverse kinematics of the z-y-x gimbal: q with Rz(q1) Ry(q2) Rx(q3) = R_0c."""
    q2 = math.asin(max(-1.0, min(1.0, -R_0c[2, 0])))
    q1 = math.atan2(R_0c[1, 0], R_0c[0, 0])
    q3 = math.atan2(R_0c[2, 1], R_0c[2, 2])
    return np.array([q1, q2, q3])


class NominalModel:
    """M_qq and J_0c^c as the controller computes them."""

    def __init__(self, parametric_error_pct: float = -50.0, misalignment_deg: float = 5.0):
        if not np.isfinite(parametric_error_pct) or parametric_error_pct <= -100:
            raise ValueError(f"parametric error must be > -100 %, got {parametric_error_pct}")
        if not np.isfinite(misalignment_deg) or abs(misalignment_deg) >= 45:
            raise ValueError(f"axis misalignment must be within +/-45 deg, got {misalignment_deg}")
        scale = 1.0 + parametric_error_pct / 100.0
        self._model = build_model(scale, free_flyer=False)
        self._data = self._model.createData()
        self.axes = misaligned_axes(misalignment_deg)
        self.dynamics = IspDynamics(scale)  # for baselines that compensate tau_d

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return quat.symmetric_from_upper(pin.crba(self._model, self._data, q))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return camera_jacobian(q, self.axes)


@dataclass(frozen=True)
class CameraEstimate:
    """The camera state a controller infers from its measurements."""

    q_c: np.ndarray  # world <- camera
    R_0c: np.ndarray
    J_hat: np.ndarray  # nominal J_0c^c with misaligned axes, for the control laws
    w_c: np.ndarray  # camera angular velocity, camera frame
    w_0c: np.ndarray  # base angular velocity, camera frame
    p_c: np.ndarray
    v_c: np.ndarray
    a_c: np.ndarray
    base: BaseMotion  # base motion as measured by the INS


class BaseEstimator:
    """The base motion at control time from the latest INS sample.

    INS samples come at 200 Hz and control runs at 1 kHz: between samples the
    attitude is propagated with the gyro rate and the position with the velocity.
    The attitude is a complementary filter: gyro-propagated, pulled towards each
    INS attitude with time constant ``attitude_tau_s``, which rejects the INS's
    white attitude noise while the gyro keeps the fast motion.
    """

    def __init__(self, attitude_tau_s: float = 1.0):
        if not (np.isfinite(attitude_tau_s) and attitude_tau_s >= 0):
            raise ValueError(f"attitude_tau_s must be >= 0, got {attitude_tau_s}")
        self.tau = attitude_tau_s
        self._q = None
        self._t = 0.0
        self._ins_t = None

    def update(self, t: float, ins: InsSample) -> BaseMotion:
        if self._q is None:
            self._q, self._t = ins.q, ins.t
        if t > self._t:  # gyro propagation, held rate between samples
            self._q = quat.multiply(self._q, quat.from_rotvec(ins.gyro * (t - self._t)))
            self._t = t
        if ins.t != self._ins_t:
            if self._ins_t is not None and self.tau > 0:
                gain = min(1.0, (ins.t - self._ins_t) / self.tau)
                # Correct towards the INS attitude, carried forward to t by the gyro.
                q_ins = quat.multiply(ins.q, quat.from_rotvec(ins.gyro * (t - ins.t)))
                if q_ins @ self._q < 0:
                    q_ins = -q_ins
                err = quat.multiply(quat.conjugate(self._q), q_ins)
                self._q = quat.normalize(
                    quat.multiply(self._q, quat.from_rotvec(2 * gain * err[1:]))
                )
            elif self.tau == 0:
                self._q = quat.multiply(ins.q, quat.from_rotvec(ins.gyro * (t - ins.t)))
            self._ins_t = ins.t
        R0 = quat.to_matrix(self._q)
        dt = t - ins.t
        return BaseMotion(
            t,
            R0,
            ins.position + ins.velocity * dt,
            ins.velocity,
            R0 @ ins.accel + GRAVITY,
            ins.gyro,
            np.zeros(3),
        )


def estimate_camera(
    nominal: NominalModel, q: np.ndarray, dq: np.ndarray, base: BaseMotion
) -> CameraEstimate:
    # The camera's orientation and rate come from the encoder kinematics; the axis
    # misalignment acts where the paper puts it, in the J_hat that eq. (30) inverts.
    R_0c, p_0c, Jv = camera_kinematics(q)
    w_0c = R_0c.T @ base.w
    w_c = camera_jacobian(q) @ dq + w_0c
    R_c = base.R @ R_0c
    # The joints' share of the camera acceleration (~1e-2 m/s^2) only perturbs the
    # feed-forward dw_cd, which the super-twisting integral absorbs.
    v_c = base.v + base.R @ (quat.cross(base.w, p_0c) + Jv @ dq)
    return CameraEstimate(
        quat.from_matrix(R_c),
        R_0c,
        nominal.jacobian(q),
        w_c,
        w_0c,
        base.p + base.R @ p_0c,
        v_c,
        base.a,
        base,
    )
