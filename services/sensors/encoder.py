"""Joint encoders as a drive reports them: integer counts and counts per second.

Plain code around one compiled kernel (``counts``). The same quantization is
applied in the embedded run and by the drive emulators, so both agree
(bus_schemas.canopen uses the same units). The noise is drawn from the
encoder's own stream in blocks: the same numbers, in the same order, as one
``normal`` call per reading would give (numpy's Generator fills arrays with the
draws of successive calls), so every process reading one encoder agrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from bus_schemas.canopen import COUNTS_PER_REV


@dataclass
class EncoderConfig:
    counts_per_rev: int = COUNTS_PER_REV
    noise_counts: float = 0.5  # 1 sigma, position
    bias_counts: float = 2.0  # magnitude of a constant offset per joint
    velocity_noise_cps: float = 1.0  # 1 sigma, counts per second

    def validate(self) -> None:
        if int(self.counts_per_rev) != self.counts_per_rev or self.counts_per_rev < 16:
            raise ValueError(
                f"encoder.counts_per_rev must be an integer >= 16, got {self.counts_per_rev}"
            )
        for name in ("noise_counts", "bias_counts", "velocity_noise_cps"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"encoder.{name} must be a finite value >= 0, got {value}")


#: Readings' worth of noise drawn at a time.
NOISE_BLOCK = 1024


@njit(cache=True)
def counts(
    angle, rate, rad_per_count, bias, offset, noise_counts, velocity_noise_cps, z_pos, z_vel
):
    """(position counts, velocity counts/s) of one joint: resolution, constant bias,
    injected offset and white noise (z_pos, z_vel: standard normal draws)."""
    position = angle / rad_per_count + bias + offset
    position = position + noise_counts * z_pos
    velocity = rate / rad_per_count + velocity_noise_cps * z_vel
    return int(np.rint(position)), int(np.rint(velocity))


@njit(cache=True)
def _read(q, dq, rad_per_count, bias, offset, noise_counts, velocity_noise_cps, z, pos, vel):
    n = len(q)
    for j in range(n):
        pos[j], vel[j] = counts(
            q[j], dq[j], rad_per_count, bias[j], offset[j], noise_counts, velocity_noise_cps,
            z[j], z[n + j],
        )  # fmt: skip


@dataclass(frozen=True)
class EncoderReading:
    position_counts: np.ndarray  # int64, one per joint
    velocity_cps: np.ndarray  # int64, counts per second


class EncoderModel:
    """Three joint encoders with resolution, constant bias and white noise."""

    def __init__(self, config: EncoderConfig, rng: np.random.Generator, joints: int = 3):
        config.validate()
        self.config = config
        self._rng = rng
        self.rad_per_count = 2 * np.pi / config.counts_per_rev
        self.joints = joints
        self.bias = rng.uniform(-config.bias_counts, config.bias_counts, joints)
        self.offset_counts = np.zeros(joints)  # injected faults add here
        # A reading's draws, one row: position noise per joint, then velocity noise.
        self._noise = np.empty((0, 2 * joints))
        self._next = 0

    def noise_block(self, rows: int) -> np.ndarray:
        """The standard normal draws of the next ``rows`` readings, (rows, 2 joints),
        taken from this encoder's stream: a reading then uses the row after them."""
        have = self._noise[self._next : self._next + rows]
        self._next += len(have)
        if len(have) == rows:
            return have
        fresh = self._rng.standard_normal((rows - len(have), 2 * self.joints))
        return np.concatenate((have, fresh)) if len(have) else fresh

    def read(self, q: np.ndarray, dq: np.ndarray) -> EncoderReading:
        c = self.config
        if len(q) != self.joints or len(dq) != self.joints:
            raise ValueError(f"expected {self.joints} joint angles and rates")
        if self._next == len(self._noise):
            self._noise = self._rng.standard_normal((NOISE_BLOCK, 2 * self.joints))
            self._next = 0
        z = self._noise[self._next]
        self._next += 1
        pos = np.empty(self.joints, dtype=np.int64)
        vel = np.empty(self.joints, dtype=np.int64)
        _read(
            np.asarray(q, dtype=float), np.asarray(dq, dtype=float), self.rad_per_count,
            self.bias, self.offset_counts, c.noise_counts, c.velocity_noise_cps, z, pos, vel,
        )  # fmt: skip
        return EncoderReading(pos, vel)

    def to_joint(self, reading: EncoderReading) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) in rad and rad/s, as a controller converts the counts."""
        return (
            reading.position_counts * self.rad_per_count,
            reading.velocity_cps * self.rad_per_count,
        )
