"""The controller's numeric core: numba kernels for one whole control step.

Calling a small compiled function from Python costs more than its arithmetic
(numba types every argument at each call; bench/README.md), so each control law
is one fused kernel per step (``stc_step``, ``stc_hosmo_step``, ``ppi_step``,
``ctpid_step``, ``joint_hold``): the law's state lives in one float64 vector
owned by the controller object (offsets below), its configuration in another,
and the kernel returns one fresh output vector (offsets ``OUT_*``). The small
kernels they are built from are callable from Python too, for the tests and the
embedded run.

Equation numbers are those of Reis, Costa and Leite; psi is eq. (39) as
corrected in the shared paper notes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from numba import njit
from numba.core import event as numba_event

from isp_hil.core import quaternion as quat

GRAVITY_Z = -9.81  # world z is up
# Joint placements and camera offset of the paper (Table 1 and p_3c).
P01 = np.array([0.3, 0.0, 0.0])
P12 = np.array([0.0, 0.0, 0.436])
P23 = np.array([-0.254, 0.0, 0.0])
P3C = np.array([0.555, 0.0, 0.014])

# The INS sample packed for the kernels (InsSample fields, in order).
INS_T, INS_Q, INS_GYRO, INS_ACCEL, INS_POS, INS_VEL, INS_SIZE = 0, 1, 5, 8, 11, 14, 17

# A law's configuration vector.
CFG_H = 0  # control period, s
CFG_LIMIT = 1  # torque limit, N m
CFG_TAU_ATT = 2  # attitude complementary filter time constant, s (0: INS attitude as is)
CFG_TARGET = 3  # 5: eq. (56) radius, omega, centre x, centre y, z
CFG_AXES = 8  # 9: the misaligned nominal joint axes (3 x 3, columns), row-major
CFG_GAINS = 17  # 8: STC lambda1..4, k_c, k1..k3; P-PI kp, kv, ki; CTPID kd, kp, ki
CFG_DELAY = 25  # actuation delay, control periods (0 or 1)
CFG_SIZE = 26

# A law's state vector.
ST_BASE_Q = 0  # 4: attitude estimate, world <- base
ST_BASE_T = 4  # time of that estimate
ST_INS_T = 5  # time of the INS sample last used (nan: none yet)
ST_STARTED = 6  # 1 once the estimator (and the observer) have their first values
ST_Z_Y = 7  # 3: int sgn(s_y)
ST_Z_X = 10  # 3: int sgn(s_x)
ST_W_INT = 13  # 3: int w dt
ST_X1 = 16  # 3: HOSMO x1, x2, x3 (eq. 44)
ST_X2 = 19
ST_X3 = 22
ST_PENDING = 25  # 3: torque commanded but not yet applied (actuation delay 1)
ST_INTEGRAL = 28  # 3: the baselines' integral
ST_SIZE = 31

# A step's output vector, in the order of a ControllerTelemetry record's values
# (bus_schemas.messages): a cycle's telemetry is the vector as it is. NaN where a
# law has no such quantity.
OUT_TAU, OUT_S_X, OUT_S_Y, OUT_DQ_HAT = 0, 3, 6, 9
OUT_W_INT, OUT_RPY_ERR, OUT_E, OUT_SIZE = 12, 15, 18, 22

# A body of the nominal chain: joint placement in the parent (translation,
# rotation row-major), joint axis, mass, centre of mass and inertia about it (row-major).
BODY_P, BODY_R, BODY_AXIS, BODY_M, BODY_C, BODY_I, BODY_SIZE = 0, 3, 12, 15, 16, 19, 28


# ---------------------------------------------------------------- small linear algebra


@njit(cache=True)
def _mv(A, x):
    """A x for 3 x 3 A."""
    out = np.empty(3)
    for r in range(3):
        out[r] = A[r, 0] * x[0] + A[r, 1] * x[1] + A[r, 2] * x[2]
    return out


@njit(cache=True)
def _mtv(A, x):
    """A^T x for 3 x 3 A."""
    out = np.empty(3)
    for r in range(3):
        out[r] = A[0, r] * x[0] + A[1, r] * x[1] + A[2, r] * x[2]
    return out


@njit(cache=True)
def _mm(A, B):
    out = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]
    return out


@njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _solve3(A, b):
    """A x = b by Cramer's rule; nan where A is singular (J_0c^c at q2 = +/-90 deg),
    so the supervisor sees a non-finite torque instead of an exception."""
    det = (
        A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
        + A[0, 1] * (A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2])
        + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])
    )
    if det == 0.0:
        return np.full(3, np.nan)
    return quat.solve3(A, b)


@njit(cache=True)
def _sig(s, alpha):
    """|s|^alpha sgn(s), elementwise."""
    out = np.empty(3)
    for i in range(3):
        out[i] = abs(s[i]) ** alpha * np.sign(s[i])
    return out


@njit(cache=True)
def _clip_into(out, u, limit):
    """out[:3] = u clipped to +/-limit (nan stays nan); True when nothing was clipped."""
    unclipped = True
    for i in range(3):
        x = u[i]
        if x > limit:
            x = limit
            unclipped = False
        elif x < -limit:
            x = -limit
            unclipped = False
        out[i] = x
    return unclipped


# ---------------------------------------------------------------- kinematics


@njit(cache=True)
def _rotate_into(out, R, v, base):
    """out = base + R v."""
    for r in range(3):
        out[r] = base[r] + (R[r, 0] * v[0] + R[r, 1] * v[1] + R[r, 2] * v[2])


@njit(cache=True)
def _cross_column(out, col, a0, a1, a2, b):
    """out[:, col] = a x b."""
    out[0, col] = a1 * b[2] - a2 * b[1]
    out[1, col] = a2 * b[0] - a0 * b[2]
    out[2, col] = a0 * b[1] - a1 * b[0]


@njit(cache=True)
def camera_kinematics(q):
    """(R_0c, p_0c, Jv): the camera pose in the base frame and the Jacobian of its
    position, d p_0c / dt = Jv dq. The joints move the camera by several cm/s when
    panning, which matters for the line of sight's rate (~1e-3 rad/s at 100 m).
    R_0c = Rz(q1) Ry(q2) Rx(q3), written out."""
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    c3, s3 = math.cos(q[2]), math.sin(q[2])
    R1 = np.zeros((3, 3))
    R1[0, 0], R1[0, 1], R1[1, 0], R1[1, 1], R1[2, 2] = c1, -s1, s1, c1, 1.0
    R2 = np.empty((3, 3))  # R1 Ry(q2)
    R2[0, 0], R2[0, 1], R2[0, 2] = c1 * c2, -s1, c1 * s2
    R2[1, 0], R2[1, 1], R2[1, 2] = s1 * c2, c1, s1 * s2
    R2[2, 0], R2[2, 1], R2[2, 2] = -s2, 0.0, c2
    R3 = np.empty((3, 3))  # R2 Rx(q3)
    for r in range(3):
        R3[r, 0] = R2[r, 0]
        R3[r, 1] = R2[r, 1] * c3 + R2[r, 2] * s3
        R3[r, 2] = R2[r, 2] * c3 - R2[r, 1] * s3
    o2 = np.empty(3)
    o3 = np.empty(3)
    p_c = np.empty(3)
    _rotate_into(o2, R1, P12, P01)
    _rotate_into(o3, R2, P23, o2)
    _rotate_into(p_c, R3, P3C, o3)
    Jv = np.empty((3, 3))
    _cross_column(Jv, 0, R1[0, 2], R1[1, 2], R1[2, 2], p_c - P01)
    _cross_column(Jv, 1, R2[0, 1], R2[1, 1], R2[2, 1], p_c - o2)
    _cross_column(Jv, 2, R3[0, 0], R3[1, 0], R3[2, 0], p_c - o3)
    return R3, p_c, Jv


@njit(cache=True)
def _jacobian_into(J, c2, s2, c3, s3, axes):
    """J_0c^c for the joint axes ``axes`` (columns): column 1 is R23^T a1, column 2
    R3^T a2, column 3 a3, with R3 = Rx(q3) and R23 = Ry(q2) Rx(q3)."""
    ax, ay, az = axes[0, 0], axes[1, 0], axes[2, 0]
    J[0, 0] = c2 * ax - s2 * az
    J[1, 0] = s2 * s3 * ax + c3 * ay + c2 * s3 * az
    J[2, 0] = s2 * c3 * ax - s3 * ay + c2 * c3 * az
    ax, ay, az = axes[0, 1], axes[1, 1], axes[2, 1]
    J[0, 1] = ax
    J[1, 1] = c3 * ay + s3 * az
    J[2, 1] = c3 * az - s3 * ay
    for r in range(3):
        J[r, 2] = axes[r, 2]


@njit(cache=True)
def camera_jacobian(q, axes):
    """J_0c^c: joint rates to the camera's angular velocity relative to the base, in
    the camera frame, for joint axes ``axes`` (columns; z, y, x when ideal). The
    joint rotations stay ideal: the misalignment acts only in this Jacobian."""
    J = np.empty((3, 3))
    _jacobian_into(J, math.cos(q[1]), math.sin(q[1]), math.cos(q[2]), math.sin(q[2]), axes)
    return J


IDEAL_AXES = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # z, y, x columns


@njit(cache=True)
def camera_state(q, dq, axes, R0, p0, v0, a0, w0):
    """The camera's state from joint angles and rates and the base motion (R0 world <-
    base, p0, v0, a0 in the world, w0 in the base frame): (R_c, w_c in the camera
    frame, p_c, v_c, a_c, J with ``axes``)."""
    R_0c, p_0c, Jv = camera_kinematics(q)
    c2, s2, c3, s3 = math.cos(q[1]), math.sin(q[1]), math.cos(q[2]), math.sin(q[2])
    J = np.empty((3, 3))
    _jacobian_into(J, c2, s2, c3, s3, IDEAL_AXES)
    w_c = _mv(J, dq) + _mtv(R_0c, w0)
    R_c = _mm(R0, R_0c)
    v_c = v0 + _mv(R0, quat.cross(w0, p_0c) + _mv(Jv, dq))
    p_c = np.empty(3)
    _rotate_into(p_c, R0, p_0c, p0)
    _jacobian_into(J, c2, s2, c3, s3, axes)
    # The joints' share of the camera acceleration (~1e-2 m/s^2) only perturbs the
    # feed-forward dw_cd, which the super-twisting integral absorbs.
    return R_c, w_c, p_c, v_c, a0, J


# ---------------------------------------------------------------- reference, eqs. (23)-(25), (56)


@njit(cache=True)
def target_state(t, target):
    """Position, velocity and acceleration of the target (eq. 56), world frame;
    target = (radius, omega, centre x, centre y, z)."""
    r, w = target[0], target[1]
    s1, c1 = math.sin(w * t), math.cos(w * t)
    s4, c4 = math.sin(4 * w * t), math.cos(4 * w * t)
    p = np.array([target[2] + r * (s1 + s4), target[3] + r * (c1 + c4), target[4]])
    v = np.array([r * w * (c1 + 4 * c4), -r * w * (s1 + 4 * s4), 0.0])
    a = np.array([-r * w * w * (s1 + 16 * s4), -r * w * w * (c1 + 16 * c4), 0.0])
    return p, v, a


@njit(cache=True)
def _unit_into(col, u, du, ddu, R, dR, ddR):
    """Column ``col`` of R, dR, ddR: n = u/|u| and its first two time derivatives."""
    r = math.sqrt(_dot(u, u))
    for i in range(3):
        R[i, col] = u[i] / r
    dr = R[0, col] * du[0] + R[1, col] * du[1] + R[2, col] * du[2]
    for i in range(3):
        dR[i, col] = (du[i] - R[i, col] * dr) / r
    ddr = (dR[0, col] * du[0] + dR[1, col] * du[1] + dR[2, col] * du[2]) + (
        R[0, col] * ddu[0] + R[1, col] * ddu[1] + R[2, col] * ddu[2]
    )
    for i in range(3):
        ddR[i, col] = (ddu[i] - 2 * dR[i, col] * dr - R[i, col] * ddr) / r


@njit(cache=True)
def _col_cross(A, i, B, j, k):
    """Component k of A[:, i] x B[:, j]."""
    k1, k2 = (k + 1) % 3, (k + 2) % 3
    return A[k1, i] * B[k2, j] - A[k2, i] * B[k1, j]


@njit(cache=True)
def _col_dot(A, i, B, j):
    """A[:, i] . B[:, j], the (i, j) element of A^T B."""
    return A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True)
def desired_orientation(p_ct, dp_ct, ddp_ct):
    """Eqs. (23)-(25) for the line of sight p_ct = p_t - p_c and its derivatives:
    (r_cd world <- desired camera, w_cd and dw_cd in the desired frame, R(r_cd)).
    Camera x on the line of sight (pointing), camera y = z_up x p_ct horizontal
    (zero roll), camera z = x x y; w_cd = vee(R^T dR), dw_cd = vee(dR^T dR + R^T ddR)."""
    R = np.empty((3, 3))
    dR = np.empty((3, 3))
    ddR = np.empty((3, 3))
    _unit_into(0, p_ct, dp_ct, ddp_ct, R, dR, ddR)
    up = np.empty((3, 3))  # rows: z_up x p_ct and its derivatives
    up[0, 0], up[0, 1], up[0, 2] = -p_ct[1], p_ct[0], 0.0
    up[1, 0], up[1, 1], up[1, 2] = -dp_ct[1], dp_ct[0], 0.0
    up[2, 0], up[2, 1], up[2, 2] = -ddp_ct[1], ddp_ct[0], 0.0
    _unit_into(1, up[0], up[1], up[2], R, dR, ddR)
    for k in range(3):
        R[k, 2] = _col_cross(R, 0, R, 1, k)
        dR[k, 2] = _col_cross(dR, 0, R, 1, k) + _col_cross(R, 0, dR, 1, k)
        ddR[k, 2] = (
            _col_cross(ddR, 0, R, 1, k)
            + 2 * _col_cross(dR, 0, dR, 1, k)
            + _col_cross(R, 0, ddR, 1, k)
        )
    w = np.empty(3)
    dw = np.empty(3)
    for k in range(3):
        i, j = (k + 2) % 3, (k + 1) % 3  # vee: element k is 1/2 (A[i, j] - A[j, i])
        w[k] = 0.5 * (_col_dot(R, i, dR, j) - _col_dot(R, j, dR, i))
        dw[k] = 0.5 * (
            (_col_dot(dR, i, dR, j) + _col_dot(R, i, ddR, j))
            - (_col_dot(dR, j, dR, i) + _col_dot(R, j, ddR, i))
        )
    return quat.from_matrix(R), w, dw, R


@njit(cache=True)
def reference_at(t, target, p_c, v_c, a_c):
    p_t, v_t, a_t = target_state(t, target)
    return desired_orientation(p_t - p_c, v_t - v_c, a_t - a_c)


# ---------------------------------------------------------------- tracking error, eq. (39)


@njit(cache=True)
def tracking_error(q_d, w_d_des, dw_d_des, q_c, w_c):
    """(e, e_w, dw_ff): e = r_c* o r_cd (the shorter rotation), e_w = R(e) w_cd - w_c
    and the feed-forward d/dt (R(e) w_cd) = R(e) dw_cd - w_c x R(e) w_cd, all in the
    camera frame (w_cd of eq. 24 is in the desired frame: rotate it by R(e))."""
    if q_d[0] * q_c[0] + q_d[1] * q_c[1] + q_d[2] * q_c[2] + q_d[3] * q_c[3] < 0:
        q_d = -q_d
    e = quat.multiply(quat.conjugate(q_c), q_d)
    R_e = quat.to_matrix(e)
    w_d = _mv(R_e, w_d_des)
    return e, w_d - w_c, _mv(R_e, dw_d_des) - quat.cross(w_c, w_d)


@njit(cache=True)
def psi(e, e_w):
    """d/dt Im(e) = 1/2 (eta_e I - S(eps_e)) e_w: eq. (39) as corrected."""
    return 0.5 * (e[0] * e_w - quat.cross(e[1:], e_w))


# ---------------------------------------------------------------- nominal dynamics


@njit(cache=True)
def _parent_rotation(Rs, i, r, c):
    """Element (r, c) of the rotation of body i's parent (the base: identity)."""
    if i == 0:
        return 1.0 if r == c else 0.0
    return Rs[i - 1, r, c]


