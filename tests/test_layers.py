"""The layers contract (pyproject.toml, enforced by ``lint-imports``) names every
module, itself or through its package (``isp_hil.runtime``, ``isp_hil.core``,
``bus_schemas`` are layers as whole packages): import-linter checks only the
modules its layers name, so a module left out would be free to import anything,
and a name that no longer exists would leave its layer empty."""

from __future__ import annotations

import re
from pathlib import Path

from isp_hil.runtime.tomlfile import read_toml

ROOT = Path(__file__).resolve().parent.parent


def _contract() -> tuple[list[str], set[str]]:
    config = read_toml(ROOT / "pyproject.toml", "pyproject", ValueError)["tool"]["importlinter"]
    (contract,) = (c for c in config["contracts"] if c["type"] == "layers")
    layers = {name.strip() for layer in contract["layers"] for name in re.split(r"[:|]", layer)}
    return config["root_packages"], layers


def test_every_module_sits_in_a_layer():
    root_packages, layers = _contract()
    unlisted = []
    for package in root_packages:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            in_layer = any(module == m or module.startswith(m + ".") for m in layers)
            if not in_layer and path.name != "__init__.py":
                unlisted.append(module)
    assert unlisted == [], f"add these to a layer in pyproject.toml: {unlisted}"


def test_every_layer_names_a_module_or_a_package():
    _, layers = _contract()
    missing = []
    for name in sorted(layers):
        path = ROOT.joinpath(*name.split("."))
        if not (path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()):
            missing.append(name)
    assert missing == [], f"these layers in pyproject.toml name no module: {missing}"
