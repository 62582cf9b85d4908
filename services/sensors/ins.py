"""INS error model: the vessel-mounted inertial navigation system.

Plain code: ``InsModel.sample(motion)`` returns an ``InsSample`` when an output
is due at ``motion.t``, else None. Frames are NWU/FLU as in BaseMotion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isp_hil import quaternion as quat
from services.vessel.motion import BaseMotion

GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class InsSample:
    """One INS output, in the project's NWU world / FLU body frames."""

    t: float  # s, time of validity
    q: np.ndarray  # (w, x, y, z), world <- body
    gyro: np.ndarray  # body angular rate, rad/s
    accel: np.ndarray  # body specific force (a - g), m/s^2
    position: np.ndarray  # world, m
    velocity: np.ndarray  # world, m/s


@dataclass
class InsConfig:
    rate_hz: float = 200.0
    attitude_noise_deg: float = 0.01  # 1 sigma per axis
    # 1 sigma per sample at 200 Hz: a FOG-grade marine INS (ARW ~0.004 deg/sqrt(h));
    # the 0.01 of a MEMS unit raises the sliding accuracy from ~4e-4 to ~1e-3.
    gyro_noise_dps: float = 0.001
    gyro_bias_dph: float = 0.1  # magnitude of the constant bias per axis
    accel_noise: float = 0.01  # m/s^2, 1 sigma
    position_noise: float = 0.002  # m, 1 sigma
    velocity_noise: float = 0.002  # m/s, 1 sigma
    gyro_resolution: float = 1e-6  # rad/s per LSB
    attitude_bias_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def validate(self) -> None:
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"ins.rate_hz must be > 0, got {self.rate_hz}")
        for name in (
            "attitude_noise_deg",
            "gyro_noise_dps",
            "gyro_bias_dph",
            "accel_noise",
            "position_noise",
            "velocity_noise",
            "gyro_resolution",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"ins.{name} must be a finite value >= 0, got {value}")


class InsModel:
    """Noise, constant bias, resolution and output rate of a vessel INS."""

    def __init__(self, config: InsConfig, rng: np.random.Generator):
        config.validate()
        self.config = config
        self._rng = rng
        self._period = 1.0 / config.rate_hz
        self._next_t = 0.0
        signs = rng.choice([-1.0, 1.0], size=3)
        self.gyro_bias = signs * np.deg2rad(config.gyro_bias_dph) / 3600.0
        self.extra_gyro_bias = np.zeros(3)  # injected faults add here
        self.attitude_bias = np.deg2rad(np.asarray(config.attitude_bias_deg, dtype=float))

    def due(self, t: float) -> bool:
        return t + 1e-9 >= self._next_t

    def sample(self, motion: BaseMotion) -> InsSample | None:
        if not self.due(motion.t):
            return None
        self._next_t += self._period
        c = self.config
        rng = self._rng
        tilt = self.attitude_bias + rng.normal(0.0, np.deg2rad(c.attitude_noise_deg), 3)
        q = quat.multiply(quat.from_matrix(motion.R), quat.from_rotvec(tilt))
        gyro = motion.w + self.gyro_bias + self.extra_gyro_bias
        gyro = gyro + rng.normal(0.0, np.deg2rad(c.gyro_noise_dps), 3)
        if c.gyro_resolution > 0:
            gyro = np.round(gyro / c.gyro_resolution) * c.gyro_resolution
        accel = motion.R.T @ (motion.a - GRAVITY) + rng.normal(0.0, c.accel_noise, 3)
        position = motion.p + rng.normal(0.0, c.position_noise, 3)
        velocity = motion.v + rng.normal(0.0, c.velocity_noise, 3)
        return InsSample(motion.t, q, gyro, accel, position, velocity)