@njit(cache=True)
def _chain(q, body):
    """Per body i: rotation R_i (base <- body i), joint origin o_i, joint axis z_i and
    centre of mass c_i, in the base frame. Scalar code: the step's hot path."""
    Rs = np.empty((3, 3, 3))
    os = np.empty((3, 3))
    zs = np.empty((3, 3))
    cs = np.empty((3, 3))
    Rj = np.empty((3, 3))  # the parent's rotation times the joint placement's
    for i in range(3):
        b = body[i]
        for r in range(3):
            o = 0.0 if i == 0 else os[i - 1, r]
            for k in range(3):
                o += _parent_rotation(Rs, i, r, k) * b[BODY_P + k]
            os[i, r] = o
            for c in range(3):
                x = 0.0
                for k in range(3):
                    x += _parent_rotation(Rs, i, r, k) * b[BODY_R + 3 * k + c]
                Rj[r, c] = x
        ax, ay, az = b[BODY_AXIS], b[BODY_AXIS + 1], b[BODY_AXIS + 2]
        cq, sq = math.cos(q[i]), math.sin(q[i])
        v = 1.0 - cq
        # Rodrigues: rotation by q_i about the unit axis a, c I + s S(a) + (1 - c) a a^T.
        r00, r01, r02 = cq + v * ax * ax, v * ax * ay - sq * az, v * ax * az + sq * ay
        r10, r11, r12 = v * ay * ax + sq * az, cq + v * ay * ay, v * ay * az - sq * ax
        r20, r21, r22 = v * az * ax - sq * ay, v * az * ay + sq * ax, cq + v * az * az
        for r in range(3):
            a0, a1, a2 = Rj[r, 0], Rj[r, 1], Rj[r, 2]
            zs[i, r] = a0 * ax + a1 * ay + a2 * az
            Rs[i, r, 0] = a0 * r00 + a1 * r10 + a2 * r20
            Rs[i, r, 1] = a0 * r01 + a1 * r11 + a2 * r21
            Rs[i, r, 2] = a0 * r02 + a1 * r12 + a2 * r22
        for r in range(3):
            cs[i, r] = os[i, r] + (
                Rs[i, r, 0] * b[BODY_C] + Rs[i, r, 1] * b[BODY_C + 1] + Rs[i, r, 2] * b[BODY_C + 2]
            )
    return Rs, os, zs, cs


