"""Reading the project's TOML files: scenario, run config, fault plan, sweep plan."""

from __future__ import annotations

import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict:
    """The tables of the TOML file at ``path``; ``error`` says which ``what`` (e.g.
    "scenario") could not be read or is not valid TOML."""
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {path} is not valid TOML: {exc}") from exc
