"""The motion of the ISP's base, as the vessel model produces it and the plant and the
INS consume it; also its row layout, which the vessel's wire chunks carry."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class BaseMotion(NamedTuple):
    """Pose, twist and acceleration of the ISP base frame (body 0).

    World frame: x north, y west, z up (NWU); base frame: x forward, y port,
    z up (FLU). MAVLink's NED/FRD is converted at the INS wire only.
    Immutable; a named tuple, so that a chunk of them is built in one C loop.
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
    """The motion of a row; its arrays are views into the row (of float64)."""
    r = np.asarray(row, dtype=float)
    return BaseMotion(
        float(r[MOTION_T]),
        r[MOTION_R : MOTION_R + 9].reshape(3, 3),
        r[MOTION_P : MOTION_P + 3],
        r[MOTION_V : MOTION_V + 3],
        r[MOTION_A : MOTION_A + 3],
        r[MOTION_W : MOTION_W + 3],
        r[MOTION_DW : MOTION_DW + 3],
    )


def motions_from_rows(rows: np.ndarray) -> list[BaseMotion]:
    """The motions of many rows at once; their arrays are views into the rows."""
    n = len(rows)
    return list(
        map(
            BaseMotion,
            rows[:, MOTION_T].tolist(),
            rows[:, MOTION_R : MOTION_R + 9].reshape(n, 3, 3),
            rows[:, MOTION_P : MOTION_P + 3],
            rows[:, MOTION_V : MOTION_V + 3],
            rows[:, MOTION_A : MOTION_A + 3],
            rows[:, MOTION_W : MOTION_W + 3],
            rows[:, MOTION_DW : MOTION_DW + 3],
        )
    )