@njit(cache=True)
def _world_inertia(Rs, body, k, out):
    """out = R_k I_k R_k^T, body k's inertia about its centre of mass, base axes."""
    for r in range(3):
        for c in range(3):
            x = 0.0
            for a in range(3):
                for d in range(3):
                    x += Rs[k, r, a] * body[k, BODY_I + 3 * a + d] * Rs[k, c, d]
            out[r, c] = x


@njit(cache=True)
def mass_matrix(q, body):
    """M_qq(q) of the fixed 3-joint chain: sum over bodies k of
    m_k Jv_k^T Jv_k + Jw_k^T (R_k I_k R_k^T) Jw_k, Jv_k[:, i] = z_i x (c_k - o_i) and
    Jw_k[:, i] = z_i for i <= k: what Pinocchio's crba computes."""
    Rs, os, zs, cs = _chain(q, body)
    M = np.zeros((3, 3))
    jv = np.empty((3, 3))  # row i: z_i x (c_k - o_i)
    Iz = np.empty((3, 3))  # row i: I_w z_i
    I_w = np.empty((3, 3))
    for k in range(3):
        m = body[k, BODY_M]
        _world_inertia(Rs, body, k, I_w)
        for i in range(k + 1):
            dx, dy, dz = cs[k, 0] - os[i, 0], cs[k, 1] - os[i, 1], cs[k, 2] - os[i, 2]
            zx, zy, zz = zs[i, 0], zs[i, 1], zs[i, 2]
            jv[i, 0] = zy * dz - zz * dy
            jv[i, 1] = zz * dx - zx * dz
            jv[i, 2] = zx * dy - zy * dx
            for r in range(3):
                Iz[i, r] = I_w[r, 0] * zx + I_w[r, 1] * zy + I_w[r, 2] * zz
        for r in range(k + 1):
            for c in range(k + 1):
                M[r, c] += m * (jv[r, 0] * jv[c, 0] + jv[r, 1] * jv[c, 1] + jv[r, 2] * jv[c, 2])
                M[r, c] += zs[r, 0] * Iz[c, 0] + zs[r, 1] * Iz[c, 1] + zs[r, 2] * Iz[c, 2]
    return M


