"""Vessel motion in a JONSWAP sea: plain code, a seeded function of time.

Waves travel along the vessel's longitudinal axis (head seas, zero speed).
Heave and pitch come from the closed-form RAOs of Jensen, Mansour and Olsen
(2004); roll from a damped second-order RAO driven by a small off-axis
component of the same sea. Every DOF is a sum of harmonics, so pose, twist
and acceleration are exact derivatives of one another.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from isp_hil.quaternion import cross
from services.vessel.config import HullConfig, VesselConfig
from services.vessel.motion import MOTION_COLUMNS, BaseMotion, motions_from_rows

G = 9.81


def jonswap(w: np.ndarray, hs: float, tp: float, gamma: float, sa: float, sb: float) -> np.ndarray:
    """JONSWAP spectral density S(w), m^2 s/rad, scaled so that 4 sqrt(m0) = hs."""
    wp = 2 * np.pi / tp
    sigma = np.where(w <= wp, sa, sb)
    shape = (
        w**-5.0
        * np.exp(-1.25 * (wp / w) ** 4)
        * gamma ** np.exp(-((w - wp) ** 2) / (2 * sigma**2 * wp**2))
    )
    grid = np.linspace(0.05, 6.0, 20000)
    sig_g = np.where(grid <= wp, sa, sb)
    ref = (
        grid**-5.0
        * np.exp(-1.25 * (wp / grid) ** 4)
        * gamma ** np.exp(-((grid - wp) ** 2) / (2 * sig_g**2 * wp**2))
    )
    m0 = np.trapezoid(ref, grid)
    return shape * (hs / 4.0) ** 2 / m0


def heave_pitch_rao(w: np.ndarray, hull: HullConfig) -> tuple[np.ndarray, np.ndarray]:
    """Jensen, Mansour and Olsen (2004), head seas, zero speed: heave per metre of
    wave amplitude and pitch in rad per metre of wave amplitude."""
    L, T = hull.length_m, hull.draft_m
    B = hull.block_coefficient * hull.beam_m
    k = w**2 / G
    kappa = np.exp(-k * T)
    A = 2 * np.sin(0.5 * k * B) * np.exp(-k * T)
    f = np.sqrt((1 - k * T) ** 2 + (A**2 / (k * B)) ** 2)
    x = 0.5 * k * L
    F = kappa * f * np.sin(x) / x
    Gp = kappa * f * 24.0 / ((k * L) ** 2 * L) * (np.sin(x) - x * np.cos(x))
    eta = 1.0 / np.sqrt((1 - 2 * k * T) ** 2 + (A**2 / (k * B)) ** 2)
    return eta * F, eta * Gp


class VesselModel:
    """6-DOF vessel motion; ``evaluate(t)`` gives the ISP base motion at time t."""

    def __init__(self, config: VesselConfig, rng: np.random.Generator):
        config.validate()
        self.config = config
        s, h = config.sea, config.hull
        edges = np.linspace(s.w_min, s.w_max, s.harmonics + 1)
        self.w = rng.uniform(edges[:-1], edges[1:])
        self.phase = rng.uniform(0, 2 * np.pi, s.harmonics)
        self.amplitude = np.sqrt(
            2 * jonswap(self.w, s.hs_m, s.tp_s, s.gamma, s.sigma_a, s.sigma_b) * np.diff(edges)
        )
        if not config.enabled:
            self.amplitude[:] = 0.0
        heave, pitch = heave_pitch_rao(self.w, h)
        k = self.w**2 / G
        wn = 2 * np.pi / h.roll_period_s
        r = self.w / wn
        roll_h = 1.0 / (1 - r**2 + 2j * h.roll_damping * r)
        roll = h.roll_excitation * k * roll_h
        # Complex amplitude per DOF: x(t) = Re(c exp(i (w t + phase))).
        # Heave in phase with the wave, pitch a quarter period behind it (head seas).
        self._c = np.stack([roll, -1j * pitch, heave + 0j]) * self.amplitude
        self.mount = np.asarray(config.mount_m, dtype=float)

    def significant_amplitudes(self) -> np.ndarray:
        """2 sqrt(m0) of roll (rad), pitch (rad) and heave (m) of this realisation."""
        return 2 * np.sqrt(0.5 * np.sum(np.abs(self._c) ** 2, axis=1))

    def dof(self, t: np.ndarray | float) -> np.ndarray:
        """[value, rate, acceleration] x [roll, pitch, heave] at times t: shape (3, 3, n)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        e = np.exp(1j * (np.outer(t, self.w) + self.phase))  # (n, harmonics)
        x = (e @ self._c.T).T  # (3, n)
        dx = (e @ (1j * self.w * self._c).T).T
        ddx = (e @ (-(self.w**2) * self._c).T).T
        return np.stack([x.real, dx.real, ddx.real])

    def evaluate(self, t: float) -> BaseMotion:
        return motion_from_dof(t, self.dof(t)[:, :, 0], self.mount)

    def evaluate_many(self, times: np.ndarray) -> list[BaseMotion]:
        """Many times at once: the harmonic sums vectorised, for chunked publishing."""
        return motions_from_rows(self.motion_rows(times))

    def motion_rows(self, times: np.ndarray) -> np.ndarray:
        """The motions at many times as rows (services.vessel.motion layout)."""
        times = np.asarray(times, dtype=float)
        out = np.empty((len(times), MOTION_COLUMNS))
        _motion_rows(times, np.ascontiguousarray(self.dof(times)), self.mount, out)
        return out

    def motion_rows_uniform(self, times: np.ndarray) -> np.ndarray:
        """``motion_rows`` at evenly spaced times, with each harmonic's phasor
        advanced by one complex multiplication a sample instead of an exp: within
        1e-12 of ``motion_rows`` over a chunk of a few thousand samples."""
        times = np.asarray(times, dtype=float)
        n = len(times)
        dt = (times[-1] - times[0]) / (n - 1) if n > 1 else 0.0
        if n > 2 and not np.allclose(np.diff(times), dt, rtol=1e-9, atol=0.0):
            raise ValueError("motion_rows_uniform needs evenly spaced times")
        d = np.zeros((3, 3, n))
        _dof_uniform(times[0], dt, self.w, self.phase, self._c, d)
        out = np.empty((n, MOTION_COLUMNS))
        _motion_rows(times, d, self.mount, out)
        return out


