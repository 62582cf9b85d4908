"""The INS as its own process: samples the vessel motion with the INS error model
and sends standard MAVLink v2 messages on its link (Zenoh, UDP or serial).

Lockstep: at each plant step where a sample is due (200 Hz) it sends it once it
has the truth of the step and its SYNC (so a sample is on the link in the cycle
of its step, never before the controller has finished the cycle before), then
says how many MAVLink datagrams it sent (``StepDone``; 1, or 0 for a sample a
fault dropped): the
controller waits for that on those steps only (``ins_due_steps``). Real time: it
sends as the plant's steps come. Either way on the thread the plant's truth arrives on
(``Service.run_inline``).
"""

from __future__ import annotations

import sys

from bus_schemas import canopen as wire
from bus_schemas import keys, messages
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.faults import FaultInjector, fault_event_payload, load_fault_plan
from isp_hil.scenario import rng_streams
from isp_hil.service import Service, ServiceError, service_main
from isp_hil.transport.mavlink_link import LinkError, open_link
from services.plant.drive_service import close_can_bus, open_can_bus
from services.sensors.ins import InsModel
from services.vessel.service import VesselFeedClient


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


def run(service: Service) -> int:
    cfg = service.config
    scenario = cfg.scenario()
    rate = scenario.controller.rate_hz
    n_steps = int(round(scenario.duration_s * rate))
    model = InsModel(scenario.ins, rng_streams(scenario.seed)["ins"])
    base_attitude_bias = model.attitude_bias.copy()
    faults = FaultInjector(load_fault_plan(cfg.run.faults), scenario.seed, "ins")
    encoder = InsEncoder()
    feed = VesselFeedClient(service.session, rate, stop=service.stop)
    try:
        link = open_link(cfg.mavlink.ins_url, session=service.session)
    except (ValueError, LinkError) as exc:
        raise ServiceError(f"cannot open the INS link {cfg.mavlink.ins_url}: {exc}") from exc
    service.subscribe(keys.plant_truth(), "truth", messages.PlantTruthMsg.decode)
    link_key = (
        keys.mavlink_bytes(cfg.mavlink.ins_url.split(":", 1)[1])
        if (cfg.mavlink.ins_url.startswith("zenoh:"))
        else cfg.mavlink.ins_url
    )
    lockstep = cfg.run.clock == "lockstep"
    backlog: list[messages.PlantTruthMsg] = []  # steps waiting for their motion or SYNC
    syncs = [0]  # lockstep: SYNC frames seen; SYNC k opens cycle k
    bus = open_can_bus(service, [wire.SYNC_ID]) if lockstep else None

    def on_step(tick: messages.PlantTruthMsg) -> None:
        service.step, service.t = tick.step, tick.t
        model.extra_gyro_bias = faults.gyro_bias(tick.t)
        model.attitude_bias = base_attitude_bias + faults.attitude_bias(tick.t)
        due = model.due(tick.t)
        sample = model.sample(feed.at(tick.step, 0)) if due else None
        sent = 0
        if sample is not None and not faults.mavlink_sample(sample.t):
            sample = None
        for event in faults.take_events():
            service.publish(keys.fault_event(), fault_event_payload(service.name, event))
        if sample is not None:
            data = encoder.encode(sample)
            link.write(data)
            sent = 1  # one datagram: the sample's packets in one write
            writes = service.published.get(link_key, 0) + 1
            service.published[link_key] = writes
            service.count("samples")
        if lockstep and due:
            service.publish(keys.clock_done("ins"), messages.StepDone(tick.step, sent).encode())
        service.health()

    def work_through() -> None:
        while backlog and backlog[0].step < n_steps:
            tick = backlog[0]
            if model.due(tick.t):
                if lockstep and syncs[0] <= tick.step:
                    return  # SYNC of the step's cycle not yet out
                if not feed.ready(tick.step):
                    service.wake.set()  # the waiting thread fetches it
                    return
            on_step(backlog.pop(0))

    def on_truth(kind: str, key: str, payload) -> None:
        if kind == "truth":
            backlog.append(payload)
        elif kind == "can" and payload.arbitration_id == wire.SYNC_ID:
            syncs[0] += 1
        work_through()

    def fetch_motion() -> None:  # off the lock: the vessel's reply needs Zenoh's thread
        if backlog:
            feed.at(backlog[0].step, 0)
            with service.exclusive():
                work_through()

    service.health("ready")
    try:
        service.run_inline(
            on_truth,
            lambda: bool(backlog) and backlog[0].step >= n_steps,
            on_wake=fetch_motion,
            stall_timeout=service.step_timeout if lockstep else None,
            describe=lambda: f"after step {service.step}",
        )
    finally:
        link.close()
        if bus is not None:
            close_can_bus(service, bus)
    return 0


def main(argv=None) -> int:
    return service_main("ins", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
