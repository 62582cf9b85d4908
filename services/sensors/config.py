"""The sensors' configuration: plain values, no model (the scenario loads it in
every process, the error models only where they run)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bus_schemas.drive_profile import COUNTS_PER_REV
from services.checks import require_finite_non_negative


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
        require_finite_non_negative(
            self, ("noise_counts", "bias_counts", "velocity_noise_cps"), "encoder."
        )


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
        if not math.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"ins.rate_hz must be > 0, got {self.rate_hz}")
        require_finite_non_negative(
            self,
            (
                "attitude_noise_deg",
                "gyro_noise_dps",
                "gyro_bias_dph",
                "accel_noise",
                "position_noise",
                "velocity_noise",
                "gyro_resolution",
            ),
            "ins.",
        )
