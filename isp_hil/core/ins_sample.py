"""One INS output: what the INS model makes, the MAVLink wire carries and the
controller reads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InsSample:
    """One INS output, in the project's NWU world / FLU body frames."""

    t: float  # s, time of validity
    q: np.ndarray  # (w, x, y, z), world <- body
    gyro: np.ndarray  # body angular rate, rad/s
    accel: np.ndarray  # body specific force (a - g), m/s^2
    position: np.ndarray  # world, m
    velocity: np.ndarray  # world, m/s
