"""The ISP's dynamics as compiled kernels: the three-joint serial chain on a
free-flying (prescribed) base, eq. (18)/(20): M_qq(q) ddq + tau_d(q, dq, base) = tau.

Pinocchio is the dynamics engine of record (``services.plant.model.IspDynamics``);
these kernels re-derive the same quantities for this fixed chain so that a whole
RK4 step is one call, and ``tests/test_plant.py`` checks them against Pinocchio.
The body parameters are read once from the Pinocchio model of the URDF
(``chain_parameters``); nothing here is typed in twice.

Spatial algebra (Featherstone), every body's quantities in its own frame, motion
vectors as (angular, linear at the frame origin):
- RNEA for tau_d = rnea(q, v, a with ddq = 0)[6:] (paper-notes "Model facts");
- CRBA for M_qq, the joint block of the free-flyer mass matrix.
The base enters as its twist in the base frame (R^T dp, w) and its *spatial*
acceleration (R^T ddp - w x R^T dp, dw), gravity folded into the latter as a
uniform upward acceleration (R^T g subtracted), as Pinocchio's rnea does.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numba import njit

from isp_hil.core.base_motion import MOTION_A, MOTION_DW, MOTION_R, MOTION_V, MOTION_W

NQ = 3
#: Gravity in the world frame, Pinocchio's (z up).
GRAVITY = pin.Model().gravity.linear.copy()
# Columns of one body's row in the parameter table.
AXIS = 0  # joint axis, unit vector in the joint frame (3)
ROT = 3  # joint placement rotation in the parent frame, row-major (9)
POS = 12  # joint placement translation in the parent frame (3)
MASS = 15
COM = 16  # centre of mass in the body frame (3)
INERTIA = 19  # rotational inertia about the centre of mass, row-major (9)
BODY_COLUMNS = 28
# The base input: one row of 12 per instant.
BASE_V, BASE_W, BASE_A, BASE_DW = 0, 3, 6, 9
BASE_COLUMNS = 12
# The friction parameters (FrictionConfig) in this order.
FRICTION_COLUMNS = 4  # breakaway_nm, coulomb_nm, viscous_nms, breakaway_velocity

_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0)}
_AXES["JointModelRZ"] = (0.0, 0.0, 1.0)


def chain_parameters(model: pin.Model) -> np.ndarray:
    """The (3, BODY_COLUMNS) parameter table of the three revolute joints of a
    Pinocchio model whose root is a free flyer."""
    rows = []
    for i in range(2, model.njoints):
        kind = model.joints[i].shortname()
        if kind not in _AXES or model.parents[i] != i - 1:
            raise ValueError(f"joint {model.names[i]} is not a revolute joint of a serial chain")
        placement, inertia = model.jointPlacements[i], model.inertias[i]
        rows.append(
            np.concatenate(
                [
                    _AXES[kind],
                    placement.rotation.ravel(),
                    placement.translation,
                    [inertia.mass],
                    inertia.lever,
                    inertia.inertia.ravel(),
                ]
            )
        )
    if len(rows) != NQ:
        raise ValueError(f"expected {NQ} joints after the free flyer, got {len(rows)}")
    return np.array(rows)


# 3-vectors and 3 x 3 matrices (row-major) are tuples in the kernels below: they
# live in registers, where small numpy arrays would each cost a heap allocation.


@njit(cache=True, inline="always")
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True, inline="always")
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True, inline="always")
def _scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _mv(A, x):
    """A x."""
    return (
        A[0] * x[0] + A[1] * x[1] + A[2] * x[2],
        A[3] * x[0] + A[4] * x[1] + A[5] * x[2],
        A[6] * x[0] + A[7] * x[1] + A[8] * x[2],
    )


@njit(cache=True, inline="always")
def _mtv(A, x):
    """A^T x."""
    return (
        A[0] * x[0] + A[3] * x[1] + A[6] * x[2],
        A[1] * x[0] + A[4] * x[1] + A[7] * x[2],
        A[2] * x[0] + A[5] * x[1] + A[8] * x[2],
    )


@njit(cache=True, inline="always")
def _mm(A, B):
    """A B."""
    return (
        A[0] * B[0] + A[1] * B[3] + A[2] * B[6],
        A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
        A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[3] + A[5] * B[6],
        A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
        A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[3] + A[8] * B[6],
        A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
        A[6] * B[2] + A[7] * B[5] + A[8] * B[8],
    )


@njit(cache=True, inline="always")
def _mmt(A, B):
    """A B^T."""
    return (
        A[0] * B[0] + A[1] * B[1] + A[2] * B[2],
        A[0] * B[3] + A[1] * B[4] + A[2] * B[5],
        A[0] * B[6] + A[1] * B[7] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[1] + A[5] * B[2],
        A[3] * B[3] + A[4] * B[4] + A[5] * B[5],
        A[3] * B[6] + A[4] * B[7] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[1] + A[8] * B[2],
        A[6] * B[3] + A[7] * B[4] + A[8] * B[5],
        A[6] * B[6] + A[7] * B[7] + A[8] * B[8],
    )


@njit(cache=True, inline="always")
def _outer_sym(a, b, s, d):
    """a b^T + b a^T + s a a^T + d I: the terms of the parallel-axis shift."""
    return (
        2.0 * a[0] * b[0] + s * a[0] * a[0] + d,
        a[0] * b[1] + b[0] * a[1] + s * a[0] * a[1],
        a[0] * b[2] + b[0] * a[2] + s * a[0] * a[2],
        a[1] * b[0] + b[1] * a[0] + s * a[1] * a[0],
        2.0 * a[1] * b[1] + s * a[1] * a[1] + d,
        a[1] * b[2] + b[1] * a[2] + s * a[1] * a[2],
        a[2] * b[0] + b[2] * a[0] + s * a[2] * a[0],
        a[2] * b[1] + b[2] * a[1] + s * a[2] * a[1],
        2.0 * a[2] * b[2] + s * a[2] * a[2] + d,
    )


@njit(cache=True, inline="always")
def _madd(A, B, s):
    """A + s B for 3 x 3 tuples."""
    return (
        A[0] + s * B[0],
        A[1] + s * B[1],
        A[2] + s * B[2],
        A[3] + s * B[3],
        A[4] + s * B[4],
        A[5] + s * B[5],
        A[6] + s * B[6],
        A[7] + s * B[7],
        A[8] + s * B[8],
    )


@njit(cache=True, inline="always")
def _row3(body, i, col):
    return (body[i, col], body[i, col + 1], body[i, col + 2])


@njit(cache=True, inline="always")
def _row9(body, i, col):
    b = body[i]
    return (
        b[col],
        b[col + 1],
        b[col + 2],
        b[col + 3],
        b[col + 4],
        b[col + 5],
        b[col + 6],
        b[col + 7],
        b[col + 8],
    )


@njit(cache=True, inline="always")
def _solve(M, b):
    """x with M x = b for a symmetric positive definite 3 x 3 M, by Cramer's rule."""
    c0 = M[4] * M[8] - M[5] * M[7]
    c1 = M[5] * M[6] - M[3] * M[8]
    c2 = M[3] * M[7] - M[4] * M[6]
    det = M[0] * c0 + M[1] * c1 + M[2] * c2
    x0 = b[0] * c0 + M[1] * (b[2] * M[5] - b[1] * M[8]) + M[2] * (b[1] * M[7] - b[2] * M[4])
    x1 = M[0] * (b[1] * M[8] - b[2] * M[5]) + b[0] * c1 + M[2] * (b[2] * M[3] - b[1] * M[6])
    x2 = M[0] * (b[2] * M[4] - b[1] * M[7]) + M[1] * (b[1] * M[6] - b[2] * M[3]) + b[0] * c2
    return (x0 / det, x1 / det, x2 / det)


