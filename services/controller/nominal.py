"""What the controller believes about the ISP: a nominal model with parametric
error and misaligned joint axes. Plain code, no transport; the arithmetic is in
services/controller/kernels.py.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import BaseMotion
from services.controller import kernels as K
from services.controller.kernels import P01, P3C, P12, P23, camera_kinematics
from services.plant.model import build_model

__all__ = ["P01", "P12", "P23", "P3C", "NominalModel", "camera_in_base", "camera_kinematics"]

# Pinocchio's revolute joints about a frame axis.
_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0)}
_AXES["JointModelRZ"] = (0.0, 0.0, 1.0)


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
    R_0c, p_0c, _ = camera_kinematics(np.asarray(q, dtype=float))
    return R_0c, p_0c


def joints_for_orientation(R_0c: np.ndarray) -> np.ndarray:
    """Inverse kinematics of the z-y-x gimbal: q with Rz(q1) Ry(q2) Rx(q3) = R_0c."""
    q2 = math.asin(max(-1.0, min(1.0, -R_0c[2, 0])))
    q1 = math.atan2(R_0c[1, 0], R_0c[0, 0])
    q3 = math.atan2(R_0c[2, 1], R_0c[2, 2])
    return np.array([q1, q2, q3])


@lru_cache(maxsize=8)
def chain_parameters(mass_scale: float) -> np.ndarray:
    """The kernels' body table (kernels.BODY_*) of the fixed-base chain, read once from
    the Pinocchio model of the URDF with every mass and inertia scaled. The kernels
    only read it."""
    model = build_model(mass_scale, free_flyer=False)
    if model.njoints != 4:
        raise ValueError(f"the ISP model must have 3 joints, has {model.njoints - 1}")
    body = np.zeros((3, K.BODY_SIZE))
    for i in range(1, 4):
        joint = model.joints[i]
        name = joint.shortname()
        if name in _AXES:
            axis = np.array(_AXES[name])
        elif name == "JointModelRevoluteUnaligned":
            axis = np.asarray(joint.extract().axis, dtype=float)
        else:
            raise ValueError(f"joint {i} of the ISP model is a {name}, not a revolute joint")
        placement, inertia = model.jointPlacements[i], model.inertias[i]
        b = body[i - 1]
        b[K.BODY_P : K.BODY_P + 3] = placement.translation
        b[K.BODY_R : K.BODY_R + 9] = placement.rotation.ravel()
        b[K.BODY_AXIS : K.BODY_AXIS + 3] = axis
        b[K.BODY_M] = inertia.mass
        b[K.BODY_C : K.BODY_C + 3] = inertia.lever
        b[K.BODY_I : K.BODY_I + 9] = inertia.inertia.ravel()
    return body


class NominalModel:
    """M_qq, tau_d and J_0c^c as the controller computes them."""

    def __init__(self, parametric_error_pct: float = -50.0, misalignment_deg: float = 5.0):
        if not np.isfinite(parametric_error_pct) or parametric_error_pct <= -100:
            raise ValueError(f"parametric error must be > -100 %, got {parametric_error_pct}")
        if not np.isfinite(misalignment_deg) or abs(misalignment_deg) >= 45:
            raise ValueError(f"axis misalignment must be within +/-45 deg, got {misalignment_deg}")
        self.body = chain_parameters(1.0 + parametric_error_pct / 100.0)
        self.axes = misaligned_axes(misalignment_deg)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return K.mass_matrix(np.asarray(q, dtype=float), self.body)

    def disturbance_torque(self, q: np.ndarray, dq: np.ndarray, base: BaseMotion) -> np.ndarray:
        """tau_d of eq. (20): M_qq ddq + tau_d = tau on the moving base."""
        return K.disturbance_torque(
            np.asarray(q, dtype=float),
            np.asarray(dq, dtype=float),
            self.body,
            base.R,
            base.a,
            base.w,
            base.dw,
        )

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return K.camera_jacobian(np.asarray(q, dtype=float), self.axes)
