"""Controller configuration: gains, rates and the nominal model's errors."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

KINDS = ("stc", "stc-hosmo", "ppi", "ctpid")


@dataclass
class TargetConfig:
    """Eq. (56): a circular pattern on the horizontal plane."""

    radius_m: float = 25.0
    omega: float = 0.0628  # rad/s
    center_m: list[float] = field(default_factory=lambda: [0.0, 100.0])
    z_m: float = 0.0

    def validate(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ValueError(f"target.radius_m must be >= 0, got {self.radius_m}")
        if not math.isfinite(self.omega):
            raise ValueError(f"target.omega must be finite, got {self.omega}")
        if len(self.center_m) != 2 or not all(map(math.isfinite, self.center_m)):
            raise ValueError(f"target.center_m must be 2 finite numbers, got {self.center_m}")

    def vector(self) -> tuple[float, ...]:
        """The kernels' form (as a float array): radius, omega, centre x, centre y, z."""
        c = self.center_m
        return (self.radius_m, self.omega, c[0], c[1], self.z_m)


@dataclass
class StcGains:
    """Paper, Section 5: Lambda1 = Lambda2 = 5, Lambda3 = Lambda4 = 10, K1 = K2 = K3 = 10."""

    lambda1: float = 5.0
    lambda2: float = 5.0
    lambda3: float = 10.0
    lambda4: float = 10.0
    k_c: float = 1.0
    k1: float = 10.0
    k2: float = 10.0
    k3: float = 10.0


@dataclass
class PpiGains:
    """Outer P on orientation, inner PI on camera rate (the usual ISP topology)."""

    rate_bandwidth_hz: float = 5.0
    orientation_bandwidth_hz: float = 1.0


@dataclass
class CtpidGains:
    """Computed torque + PID on the camera orientation: a triple pole at -pole."""

    pole_rad_s: float = 8.0


@dataclass
class ControllerConfig:
    kind: str = "stc"
    rate_hz: float = 1000.0
    parametric_error_pct: float = -50.0
    misalignment_deg: float = 5.0
    torque_limit_nm: float = 12.2
    #: Control periods between a torque command and its application: 0 for drives
    #: that actuate the RPDO on reception (transmission type 255), 1 for drives that
    #: actuate a synchronous RPDO at the next SYNC. In a scenario, Scenario.validate
    #: sets it from drive.rpdo_transmission_type.
    actuation_delay_steps: int = 0
    #: Complementary filter on the INS attitude (0: use the INS attitude as it is).
    attitude_filter_tau_s: float = 1.0
    stc: StcGains = field(default_factory=StcGains)
    ppi: PpiGains = field(default_factory=PpiGains)
    ctpid: CtpidGains = field(default_factory=CtpidGains)
    target: TargetConfig = field(default_factory=TargetConfig)

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(
                f"controller.kind must be one of {', '.join(KINDS)}, got {self.kind!r}"
            )
        if not (math.isfinite(self.rate_hz) and 10 <= self.rate_hz <= 20000):
            raise ValueError(f"controller.rate_hz must be within 10..20000, got {self.rate_hz}")
        if not (math.isfinite(self.parametric_error_pct) and self.parametric_error_pct > -100):
            raise ValueError(
                f"controller.parametric_error_pct must be > -100, got {self.parametric_error_pct}"
            )
        if not (math.isfinite(self.misalignment_deg) and abs(self.misalignment_deg) < 45):
            raise ValueError(
                f"controller.misalignment_deg must be within +/-45, got {self.misalignment_deg}"
            )
        if not (math.isfinite(self.torque_limit_nm) and self.torque_limit_nm > 0):
            raise ValueError(f"controller.torque_limit_nm must be > 0, got {self.torque_limit_nm}")
        if not (math.isfinite(self.attitude_filter_tau_s) and self.attitude_filter_tau_s >= 0):
            raise ValueError("controller.attitude_filter_tau_s must be >= 0")
        if self.actuation_delay_steps not in (0, 1):
            raise ValueError("controller.actuation_delay_steps must be 0 or 1")
        for group in (self.stc, self.ppi, self.ctpid):
            for name, value in vars(group).items():
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(f"controller gain {name} must be > 0, got {value}")
        self.target.validate()
