"""A fault plan carried out in one service (``isp_hil.runtime.faults`` reads the plan):
its decisions drawn from one random stream per fault, and what it injected, to
log and publish. Plain code: the services call it, it touches no bus."""

from __future__ import annotations

import json

import numpy as np

from isp_hil.runtime.faults import CAN_KINDS, Fault, FaultPlan, can_object


class FaultInjector:
    """Draws the plan's decisions for one service; reports what it injected."""

    def __init__(self, plan: FaultPlan, run_seed: int, who: str):
        self.plan = plan
        seed = plan.seed if plan.seed is not None else run_seed
        # One stream per fault and service: a frame offered elsewhere never shifts these.
        self._rng = {
            i: np.random.default_rng([seed, i, sum(map(ord, who))]) for i in range(len(plan.faults))
        }
        self.events: list[dict] = []
        self.counts: dict[str, int] = {}
        self.silent = False  # a drive outage: nothing this service sends goes out
        self._started: set[int] = set()  # window faults whose start was reported

    @property
    def touches_can(self) -> bool:
        """Whether any fault of the plan acts on the CAN frames this service sends."""
        return bool(self.plan.of(*CAN_KINDS, "drive_outage"))

    def _hit(self, i: int, f: Fault) -> bool:
        return f.fraction >= 1.0 or self._rng[i].random() < f.fraction

    def _event(self, t: float, f: Fault, **detail) -> None:
        self.counts[f.kind] = self.counts.get(f.kind, 0) + 1
        self.events.append({"t": t, "kind": f.kind, **detail})

    def take_events(self) -> list[dict]:
        events, self.events = self.events, []
        return events

    def can_frame(self, t: float, cob_id: int, data: bytes) -> list[tuple[int, bytes, int]]:
        """What goes on the bus for one frame offered at t: (cob_id, data, delay cycles),
        none (dropped), one, or two (duplicated)."""
        obj, node = can_object(cob_id)
        if self.silent:
            self.counts["drive_outage"] = self.counts.get("drive_outage", 0) + 1
            return []
        out = [(cob_id, bytes(data), 0)]
        for i, f in self.plan.of(*CAN_KINDS):
            if not f.active(t) or obj not in f.objects:
                continue
            if node is not None and obj not in ("NMT", "SYNC") and node not in f.nodes:
                continue
            if not self._hit(i, f):
                continue
            detail = {"cob_id": hex(cob_id)}
            if f.kind == "can_drop":
                self._event(t, f, **detail)
                return []
            if f.kind == "can_duplicate":
                out.append(out[0])
            elif f.kind == "can_corrupt" and data:
                flipped = bytearray(data)
                flipped[int(self._rng[i].integers(len(flipped)))] ^= 0xFF
                out = [(cob_id, bytes(flipped), d) for _, _, d in out]
            elif f.kind == "can_delay":
                out = [(c, d_, f.cycles) for c, d_, _ in out]
            self._event(t, f, **detail)
        return out

    def mavlink_sample(self, t: float) -> bool:
        """False when this INS sample is not sent (outage or drop)."""
        for i, f in self.plan.of("ins_outage", "mavlink_drop"):
            if f.active(t) and (f.kind == "ins_outage" or self._hit(i, f)):
                self._event(t, f)
                return False
        return True

    def _window(self, t: float, kind: str, node: int | None = None) -> list[Fault]:
        """The active faults of a kind; reports each one's start and end once."""
        active = []
        for i, f in self.plan.of(kind):
            if node is not None and f.node != node:
                continue
            on = f.active(t)
            if on and i not in self._started:
                self._started.add(i)
                self._event(t, f, phase="start")
            elif not on and i in self._started:
                self._started.discard(i)
                self._event(t, f, phase="end")
            if on:
                active.append(f)
        return active

    def drive_silent(self, t: float, node: int) -> bool:
        return bool(self._window(t, "drive_outage", node))

    def encoder_offset(self, t: float, node: int) -> int:
        return sum(f.counts for f in self._window(t, "encoder_offset", node))

    def gyro_bias(self, t: float) -> np.ndarray:
        return sum((np.deg2rad(f.dps) for f in self._window(t, "gyro_bias")), np.zeros(3))

    def attitude_bias(self, t: float) -> np.ndarray:
        return sum((np.deg2rad(f.deg) for f in self._window(t, "attitude_bias")), np.zeros(3))


def fault_event_payload(service: str, event: dict) -> bytes:
    return json.dumps({"v": 1, "service": service, **event}).encode()