@njit(cache=True)
def _cross_t(a, b):
    """a x b on 3-tuples (no allocation)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def _add_t(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def _row_t(A, i):
    return (A[i, 0], A[i, 1], A[i, 2])


@njit(cache=True)
def _mv_t(A, x):
    """A x for 3 x 3 A and a 3-tuple x."""
    return (
        A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
        A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
        A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2],
    )


@njit(cache=True)
def disturbance_torque(q, dq, body, R0, a0, w0, dw0):
    """tau_d of eq. (20): the joint torques with ddq = 0 on the moving base (R0 world
    <- base, a0 the classical acceleration of the base origin in the world, w0 and dw0
    in the base frame), gravity included. Newton-Euler in the base frame, where the
    base's acceleration and gravity act as an acceleration a0 - g of the origin."""
    Rs, os, zs, cs = _chain(q, body)
    a_g = (a0[0], a0[1], a0[2] - GRAVITY_Z)
    a_o = (  # base origin, base frame: R0^T (a0 - g)
        R0[0, 0] * a_g[0] + R0[1, 0] * a_g[1] + R0[2, 0] * a_g[2],
        R0[0, 1] * a_g[0] + R0[1, 1] * a_g[1] + R0[2, 1] * a_g[2],
        R0[0, 2] * a_g[0] + R0[1, 2] * a_g[1] + R0[2, 2] * a_g[2],
    )
    w = (w0[0], w0[1], w0[2])
    dw = (dw0[0], dw0[1], dw0[2])
    o_prev = (0.0, 0.0, 0.0)
    forces = np.empty((3, 3))
    moments = np.empty((3, 3))  # about each body's centre of mass
    I_w = np.empty((3, 3))
    for i in range(3):
        o = _row_t(os, i)
        r = (o[0] - o_prev[0], o[1] - o_prev[1], o[2] - o_prev[2])
        a_o = _add_t(_add_t(a_o, _cross_t(dw, r)), _cross_t(w, _cross_t(w, r)))
        wz = (zs[i, 0] * dq[i], zs[i, 1] * dq[i], zs[i, 2] * dq[i])
        dw = _add_t(dw, _cross_t(w, wz))  # + z ddq, ddq = 0
        w = _add_t(w, wz)
        rc = (cs[i, 0] - o[0], cs[i, 1] - o[1], cs[i, 2] - o[2])
        a_c = _add_t(_add_t(a_o, _cross_t(dw, rc)), _cross_t(w, _cross_t(w, rc)))
        _world_inertia(Rs, body, i, I_w)
        n_c = _add_t(_mv_t(I_w, dw), _cross_t(w, _mv_t(I_w, w)))
        m = body[i, BODY_M]
        for k in range(3):
            forces[i, k] = m * a_c[k]
            moments[i, k] = n_c[k]
        o_prev = o
    tau = np.empty(3)
    f = (0.0, 0.0, 0.0)
    n = (0.0, 0.0, 0.0)  # about the current joint origin
    for i in range(2, -1, -1):
        o = _row_t(os, i)
        if i < 2:
            d = (os[i + 1, 0] - o[0], os[i + 1, 1] - o[1], os[i + 1, 2] - o[2])
            n = _add_t(n, _cross_t(d, f))
        rc = (cs[i, 0] - o[0], cs[i, 1] - o[1], cs[i, 2] - o[2])
        fi = _row_t(forces, i)
        n = _add_t(_add_t(n, _row_t(moments, i)), _cross_t(rc, fi))
        f = _add_t(f, fi)
        tau[i] = zs[i, 0] * n[0] + zs[i, 1] * n[1] + zs[i, 2] * n[2]
    return tau


