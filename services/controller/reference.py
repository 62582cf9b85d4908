"""The reference of eqs. (23)-(25) and (56): target path, desired camera
orientation from the pointing and zero-roll conditions, w_cd and dw_cd.

w_cd and dw_cd come out in the desired frame (eq. 24); rotate them by R(e)
before comparing with the camera's rate (shared paper notes, errata). The
arithmetic is in services/controller/kernels.py; these are its Python faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.controller import kernels as K
from services.controller.config import TargetConfig


def target_state(t: float, c: TargetConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of the target (eq. 56), world frame."""
    return K.target_state(float(t), np.array(c.vector(), dtype=float))


@dataclass(frozen=True)
class Reference:
    q: np.ndarray  # r_cd, world <- desired camera
    w: np.ndarray  # w_cd in the desired frame
    dw: np.ndarray  # dw_cd in the desired frame
    R: np.ndarray


def desired_orientation(p_ct: np.ndarray, dp_ct: np.ndarray, ddp_ct: np.ndarray) -> Reference:
    """Eqs. (23)-(25) for the line of sight p_ct = p_t - p_c and its derivatives."""
    f = np.asarray
    return Reference(*K.desired_orientation(f(p_ct, float), f(dp_ct, float), f(ddp_ct, float)))


def reference_at(
    t: float, target: TargetConfig, p_c: np.ndarray, v_c: np.ndarray, a_c: np.ndarray
) -> Reference:
    f = np.asarray
    return Reference(
        *K.reference_at(
            float(t), f(target.vector(), float), f(p_c, float), f(v_c, float), f(a_c, float)
        )
    )
