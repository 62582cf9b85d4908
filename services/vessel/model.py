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

from isp_hil.core.base_motion import (
    MOTION_A,
    MOTION_COLUMNS,
    MOTION_DW,
    MOTION_P,
    MOTION_R,
    MOTION_T,
    MOTION_V,
    MOTION_W,
    BaseMotion,
    motions_from_rows,
)
from services.vessel.config import HullConfig, VesselConfig

G = 9.81
_EVEN_MIN = 16  # fewer evenly spaced times than this: the direct sums cost no more
# OpenBLAS runs a gemm of m n k at most 2^18 on the calling thread.
_GEMM_SINGLE_THREAD = 2**18 - 1


def _evenly_spaced(t: np.ndarray) -> bool:
    """Whether t_j = t_0 + j dt to within the rounding of the times themselves."""
    dt = (t[-1] - t[0]) / (len(t) - 1)
    if not dt > 0:
        return False
    drift = np.abs(t - (t[0] + np.arange(len(t)) * dt)).max()
    return bool(drift <= 4 * np.finfo(float).eps * max(abs(t[0]), abs(t[-1])))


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
        self.complex_amplitude = np.stack([roll, -1j * pitch, heave + 0j]) * self.amplitude
        self.mount = np.asarray(config.mount_m, dtype=float)
        # Value, rate and acceleration weights per harmonic: x = Re(sum c e),
        # dx/dt = Re(sum i w c e), d2x/dt2 = Re(sum -w^2 c e); (9, harmonics).
        c = self.complex_amplitude
        self._weights = np.concatenate([c, 1j * self.w * c, -(self.w**2) * c])

    def significant_amplitudes(self) -> np.ndarray:
        """2 sqrt(m0) of roll (rad), pitch (rad) and heave (m) of this realisation."""
        return 2 * np.sqrt(0.5 * np.sum(np.abs(self.complex_amplitude) ** 2, axis=1))

    def dof(self, t: np.ndarray | float) -> np.ndarray:
        """[value, rate, acceleration] x [roll, pitch, heave] at times t: shape (3, 3, n).

        Evenly spaced times (a published chunk) take ``_dof_even``, which gives the
        same sums as ``dof_direct`` to rounding; any other times take ``dof_direct``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if len(t) >= _EVEN_MIN and _evenly_spaced(t):
            return self._dof_even(t)
        return self.dof_direct(t)

    def dof_direct(self, t: np.ndarray | float) -> np.ndarray:
        """``dof`` term by term: one complex exponential per time and harmonic."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        e = np.exp(1j * (np.outer(t, self.w) + self.phase))  # (n, harmonics)
        x = (e @ self.complex_amplitude.T).T  # (3, n)
        dx = (e @ (1j * self.w * self.complex_amplitude).T).T
        ddx = (e @ (-(self.w**2) * self.complex_amplitude).T).T
        return np.stack([x.real, dx.real, ddx.real])

    def _dof_even(self, t: np.ndarray) -> np.ndarray:
        """``dof`` at evenly spaced times t_j = t_0 + j dt, by angle addition.

        Sample j = p m + q (block p, offset q) has the phasor
        e^(i (w t_j + phase)) = e^(i (w t_pm + phase)) e^(i w q dt), so with
        g_p = weights e^(i (w t_pm + phase)) (3 x 3 sums, weights from __init__)
        and f_q = e^(i w q dt), each value is Re(sum_h g_ph f_qh): per block one
        real product [Re g_p, -Im g_p] @ [cos(w q dt); sin(w q dt)]. Only
        (blocks + m) x harmonics sines and cosines, each from its own angle
        (no recurrence, so no drift along the chunk), instead of n x harmonics.
        """
        n, harmonics = len(t), len(self.w)
        dt = (t[-1] - t[0]) / (n - 1)
        # m near sqrt(n) balances blocks and offsets; capped so each block's product
        # (9 x 2 harmonics x m) stays under OpenBLAS's 2^18 threading threshold: a
        # threaded gemm leaves its workers spinning after it returns (for how long:
        # bench/README.md), CPU the service would pay every chunk for no gain here.
        m = max(1, min(math.isqrt(n - 1) + 1, _GEMM_SINGLE_THREAD // (18 * harmonics)))
        blocks = -(-n // m)
        g = np.exp(1j * (np.outer(t[::m], self.w) + self.phase))[:, None, :] * self._weights
        a = np.concatenate([g.real, -g.imag], axis=2)  # (blocks, 9, 2 harmonics)
        angle = np.outer(self.w, np.arange(m) * dt)
        f = np.concatenate([np.cos(angle), np.sin(angle)])  # (2 harmonics, m)
        d = (a @ f).transpose(1, 0, 2).reshape(9, blocks * m)[:, :n]
        return d.reshape(3, 3, n)

    def evaluate(self, t: float) -> BaseMotion:
        return motion_from_dof(t, self.dof(t)[:, :, 0], self.mount)

    def evaluate_many(self, times: np.ndarray) -> list[BaseMotion]:
        """Many times at once: the harmonic sums vectorised, for chunked publishing."""
        return motions_from_rows(self.motion_rows(times))

    def motion_rows(self, times: np.ndarray) -> np.ndarray:
        """The motions at many times as rows (isp_hil.core.base_motion layout)."""
        times = np.asarray(times, dtype=float)
        return motion_rows_from_dof(times, self.dof(times), self.mount)


def motion_from_dof(t: float, d: np.ndarray, mount: np.ndarray) -> BaseMotion:
    """Base motion at the ISP mount from [value, rate, accel] x [roll, pitch, heave]."""
    return motions_from_rows(motion_rows_from_dof(np.array([t]), d[:, :, np.newaxis], mount))[0]


def motion_rows_from_dof(times: np.ndarray, d: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """Motion rows (t, R, p, v, a, w, dw) at the ISP mount from each time's [value,
    rate, accel] x [roll, pitch, heave], ``d`` of shape (3, 3, n): one array
    operation per term, over every time at once."""
    (phi, th, z), (dphi, dth, dz), (ddphi, ddth, ddz) = d
    mx, my, mz = (float(c) for c in mount)
    cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
    out = np.empty((len(times), MOTION_COLUMNS))
    out[:, MOTION_T] = times
    # R = Ry(pitch) Rx(roll), yaw zero in head seas; row-major.
    R = (ct, st * sp, st * cp, 0.0, cp, -sp, -st, ct * sp, ct * cp)
    w = (dphi, cp * dth, -sp * dth)
    dw = (ddphi, -sp * dphi * dth + cp * ddth, -cp * dphi * dth - sp * ddth)
    wr = (w[1] * mz - w[2] * my, w[2] * mx - w[0] * mz, w[0] * my - w[1] * mx)  # w x mount
    acc = (  # dw x mount + w x (w x mount)
        dw[1] * mz - dw[2] * my + w[1] * wr[2] - w[2] * wr[1],
        dw[2] * mx - dw[0] * mz + w[2] * wr[0] - w[0] * wr[2],
        dw[0] * my - dw[1] * mx + w[0] * wr[1] - w[1] * wr[0],
    )
    for i, value in enumerate(R):
        out[:, MOTION_R + i] = value
    for r in range(3):
        R0, R1, R2 = R[3 * r : 3 * r + 3]
        out[:, MOTION_P + r] = R0 * mx + R1 * my + R2 * mz
        out[:, MOTION_V + r] = R0 * wr[0] + R1 * wr[1] + R2 * wr[2]
        out[:, MOTION_A + r] = R0 * acc[0] + R1 * acc[1] + R2 * acc[2]
        out[:, MOTION_W + r] = w[r]
        out[:, MOTION_DW + r] = dw[r]
    out[:, MOTION_P + 2] += z
    out[:, MOTION_V + 2] += dz
    out[:, MOTION_A + 2] += ddz
    return out