# ---------------------------------------------------------------- base estimator


@njit(cache=True)
def _estimate_base(t, ins, cfg, state):
    """The base motion at control time from the latest INS sample: (R0, p0, v0, a0, w0).

    INS samples come at 200 Hz and control runs at 1 kHz: between samples the
    attitude is propagated with the gyro rate and the position with the velocity.
    The attitude is a complementary filter: gyro-propagated, pulled towards each
    INS attitude with time constant tau, which rejects the INS's white attitude
    noise while the gyro keeps the fast motion.
    """
    ins_t = ins[INS_T]
    q_ins = ins[INS_Q : INS_Q + 4]
    gyro = ins[INS_GYRO : INS_GYRO + 3]
    tau = cfg[CFG_TAU_ATT]
    bq = state[ST_BASE_Q : ST_BASE_Q + 4]
    if state[ST_STARTED] == 0.0:
        bq[:] = q_ins
        state[ST_BASE_T] = ins_t
        state[ST_INS_T] = np.nan
    if t > state[ST_BASE_T]:  # gyro propagation, held rate between samples
        bq[:] = quat.multiply(bq, quat.from_rotvec(gyro * (t - state[ST_BASE_T])))
        state[ST_BASE_T] = t
    if ins_t != state[ST_INS_T]:
        if not math.isnan(state[ST_INS_T]) and tau > 0:
            gain = min(1.0, (ins_t - state[ST_INS_T]) / tau)
            # Correct towards the INS attitude, carried forward to t by the gyro.
            q_fwd = quat.multiply(q_ins, quat.from_rotvec(gyro * (t - ins_t)))
            if q_fwd[0] * bq[0] + q_fwd[1] * bq[1] + q_fwd[2] * bq[2] + q_fwd[3] * bq[3] < 0:
                q_fwd = -q_fwd
            err = quat.multiply(quat.conjugate(bq), q_fwd)
            bq[:] = quat.normalize(quat.multiply(bq, quat.from_rotvec(2 * gain * err[1:])))
        elif tau == 0:
            bq[:] = quat.multiply(q_ins, quat.from_rotvec(gyro * (t - ins_t)))
        state[ST_INS_T] = ins_t
    R0 = quat.to_matrix(bq)
    dt = t - ins_t
    vel = ins[INS_VEL : INS_VEL + 3]
    p0 = ins[INS_POS : INS_POS + 3] + vel * dt
    a0 = _mv(R0, ins[INS_ACCEL : INS_ACCEL + 3])
    a0[2] += GRAVITY_Z  # specific force back to acceleration
    return R0, p0, vel.copy(), a0, gyro.copy()


