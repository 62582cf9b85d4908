"""A scenario: every parameter of a run, with the paper's scenario as default.

Loaded from TOML; unknown keys, wrong types and out-of-range values are
rejected with the offending key named. A preset (``hardware``, the default, or
``paper``) sets the sensors and the drives' PDO timing; a file's own values
apply on top of it.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

from isp_hil.runtime.tomlfile import read_toml
from services.controller.config import ControllerConfig
from services.plant.config import FrictionConfig
from services.sensors.config import EncoderConfig, InsConfig
from services.vessel.config import VesselConfig


class ConfigError(ValueError):
    """A scenario, run config or fault plan (a file or a value) that cannot be used."""


@dataclass
class PlantConfig:
    torque_limit_nm: float = 12.2
    friction_enabled: bool = True
    friction: FrictionConfig = field(default_factory=FrictionConfig)


#: CiA 301 RPDO transmission types: 0..240 synchronous (the received data act at
#: the next SYNC), 254 and 255 event-driven (they act on reception).
SYNCHRONOUS_RPDO_TYPES = range(0, 241)
EVENT_DRIVEN_RPDO_TYPES = (254, 255)


@dataclass
class DriveConfig:
    """The drives' torque interface (CiA 402 target torque 0x6071, per mille of
    the rated torque 0x6076) and how they apply it (RPDO1 0x1400 sub2)."""

    rated_torque_nm: float = 6.1
    #: 1: synchronous (a torque received after SYNC k is applied at SYNC k+1);
    #: 255: applied on reception.
    rpdo_transmission_type: int = 1

    @property
    def actuation_delay_steps(self) -> int:
        """Control periods between a torque command and its application."""
        return 1 if self.rpdo_transmission_type in SYNCHRONOUS_RPDO_TYPES else 0


@dataclass
class InitialConfig:
    pointing_offset_deg: float = 5.0  # split equally over pan and tilt


PRESETS = ("hardware", "paper")
DEFAULT_PRESET = "hardware"


def preset_data(name: str, rate_hz: float) -> dict:
    """The scenario values a preset sets, as a scenario file would write them.

    ``hardware``: the realistic sensors of the defaults and synchronous PDOs.
    ``paper``: the paper's idealized conditions: encoders and INS without noise
    or bias, the encoders at 28 bits and the INS without resolution limits (its
    MAVLink fields stay float32), the INS at the control rate ``rate_hz``, torque
    applied on reception. The drives' torque keeps its resolution (per mille of
    the rated torque 0x6076, 6.1 mN m)."""
    if name == "hardware":
        return {"drive": {"rpdo_transmission_type": 1}}
    if name == "paper":
        return {
            "drive": {"rpdo_transmission_type": 255},
            # 2**28 counts a turn (0x608F, which the distributed drives and master take
            # from the scenario): 2.3e-8 rad; int32 counts still span +/-8 turns, of
            # position and of velocity per second.
            "encoder": {
                "counts_per_rev": 2**28,
                "noise_counts": 0.0,
                "bias_counts": 0.0,
                "velocity_noise_cps": 0.0,
            },
            "ins": {
                "rate_hz": rate_hz,
                "attitude_noise_deg": 0.0,
                "gyro_noise_dps": 0.0,
                "gyro_bias_dph": 0.0,
                "accel_noise": 0.0,
                "position_noise": 0.0,
                "velocity_noise": 0.0,
                "gyro_resolution": 0.0,
            },
        }
    raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}")


@dataclass
class Scenario:
    #: The preset the values started from (informative: the values are resolved).
    preset: str = DEFAULT_PRESET
    duration_s: float = 60.0
    seed: int = 1
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    vessel: VesselConfig = field(default_factory=VesselConfig)
    ins: InsConfig = field(default_factory=InsConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)

    def validate(self) -> None:
        """Check every value; also sets what follows from others: the controller's
        actuation delay is the drives' RPDO transmission type, one fact."""
        tt = self.drive.rpdo_transmission_type
        if tt not in SYNCHRONOUS_RPDO_TYPES and tt not in EVENT_DRIVEN_RPDO_TYPES:
            raise ConfigError(
                "scenario value drive.rpdo_transmission_type must be 0..240 (synchronous) "
                f"or 254/255 (on reception), got {tt}"
            )
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        self.controller.actuation_delay_steps = self.drive.actuation_delay_steps
        checks = [
            ("duration_s", self.duration_s > 0 and self.duration_s < 1e6),
            ("drive.rated_torque_nm", self.drive.rated_torque_nm > 0),
            ("plant.torque_limit_nm", self.plant.torque_limit_nm > 0),
            ("initial.pointing_offset_deg", abs(self.initial.pointing_offset_deg) < 45),
        ]
        for name, ok in checks:
            if not ok:
                raise ConfigError(f"scenario value {name} is out of range")
        try:
            self.controller.validate()
            self.vessel.validate()
            self.ins.validate()
            self.encoder.validate()
            self.plant.friction.validate()
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'scenario'} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown key(s) in {where or 'scenario'}: {', '.join(sorted(unknown))}")
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        kwargs[key] = _convert(hints[key], value, path)
    return cls(**kwargs)


def _convert(hint, value, path):
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, path)
    origin = typing.get_origin(hint)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        (item,) = typing.get_args(hint)
        return [_convert(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported type {hint}")  # pragma: no cover


def merge(base: dict, top: dict) -> dict:
    """``base`` with ``top``'s values on top, table by table."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def scenario_from_dict(data: dict, preset: str | None = None) -> Scenario:
    """The scenario of ``data`` (a scenario file's tables) on top of a preset: the
    ``preset`` argument, else the file's top-level ``preset``, else hardware."""
    if not isinstance(data, dict):
        raise ConfigError(f"scenario must be a table, got {type(data).__name__}")
    controller = data.get("controller")
    if isinstance(controller, dict) and "actuation_delay_steps" in controller:
        raise ConfigError(
            "controller.actuation_delay_steps follows the drives: set "
            "drive.rpdo_transmission_type (1: next SYNC, 255: on reception) instead"
        )
    name = preset if preset is not None else data.get("preset", DEFAULT_PRESET)
    if not isinstance(name, str):
        raise ConfigError(f"preset must be a string, got {name!r}")
    rate = ControllerConfig().rate_hz
    if isinstance(controller, dict) and "rate_hz" in controller:
        rate = _convert(float, controller["rate_hz"], "controller.rate_hz")
    resolved = merge(preset_data(name, rate), data)
    resolved["preset"] = name
    scenario = _build(Scenario, resolved, "")
    scenario.validate()
    return scenario


def load_scenario(
    path: str | Path | None = None, preset: str | None = None, overrides: dict | None = None
) -> Scenario:
    """The scenario of a TOML file (None: the defaults) on top of ``preset`` (None:
    the file's top-level ``preset`` key, else hardware), with ``overrides`` (tables
    as in a file, e.g. from command-line options) on top of the file."""
    data = {} if path is None else read_toml(path, "scenario", ConfigError)
    return scenario_from_dict(merge(data, overrides or {}), preset)


def to_dict(scenario: Scenario) -> dict:
    """The scenario's values as a scenario file holds them: without what follows from
    others (the controller's actuation delay is the drives' RPDO transmission type),
    so ``scenario_from_dict(to_dict(s))`` gives ``s`` back."""
    data = dataclasses.asdict(scenario)
    del data["controller"]["actuation_delay_steps"]
    return data
