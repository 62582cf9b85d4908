"""The INS as its own process: samples the vessel motion with the INS error model
and sends standard MAVLink v2 messages on its link (Zenoh, UDP or serial).

Lockstep: SYNC k opens step k (the controller sends one SYNC a step, from 0).
At each step where a sample is due (200 Hz) it sends it once that SYNC is out (so
a sample is on the link in the cycle of its step, never before the controller
has finished the cycle before) and the step's vessel motion is in, then says how
many MAVLink datagrams it sent (``StepDone``; 1, or 0 for a sample a fault
dropped): the controller waits for that on those steps only
(``isp_hil.runtime.clock.ins_due_steps``). The INS measures the vessel, not the gimbal:
it needs no plant truth there. Real time: the plant's truth is its clock; it
samples as the plant's steps come. Either way on the thread its clock arrives on
(``Runtime.run_inline``).
"""

from __future__ import annotations

import sys

from bus_schemas import drive_profile, keys, messages
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.fault_injector import FaultInjector, fault_event_payload
from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.service import Runtime, ServiceError, service_main
from isp_hil.runtime.transport.can_bus import close_can_bus, open_can_bus
from isp_hil.runtime.transport.mavlink_link import LinkError, open_link
from isp_hil.runtime.transport.vessel_feed import VesselFeedClient
from services.sensors.ins import InsModel


def run(runtime: Runtime) -> int:
    cfg = runtime.config
    scenario = cfg.scenario()
    rate = scenario.controller.rate_hz
    n_steps = int(round(scenario.duration_s * rate))
    model = InsModel(scenario.ins, rng_streams(scenario.seed)["ins"])
    base_attitude_bias = model.attitude_bias.copy()
    faults = FaultInjector(load_fault_plan(cfg.run.faults), scenario.seed, "ins")
    encoder = InsEncoder()
    feed = VesselFeedClient(runtime.session, rate, stop=runtime.stop)
    try:
        link = open_link(cfg.mavlink.ins_url, session=runtime.session)
    except (ValueError, LinkError) as exc:
        raise ServiceError(f"cannot open the INS link {cfg.mavlink.ins_url}: {exc}") from exc
    link_key = (
        keys.mavlink_bytes(cfg.mavlink.ins_url.split(":", 1)[1])
        if (cfg.mavlink.ins_url.startswith("zenoh:"))
        else cfg.mavlink.ins_url
    )
    lockstep = cfg.run.clock == "lockstep"
    h = 1.0 / rate
    backlog: list[int] = []  # steps opened (lockstep: by SYNC; else by the truth) not yet done
    steps_done = [0]
    syncs = [0]  # lockstep: SYNC frames seen
    if lockstep:
        bus = open_can_bus(runtime, [drive_profile.SYNC_ID])
    else:
        bus = None
        runtime.subscribe(keys.plant_truth(), "truth", messages.PlantTruth.decode)

    biased = bool(faults.plan.of("gyro_bias", "attitude_bias"))  # else the biases stay

    def on_step(step: int) -> None:
        t = step * h
        runtime.step, runtime.t = step, t
        if biased:
            model.extra_gyro_bias = faults.gyro_bias(t)
            model.attitude_bias = base_attitude_bias + faults.attitude_bias(t)
        due = model.due(t)
        sample = model.sample(feed.at(step, 0)) if due else None
        sent = 0
        if sample is not None and not faults.mavlink_sample(sample.t):
            sample = None
        for event in faults.take_events():
            runtime.publish(keys.fault_event(), fault_event_payload(runtime.name, event))
        if sample is not None:
            data = encoder.encode(sample)
            link.write(data)
            sent = 1  # one datagram: the sample's packets in one write
            writes = runtime.published.get(link_key, 0) + 1
            runtime.published[link_key] = writes
            runtime.count("samples")
        if lockstep and due:
            runtime.publish(keys.clock_done("ins"), messages.StepDone(step, sent).encode())
        steps_done[0] += 1
        runtime.health()

    def work_through() -> None:
        while backlog and backlog[0] < n_steps:
            if model.due(backlog[0] * h) and not feed.ready(backlog[0]):
                runtime.wake.set()  # the waiting thread fetches it
                return
            on_step(backlog.pop(0))

    def on_clock(kind: str, key: str, payload) -> None:
        if kind == "truth":
            backlog.append(payload.step)
        elif kind == "can" and payload.arbitration_id == drive_profile.SYNC_ID:
            backlog.append(syncs[0])
            syncs[0] += 1
        work_through()

    def fetch_motion() -> None:  # off the lock: the vessel's reply needs Zenoh's thread
        if backlog:
            feed.at(backlog[0], 0)
            with runtime.exclusive():
                work_through()

    def finished() -> bool:
        # Lockstep: step n - 1 is done (a SYNC n, sent when torque applies on
        # reception, opens no step). Real time: the plant's truth n has come.
        if lockstep:
            return steps_done[0] >= n_steps
        return bool(backlog) and backlog[0] >= n_steps

    runtime.ready()
    try:
        runtime.run_inline(
            on_clock,
            finished,
            on_wake=fetch_motion,
            stall_timeout=runtime.step_timeout if lockstep else None,
            describe=lambda: f"after step {runtime.step}",
        )
    finally:
        link.close()
        if bus is not None:
            close_can_bus(runtime, bus)
    return 0


def main(argv=None) -> int:
    return service_main("ins", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
