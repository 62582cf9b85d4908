"""The clock policy of a run, written once for every service.

- Lockstep: :class:`StepBarrier`. A service's step k runs once every input of
  step k has come: each party expected at step k has said it is done with k
  (its one message of that step: a drive's torque, the plant's truth, the INS's
  bytes count, a SYNC frame), and the service's own condition holds (the frames
  a done message announced have all arrived). One barrier per step, nothing
  sent back: the step's own outputs are the next barrier's inputs.
  The INS is a party on its sampling steps only (:func:`ins_due_steps`), and
  only those the controller opens for it (``keys.clock_open``): it is on no CAN
  bus, and SYNC would wake it at the control rate, not at its own.
- Real time: :class:`RealTimeSchedule`. Cycle k starts at ``t0 + k * period`` on
  the monotonic clock, an absolute schedule that never drifts; a late cycle is
  late, the next one is still on the grid; the period error of every start is
  kept (SYNC jitter).

Both are plain code: the services feed them from their inline handlers
(:meth:`isp_hil.runtime.service.Runtime.run_inline`).

A lockstep step with synchronous PDOs (RPDO1 transmission type 1), and its
critical path in Zenoh hops (client -> router -> client each)::

    controller --SYNC k-->  drives      1 hop: each drive, once it has the truth of
                                        step k, applies RPDO k-1, sends TPDO1/2 k and
                                        its DriveTorque k, all three in parallel
    controller --open k-->  INS         1 hop, on its sampling steps, right after
                                        SYNC k: its sample of step k and StepDone k,
                                        in parallel with the drives
    drives --TPDOs, DriveTorque k--> controller   1 hop: cycle k, RPDOs k, SYNC k+1
                                                  (and open k+1)
    drives --DriveTorque k--> plant --truth k+1--> drives   (in parallel)

Two hops in sequence per step (before: six, the drives one after another and
the plant between the controller and the drives).
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable, Iterable

import numpy as np


class StepBarrier:
    """Runs ``on_step(k, inputs)`` for k = 0, 1, ..., ``n_steps - 1`` in order, each as
    soon as every party ``parties(k)`` names has arrived for step k and
    ``ready(k, inputs)`` holds. ``inputs`` maps each party to what it brought.
    Arrivals for later steps wait their turn; a second arrival of a party for one
    step is refused."""

    def __init__(
        self,
        n_steps: int,
        parties: Callable[[int], Iterable[str]],
        on_step: Callable[[int, dict[str, object]], None],
        ready: Callable[[int, dict[str, object]], bool] | None = None,
    ):
        self.n_steps = n_steps
        self.k = 0
        self._parties = parties
        self._on_step = on_step
        self._ready = ready
        self._arrived: dict[int, dict[str, object]] = {}

    @property
    def finished(self) -> bool:
        return self.k >= self.n_steps

    def arrive(self, party: str, step: int, value: object = None) -> bool:
        """A party's done message of a step; False (and nothing kept) for a step
        already run or a party that has arrived for it before."""
        if step < self.k:
            return False
        got = self._arrived.setdefault(step, {})
        if party in got:
            return False
        got[party] = value
        self.advance()
        return True

    def advance(self) -> None:
        """Run every step whose inputs are all in (also after ``ready`` changed)."""
        while self.k < self.n_steps:
            k = self.k
            got = self._arrived.get(k)
            if got is None or not all(map(got.__contains__, self._parties(k))):
                return
            if self._ready is not None and not self._ready(k, got):
                return
            del self._arrived[k]
            self.k = k + 1  # before on_step: what it sends may come back at once
            self._on_step(k, got)

    def missing(self) -> list[str]:
        """The parties the current step still waits for (for a stall report)."""
        if self.finished:
            return []
        got = self._arrived.get(self.k, {})
        return [p for p in self._parties(self.k) if p not in got]


def next_tick_of(offset_s: float, period_s: float, now: float | None = None) -> float:
    """The first ``time.monotonic()`` from ``now`` at which another clock, ``offset_s``
    ahead of it (its time = monotonic + offset), reads a whole number of periods:
    the start for a schedule in step with that clock's."""
    now = time.monotonic() if now is None else now
    other = now + offset_s
    return now + (math.ceil(other / period_s) * period_s - other)


class RealTimeSchedule:
    """Cycle k at ``t0 + k * period`` on ``time.monotonic``: :meth:`wait` sleeps until
    the start of a cycle and returns how late it woke (the period error)."""

    def __init__(self, period_s: float, t0: float | None = None):
        self.period_s = period_s
        self.t0 = time.monotonic() if t0 is None else t0
        # 8 bytes a cycle (a list of floats takes four times that: a long run's millions)
        self.errors_s = array("d")

    def start_of(self, k: int) -> float:
        return self.t0 + k * self.period_s

    def current(self) -> int:
        """The cycle the clock is in now."""
        return max(0, int((time.monotonic() - self.t0) / self.period_s))

    def next_cycle(self, k: int) -> tuple[int, int]:
        """The cycle to run after k and how many it skips: k + 1, or, when the clock
        is already a whole period past it, the one after the current (back on the
        grid, no burst of late cycles)."""
        now, nxt = self.current(), k + 1
        return (now + 1, now - nxt) if now > nxt else (nxt, 0)

    def wait(self, k: int, idle: Callable[[float], None] | None = None) -> float:
        """Sleep until the start of cycle k, or call ``idle(start)``, which returns at
        that ``time.monotonic()`` (a loop that reads its sockets meanwhile); the
        lateness (s) is kept and returned."""
        start = self.start_of(k)
        if idle is not None:
            idle(start)
        elif (delay := start - time.monotonic()) > 0:
            time.sleep(delay)
        late = time.monotonic() - start
        self.errors_s.append(late)
        return late

    def jitter_us(self) -> dict[str, float | None]:
        """p50 and p99 of the cycle starts' period error, us."""
        if not self.errors_s:
            return {"sync_jitter_p50_us": None, "sync_jitter_p99_us": None}
        e = np.abs(np.asarray(self.errors_s)) * 1e6
        return {
            "sync_jitter_p50_us": float(np.percentile(e, 50)),
            "sync_jitter_p99_us": float(np.percentile(e, 99)),
        }


def ins_due_steps(scenario) -> list[bool]:
    """The steps at which the INS samples (``InsModel.due`` on the plant's step times):
    the steps on which the controller waits for the INS in lockstep."""
    h, period = 1.0 / scenario.controller.rate_hz, 1.0 / scenario.ins.rate_hz
    n_steps = int(round(scenario.duration_s * scenario.controller.rate_hz))
    due, next_t = [], 0.0
    for k in range(n_steps):
        now = k * h + 1e-9 >= next_t
        due.append(now)
        if now:
            next_t += period
    return due
