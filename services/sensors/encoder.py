"""Joint encoders as a drive reports them: integer counts and counts per second.

Plain code. The same quantization is applied in the embedded run and by the
drive emulators, so both agree (bus_schemas.canopen uses the same units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
        self.bias = rng.uniform(-config.bias_counts, config.bias_counts, joints)
        self.offset_counts = np.zeros(joints)  # injected faults add here

    def read(self, q: np.ndarray, dq: np.ndarray) -> EncoderReading:
        c = self.config
        n = len(q)
        pos = q / self.rad_per_count + self.bias + self.offset_counts
        pos = pos + self._rng.normal(0.0, c.noise_counts, n)
        vel = dq / self.rad_per_count + self._rng.normal(0.0, c.velocity_noise_cps, n)
        return EncoderReading(np.rint(pos).astype(np.int64), np.rint(vel).astype(np.int64))

    def to_joint(self, reading: EncoderReading) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) in rad and rad/s, as a controller converts the counts."""
        return (
            reading.position_counts * self.rad_per_count,
            reading.velocity_cps * self.rad_per_count,
        )
