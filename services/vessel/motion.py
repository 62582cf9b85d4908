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
