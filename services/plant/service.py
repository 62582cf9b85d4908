"""The plant service: the ISP's dynamics on the moving base; it owns simulated time.

Lockstep (``isp_hil.runtime.clock.StepBarrier``): step k runs once every drive's torque
of step k (latched at SYNC k) is in: it integrates, on the thread the last torque
came on, and publishes the truth of step k+1 (and every 100 steps its clock
tick). Real time: it integrates on the absolute wall-clock schedule
(``RealTimeSchedule``) with the latest torque of each drive (zero-order hold),
zero for a drive whose process has died (its Zenoh liveliness token went), and
counts the steps it could not start in time. With a shaft (``run.shaft``: real
time on one host) the truth and the torques go through it, not Zenoh
(isp_hil.runtime.transport.shaft); the truth is published on Zenoh all the same.
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np

from bus_schemas import keys, messages
from isp_hil.runtime import runconfig
from isp_hil.runtime.clock import RealTimeSchedule, StepBarrier
from isp_hil.runtime.series import SeriesWriter
from isp_hil.runtime.service import Runtime, ServiceError, drive_torques, service_main
from isp_hil.runtime.transport.shaft import Shaft, ShaftError
from isp_hil.runtime.transport.vessel_feed import VesselFeedClient
from services.plant.model import Plant
from services.plant.truth import TrueErrors, initial_joints

NODES = (1, 2, 3)
DRIVES = tuple(f"drive{n}" for n in NODES)
READY_TIMEOUT_S = 300.0  # slow machines (an emulated VM) start seven Pythons slowly


def wait_until_ready(runtime: Runtime, names) -> None:
    """Block until every named service holds its ready token (``Runtime.ready``);
    the tokens come in as they are declared, or at once if they already are."""
    waiting = set(names)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while waiting:
        event = runtime.next_event(max(0.0, deadline - time.monotonic()))
        if event is None:
            raise ServiceError(
                f"services not ready after {READY_TIMEOUT_S:.0f} s: {', '.join(sorted(waiting))}"
            )
        kind, key, present = event
        if kind == "stop":
            raise ServiceError("stopped while waiting for the other services")
        if kind == "ready":
            name = key.rsplit("/", 1)[-1]
            if present:
                waiting.discard(name)
            elif name in names:  # gone again: its process died before the run began
                waiting.add(name)
        else:
            runtime.events.put(event)  # keep torques for later


class PlantRun:
    """One run of the plant: publishes the truth of a step, then integrates it under
    the drives' torques."""

    def __init__(self, runtime: Runtime):
        self.runtime = runtime
        cfg = runtime.config
        scenario = cfg.scenario()
        self.h = 1.0 / scenario.controller.rate_hz
        self.n_steps = int(round(scenario.duration_s / self.h))
        self.feed = VesselFeedClient(
            runtime.session, scenario.controller.rate_hz, stop=runtime.stop
        )
        self.plant = Plant(
            initial_joints(
                scenario.controller.target,
                scenario.initial.pointing_offset_deg,
                self.feed.at(0, 0),
            ),
            scenario.plant.friction,
            scenario.plant.torque_limit_nm,
            scenario.plant.friction_enabled,
        )
        self.truth_errors = TrueErrors(scenario.controller)
        # A drive saturates at its maximum torque; 1 % above it, for the per-mille rounding.
        self.limit_nm = 1.01 * scenario.plant.torque_limit_nm
        self.series = SeriesWriter(
            cfg.run_dir / "plant_series.f64",
            {"t": 1, "q": 3, "dq": 3, "rpy_err": 3, "s_y": 3, "tau": 3},
        )
        self.row = np.empty(self.series.width)  # step k's: its truth, then its torque
        self.tau_cols = self.series.columns["tau"]
        self.truth_cols = [self.series.columns[c] for c in ("q", "dq", "rpy_err", "s_y")]
        self.k = 0
        self.scratch = np.zeros(3)  # lockstep: the torques are the barrier's
        self.tau = np.zeros(3)  # applied during the last step (reported in the truth)
        self.wall0 = time.perf_counter()  # reset when the run starts
        self.next_progress = 5.0
        try:
            self.shaft = Shaft(cfg.run.shaft) if cfg.run.shaft else None
        except ShaftError as exc:
            raise ServiceError(str(exc)) from exc

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernels of a step, on a copy: the
        first step of the loop must not wait for a compiler while every service waits."""
        rows = self.feed.rows(0)
        copy.deepcopy(self.plant).step_rows(self.h, np.zeros(3), rows)
        copy.deepcopy(self.truth_errors).evaluate_row(0.0, self.plant.state.q, np.zeros(3), rows[0])

    def publish_truth(self) -> None:
        """The truth of step k (and every 100 steps the clock tick)."""
        k, t, s = self.k, self.k * self.h, self.plant.state
        rpy_err, s_y = self.truth_errors.evaluate_row(t, s.q, s.dq, self.feed.rows(k, 1)[0])
        self.runtime.step, self.runtime.t = k, t
        if self.shaft is not None:  # first: the drives read it as they sample
            self.shaft.write_truth(k, t, s.q, s.dq)
        self.runtime.publish(
            keys.plant_truth(), messages.PlantTruth.pack(k, t, s.q, s.dq, self.tau, rpy_err)
        )
        if k % messages.TICK_EVERY_STEPS == 0:
            self.runtime.publish(keys.clock_tick(), messages.ClockTick(k, t).encode())
        row = self.row
        row[0] = t
        for cols, values in zip(self.truth_cols, (s.q, s.dq, rpy_err, s_y), strict=True):
            row[cols] = values

    def integrate(self, tau: np.ndarray) -> None:
        """Step k -> k+1 under tau."""
        k, feed = self.k, self.feed
        self.row[self.tau_cols] = tau
        self.series.append(self.row)
        self.tau = tau
        self.plant.step_rows(self.h, tau, feed.rows(k))
        self.k = k + 1
        self.runtime.health()
        t = self.k * self.h
        if t >= self.next_progress:
            self.runtime.info(
                "progress",
                t=round(t, 3),
                real_time_factor=round(t / (time.perf_counter() - self.wall0), 3),
            )
            self.next_progress += 5.0

    # -- lockstep: the last torque of a step integrates it, on the thread it came on
    def run_lockstep(self) -> None:
        s = self.runtime
        self.barrier = StepBarrier(
            self.n_steps, lambda k: DRIVES, self.on_step, ready=self.motion_ready
        )
        self.publish_truth()

        def fetch_motion() -> None:  # off the lock: the vessel's reply needs Zenoh's thread
            if not self.barrier.finished:
                self.feed.at(self.barrier.k + 1, 0)
                with s.exclusive():
                    self.barrier.advance()

        s.run_lockstep(self.on_lockstep_event, self.barrier, on_wake=fetch_motion)

    def on_lockstep_event(self, kind: str, key: str, msg) -> None:
        for node, step, value in _take_torques(
            self.runtime, (kind, key, msg), self.scratch, self.limit_nm
        ):
            self.barrier.arrive(DRIVES[node - 1], step, value)

    def motion_ready(self, k: int, torques: dict) -> bool:
        if self.feed.ready(k + 1):
            return True
        self.runtime.wake.set()  # the waiting thread fetches it
        return False

    def on_step(self, k: int, torques: dict) -> None:
        self.integrate(np.array([torques[d] for d in DRIVES]))
        self.publish_truth()

    # -- real time: physics keeps the wall clock, torques are held as they come
    def run_realtime(self) -> None:
        s = self.runtime
        latest = np.zeros(3)
        drive_processes = runconfig.drive_processes(s.config.run.drives)

        def on_event(kind: str, key: str, payload) -> None:
            if kind == "alive":
                # The drives' tokens also go as the run ends: only a loss during it counts.
                nodes = drive_processes.get(key.rsplit("/", 1)[-1], ())
                if not payload and self.k < self.n_steps:
                    if self.shaft is not None:  # what it wrote before it died, not after
                        take_shaft_torques()
                    # A drive process that died has no power stage left: its torque is off.
                    for node in nodes:
                        latest[node - 1] = 0.0
                        s.count("drives_lost")
                        s.warn("drive gone: its torque is off", node=node, t=round(s.t, 4))
                return
            _take_torques(s, (kind, key, payload), latest, self.limit_nm)

        def take_shaft_torques() -> None:
            for node in NODES:
                try:
                    torque = self.shaft.take_torque(node)
                except ShaftError as exc:
                    s.reject("torque", str(exc), node=node)
                    continue
                if torque is not None:
                    _hold_torque(
                        s, node, torque.tau_nm, latest, self.limit_nm, f"shaft, drive {node}"
                    )

        s.handle_inline(on_event)
        s.watch_liveliness(keys.alive_all(), "alive")
        schedule = RealTimeSchedule(self.h)
        late_steps = 0
        while not s.stop.is_set():
            self.publish_truth()
            if self.k >= self.n_steps:
                break
            if schedule.wait(self.k + 1) > self.h:  # a step that starts late is counted
                late_steps += 1
            with s.exclusive():
                if self.shaft is not None:
                    take_shaft_torques()
                tau = latest.copy()
            self.integrate(tau)
        s.counters["late_steps"] = late_steps

    def save(self) -> int:
        wall = time.perf_counter() - self.wall0
        done = min(self.k, self.n_steps)
        run_dir = self.runtime.config.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.series.save(run_dir / "plant_series.npz", wall_s=wall, steps=done)
        self.runtime.info(
            "finished",
            steps=done,
            wall_s=round(wall, 3),
            real_time_factor=round(done * self.h / wall, 3) if wall > 0 else None,
            late_steps=self.runtime.counters.get("late_steps", 0),
        )
        return 0 if done == self.n_steps else 1


def run(runtime: Runtime) -> int:
    cfg = runtime.config
    plant = PlantRun(runtime)
    if plant.shaft is None:  # else the torques come through it
        runtime.subscribe(keys.drive_torque_all(), "torque", messages.DriveTorque.decode)
        runtime.subscribe(keys.rack_torque_all(), "rack_torque", messages.RackTorque.decode)
    runtime.watch_liveliness(keys.ready_all(), "ready", history=True)
    plant.warm_up()  # subscribed first: what comes meanwhile waits in the queue
    runtime.ready()
    wait_until_ready(
        runtime,
        [s for s in runconfig.service_names(cfg.run.drives) if s != "plant"]
        + (["recorder"] if cfg.run.record else []),
    )
    runtime.info("running", clock=cfg.run.clock, steps=plant.n_steps, rate_hz=1.0 / plant.h)
    runtime.health("running")
    plant.wall0 = time.perf_counter()  # the loop's wall time starts once all are ready
    if cfg.run.clock == "lockstep":
        plant.run_lockstep()
    else:
        plant.run_realtime()
    return plant.save()


def _take_torques(runtime: Runtime, event, latest: np.ndarray, limit_nm: float) -> list:
    """The torques a drive's or a rack's message brings, as ``(node, step, tau_nm)``,
    each also put in ``latest``; none for another event. A torque beyond what a
    drive can apply is not one of its: rejected (counted, logged), as is a message
    of no drive."""
    kind, key, msg = event
    return [
        (node, torque.step, torque.tau_nm)
        for node, torque in drive_torques(runtime, kind, key, msg)
        if _hold_torque(runtime, node, torque.tau_nm, latest, limit_nm, key)
    ]


def _hold_torque(
    runtime: Runtime, node: int, tau_nm: float, latest: np.ndarray, limit_nm: float, came_by: str
) -> bool:
    """Put a drive's torque in ``latest``, if within what a drive can apply; else
    reject it (counted, logged). Whether it was taken."""
    if abs(tau_nm) > limit_nm:
        runtime.reject("torque", f"{tau_nm} N m exceeds the drive's {limit_nm} N m", key=came_by)
        return False
    latest[node - 1] = tau_nm
    return True


def main(argv=None) -> int:
    return service_main("plant", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
