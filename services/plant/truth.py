"""The plant's truth against the line of sight: the joints a run starts at, and the
errors a user cares about, the camera's orientation error against the true line of
sight and the outer sliding variable s_y, computed as the controller would with
perfect measurements (ideal joint axes, exact base motion). One compiled kernel
per evaluation."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import MOTION_A, MOTION_P, MOTION_R, MOTION_V, MOTION_W, BaseMotion
from services.controller import kernels as K
from services.controller.config import ControllerConfig, TargetConfig
from services.controller.nominal import camera_in_base, joints_for_orientation
from services.controller.reference import reference_at


def initial_joints(
    target: TargetConfig, pointing_offset_deg: float, base: BaseMotion
) -> np.ndarray:
    """Joint angles pointing the camera at the target at t = 0, then offset by the
    pointing error, split equally over pan and tilt."""
    q = np.zeros(3)
    for _ in range(3):  # the camera position depends weakly on q
        R_0c, p_0c = camera_in_base(q)
        ref = reference_at(0.0, target, base.p + base.R @ p_0c, base.v, base.a)
        q = joints_for_orientation(base.R.T @ ref.R)
    offset = math.radians(pointing_offset_deg) / math.sqrt(2.0)
    return q + np.array([offset, offset, 0.0])


@njit(cache=True)
def true_errors(t, q, dq, R0, p0, v0, a0, w0, target, k_c):
    """(rpy of e, s_y = e_w + K_c Im(e)) for the true joint state and base motion."""
    R_c, w_c, p_c, v_c, a_c, _ = K.camera_state(q, dq, K.IDEAL_AXES, R0, p0, v0, a0, w0)
    q_d, w_d, dw_d, _ = K.reference_at(t, target, p_c, v_c, a_c)
    e, e_w, _ = K.tracking_error(q_d, w_d, dw_d, quat.from_matrix(R_c), w_c)
    return quat.to_rpy(e), e_w + k_c * e[1:]


@njit(cache=True)
def true_errors_of_row(t, q, dq, row, target, k_c):
    """``true_errors`` on the base motion of a motion row (isp_hil.core.base_motion
    layout): one call with the row, not a call with each of its parts."""
    R0 = np.empty((3, 3))
    for i in range(9):
        R0[i // 3, i % 3] = row[MOTION_R + i]
    return true_errors(
        t,
        q,
        dq,
        R0,
        row[MOTION_P : MOTION_P + 3],
        row[MOTION_V : MOTION_V + 3],
        row[MOTION_A : MOTION_A + 3],
        row[MOTION_W : MOTION_W + 3],
        target,
        k_c,
    )


class TrueErrors:
    """The errors a user cares about, from the plant's truth, against the controller's
    target and K_c."""

    def __init__(self, controller: ControllerConfig):
        self.target = np.array(controller.target.vector(), dtype=float)
        self.k_c = float(controller.stc.k_c)

    def evaluate(
        self, t: float, q: np.ndarray, dq: np.ndarray, base: BaseMotion
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rpy_err, s_y) at t for joint state (q, dq) on the base motion ``base``."""
        return true_errors(
            float(t), q, dq, base.R, base.p, base.v, base.a, base.w, self.target, self.k_c
        )

    def evaluate_row(
        self, t: float, q: np.ndarray, dq: np.ndarray, row: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``evaluate`` on the base motion of a motion row."""
        return true_errors_of_row(float(t), q, dq, row, self.target, self.k_c)


def warm_up() -> None:
    """Compile (or load from the cache) the truth kernel for the callers' argument types."""
    z = np.zeros(3)
    TrueErrors(ControllerConfig()).evaluate(0.0, z, z, BaseMotion(0.0, np.eye(3), z, z, z, z, z))
