"""INS error model: the vessel-mounted inertial navigation system.

Plain code around one compiled kernel (``measure``): ``InsModel.sample(motion)``
returns an ``InsSample`` when an output is due at ``motion.t``, else None.
Frames are NWU/FLU as in BaseMotion. The noise is drawn from the INS's stream
in blocks: the same numbers, in the same order, as one ``normal`` call per
quantity and sample would give, so every process running the model agrees.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import (
    MOTION_A,
    MOTION_P,
    MOTION_R,
    MOTION_V,
    MOTION_W,
    BaseMotion,
    motion_row,
)
from isp_hil.core.ins_sample import InsSample
from services.sensors.config import InsConfig

GRAVITY = np.array([0.0, 0.0, -9.81])
#: Samples' worth of noise drawn at a time.
NOISE_BLOCK = 256
#: Standard normal draws per sample: attitude tilt, gyro, accel, position, velocity.
DRAWS = 15
#: One measurement row, as ``measure`` writes it: q (w, x, y, z), gyro, accel, position, velocity.
OUT_Q, OUT_GYRO, OUT_ACCEL, OUT_POSITION, OUT_VELOCITY = 0, 4, 7, 10, 13
OUT_COLUMNS = 16


@njit(cache=True)
def measure(motion, attitude_bias, gyro_bias, extra_gyro_bias, sigma, resolution, z, out) -> None:
    """One INS output from one motion row (isp_hil.core.base_motion): attitude
    tilted by bias and noise, gyro with bias, noise and resolution, specific force,
    position and velocity with noise. ``sigma``: 1-sigma of tilt (rad), gyro
    (rad/s), accel, position, velocity; ``z``: the sample's DRAWS standard normal
    draws, in that order."""
    R = np.empty((3, 3))
    for i in range(9):
        R[i // 3, i % 3] = motion[MOTION_R + i]
    tilt = np.empty(3)
    for i in range(3):
        tilt[i] = attitude_bias[i] + sigma[0] * z[i]
    out[OUT_Q : OUT_Q + 4] = quat.multiply(quat.from_matrix(R), quat.from_rotvec(tilt))
    for i in range(3):
        gyro = motion[MOTION_W + i] + gyro_bias[i] + extra_gyro_bias[i]
        gyro = gyro + sigma[1] * z[3 + i]
        if resolution > 0:
            gyro = np.rint(gyro / resolution) * resolution
        out[OUT_GYRO + i] = gyro
        # R^T (a - g): the specific force in the body frame.
        f = 0.0
        for r in range(3):
            f += R[r, i] * (motion[MOTION_A + r] - GRAVITY[r])
        out[OUT_ACCEL + i] = f + sigma[2] * z[6 + i]
        out[OUT_POSITION + i] = motion[MOTION_P + i] + sigma[3] * z[9 + i]
        out[OUT_VELOCITY + i] = motion[MOTION_V + i] + sigma[4] * z[12 + i]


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
        c = config
        self._sigma = np.array(
            [
                np.deg2rad(c.attitude_noise_deg),
                np.deg2rad(c.gyro_noise_dps),
                c.accel_noise,
                c.position_noise,
                c.velocity_noise,
            ]
        )
        self._noise = np.empty((0, DRAWS))
        self._next = 0

    def due(self, t: float) -> bool:
        return t + 1e-9 >= self._next_t

    def advance(self) -> None:
        """The output due is being made: the next one is a period later."""
        self._next_t += self._period

    def noise(self) -> np.ndarray:
        """The standard normal draws of the next sample (DRAWS of them)."""
        if self._next == len(self._noise):
            self._noise = self._rng.standard_normal((NOISE_BLOCK, DRAWS))
            self._next = 0
        z = self._noise[self._next]
        self._next += 1
        return z

    def measure_row(self, motion: np.ndarray, out: np.ndarray) -> None:
        """The next sample's measurement of a motion row into ``out`` (OUT_COLUMNS)."""
        measure(
            motion,
            self.attitude_bias,
            self.gyro_bias,
            self.extra_gyro_bias,
            self._sigma,
            self.config.gyro_resolution,
            self.noise(),
            out,
        )

    def sample(self, motion: BaseMotion) -> InsSample | None:
        if not self.due(motion.t):
            return None
        return self.sample_now(motion)

    def sample_now(self, motion: BaseMotion) -> InsSample:
        """The next sample, of ``motion``, due or not: for an INS on a clock of its
        own, which samples at each of its periods (the next due time moves on one)."""
        self.advance()
        out = np.empty(OUT_COLUMNS)
        self.measure_row(motion_row(motion), out)
        return sample_from_row(motion.t, out)


def sample_from_row(t: float, out: np.ndarray) -> InsSample:
    return InsSample(
        t,
        out[OUT_Q : OUT_Q + 4].copy(),
        out[OUT_GYRO : OUT_GYRO + 3].copy(),
        out[OUT_ACCEL : OUT_ACCEL + 3].copy(),
        out[OUT_POSITION : OUT_POSITION + 3].copy(),
        out[OUT_VELOCITY : OUT_VELOCITY + 3].copy(),
    )
