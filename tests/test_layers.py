"""The layers contract (pyproject.toml, enforced by ``lint-imports``) names every
module: import-linter checks only the modules its layers name, so a module left
out would be free to import anything."""

from __future__ import annotations

import re
from pathlib import Path

from isp_hil.tomlfile import read_toml

ROOT = Path(__file__).resolve().parent.parent


def test_every_module_sits_in_a_layer():
    config = read_toml(ROOT / "pyproject.toml", "pyproject", ValueError)["tool"]["importlinter"]
    (contract,) = (c for c in config["contracts"] if c["type"] == "layers")
    layers = {name.strip() for layer in contract["layers"] for name in re.split(r"[:|]", layer)}
    unlisted = []
    for package in config["root_packages"]:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            in_layer = any(module == m or module.startswith(m + ".") for m in layers)
            if not in_layer and path.name != "__init__.py":
                unlisted.append(module)
    assert unlisted == [], f"add these to a layer in pyproject.toml: {unlisted}"