def motion_from_dof(t: float, d: np.ndarray, mount: np.ndarray) -> BaseMotion:
    """Base motion at the ISP mount from [value, rate, accel] x [roll, pitch, heave]."""
    (phi, th, z), (dphi, dth, dz), (ddphi, ddth, ddz) = d
    cp, sp, ct, st = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
    # R = Ry(pitch) Rx(roll), yaw zero in head seas.
    R = np.array([[ct, st * sp, st * cp], [0.0, cp, -sp], [-st, ct * sp, ct * cp]])
    w = np.array([dphi, cp * dth, -sp * dth])
    dw = np.array([ddphi, -sp * dphi * dth + cp * ddth, -cp * dphi * dth - sp * ddth])
    wr = cross(w, mount)
    p = np.array([0.0, 0.0, z]) + R @ mount
    v = np.array([0.0, 0.0, dz]) + R @ wr
    a = np.array([0.0, 0.0, ddz]) + R @ (cross(dw, mount) + cross(w, wr))
    return BaseMotion(t, R, p, v, a, w, dw)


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


@njit(cache=True)
def _motion_rows(times, d, mount, out) -> None:
    """``motion_from_dof`` for every time, into motion rows (t, R, p, v, a, w, dw)."""
    mx, my, mz = mount[0], mount[1], mount[2]
    for n in range(len(times)):
        phi, th, z = d[0, 0, n], d[0, 1, n], d[0, 2, n]
        dphi, dth, dz = d[1, 0, n], d[1, 1, n], d[1, 2, n]
        ddphi, ddth, ddz = d[2, 0, n], d[2, 1, n], d[2, 2, n]
        cp, sp, ct, st = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
        R = (ct, st * sp, st * cp, 0.0, cp, -sp, -st, ct * sp, ct * cp)  # Ry(pitch) Rx(roll)
        w = (dphi, cp * dth, -sp * dth)
        dw = (ddphi, -sp * dphi * dth + cp * ddth, -cp * dphi * dth - sp * ddth)
        wr = (w[1] * mz - w[2] * my, w[2] * mx - w[0] * mz, w[0] * my - w[1] * mx)
        dwr = (dw[1] * mz - dw[2] * my, dw[2] * mx - dw[0] * mz, dw[0] * my - dw[1] * mx)
        wwr = (
            w[1] * wr[2] - w[2] * wr[1],
            w[2] * wr[0] - w[0] * wr[2],
            w[0] * wr[1] - w[1] * wr[0],
        )
        row = out[n]
        row[0] = times[n]
        for r in range(3):
            Rm = R[3 * r] * mx + R[3 * r + 1] * my + R[3 * r + 2] * mz
            Rwr = R[3 * r] * wr[0] + R[3 * r + 1] * wr[1] + R[3 * r + 2] * wr[2]
            acc = (
                R[3 * r] * (dwr[0] + wwr[0])
                + R[3 * r + 1] * (dwr[1] + wwr[1])
                + R[3 * r + 2] * (dwr[2] + wwr[2])
            )
            row[10 + r] = Rm + (z if r == 2 else 0.0)
            row[13 + r] = Rwr + (dz if r == 2 else 0.0)
            row[16 + r] = acc + (ddz if r == 2 else 0.0)
            row[19 + r] = w[r]
            row[22 + r] = dw[r]
        for i in range(9):
            row[1 + i] = R[i]