@njit(cache=True)
def base_input(R, v, a, w, dw, gravity, out) -> None:
    """One base-input row from the base's pose rotation R (world <- base), linear
    velocity and acceleration in the world, angular velocity and acceleration in
    the base frame: twist in the base frame and spatial acceleration, gravity in."""
    Rt = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])
    vb = _mtv(Rt, (v[0], v[1], v[2]))
    wb = (w[0], w[1], w[2])
    # d/dt (R^T dp) = R^T ddp - w x R^T dp: the spatial, not classical, acceleration.
    ab = _sub(_mtv(Rt, (a[0] - gravity[0], a[1] - gravity[1], a[2] - gravity[2])), _cross(wb, vb))
    for r in range(3):
        out[BASE_V + r] = vb[r]
        out[BASE_W + r] = wb[r]
        out[BASE_A + r] = ab[r]
        out[BASE_DW + r] = dw[r]


@njit(cache=True)
def base_inputs(motions, gravity, out) -> None:
    """``base_input`` of every motion row (isp_hil.core.base_motion layout: t, R, p, v,
    a, w, dw) into the rows of ``out``."""
    R = np.empty((3, 3))
    for n in range(motions.shape[0]):
        m = motions[n]
        for i in range(9):
            R[i // 3, i % 3] = m[MOTION_R + i]
        v, a = m[MOTION_V : MOTION_V + 3], m[MOTION_A : MOTION_A + 3]
        w, dw = m[MOTION_W : MOTION_W + 3], m[MOTION_DW : MOTION_DW + 3]
        base_input(R, v, a, w, dw, gravity, out[n])


@njit(cache=True)
def joint_rotation(body, i, angle):
    """Body i's rotation in its parent's frame: placement rotation times the
    rotation about the joint axis by ``angle`` (Rodrigues)."""
    x, y, z = body[i, AXIS], body[i, AXIS + 1], body[i, AXIS + 2]
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    J = (
        c + t * x * x,
        t * x * y - s * z,
        t * x * z + s * y,
        t * x * y + s * z,
        c + t * y * y,
        t * y * z - s * x,
        t * x * z - s * y,
        t * y * z + s * x,
        c + t * z * z,
    )
    return _mm(_row9(body, i, ROT), J)


# Columns of the per-body work table the kernels below share (one allocation a step).
W_ROT = 0  # body rotation in its parent's frame (9)
W_F_ANG = 9  # RNEA: force on the body, moment (3) ...
W_F_LIN = 12  # ... and linear part (3)
W_H = 15  # CRBA: composite first moment (3) ...
W_I = 18  # ... and rotational inertia about the joint origin (9)
WORK_COLUMNS = 27


@njit(cache=True, inline="always")
def _put(work, i, col, x):
    for r in range(len(x)):
        work[i, col + r] = x[r]


@njit(cache=True)
def _rotations(body, q, work) -> None:
    for i in range(NQ):
        _put(work, i, W_ROT, joint_rotation(body, i, q[i]))


@njit(cache=True)
def _bias_torque(body, work, dq, base):
    """tau_d of eq. (20): the joint torques of RNEA with ddq = 0 on the moving base
    (Coriolis, centrifugal, gravity and the base motion's inertial torques)."""
    w_p = (base[BASE_W], base[BASE_W + 1], base[BASE_W + 2])
    v_p = (base[BASE_V], base[BASE_V + 1], base[BASE_V + 2])
    dw_p = (base[BASE_DW], base[BASE_DW + 1], base[BASE_DW + 2])
    a_p = (base[BASE_A], base[BASE_A + 1], base[BASE_A + 2])
    for i in range(NQ):
        R = _row9(work, i, W_ROT)
        p = _row3(body, i, POS)
        wj = _scale(dq[i], _row3(body, i, AXIS))
        # Parent motion moved to this joint's origin, then into its frame (R^T).
        w = _add(_mtv(R, w_p), wj)
        v = _mtv(R, _add(v_p, _cross(w_p, p)))
        dw = _add(_mtv(R, dw_p), _cross(w, wj))  # + axis ddq_i, zero here
        a = _add(_mtv(R, _add(a_p, _cross(dw_p, p))), _cross(v, wj))
        # f = I a + v x* I v, with the inertia I_com about the centre of mass c.
        m = body[i, MASS]
        c = _row3(body, i, COM)
        I_com = _row9(body, i, INERTIA)
        h_lin = _scale(m, _add(v, _cross(w, c)))
        h_ang = _add(_mv(I_com, w), _cross(c, h_lin))
        ma = _scale(m, _add(a, _cross(dw, c)))
        _put(work, i, W_F_LIN, _add(ma, _cross(w, h_lin)))
        _put(
            work,
            i,
            W_F_ANG,
            _add(_add(_mv(I_com, dw), _cross(c, ma)), _add(_cross(w, h_ang), _cross(v, h_lin))),
        )
        w_p, v_p, dw_p, a_p = w, v, dw, a
    for i in range(NQ - 1, 0, -1):  # each joint's reaction on its parent, in the parent's frame
        R = _row9(work, i, W_ROT)
        fl = _mv(R, _row3(work, i, W_F_LIN))
        fa = _add(_mv(R, _row3(work, i, W_F_ANG)), _cross(_row3(body, i, POS), fl))
        _put(work, i - 1, W_F_LIN, _add(_row3(work, i - 1, W_F_LIN), fl))
        _put(work, i - 1, W_F_ANG, _add(_row3(work, i - 1, W_F_ANG), fa))
    return (
        _dot(_row3(body, 0, AXIS), _row3(work, 0, W_F_ANG)),
        _dot(_row3(body, 1, AXIS), _row3(work, 1, W_F_ANG)),
        _dot(_row3(body, 2, AXIS), _row3(work, 2, W_F_ANG)),
    )


@njit(cache=True)
def _mass_matrix(body, work):
    """M_qq of eq. (18) by CRBA, as a 3 x 3 tuple: composite inertias (mass, first
    moment h = m c and rotational inertia about the joint origin) from the tip
    down, then the force of each joint's unit acceleration carried down the chain."""
    zero3 = (0.0, 0.0, 0.0)
    m_c, h_c, I_c = 0.0, zero3, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for i in range(NQ - 1, -1, -1):
        if i < NQ - 1:
            # The child's composite moved into this frame: rotated, then shifted by
            # p: I_O' = R I_O R^T - [h][p] - [p][h] - m [p]^2 (h rotated), that is
            # minus (p h^T + h p^T + m p p^T) plus (2 h.p + m p.p) I.
            R = _row9(work, i + 1, W_ROT)
            p = _row3(body, i + 1, POS)
            h_rot = _mv(R, h_c)
            shift = _outer_sym(p, h_rot, m_c, -(2.0 * _dot(h_rot, p) + m_c * _dot(p, p)))
            I_c = _madd(_mmt(_mm(R, I_c), R), shift, -1.0)
            h_c = _add(h_rot, _scale(m_c, p))
        # The body's own inertia about its joint origin: I_com - m [c]^2.
        m = body[i, MASS]
        c = _row3(body, i, COM)
        own = _madd(_row9(body, i, INERTIA), _outer_sym(c, zero3, 1.0, -_dot(c, c)), -m)
        m_c += m
        h_c = _add(h_c, _scale(m, c))
        I_c = _madd(I_c, own, 1.0)
        _put(work, i, W_H, h_c)
        _put(work, i, W_I, I_c)
    # F = I^c_j S_j, the force of a unit rate of joint j on its composite body,
    # carried down to each joint i < j: M_ij = S_i^T F.
    fa2, fl2 = _unit_force(body, work, 2)
    fa2_1, fl2_1 = _carry(body, work, 2, fa2, fl2)
    fa2_0, _ = _carry(body, work, 1, fa2_1, fl2_1)
    fa1, fl1 = _unit_force(body, work, 1)
    fa1_0, _ = _carry(body, work, 1, fa1, fl1)
    fa0, _ = _unit_force(body, work, 0)
    a0, a1, a2 = _row3(body, 0, AXIS), _row3(body, 1, AXIS), _row3(body, 2, AXIS)
    m01, m02, m12 = _dot(a0, fa1_0), _dot(a0, fa2_0), _dot(a1, fa2_1)
    return (_dot(a0, fa0), m01, m02, m01, _dot(a1, fa1), m12, m02, m12, _dot(a2, fa2))


@njit(cache=True, inline="always")
def _unit_force(body, work, j):
    """I^c_j S_j: (moment, force) of a unit rate of joint j on its composite body."""
    axis = _row3(body, j, AXIS)
    return _mv(_row9(work, j, W_I), axis), _cross(axis, _row3(work, j, W_H))


@njit(cache=True, inline="always")
def _carry(body, work, i, f_ang, f_lin):
    """A force at body i's origin in its frame, moved to its parent's origin and frame."""
    R = _row9(work, i, W_ROT)
    fl = _mv(R, f_lin)
    return _add(_mv(R, f_ang), _cross(_row3(body, i, POS), fl)), fl


@njit(cache=True)
def _friction_one(w, friction):
    """Stribeck + Coulomb + viscous, as Simscape's Rotational Friction block."""
    breakaway, coulomb, viscous, w_brk = friction[0], friction[1], friction[2], friction[3]
    x = w / (w_brk * math.sqrt(2.0))
    stribeck = math.sqrt(2.0 * math.e) * (breakaway - coulomb) * math.exp(-x * x) * x
    return stribeck + coulomb * math.tanh(w / (w_brk / 10.0)) + viscous * w


@njit(cache=True)
def _friction(dq, friction):
    return (
        _friction_one(dq[0], friction),
        _friction_one(dq[1], friction),
        _friction_one(dq[2], friction),
    )


@njit(cache=True)
def _accel(body, friction, use_friction, q, dq, base, tau, work):
    """ddq of eq. (18): M_qq^-1 (tau - tau_friction - tau_d)."""
    _rotations(body, q, work)
    rhs = _sub(tau, _bias_torque(body, work, dq, base))
    if use_friction:
        rhs = _sub(rhs, _friction(dq, friction))
    return _solve(_mass_matrix(body, work), rhs)


# Array versions of the above, for tests and for callers outside the kernels.


@njit(cache=True)
def mass_matrix(body, q) -> np.ndarray:
    work = np.empty((NQ, WORK_COLUMNS))
    _rotations(body, q, work)
    return np.array(_mass_matrix(body, work)).reshape(3, 3)


@njit(cache=True)
def bias_torque(body, q, dq, base) -> np.ndarray:
    work = np.empty((NQ, WORK_COLUMNS))
    _rotations(body, q, work)
    return np.array(_bias_torque(body, work, (dq[0], dq[1], dq[2]), base))


@njit(cache=True)
def friction_torque(dq, friction) -> np.ndarray:
    return np.array(_friction((dq[0], dq[1], dq[2]), friction))


@njit(cache=True)
def joint_acceleration(body, friction, use_friction, q, dq, base, tau) -> np.ndarray:
    work = np.empty((NQ, WORK_COLUMNS))
    acc = _accel(
        body,
        friction,
        use_friction,
        (q[0], q[1], q[2]),
        (dq[0], dq[1], dq[2]),
        base,
        (tau[0], tau[1], tau[2]),
        work,
    )
    return np.array(acc)


@njit(cache=True)
def rk4_step(body, friction, use_friction, limit, h, tau_cmd, base3, state) -> bool:
    """One RK4 step of length h under a zero-order hold on the saturated torque.

    ``base3``: the base-input rows at the start, middle and end of the step.
    ``state``: [q (3), dq (3), ddq (3), tau (3)], advanced in place: q and dq to
    the end of the step; ddq and tau (saturated) as they were at its start.
    Returns False, the state untouched, for a non-finite torque."""
    for i in range(NQ):
        if not math.isfinite(tau_cmd[i]):
            return False
    tau = (
        min(max(tau_cmd[0], -limit), limit),
        min(max(tau_cmd[1], -limit), limit),
        min(max(tau_cmd[2], -limit), limit),
    )
    q = (state[0], state[1], state[2])
    dq = (state[3], state[4], state[5])
    half = 0.5 * h
    work = np.empty((NQ, WORK_COLUMNS))
    a1 = _accel(body, friction, use_friction, q, dq, base3[0], tau, work)
    q2, dq2 = _add(q, _scale(half, dq)), _add(dq, _scale(half, a1))
    a2 = _accel(body, friction, use_friction, q2, dq2, base3[1], tau, work)
    q3, dq3 = _add(q, _scale(half, dq2)), _add(dq, _scale(half, a2))
    a3 = _accel(body, friction, use_friction, q3, dq3, base3[1], tau, work)
    q4, dq4 = _add(q, _scale(h, dq3)), _add(dq, _scale(h, a3))
    a4 = _accel(body, friction, use_friction, q4, dq4, base3[2], tau, work)
    sixth = h / 6.0
    for i in range(NQ):
        state[i] = q[i] + sixth * (dq[i] + 2.0 * dq2[i] + 2.0 * dq3[i] + dq4[i])
        state[3 + i] = dq[i] + sixth * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])
        state[6 + i] = a1[i]
        state[9 + i] = tau[i]
    return True
