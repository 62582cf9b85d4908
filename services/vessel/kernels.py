"""The vessel's compiled kernel, for the embedded run: the motion at evenly spaced
times, each harmonic's phasor advanced by one complex multiplication a sample
instead of an exp. The vessel service needs no compiler: its chunks come from
``VesselModel.motion_rows``."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.vessel.model import VesselModel, motion_rows_from_dof


def motion_rows_uniform(model: VesselModel, times: np.ndarray) -> np.ndarray:
    """``model.motion_rows`` at evenly spaced times: within 1e-12 of it over a chunk
    of a few thousand samples."""
    times = np.asarray(times, dtype=float)
    n = len(times)
    dt = (times[-1] - times[0]) / (n - 1) if n > 1 else 0.0
    if n > 2 and not np.allclose(np.diff(times), dt, rtol=1e-9, atol=0.0):
        raise ValueError("motion_rows_uniform needs evenly spaced times")
    d = np.zeros((3, 3, n))
    _dof_uniform(times[0], dt, model.w, model.phase, model.complex_amplitude, d)
    return motion_rows_from_dof(times, d, model.mount)


# fastmath: lets the sums over the harmonics be vectorised (reassociated); every
# value is finite, and the test holds the result to 1e-12 of the exact sums.
@njit(cache=True, fastmath=True)
def _dof_uniform(t0, dt, w, phase, c, d) -> None:
    """``VesselModel.dof`` at t0 + j dt into d, (3, 3, n): x = Re(c e^(i (w t + phase))),
    dx/dt = -w Im(...), d2x/dt2 = -w^2 x, summed over the harmonics."""
    harmonics, n = len(w), d.shape[2]
    zr, zi = np.empty(harmonics), np.empty(harmonics)  # each harmonic's phasor at t
    sr, si = np.empty(harmonics), np.empty(harmonics)  # its turn in dt
    cr, ci = np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag)
    for h in range(harmonics):
        zr[h], zi[h] = math.cos(w[h] * t0 + phase[h]), math.sin(w[h] * t0 + phase[h])
        sr[h], si[h] = math.cos(w[h] * dt), math.sin(w[h] * dt)
    for j in range(n):
        for k in range(3):
            x = dx = ddx = 0.0
            for h in range(harmonics):
                re = zr[h] * cr[k, h] - zi[h] * ci[k, h]
                im = zr[h] * ci[k, h] + zi[h] * cr[k, h]
                x += re
                dx -= w[h] * im
                ddx -= w[h] * w[h] * re
            d[0, k, j], d[1, k, j], d[2, k, j] = x, dx, ddx
        for h in range(harmonics):  # independent across harmonics: no serial chain
            zr[h], zi[h] = zr[h] * sr[h] - zi[h] * si[h], zr[h] * si[h] + zi[h] * sr[h]
