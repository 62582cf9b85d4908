"""When the control law may run: the controller's safety logic, plain code.

The law runs only while every drive is enabled and its data and the INS's are
fresh. Without a fresh INS but with fresh encoders the gimbal is held where it
was in joint space (a PID on the joint angles, scaled by the nominal mass
matrix): the camera then moves with the ship, but nothing falls. Without fresh
encoders, or with a drive not enabled, the torque is zero. When the data come
back the law starts afresh, so no integral winds up while it could not act.
A law whose torque is not finite (NaN or inf: a state that diverged) never
reaches the drives: that step's torque is zero and the law starts afresh.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from isp_hil.core.ins_sample import InsSample
from services.controller.kernels import joint_hold
from services.controller.stc import ControlOutput

INS_STALE_S = 0.05  # 10 INS periods
JOINT_STALE_S = 0.02  # 20 SYNC periods
# Joint hold: a triple pole at -HOLD_POLE rad/s on each joint.
HOLD_POLE = 10.0


class SupervisedOutput:
    __slots__ = ("tau", "out", "event")

    def __init__(self, tau: np.ndarray, out: ControlOutput | None, event: str | None):
        self.tau = tau
        self.out = out  # None while holding
        self.event = event  # "on", "hold", "resume", "law_fault" when the mode changed here


class ControlSupervisor:
    def __init__(self, make_law: Callable[[], object], observer: bool):
        self.make_law = make_law
        self.law = make_law()
        self.observer = observer
        self.active_since: float | None = None
        self.holding = False
        self.holds = 0
        self.law_faults = 0
        self._hold = np.zeros(6)  # joint hold: q held, int (q held - q) dt

    def joints_ok(self, t: float, enabled: bool, joint_times: list[float | None]) -> bool:
        if not enabled:
            return False
        # A loop, not all() over a generator, which costs more: this runs every cycle.
        for jt in joint_times:  # noqa: SIM110
            if jt is None or t - jt > JOINT_STALE_S:
                return False
        return True

    def fresh(
        self, t: float, enabled: bool, joint_times: list[float | None], ins: InsSample | None
    ) -> tuple[bool, bool]:
        """(every input fresh: the law may run, the joints fresh: the hold may run)."""
        joints_ok = self.joints_ok(t, enabled, joint_times)
        return joints_ok and ins is not None and t - ins.t <= INS_STALE_S, joints_ok

    def step(
        self,
        t: float,
        ok: bool,
        q: np.ndarray,
        dq: np.ndarray,
        ins: InsSample | None,
        joints_ok: bool = False,
    ) -> SupervisedOutput:
        event = None
        if not ok:
            if self.active_since is not None and not self.holding:
                self.holding = True
                self.holds += 1
                self._hold[:3] = q
                self._hold[3:] = 0.0
                event = "hold"
            if self.holding and joints_ok:
                law = self.law
                tau = joint_hold(q, dq, self._hold, law.nominal.body, law.h, law.limit, HOLD_POLE)
                return SupervisedOutput(tau, None, event)
            return SupervisedOutput(np.zeros(3), None, event)
        if self.active_since is None:
            self.active_since = t
            event = "on"
        if self.holding:
            self.law = self.make_law()
            self.holding = False
            event = "resume"
        out = self.law.step(t, q, None if self.observer else dq, ins)
        t0, t1, t2 = out.tau.tolist()
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
            return self.law_fault()
        return SupervisedOutput(out.tau, out, event)

    def law_fault(self) -> SupervisedOutput:
        """The law's torque was not finite: zero torque this step, the law starts afresh.
        Also called by the embedded run's compiled loop, which runs the law itself."""
        self.law_faults += 1
        self.law = self.make_law()
        return SupervisedOutput(np.zeros(3), None, "law_fault")
