"""Cascade super-twisting control with quaternion feedback (eqs. 29-32) and its
output-feedback variant with the high-order sliding-mode observer (eqs. 44-46).

``step(t, q, dq, ins) -> ControlOutput``: one call of a compiled kernel
(services/controller/kernels.py) per step, on state vectors this object owns;
integrals by explicit Euler at the control rate (shared paper notes: it reaches
~1e-5 sliding accuracy).
"""

from __future__ import annotations

import numpy as np

from bus_schemas.messages import ControllerTelemetry
from isp_hil.core import quaternion as quat
from isp_hil.core.ins_sample import InsSample
from services.controller import kernels as K
from services.controller.config import ControllerConfig
from services.controller.nominal import NominalModel

# Fields of a kernel's output vector.
TAU = slice(K.OUT_TAU, K.OUT_TAU + 3)
S_X = slice(K.OUT_S_X, K.OUT_S_X + 3)
S_Y = slice(K.OUT_S_Y, K.OUT_S_Y + 3)
DQ_HAT = slice(K.OUT_DQ_HAT, K.OUT_DQ_HAT + 3)
E = slice(K.OUT_E, K.OUT_E + 4)
W_INT = slice(K.OUT_W_INT, K.OUT_W_INT + 3)


def _view(name: str, where: slice, doc: str) -> property:
    """A ControlOutput field: a view of its vector made when read, None where the
    law has no such field."""
    return property(lambda out: out.vector[where] if name in out.has else None, doc=doc)


class ControlOutput:
    """One step of a law. ``tau`` is within the torque limit; the other fields are
    None where a law has no such quantity. ``vector``: the kernel's output vector in
    telemetry order (``K.OUT_*``); ``has``, the fields of it the law has, which are
    views of it made when read (a cycle reads only ``tau`` and the vector)."""

    __slots__ = ("tau", "vector", "has")

    def __init__(self, tau=None, vector=None, has: frozenset[str] = frozenset()):
        self.tau = vector[TAU] if tau is None else tau  # commanded joint torque, N m
        self.vector = vector
        self.has = has

    s_x = _view("s_x", S_X, "The inner sliding surface, dq - int w dt (eq. 31).")
    s_y = _view("s_y", S_Y, "The outer sliding surface (eqs. 29-30).")
    dq_hat = _view("dq_hat", DQ_HAT, "The observer's joint-rate estimate.")
    e = _view("e", E, "The quaternion error as the controller sees it.")
    w_int = _view("w_int", W_INT, "int w dt (the inner surface's reference rate).")


#: The fields of each kind of law's output vector (ControlOutput.has).
STC_FIELDS = frozenset(("s_x", "s_y", "e", "w_int"))
STC_HOSMO_FIELDS = STC_FIELDS | {"dq_hat"}
BASELINE_FIELDS = frozenset(("e",))


def telemetry_values(tau: np.ndarray, out: ControlOutput | None) -> list[float]:
    """A step's 22 telemetry values in ControllerTelemetry's order: the law's output
    vector as it is, or, while the supervisor holds (no output), the torque and NaN."""
    if out is None or out.vector is None:
        return ControllerTelemetry.output_values(tau, out, quat.to_rpy)
    return out.vector.tolist()


class ControllerBase:
    """Shared plumbing: configuration and state vectors of the kernels, nominal model,
    the latest INS sample packed for the kernels."""

    def __init__(self, config: ControllerConfig):
        config.validate()
        self.config = config
        self.h = 1.0 / config.rate_hz
        self.limit = config.torque_limit_nm
        self.nominal = NominalModel(config.parametric_error_pct, config.misalignment_deg)
        cfg = np.zeros(K.CFG_SIZE)
        cfg[K.CFG_H] = self.h
        cfg[K.CFG_LIMIT] = self.limit
        cfg[K.CFG_TAU_ATT] = config.attitude_filter_tau_s
        tg = config.target
        cfg[K.CFG_TARGET : K.CFG_TARGET + 5] = (
            tg.radius_m,
            tg.omega,
            tg.center_m[0],
            tg.center_m[1],
            tg.z_m,
        )
        cfg[K.CFG_AXES : K.CFG_AXES + 9] = self.nominal.axes.ravel()
        gains = self.gains()
        cfg[K.CFG_GAINS : K.CFG_GAINS + len(gains)] = gains
        cfg[K.CFG_DELAY] = config.actuation_delay_steps
        self.cfg = cfg
        self.body = self.nominal.body
        self.state = np.zeros(K.ST_SIZE)
        self._ins: InsSample | None = None
        self._ins_vec = np.zeros(K.INS_SIZE)

    def gains(self) -> tuple[float, ...]:
        raise NotImplementedError

    def ins_vector(self, ins: InsSample) -> np.ndarray:
        """The INS sample packed for the kernels, repacked only when a new one comes."""
        if ins is not self._ins:
            v = self._ins_vec
            v[K.INS_T] = ins.t
            v[K.INS_Q : K.INS_Q + 4] = ins.q
            v[K.INS_GYRO : K.INS_GYRO + 3] = ins.gyro
            v[K.INS_ACCEL : K.INS_ACCEL + 3] = ins.accel
            v[K.INS_POS : K.INS_POS + 3] = ins.position
            v[K.INS_VEL : K.INS_VEL + 3] = ins.velocity
            self._ins = ins
        return self._ins_vec

    def clip(self, tau: np.ndarray) -> np.ndarray:
        return np.clip(tau, -self.limit, self.limit)


class StcController(ControllerBase):
    """Cascade STC with full state feedback (Theorem 1)."""

    def gains(self) -> tuple[float, ...]:
        g = self.config.stc
        return (g.lambda1, g.lambda2, g.lambda3, g.lambda4, g.k_c, g.k1, g.k2, g.k3)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, ins: InsSample) -> ControlOutput:
        v = K.stc_step(float(t), q, dq, self.ins_vector(ins), self.cfg, self.body, self.state)
        return ControlOutput(vector=v, has=STC_FIELDS)


class StcHosmoController(StcController):
    """Cascade STC with the HOSM observer of joint rates (Theorem 2): encoders only."""

    def __init__(self, config: ControllerConfig, q0: np.ndarray | None = None):
        super().__init__(config)
        # The observer starts at (q0, 0, x3_0), q0 the first measured q unless given.
        self.state[K.ST_X1 : K.ST_X1 + 3] = np.nan if q0 is None else q0

    def step(self, t: float, q: np.ndarray, dq: np.ndarray | None, ins: InsSample) -> ControlOutput:
        v = K.stc_hosmo_step(float(t), q, self.ins_vector(ins), self.cfg, self.body, self.state)
        return ControlOutput(vector=v, has=STC_HOSMO_FIELDS)
