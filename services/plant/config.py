"""The plant's configuration: plain values, no model (the scenario loads it in
every process, the plant's dynamics only in the plant's)."""

from __future__ import annotations

from dataclasses import dataclass

from services.checks import require_finite_non_negative


@dataclass
class FrictionConfig:
    """Stribeck + Coulomb + viscous, as Simscape's Rotational Friction block."""

    breakaway_nm: float = 0.4
    coulomb_nm: float = 0.3
    viscous_nms: float = 0.05
    breakaway_velocity: float = 0.1  # rad/s

    def validate(self) -> None:
        require_finite_non_negative(
            self, ("breakaway_nm", "coulomb_nm", "viscous_nms", "breakaway_velocity"), "friction."
        )
        if self.breakaway_velocity == 0:
            raise ValueError("friction.breakaway_velocity must be > 0")
        if self.breakaway_nm < self.coulomb_nm:
            raise ValueError("friction.breakaway_nm must be >= friction.coulomb_nm")
