"""Unit quaternions as numpy arrays (w, x, y, z), Hamilton convention, and the
small 3-D helpers the models share: compiled kernels (numba), callable from
Python and from other kernels alike.

``multiply(a, b)`` is the paper's a o b (eq. 2); ``to_matrix(q)`` is the
rotation R with v_world = R v_body for q = world <- body.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@njit(cache=True)
def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    out = np.empty(4)
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw
    return out


@njit(cache=True)
def conjugate(q: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = q[0], -q[1], -q[2], -q[3]
    return out


@njit(cache=True)
def normalize(q: np.ndarray) -> np.ndarray:
    return q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


@njit(cache=True)
def to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True)
def from_matrix(R: np.ndarray) -> np.ndarray:
    """Shepperd's method: stable for every rotation; returns w >= 0."""
    q = np.empty(4)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q[0], q[1] = 0.25 * s, (R[2, 1] - R[1, 2]) / s
        q[2], q[3] = (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q[0], q[1] = (R[2, 1] - R[1, 2]) / s, 0.25 * s
        q[2], q[3] = (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q[0], q[1] = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s
        q[2], q[3] = 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q[0], q[1] = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s
        q[2], q[3] = (R[1, 2] + R[2, 1]) / s, 0.25 * s
    if q[0] < 0:
        return -q
    return q


@njit(cache=True)
def from_rotvec(v: np.ndarray) -> np.ndarray:
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    q = np.empty(4)
    if angle < 1e-12:
        q[0], q[1], q[2], q[3] = 1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]
        return normalize(q)
    s = math.sin(0.5 * angle) / angle
    q[0], q[1], q[2], q[3] = math.cos(0.5 * angle), s * v[0], s * v[1], s * v[2]
    return q


@njit(cache=True)
def to_rpy(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of q, intrinsic Z-Y-X: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out = np.empty(3)
    out[0] = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    out[1] = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    out[2] = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return out


@njit(cache=True)
def skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -v[2], v[1]
    S[1, 0], S[1, 2] = v[2], -v[0]
    S[2, 0], S[2, 1] = -v[1], v[0]
    return S


@njit(cache=True)
def vee(S: np.ndarray) -> np.ndarray:
    """The vector of a (nearly) skew-symmetric matrix, averaging its two halves."""
    out = np.empty(3)
    out[0] = 0.5 * (S[2, 1] - S[1, 2])
    out[1] = 0.5 * (S[0, 2] - S[2, 0])
    out[2] = 0.5 * (S[1, 0] - S[0, 1])
    return out


@njit(cache=True)
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    R = np.zeros((3, 3))
    R[0, 0] = 1.0
    R[1, 1], R[1, 2] = c, -s
    R[2, 1], R[2, 2] = s, c
    return R


@njit(cache=True)
def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    R = np.zeros((3, 3))
    R[0, 0], R[0, 2] = c, s
    R[1, 1] = 1.0
    R[2, 0], R[2, 2] = -s, c
    return R


@njit(cache=True)
def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    R = np.zeros((3, 3))
    R[0, 0], R[0, 1] = c, -s
    R[1, 0], R[1, 1] = s, c
    R[2, 2] = 1.0
    return R


@njit(cache=True)
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross, called from Python, costs far more than the
    arithmetic: bench/README.md)."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for a 3 x 3 A, by Cramer's rule."""
    a_, b_, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    x, y, z = b[0], b[1], b[2]
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a_ * co0 + b_ * co1 + c * co2
    if det == 0.0:
        raise np.linalg.LinAlgError("singular 3 x 3 matrix")
    out = np.empty(3)
    out[0] = (x * co0 + b_ * (z * f - y * i) + c * (y * h - z * e)) / det
    out[1] = (a_ * (y * i - z * f) + x * co1 + c * (z * d - y * g)) / det
    out[2] = (a_ * (z * e - y * h) + b_ * (y * g - z * d) + x * co2) / det
    return out


@njit(cache=True)
def symmetric_from_upper(M: np.ndarray) -> np.ndarray:
    """The symmetric matrix whose upper triangle is M's (Pinocchio's crba fills only that)."""
    n = M.shape[0]
    out = np.empty((n, n))
    for r in range(n):
        for c in range(r, n):
            out[r, c] = M[r, c]
            out[c, r] = M[r, c]
    return out
