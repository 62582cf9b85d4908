"""The errors a user cares about, from the plant's truth: the camera's orientation
error against the true line of sight and the outer sliding variable s_y, computed
as the controller would with perfect measurements (ideal joint axes, exact base
motion). One compiled kernel per evaluation."""

from __future__ import annotations

import numpy as np
from numba import njit

from isp_hil import quaternion as quat
from isp_hil.base_motion import BaseMotion
from services.controller import kernels as K


@njit(cache=True)
def true_errors(t, q, dq, R0, p0, v0, a0, w0, target, k_c):
    """(rpy of e, s_y = e_w + K_c Im(e)) for the true joint state and base motion."""
    R_c, w_c, p_c, v_c, a_c, _ = K.camera_state(q, dq, K.IDEAL_AXES, R0, p0, v0, a0, w0)
    q_d, w_d, dw_d, _ = K.reference_at(t, target, p_c, v_c, a_c)
    e, e_w, _ = K.tracking_error(q_d, w_d, dw_d, quat.from_matrix(R_c), w_c)
    return quat.to_rpy(e), e_w + k_c * e[1:]


class TrueErrors:
    """The errors a user cares about, from the plant's truth."""

    def __init__(self, scenario):
        self.target = np.array(scenario.controller.target.vector(), dtype=float)
        self.k_c = float(scenario.controller.stc.k_c)

    def evaluate(
        self, t: float, q: np.ndarray, dq: np.ndarray, base: BaseMotion
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rpy_err, s_y) at t for joint state (q, dq) on the base motion ``base``."""
        return true_errors(
            float(t), q, dq, base.R, base.p, base.v, base.a, base.w, self.target, self.k_c
        )


def warm_up() -> None:
    """Compile (or load from the cache) the truth kernel for the callers' argument types."""
    from isp_hil.scenario import Scenario

    z = np.zeros(3)
    TrueErrors(Scenario()).evaluate(0.0, z, z, BaseMotion(0.0, np.eye(3), z, z, z, z, z))
