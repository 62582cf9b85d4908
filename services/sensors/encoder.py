"""Joint encoders as a drive reports them: integer counts and counts per second.

Plain Python, one formula (``counts``): a drive process runs it as it is, with no
compiler in the process; the embedded run compiles the same function into its
fused loop (isp_hil.sim), so both quantize alike, bit for bit (bus_schemas.drive_profile
uses the same units). The noise is drawn from the encoder's own stream in
blocks: the same numbers, in the same order, as one ``normal`` call per reading
would give (numpy's Generator fills arrays with the draws of successive calls),
so every process reading one encoder agrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.sensors.config import EncoderConfig

#: Readings' worth of noise drawn at a time.
NOISE_BLOCK = 1024


def counts(
    angle, rate, rad_per_count, bias, offset, noise_counts, velocity_noise_cps, z_pos, z_vel
):
    """(position counts, velocity counts/s) of one joint: resolution, constant bias,
    injected offset and white noise (z_pos, z_vel: standard normal draws)."""
    position = angle / rad_per_count + bias + offset
    position = position + noise_counts * z_pos
    velocity = rate / rad_per_count + velocity_noise_cps * z_vel
    return int(np.rint(position)), int(np.rint(velocity))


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

    def _draws(self) -> np.ndarray:
        """The next reading's standard normal draws (a new block when one is used up)."""
        if self._next == len(self._noise):
            self._noise = self._rng.standard_normal((NOISE_BLOCK, 2 * self.joints))
            self._next = 0
        self._next += 1
        return self._noise[self._next - 1]

    def read(self, q: np.ndarray, dq: np.ndarray) -> EncoderReading:
        c = self.config
        if len(q) != self.joints or len(dq) != self.joints:
            raise ValueError(f"expected {self.joints} joint angles and rates")
        z = self._draws()
        n = self.joints
        pos = np.empty(n, dtype=np.int64)
        vel = np.empty(n, dtype=np.int64)
        q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        for j in range(n):
            pos[j], vel[j] = counts(
                q[j], dq[j], self.rad_per_count, self.bias[j], self.offset_counts[j],
                c.noise_counts, c.velocity_noise_cps, z[j], z[n + j],
            )  # fmt: skip
        return EncoderReading(pos, vel)

    def read_joint(self, angle: float, rate: float) -> tuple[int, int]:
        """(position counts, velocity counts/s) of a one-joint encoder (a drive's): the
        reading ``read`` gives, with plain floats in and out."""
        if self.joints != 1:
            raise ValueError(f"read_joint is for one joint; this model has {self.joints}")
        c = self.config
        z_pos, z_vel = self._draws().tolist()
        return counts(
            float(angle), float(rate), self.rad_per_count, float(self.bias[0]),
            float(self.offset_counts[0]), c.noise_counts, c.velocity_noise_cps, z_pos, z_vel,
        )  # fmt: skip

    def to_joint(self, reading: EncoderReading) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) in rad and rad/s, as a controller converts the counts."""
        return (
            reading.position_counts * self.rad_per_count,
            reading.velocity_cps * self.rad_per_count,
        )
