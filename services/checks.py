"""Checks the models' and configs' parameters share: plain code, no dependencies."""

from __future__ import annotations

import math


def require_finite_non_negative(obj: object, names, prefix: str = "") -> None:
    """``ValueError`` naming the first of ``obj``'s attributes ``names`` that is not a
    finite value >= 0 (``prefix``: the config section, as the user wrote it)."""
    for name in names:
        value = getattr(obj, name)
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{prefix}{name} must be a finite value >= 0, got {value}")
