"""A scenario: every parameter of a run, with the paper's scenario as default.

Loaded from TOML; unknown keys, wrong types and out-of-range values are
rejected with the offending key named.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.controller.config import ControllerConfig
from services.plant.model import FrictionConfig
from services.sensors.encoder import EncoderConfig
from services.sensors.ins import InsConfig
from services.vessel.model import VesselConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ScenarioError(ValueError):
    """A scenario file or value that cannot be used."""


@dataclass
class PlantConfig:
    torque_limit_nm: float = 12.2
    friction_enabled: bool = True
    friction: FrictionConfig = field(default_factory=FrictionConfig)


@dataclass
class DriveConfig:
    """The drives' torque interface (CiA 402 target torque 0x6071, per mille of
    the rated torque 0x6076)."""

    rated_torque_nm: float = 6.1


@dataclass
class InitialConfig:
    pointing_offset_deg: float = 5.0  # split equally over pan and tilt


@dataclass
class Scenario:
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
        checks = [
            ("duration_s", self.duration_s > 0 and self.duration_s < 1e6),
            ("drive.rated_torque_nm", self.drive.rated_torque_nm > 0),
            ("plant.torque_limit_nm", self.plant.torque_limit_nm > 0),
            ("initial.pointing_offset_deg", abs(self.initial.pointing_offset_deg) < 45),
        ]
        for name, ok in checks:
            if not ok:
                raise ScenarioError(f"scenario value {name} is out of range")
        try:
            self.controller.validate()
            self.vessel.validate()
            self.ins.validate()
            self.encoder.validate()
            self.plant.friction.validate()
        except ValueError as exc:
            raise ScenarioError(str(exc)) from exc


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ScenarioError(f"{where or 'scenario'} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ScenarioError(
            f"unknown key(s) in {where or 'scenario'}: {', '.join(sorted(unknown))}"
        )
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
            raise ScenarioError(f"{path} must be a list, got {value!r}")
        (item,) = typing.get_args(hint)
        return [_convert(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{path} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path} must be a string, got {value!r}")
        return value
    raise ScenarioError(f"{path}: unsupported type {hint}")  # pragma: no cover


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent, named random streams, the same in every process of a run: one
    model's draws never shift another's, and embedded and distributed runs agree."""
    names = ("vessel", "ins", "encoder1", "encoder2", "encoder3")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, children, strict=True)}


def scenario_from_dict(data: dict) -> Scenario:
    scenario = _build(Scenario, data, "")
    scenario.validate()
    return scenario


def load_scenario(path: str | Path | None) -> Scenario:
    if path is None:
        scenario = Scenario()
        scenario.validate()
        return scenario
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {path} is not valid TOML: {exc}") from exc
    return scenario_from_dict(data)


def to_dict(scenario: Scenario) -> dict:
    return dataclasses.asdict(scenario)
