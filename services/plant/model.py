"""The ISP plant: rigid-body dynamics on a moving base, joint friction, motor saturation.

Model/data split as in Pinocchio: ``IspDynamics`` holds one Pinocchio model
and its data, the dynamics engine of record; ``Plant`` owns the state and
integrates it with RK4 under a zero-order hold on torque, one compiled kernel
call a step (``services.plant.chain``, parameters read from the same Pinocchio
model and tested against it). No transport, no clock: time and inputs are handed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np
import pinocchio as pin

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import BaseMotion
from services.plant import chain
from services.plant.config import FrictionConfig

URDF_NAME = "isp3dof.urdf"
CAMERA_FRAME = "camera"
NQ = 3


def urdf_path() -> str:
    return str(resources.files("services.plant").joinpath(URDF_NAME))


def build_model(mass_scale: float = 1.0, free_flyer: bool = True) -> pin.Model:
    """The ISP model from the URDF; ``mass_scale`` scales every mass and inertia
    (a nominal model with a parametric error of (mass_scale - 1) * 100 %)."""
    if not np.isfinite(mass_scale) or mass_scale <= 0:
        raise ValueError(f"mass scale must be > 0, got {mass_scale}")
    root = pin.JointModelFreeFlyer() if free_flyer else None
    model = (
        pin.buildModelFromUrdf(urdf_path(), root) if root else pin.buildModelFromUrdf(urdf_path())
    )
    for i in range(1, model.njoints):
        inertia = model.inertias[i]
        model.inertias[i] = pin.Inertia(
            inertia.mass * mass_scale, inertia.lever.copy(), inertia.inertia * mass_scale
        )
    return model


class IspDynamics:
    """M_qq and the disturbance torque tau_d of eq. (20) for a prescribed base motion."""

    def __init__(self, mass_scale: float = 1.0):
        self.model = build_model(mass_scale)
        self.data = self.model.createData()
        self._q = pin.neutral(self.model)
        self._v = np.zeros(self.model.nv)
        self._a = np.zeros(self.model.nv)

    def _load(self, q: np.ndarray, dq: np.ndarray, base: BaseMotion) -> None:
        x, y, z, w = _xyzw(quat.from_matrix(base.R))
        v_lin = base.R.T @ base.v
        self._q[:3] = base.p
        self._q[3:7] = (x, y, z, w)
        self._q[7:] = q
        self._v[:3] = v_lin
        self._v[3:6] = base.w
        self._v[6:] = dq
        # Spatial, not classical, base acceleration: d/dt (R^T dp) = R^T ddp - w x (R^T dp).
        self._a[:3] = base.R.T @ base.a - quat.cross(base.w, v_lin)
        self._a[3:6] = base.dw
        self._a[6:] = 0.0

    def terms(
        self, q: np.ndarray, dq: np.ndarray, base: BaseMotion
    ) -> tuple[np.ndarray, np.ndarray]:
        """(M_qq, tau_d): M_qq ddq + tau_d = tau."""
        self._load(q, dq, base)
        tau_d = pin.rnea(self.model, self.data, self._q, self._v, self._a)[6:].copy()
        return quat.symmetric_from_upper(pin.crba(self.model, self.data, self._q)[6:, 6:]), tau_d

    def accel(self, q: np.ndarray, dq: np.ndarray, base: BaseMotion, tau: np.ndarray) -> np.ndarray:
        self._load(q, dq, base)
        tau_d = pin.rnea(self.model, self.data, self._q, self._v, self._a)[6:]
        M = pin.crba(self.model, self.data, self._q)[6:, 6:]
        (m00, m01, m02), (_, m11, m12), (_, _, m22) = M.tolist()  # upper triangle only
        M_full = np.array([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
        return quat.solve3(M_full, tau - tau_d)

    def camera_pose(self, q: np.ndarray, base: BaseMotion) -> tuple[np.ndarray, np.ndarray]:
        """(R, p) of the camera frame in the world."""
        self._load(q, np.zeros(NQ), base)
        pin.framesForwardKinematics(self.model, self.data, self._q)
        placement = self.data.oMf[self.model.getFrameId(CAMERA_FRAME)]
        return placement.rotation.copy(), placement.translation.copy()


def _xyzw(q: np.ndarray) -> tuple[float, float, float, float]:
    return q[1], q[2], q[3], q[0]


def friction_torque(dq: np.ndarray, c: FrictionConfig) -> np.ndarray:
    w_st = c.breakaway_velocity * np.sqrt(2.0)
    w_coul = c.breakaway_velocity / 10.0
    x = dq / w_st
    stribeck = np.sqrt(2.0 * np.e) * (c.breakaway_nm - c.coulomb_nm) * np.exp(-x * x) * x
    return stribeck + c.coulomb_nm * np.tanh(dq / w_coul) + c.viscous_nms * dq


@dataclass
class PlantState:
    t: float
    q: np.ndarray
    dq: np.ndarray


@dataclass(frozen=True)
class PlantSnapshot:
    """What the plant knows at an instant and a real controller never sees."""

    t: float
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau_applied: np.ndarray
    camera_R: np.ndarray  # world <- camera
    camera_p: np.ndarray
    camera_w: np.ndarray  # camera angular velocity in camera frame


class Plant:
    """The ISP on its moving base; RK4 at a fixed step, zero-order hold on torque."""

    def __init__(
        self,
        q0: np.ndarray,
        friction: FrictionConfig,
        torque_limit: float = 12.2,
        enable_friction: bool = True,
    ):
        friction.validate()
        if not np.isfinite(torque_limit) or torque_limit <= 0:
            raise ValueError(f"torque limit must be > 0, got {torque_limit}")
        self.dynamics = IspDynamics()
        self.body = chain.chain_parameters(self.dynamics.model)
        self.gravity = self.dynamics.model.gravity.linear.copy()
        self.friction = friction
        #: The friction parameters as the kernels take them (chain.FRICTION_COLUMNS).
        self.friction_params = np.array(
            [
                friction.breakaway_nm,
                friction.coulomb_nm,
                friction.viscous_nms,
                friction.breakaway_velocity,
            ]
        )
        self.torque_limit = float(torque_limit)
        self.enable_friction = bool(enable_friction)
        self.state = PlantState(0.0, np.array(q0, dtype=float), np.zeros(NQ))
        self._x = np.zeros(4 * NQ)  # the kernel's state: q, dq, ddq, tau
        self._base3 = np.empty((3, chain.BASE_COLUMNS))

    def saturate(self, tau: np.ndarray) -> np.ndarray:
        return np.clip(tau, -self.torque_limit, self.torque_limit)

    def base_input(self, base: BaseMotion, out: np.ndarray) -> None:
        """The kernel's input row of a base motion (twist and spatial acceleration)."""
        chain.base_input(base.R, base.v, base.a, base.w, base.dw, self.gravity, out)

    def step(
        self, h: float, tau: np.ndarray, base0: BaseMotion, base_mid: BaseMotion, base1: BaseMotion
    ) -> PlantState:
        """Advance by h under torque tau (saturated here), given the base motion at
        the start, middle and end of the step."""
        for i, base in enumerate((base0, base_mid, base1)):
            self.base_input(base, self._base3[i])
        return self.step_inputs(h, tau, self._base3)

    def step_rows(self, h: float, tau: np.ndarray, rows3: np.ndarray) -> PlantState:
        """``step`` with the base motion as motion rows (isp_hil.core.base_motion
        layout) at the start, middle and end of the step: one kernel call for the
        three, not a BaseMotion and a call each."""
        chain.base_inputs(rows3, self.gravity, self._base3)
        return self.step_inputs(h, tau, self._base3)

    def step_inputs(self, h: float, tau: np.ndarray, base3: np.ndarray) -> PlantState:
        """``step`` with the base motion as kernel input rows (3 x chain.BASE_COLUMNS)."""
        tau = np.asarray(tau, dtype=float)
        s = self.state
        x = self._x
        x[0:3] = s.q
        x[3:6] = s.dq
        if not chain.rk4_step(
            self.body,
            self.friction_params,
            self.enable_friction,
            self.torque_limit,
            h,
            tau,
            base3,
            x,
        ):
            raise ValueError(f"non-finite torque {tau}")
        self.state = PlantState(s.t + h, x[0:3].copy(), x[3:6].copy())
        return self.state

    def truth(self, base: BaseMotion) -> PlantSnapshot:
        s = self.state
        R, p = self.dynamics.camera_pose(s.q, base)
        R0c = base.R.T @ R
        w_cam = camera_jacobian(s.q) @ s.dq + R0c.T @ base.w
        x = self._x
        return PlantSnapshot(
            s.t, s.q.copy(), s.dq.copy(), x[6:9].copy(), x[9:12].copy(), R, p, w_cam
        )


def camera_jacobian(q: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
    """J_0c^c: joint rates to the camera's angular velocity relative to the base,
    in the camera frame. ``axes`` (3 x 3, columns) replaces the joint axes z, y, x
    (the controller's misaligned nominal axes); the joint rotations stay ideal."""
    if axes is None:
        axes = np.eye(3)[:, [2, 1, 0]]
    R3 = quat.rot_x(q[2])
    R23 = quat.rot_y(q[1]) @ R3
    return np.array((R23.T @ axes[:, 0], R3.T @ axes[:, 1], axes[:, 2])).T
