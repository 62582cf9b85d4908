"""The motion of the ISP's base, as the vessel model produces it and the plant consumes it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BaseMotion:
    """Pose, twist and acceleration of the ISP base frame (body 0).

    World frame: x north, y west, z up (NWU); base frame: x forward, y port,
    z up (FLU). MAVLink's NED/FRD is converted at the INS wire only.
    """

    t: float
    R: np.ndarray  # world <- base rotation
    p: np.ndarray  # base origin in world, m
    v: np.ndarray  # d/dt p in world, m/s
    a: np.ndarray  # d2/dt2 p in world, m/s^2
    w: np.ndarray  # angular velocity in base frame, rad/s
    dw: np.ndarray  # angular acceleration in base frame, rad/s^2


# One motion as a row of numbers, the layout the kernels and the vessel's wire
# chunks (bus_schemas.messages.VesselChunk) share: t, R (row-major), p, v, a, w, dw.
MOTION_T, MOTION_R, MOTION_P, MOTION_V, MOTION_A, MOTION_W, MOTION_DW = 0, 1, 10, 13, 16, 19, 22
MOTION_COLUMNS = 25


def motion_row(m: BaseMotion) -> np.ndarray:
    return np.concatenate(([m.t], m.R.ravel(), m.p, m.v, m.a, m.w, m.dw))


def motion_from_row(row: np.ndarray) -> BaseMotion:
    """The motion of a row; its arrays are views into the row."""
    return BaseMotion(
        float(row[MOTION_T]),
        row[MOTION_R : MOTION_R + 9].reshape(3, 3),
        row[MOTION_P : MOTION_P + 3],
        row[MOTION_V : MOTION_V + 3],
        row[MOTION_A : MOTION_A + 3],
        row[MOTION_W : MOTION_W + 3],
        row[MOTION_DW : MOTION_DW + 3],
    )