@njit(cache=True)
def _tracking(t, q, dq, ins, cfg, state):
    """Base estimate, camera estimate, reference and tracking error of one step:
    (e, e_w, dw_ff, J_hat, R0, a0, w0)."""
    R0, p0, v0, a0, w0 = _estimate_base(t, ins, cfg, state)
    axes = cfg[CFG_AXES : CFG_AXES + 9].reshape(3, 3)
    R_c, w_c, p_c, v_c, a_c, J_hat = camera_state(q, dq, axes, R0, p0, v0, a0, w0)
    q_d, w_d, dw_d, _ = reference_at(t, cfg[CFG_TARGET : CFG_TARGET + 5], p_c, v_c, a_c)
    e, e_w, dw_ff = tracking_error(q_d, w_d, dw_d, quat.from_matrix(R_c), w_c)
    return e, e_w, dw_ff, J_hat, R0, a0, w0


# ---------------------------------------------------------------- the control laws


@njit(cache=True)
def _error_into(out, e):
    """The quaternion error into the output vector, with its roll, pitch and yaw."""
    out[OUT_E : OUT_E + 4] = e
    out[OUT_RPY_ERR : OUT_RPY_ERR + 3] = quat.to_rpy(e)


@njit(cache=True)
def _stc_outer(t, q, dq, ins, cfg, state, out):
    """Eqs. (29)-(30): the joint acceleration w the outer loop asks for; writes s_y, e."""
    g = cfg[CFG_GAINS : CFG_GAINS + 8]
    lambda3, lambda4, k_c = g[2], g[3], g[4]
    e, e_w, dw_ff, J_hat, R0, a0, w0 = _tracking(t, q, dq, ins, cfg, state)
    z_y = state[ST_Z_Y : ST_Z_Y + 3]
    s_y = e_w + k_c * e[1:]
    rhs = dw_ff + k_c * psi(e, e_w) + lambda3 * _sig(s_y, 0.5) + lambda4 * z_y
    w = _solve3(J_hat, rhs)
    z_y += cfg[CFG_H] * np.sign(s_y)
    out[OUT_S_Y : OUT_S_Y + 3] = s_y
    _error_into(out, e)
    return w, R0, a0, w0


