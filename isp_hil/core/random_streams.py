"""The run's random streams, one per model, from its seed."""

from __future__ import annotations

import numpy as np


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent, named random streams, the same in every process of a run: one
    model's draws never shift another's, and embedded and distributed runs agree."""
    names = ("vessel", "ins", "encoder1", "encoder2", "encoder3")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, children, strict=True)}
