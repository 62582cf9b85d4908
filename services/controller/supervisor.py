"""When the control law may run: the controller's safety logic, plain code.

The law runs only while every drive is enabled and its data and the INS's are
fresh; otherwise the torque is held at zero. When the data come back the law
starts afresh, so no integral winds up while it could not act.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.controller.stc import ControlOutput
from services.sensors.ins import InsSample

INS_STALE_S = 0.05  # 10 INS periods
JOINT_STALE_S = 0.02  # 20 SYNC periods


@dataclass(frozen=True)
class SupervisedOutput:
    tau: np.ndarray
    out: ControlOutput | None  # None while holding
    event: str | None  # "on", "hold", "resume" when the mode changed at this step


class ControlSupervisor:
    def __init__(self, make_law: Callable[[], object], observer: bool):
        self.make_law = make_law
        self.law = make_law()
        self.observer = observer
        self.active_since: float | None = None
        self.holding = False
        self.holds = 0

    def ok(
        self, t: float, enabled: bool, joint_times: list[float | None], ins: InsSample | None
    ) -> bool:
        if not enabled or ins is None or t - ins.t > INS_STALE_S:
            return False
        return all(jt is not None and t - jt <= JOINT_STALE_S for jt in joint_times)

    def step(
        self, t: float, ok: bool, q: np.ndarray, dq: np.ndarray, ins: InsSample | None
    ) -> SupervisedOutput:
        event = None
        if not ok:
            if self.active_since is not None and not self.holding:
                self.holding = True
                self.holds += 1
                event = "hold"
            return SupervisedOutput(np.zeros(3), None, event)
        if self.active_since is None:
            self.active_since = t
            event = "on"
        if self.holding:
            self.law = self.make_law()
            self.holding = False
            event = "resume"
        out = self.law.step(t, q, None if self.observer else dq, ins)
        return SupervisedOutput(out.tau, out, event)
