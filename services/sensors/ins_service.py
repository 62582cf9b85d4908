"""The INS as its own process: samples the vessel motion with the INS error model
and sends standard MAVLink v2 messages on its link (Zenoh, UDP or serial).

Like a real INS it is not on the drive CAN bus and wakes only to sample (200 Hz).
Lockstep: the controller opens each step the INS samples on
(``isp_hil.runtime.clock.ins_due_steps``; ``keys.clock_open("ins")``) once the
burst with that step's SYNC has left, so a sample is on the link in the cycle of
its step, never before the controller has finished the cycle before. Once the
step's vessel motion is in, the INS sends the sample and says how many MAVLink
datagrams it sent (``StepDone``; 1, or 0 for a sample a fault dropped): the
controller waits for that on those steps. Real time: its own schedule at its own
period (``RealTimeSchedule``) on the plant's clock (the offset of its
``keys.clock_tick``); each period it samples the vessel motion of the step the
plant is at. The INS measures the vessel, not the gimbal: it needs no plant truth.
Its inputs are handled on the thread they arrive on (``Runtime.run_inline``); the
vessel's motion is fetched off Zenoh's thread, whose reply it needs.
"""

from __future__ import annotations

import copy
import sys
import time
from collections.abc import Callable

from bus_schemas import keys, messages
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.clock import RealTimeSchedule, ins_due_steps
from isp_hil.runtime.fault_injector import FaultInjector, fault_event_payload
from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.service import Runtime, ServiceError, service_main
from isp_hil.runtime.transport.mavlink_link import LinkError, open_link
from isp_hil.runtime.transport.vessel_feed import VesselFeedClient
from services.sensors.ins import InsModel


def run(runtime: Runtime) -> int:
    cfg = runtime.config
    scenario = cfg.scenario()
    rate = scenario.controller.rate_hz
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
    h = 1.0 / rate
    biased = bool(faults.plan.of("gyro_bias", "attitude_bias"))  # else the biases stay

    def sample_step(step: int) -> int:
        """The sample of step ``step``'s vessel motion, with its faults, on the link;
        the datagrams sent (1, or 0 for a sample a fault dropped)."""
        t = step * h
        runtime.step, runtime.t = step, t
        if biased:
            model.extra_gyro_bias = faults.gyro_bias(t)
            model.attitude_bias = base_attitude_bias + faults.attitude_bias(t)
        sample = model.sample_now(feed.at(step, 0))
        kept = faults.mavlink_sample(sample.t)
        for event in faults.take_events():
            runtime.publish(keys.fault_event(), fault_event_payload(runtime.name, event))
        if not kept:
            return 0
        link.write(encoder.encode(sample))
        runtime.published[link_key] = runtime.published.get(link_key, 0) + 1
        runtime.count("samples")
        return 1  # one datagram: the sample's packets in one write

    lockstep = cfg.run.clock == "lockstep"
    # A first sample on a copy of the model, before it says it is ready: else loading
    # its compiled kernels and the vessel's first motion make a real-time run's first
    # sample late, while the plant's clock runs and the controller, which waits for a
    # fresh INS, holds the torque at zero (README, Known limits, session 17).
    copy.deepcopy(model).sample_now(feed.at(0, 0))
    # Its clock, subscribed before it says it is ready: the plant starts then.
    if lockstep:
        runtime.subscribe(keys.clock_open("ins"), "open", messages.ClockTick.decode)
    else:
        runtime.subscribe(keys.clock_tick(), "tick", messages.ClockTick.decode)
    runtime.ready()
    try:
        if lockstep:
            run_lockstep(runtime, scenario, feed, sample_step)
        else:
            run_realtime(runtime, scenario, feed, sample_step)
    finally:
        link.close()
    return 0


def run_lockstep(
    runtime: Runtime, scenario, feed: VesselFeedClient, sample_step: Callable[[int], int]
) -> None:
    """Each step the controller opens, in order, sampled once its motion is in."""
    due_steps = [k for k, due in enumerate(ins_due_steps(scenario)) if due]
    backlog: list[int] = []  # steps opened, not yet sampled
    opened, done = [0], [0]  # of due_steps

    def work_through() -> None:
        while backlog:
            if not feed.ready(backlog[0]):
                runtime.wake.set()  # the waiting thread fetches it
                return
            step = backlog.pop(0)
            sent = sample_step(step)
            runtime.publish(keys.clock_done("ins"), messages.StepDone(step, sent).encode())
            done[0] += 1
            runtime.health()

    def on_open(kind: str, key: str, tick: messages.ClockTick) -> None:
        runtime.count("clock_inputs")
        i = opened[0]
        expected = due_steps[i] if i < len(due_steps) else None
        if tick.step != expected:  # not the controller's, or a step seen before
            runtime.reject("open", "a step opened out of order", step=tick.step, expected=expected)
            return
        opened[0] = i + 1
        backlog.append(tick.step)
        work_through()

    def fetch_motion() -> None:  # off the lock: the vessel's reply needs Zenoh's thread
        if backlog:
            feed.at(backlog[0], 0)
            with runtime.exclusive():
                work_through()

    runtime.run_inline(
        on_open,
        # Its last sampling step is done: nothing after it opens one (nor SYNC n).
        lambda: done[0] >= len(due_steps),
        on_wake=fetch_motion,
        stall_timeout=runtime.step_timeout,
        describe=lambda: f"after step {runtime.step}",
    )


def run_realtime(
    runtime: Runtime, scenario, feed: VesselFeedClient, sample_step: Callable[[int], int]
) -> None:
    """A sample each INS period on this thread, of the step the plant's clock is at,
    until the run's duration."""
    rate = scenario.controller.rate_hz
    h, n_steps = 1.0 / rate, int(round(scenario.duration_s * rate))
    offset: list[float | None] = [None]  # plant time - monotonic time, as of its latest tick

    def on_tick(kind: str, key: str, tick: messages.ClockTick) -> None:
        runtime.count("clock_inputs")
        if offset[0] is None:
            runtime.wake.set()  # the plant's clock has started
        offset[0] = tick.t - time.monotonic()

    runtime.handle_inline(on_tick)
    try:
        while offset[0] is None and not runtime.stop.is_set():
            runtime.wake.wait(1.0)
            runtime.health()
        schedule = RealTimeSchedule(1.0 / scenario.ins.rate_hz)
        period, last = 0, -1
        while not runtime.stop.is_set():
            schedule.wait(period)
            k = int(round((time.monotonic() + offset[0]) / h))
            if k >= n_steps:  # the run's duration
                break
            if k > last:  # else sampled already: the plant's clock stood still
                last = k
                feed.at(k, 0)  # off the lock: the vessel's reply needs Zenoh's thread
                with runtime.exclusive():
                    if runtime.failure is not None:
                        raise runtime.failure
                    sample_step(k)
                    runtime.health()
            period, skipped = schedule.next_cycle(period)
            if skipped:
                runtime.count("skipped_periods", skipped)
    finally:
        runtime.end_inline()


def main(argv=None) -> int:
    return service_main("ins", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