@njit(cache=True)
def stc_step(t, q, dq, ins, cfg, body, state):
    """Cascade STC with full state feedback (Theorem 1), one step: eqs. (29)-(32)."""
    out = np.full(OUT_SIZE, np.nan)
    w, _, _, _ = _stc_outer(t, q, dq, ins, cfg, state, out)
    state[ST_STARTED] = 1.0
    g = cfg[CFG_GAINS : CFG_GAINS + 8]
    lambda1, lambda2 = g[0], g[1]
    h = cfg[CFG_H]
    z_x = state[ST_Z_X : ST_Z_X + 3]
    w_int = state[ST_W_INT : ST_W_INT + 3]
    s_x = dq - w_int  # eq. (31)
    u = _mv(mass_matrix(q, body), w - lambda1 * _sig(s_x, 0.5) - lambda2 * z_x)  # eq. (32)
    _clip_into(out, u, cfg[CFG_LIMIT])
    z_x += h * np.sign(s_x)
    out[OUT_S_X : OUT_S_X + 3] = s_x
    out[OUT_W_INT : OUT_W_INT + 3] = w_int
    w_int += h * w
    return out


@njit(cache=True)
def stc_hosmo_step(t, q, ins, cfg, body, state):
    """Cascade STC with the HOSM observer of joint rates (Theorem 2), one step from the
    encoders alone: the observer of eq. (44) gives x2 for dq in eqs. (29)-(32), with
    the observer's correction term in the inner loop (eqs. 45-46)."""
    out = np.full(OUT_SIZE, np.nan)
    g = cfg[CFG_GAINS : CFG_GAINS + 8]
    lambda1, lambda2, k1, k2, k3 = g[0], g[1], g[5], g[6], g[7]
    h = cfg[CFG_H]
    x1 = state[ST_X1 : ST_X1 + 3]
    x2 = state[ST_X2 : ST_X2 + 3]
    x3 = state[ST_X3 : ST_X3 + 3]
    first = state[ST_STARTED] == 0.0
    if math.isnan(x1[0]):
        x1[:] = q  # the observer starts at (q, 0, x3_0) unless given its q0
    e1 = q - x1
    w, R0, a0, w0 = _stc_outer(t, q, x2, ins, cfg, state, out)
    state[ST_STARTED] = 1.0
    M = mass_matrix(q, body)
    if first:
        # x3 estimates the drift ddq - M^-1 u. Starting it at the nominal model's
        # -M^-1 tau_d (gravity and base acceleration for the INS-measured base, at
        # rest) saves the observer learning gravity, a sag of several seconds. The
        # parametric error cancels here: M and tau_d scale with the same masses.
        x3[:] = -_solve3(M, disturbance_torque(q, x2, body, R0, a0, w0, np.zeros(3)))
    z_x = state[ST_Z_X : ST_Z_X + 3]
    w_int = state[ST_W_INT : ST_W_INT + 3]
    s_x = x2 - w_int
    k2_term = k2 * _sig(e1, 1.0 / 3.0)
    u = _mv(M, w - k2_term - lambda1 * _sig(s_x, 0.5) - lambda2 * z_x)
    _clip_into(out, u, cfg[CFG_LIMIT])
    z_x += h * np.sign(s_x)
    out[OUT_S_X : OUT_S_X + 3] = s_x
    out[OUT_W_INT : OUT_W_INT + 3] = w_int
    out[OUT_DQ_HAT : OUT_DQ_HAT + 3] = x2
    w_int += h * w
    # Eq. (44) with the torque that acts during this step.
    pending = state[ST_PENDING : ST_PENDING + 3]
    if cfg[CFG_DELAY] > 0:
        u_applied = pending.copy()
        pending[:] = out[OUT_TAU : OUT_TAU + 3]
    else:
        u_applied = out[OUT_TAU : OUT_TAU + 3].copy()
    dx2 = k2_term + x3 + _solve3(M, u_applied)
    x1 += h * (k1 * _sig(e1, 2.0 / 3.0) + x2)
    x2 += h * dx2
    x3 += h * k3 * np.sign(e1)
    return out


