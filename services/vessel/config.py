"""The vessel's configuration: plain values, no model (the scenario loads it in
every process, the sea model only in the vessel service and the embedded run)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class SeaConfig:
    hs_m: float = 3.0
    tp_s: float = 10.0
    gamma: float = 3.3
    sigma_a: float = 0.07
    sigma_b: float = 0.09
    harmonics: int = 200
    w_min: float = 0.2  # rad/s
    w_max: float = 2.5


@dataclass
class HullConfig:
    length_m: float = 80.0
    beam_m: float = 14.0
    draft_m: float = 5.0
    block_coefficient: float = 0.65
    roll_period_s: float = 9.0
    roll_damping: float = 0.1
    roll_excitation: float = (
        0.257  # off-axis share of the wave slope driving roll (~3.5 deg significant)
    )


@dataclass
class VesselConfig:
    sea: SeaConfig = field(default_factory=SeaConfig)
    hull: HullConfig = field(default_factory=HullConfig)
    mount_m: list[float] = field(
        default_factory=lambda: [0.0, 0.0, 10.0]
    )  # ISP base in vessel frame
    enabled: bool = True

    def validate(self) -> None:
        s, h = self.sea, self.hull
        positive = {
            "sea.hs_m": s.hs_m,
            "sea.tp_s": s.tp_s,
            "sea.gamma": s.gamma,
            "sea.sigma_a": s.sigma_a,
            "sea.sigma_b": s.sigma_b,
            "sea.w_min": s.w_min,
            "hull.length_m": h.length_m,
            "hull.beam_m": h.beam_m,
            "hull.draft_m": h.draft_m,
            "hull.block_coefficient": h.block_coefficient,
            "hull.roll_period_s": h.roll_period_s,
            "hull.roll_damping": h.roll_damping,
        }
        for name, value in positive.items():
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"vessel.{name} must be a finite value > 0, got {value}")
        if not (s.harmonics >= 1 and s.w_max > s.w_min):
            raise ValueError("vessel.sea needs harmonics >= 1 and w_max > w_min")
        if len(self.mount_m) != 3 or not all(map(math.isfinite, self.mount_m)):
            raise ValueError(f"vessel.mount_m must be 3 finite numbers, got {self.mount_m}")
