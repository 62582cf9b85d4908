"""The reference of eqs. (23)-(25) and (56): target path, desired camera
orientation from the pointing and zero-roll conditions, w_cd and dw_cd.

w_cd and dw_cd come out in the desired frame (eq. 24); rotate them by R(e)
before comparing with the camera's rate (shared paper notes, errata).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from isp_hil import quaternion as quat

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class TargetConfig:
    """Eq. (56): a circular pattern on the horizontal plane."""

    radius_m: float = 25.0
    omega: float = 0.0628  # rad/s
    center_m: list[float] = field(default_factory=lambda: [0.0, 100.0])
    z_m: float = 0.0

    def validate(self) -> None:
        if not (np.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ValueError(f"target.radius_m must be >= 0, got {self.radius_m}")
        if not np.isfinite(self.omega):
            raise ValueError(f"target.omega must be finite, got {self.omega}")
        if len(self.center_m) != 2 or not np.all(np.isfinite(self.center_m)):
            raise ValueError(f"target.center_m must be 2 finite numbers, got {self.center_m}")


def target_state(t: float, c: TargetConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of the target (eq. 56), world frame."""
    w, r = c.omega, c.radius_m
    s1, c1, s4, c4 = math.sin(w * t), math.cos(w * t), math.sin(4 * w * t), math.cos(4 * w * t)
    p = np.array([c.center_m[0] + r * (s1 + s4), c.center_m[1] + r * (c1 + c4), c.z_m])
    v = np.array([r * w * (c1 + 4 * c4), -r * w * (s1 + 4 * s4), 0.0])
    a = np.array([-r * w * w * (s1 + 16 * s4), -r * w * w * (c1 + 16 * c4), 0.0])
    return p, v, a


def _unit_derivatives(u, du, ddu):
    """n = u/|u| and its first two time derivatives."""
    r = math.sqrt(u @ u)
    n = u / r
    dr = n @ du
    dn = (du - n * dr) / r
    ddr = dn @ du + n @ ddu
    ddn = (ddu - 2 * dn * dr - n * ddr) / r
    return n, dn, ddn


@dataclass(frozen=True)
class Reference:
    q: np.ndarray  # r_cd, world <- desired camera
    w: np.ndarray  # w_cd in the desired frame
    dw: np.ndarray  # dw_cd in the desired frame
    R: np.ndarray


def desired_orientation(p_ct: np.ndarray, dp_ct: np.ndarray, ddp_ct: np.ndarray) -> Reference:
    """Eqs. (23)-(25) for the line of sight p_ct = p_t - p_c and its derivatives."""
    x, dx, ddx = _unit_derivatives(p_ct, dp_ct, ddp_ct)
    y, dy, ddy = _unit_derivatives(
        quat.cross(UP, p_ct), quat.cross(UP, dp_ct), quat.cross(UP, ddp_ct)
    )
    z = quat.cross(x, y)
    dz = quat.cross(dx, y) + quat.cross(x, dy)
    ddz = quat.cross(ddx, y) + 2 * quat.cross(dx, dy) + quat.cross(x, ddy)
    R = np.column_stack((x, y, z))
    dR = np.column_stack((dx, dy, dz))
    ddR = np.column_stack((ddx, ddy, ddz))
    w = quat.vee(R.T @ dR)
    dw = quat.vee(dR.T @ dR + R.T @ ddR)
    return Reference(quat.from_matrix(R), w, dw, R)


def reference_at(
    t: float, target: TargetConfig, p_c: np.ndarray, v_c: np.ndarray, a_c: np.ndarray
) -> Reference:
    p_t, v_t, a_t = target_state(t, target)
    return desired_orientation(p_t - p_c, v_t - v_c, a_t - a_c)