@njit(cache=True)
def ppi_step(t, q, dq, ins, cfg, body, state):
    """P-PI: a proportional orientation loop under a PI camera-rate loop, gain-scheduled
    by the nominal M_qq; the integral stops while the torque saturates (anti-windup)."""
    out = np.full(OUT_SIZE, np.nan)
    g = cfg[CFG_GAINS : CFG_GAINS + 8]
    kp, kv, ki = g[0], g[1], g[2]
    e, e_w, _, J_hat, _, _, _ = _tracking(t, q, dq, ins, cfg, state)
    state[ST_STARTED] = 1.0
    integral = state[ST_INTEGRAL : ST_INTEGRAL + 3]
    rate_error = e_w + kp * 2 * e[1:]
    joint_rate_error = _solve3(J_hat, rate_error)
    u = _mv(mass_matrix(q, body), kv * joint_rate_error + ki * integral)
    if _clip_into(out, u, cfg[CFG_LIMIT]):
        integral += cfg[CFG_H] * joint_rate_error
    _error_into(out, e)
    return out


@njit(cache=True)
def ctpid_step(t, q, dq, ins, cfg, body, state):
    """Computed torque + PID on the camera orientation error, compensating the nominal
    tau_d (eq. 20) for the INS-measured base motion."""
    out = np.full(OUT_SIZE, np.nan)
    g = cfg[CFG_GAINS : CFG_GAINS + 8]
    kd, kp, ki = g[0], g[1], g[2]
    e, e_w, dw_ff, J_hat, R0, a0, w0 = _tracking(t, q, dq, ins, cfg, state)
    state[ST_STARTED] = 1.0
    integral = state[ST_INTEGRAL : ST_INTEGRAL + 3]
    rot_error = 2 * e[1:]
    accel = dw_ff + kd * e_w + kp * rot_error + ki * integral
    ddq = _solve3(J_hat, accel)
    tau_d = disturbance_torque(q, dq, body, R0, a0, w0, np.zeros(3))
    u = _mv(mass_matrix(q, body), ddq) + tau_d
    if _clip_into(out, u, cfg[CFG_LIMIT]):
        integral += cfg[CFG_H] * rot_error
    _error_into(out, e)
    return out


@njit(cache=True)
def joint_hold(q, dq, hold, body, h, limit, pole):
    """The supervisor's hold: a triple pole at -pole rad/s on each joint, scaled by the
    nominal M_qq; hold = (q held, int (q held - q) dt), the integral updated here."""
    tau = np.empty(3)
    accel = np.empty(3)
    for i in range(3):
        err = hold[i] - q[i]
        hold[3 + i] += h * err
        accel[i] = 3 * pole * pole * err + pole**3 * hold[3 + i] - 3 * pole * dq[i]
    _clip_into(tau, _mv(mass_matrix(q, body), accel), limit)
    return tau


# ---------------------------------------------------------------- warm-up


class _FirstCompile(numba_event.Listener):
    """Calls ``announce`` once, when numba starts compiling (a cache miss)."""

    def __init__(self, announce: Callable[[str], None]):
        self.announce = announce
        self.announced = False

    def on_start(self, event) -> None:
        if not self.announced:
            self.announced = True
            self.announce("compiling the controller's numba kernels (first run only; then cached)")

    def on_end(self, event) -> None:
        pass


def warm_up(announce: Callable[[str], None] | None = None) -> float:
    """Compile (or load from numba's cache) every kernel the controller and the truth
    errors use, with the argument types of the services and the embedded run, so the
    first control step does not pay for it. ``announce`` gets one line when a kernel
    is not in the cache and compiles (a machine's first run compiles them all, for
    minutes: bench/README.md). Returns the seconds it took."""
    from isp_hil.core.ins_sample import InsSample
    from services.controller.config import ControllerConfig
    from services.controller.controllers import make_controller
    from services.controller.supervisor import ControlSupervisor
    from services.plant.truth import warm_up as warm_up_truth

    t0 = time.perf_counter()
    listener = _FirstCompile(announce or (lambda message: None))
    with numba_event.install_listener("numba:compile", listener):
        ins = InsSample(0.0, np.array([1.0, 0.0, 0.0, 0.0]), *np.zeros((4, 3)))
        q = np.array([0.1, 0.2, 0.3])
        for kind in ("stc", "stc-hosmo", "ppi", "ctpid"):
            config = ControllerConfig(kind=kind)
            sup = ControlSupervisor(lambda c=config: make_controller(c), kind == "stc-hosmo")
            sup.step(0.0, True, q, np.zeros(3), ins, True)
            sup.step(0.001, False, q, np.zeros(3), ins, True)  # the joint hold
        warm_up_truth()
    return time.perf_counter() - t0
