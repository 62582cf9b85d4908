"""The plant service: the ISP's dynamics on the moving base; it owns simulated time.

Lockstep: for each step it publishes its truth (and every 100 steps its clock
tick), waits for the torque of every drive for that step, then integrates. Real time: it integrates
at the wall-clock rate with the latest torque of each drive (zero-order hold),
and counts the steps it could not finish in time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from bus_schemas import keys, messages
from isp_hil.runconfig import SERVICES
from isp_hil.service import Service, ServiceError, service_main
from isp_hil.sim import TrueErrors, initial_joints
from services.plant.model import Plant
from services.vessel.service import VesselFeedClient

NODES = (1, 2, 3)
READY_TIMEOUT_S = 300.0  # slow machines (an emulated VM) start seven Pythons slowly
MAX_LAG_S = 0.05


def wait_until_ready(service: Service, names) -> None:
    """Block until every named service has published a health other than 'starting'."""
    waiting = set(names)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while waiting:
        event = service.next_event(max(0.0, deadline - time.monotonic()))
        if event is None:
            raise ServiceError(
                f"services not ready after {READY_TIMEOUT_S:.0f} s: {', '.join(sorted(waiting))}"
            )
        kind, _, health = event
        if kind == "stop":
            raise ServiceError("stopped while waiting for the other services")
        if kind == "health":
            if health["state"] in ("ready", "running"):
                waiting.discard(health["service"])
        else:
            service.events.put(event)  # keep torques for later


def run(service: Service) -> int:
    cfg = service.config
    scenario = cfg.scenario()
    c = scenario.controller
    h = 1.0 / c.rate_hz
    n_steps = int(round(scenario.duration_s / h))
    feed = VesselFeedClient(service.session, c.rate_hz)
    plant = Plant(
        initial_joints(scenario, feed.at(0, 0)),
        scenario.plant.friction,
        scenario.plant.torque_limit_nm,
        scenario.plant.friction_enabled,
    )
    truth_errors = TrueErrors(scenario)
    # A drive saturates at its maximum torque; 1 % above it, for the per-mille rounding.
    limit_nm = 1.01 * scenario.plant.torque_limit_nm
    service.subscribe(keys.drive_torque_all(), "torque", messages.DriveTorque.decode)
    service.subscribe(keys.health_all(), "health", messages.decode_health)
    service.health("ready")
    wait_until_ready(
        service, [s for s in SERVICES if s != "plant"] + (["recorder"] if cfg.run.record else [])
    )
    lockstep = cfg.run.clock == "lockstep"
    service.info("running", clock=cfg.run.clock, steps=n_steps, rate_hz=c.rate_hz)
    service.health("running")

    series = {name: np.zeros((n_steps, 3)) for name in ("q", "dq", "tau", "rpy_err", "s_y")}
    series["t"] = np.arange(n_steps) * h
    pending: dict[int, dict[int, float]] = {}  # lockstep: step -> node -> torque
    latest = np.zeros(3)
    tau = np.zeros(3)
    wall0 = time.perf_counter()
    late_steps = 0
    next_progress = 5.0
    for k in range(n_steps + 1):
        if service.stop.is_set():
            break
        t = k * h
        base = feed.at(k, 0)
        s = plant.state
        rpy_err, s_y = truth_errors.evaluate(t, s.q, s.dq, base)
        service.step, service.t = k, t
        service.publish(
            keys.plant_truth(), messages.PlantTruthMsg(k, t, s.q, s.dq, tau, rpy_err).encode()
        )
        if k % messages.TICK_EVERY_STEPS == 0:
            service.publish(keys.clock_tick(), messages.ClockTick(k, t).encode())
        if k == n_steps:
            break
        if lockstep:
            tau = _wait_torques(service, pending, k, cfg.run.step_timeout_s, limit_nm)
        else:
            # Real time: physics keeps the wall clock; a step that starts late is counted.
            deadline = wall0 + (k + 1) * h
            while True:
                event = service.next_event(max(0.0, deadline - time.perf_counter()))
                if event is None:
                    break
                _take_torque(service, event, latest, limit_nm)
                if time.perf_counter() >= deadline:
                    break
            lag = time.perf_counter() - deadline
            if lag > h:
                late_steps += 1
                if lag > MAX_LAG_S:  # hopelessly behind: let time slip, do not burst
                    wall0 += lag
            tau = latest.copy()
        for name, value in (
            ("q", s.q),
            ("dq", s.dq),
            ("tau", tau),
            ("rpy_err", rpy_err),
            ("s_y", s_y),
        ):
            series[name][k] = value
        plant.step(h, tau, base, feed.at(k, 1), feed.at(k + 1, 0))
        service.health()
        if t >= next_progress:
            service.info(
                "progress",
                t=round(t, 3),
                real_time_factor=round(t / (time.perf_counter() - wall0), 3),
            )
            next_progress += 5.0
    wall = time.perf_counter() - wall0
    service.counters["late_steps"] = late_steps
    done = min(k, n_steps)
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        cfg.run_dir / "plant_series.npz",
        wall_s=wall,
        steps=done,
        **{k_: v[:done] if v.ndim else v for k_, v in series.items()},
    )
    service.info(
        "finished",
        steps=done,
        wall_s=round(wall, 3),
        real_time_factor=round(done * h / wall, 3) if wall > 0 else None,
        late_steps=late_steps,
    )
    return 0 if done == n_steps else 1


def _take_torque(
    service: Service, event, latest: np.ndarray, limit_nm: float
) -> tuple[int, int, float] | None:
    kind, key, msg = event
    if kind != "torque":
        return None
    try:
        node = keys.node_of_drive_key(key)
    except ValueError as exc:
        service.reject("torque", str(exc), key=key)
        return None
    if node not in NODES:
        service.reject("torque", f"no drive {node}", key=key)
        return None
    if abs(msg.tau_nm) > limit_nm:  # more than the drive can apply: not a torque of its
        service.reject("torque", f"{msg.tau_nm} N m exceeds the drive's {limit_nm} N m", key=key)
        return None
    latest[node - 1] = msg.tau_nm
    return node, msg.step, msg.tau_nm


def _wait_torques(
    service: Service, pending: dict, k: int, timeout: float, limit_nm: float
) -> np.ndarray:
    scratch = np.zeros(3)
    while len(pending.get(k, {})) < len(NODES):
        event = service.next_event(timeout)
        if event is None:
            missing = sorted(set(NODES) - set(pending.get(k, {})))
            raise ServiceError(
                f"lockstep stalled at step {k}: no torque from drive(s) "
                f"{missing} within {timeout:g} s"
            )
        if event[0] == "stop":
            raise ServiceError("stopped")
        got = _take_torque(service, event, scratch, limit_nm)
        if got is not None:
            node, step, value = got
            pending.setdefault(step, {})[node] = value
    values = pending.pop(k)
    return np.array([values[n] for n in NODES])


def main(argv=None) -> int:
    return service_main("plant", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
