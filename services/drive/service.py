"""The motor drives as a process: one CiA 402 node on the CAN bus per joint, whose
encoder reads the plant's truth and whose torque acts on the plant.

One process runs one drive (``--node-id 2``, service ``drive2``) or a rack of
them (``--node-id 1 2 3``, service ``drives``), as a multi-axis drive carries
several CANopen nodes: the rack hears each SYNC and each truth once for all its
nodes, and tells the torques of a step in one message (``RackTorque``). Either
way every node keeps its own object dictionary, encoder, fault injector and
report, so the bus cannot tell the two apart.

CiA 301 synchronous PDOs: at SYNC k a drive applies the torque it received in
cycle k-1 (RPDO1 transmission type 1; 255 applies it on reception), samples its
encoder into TPDO1/TPDO2 and tells the plant the torque of step k.

Lockstep (``isp_hil.runtime.clock.StepBarrier``): step k runs once SYNC k and the
plant's truth of step k are in; the drives answer SYNC k in parallel, each with
its one message of the step (its torque and the frames it sent in the cycle,
``DriveTorque``; a rack's drives' in one ``RackTorque``). Frames that come after
a SYNC wait until that SYNC has been handled. Real time: frames are handled as
they come; with a shaft (``run.shaft``: real time on one host) the encoders read
the plant's newest truth from it as they sample, at SYNC, and the torques go to
the plant through it (isp_hil.runtime.transport.shaft), not Zenoh; each drive
counts the cycles it missed (no RPDO between two SYNCs, CiA 301) and the
SYNC-to-RPDO latency. With ``[can] sync = "drive"`` (real time) the process of
node 1 is the bus's SYNC producer (CiA 301 lets any node be one: object 0x1005
bit 30): SYNC on its absolute schedule (``RealTimeSchedule``), sent in one burst
with the TPDOs its drives sample at it. Either way every input is
handled on the thread it arrives on (``Runtime.run_inline``), a Zenoh burst's
frames as (COB-ID, data) pairs, in order, as their messages would be
(``DriveNode.handle_data``).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import time
from array import array

import can
import numpy as np

from bus_schemas import drive_profile, keys, messages
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.clock import RealTimeSchedule, StepBarrier
from isp_hil.runtime.fault_bus import FaultyBus
from isp_hil.runtime.fault_injector import FaultInjector, fault_event_payload
from isp_hil.runtime.faults import FaultPlan, load_fault_plan
from isp_hil.runtime.runconfig import drive_process_name
from isp_hil.runtime.scenario import Scenario
from isp_hil.runtime.service import Runtime, ServiceError, service_main
from isp_hil.runtime.transport.can_bus import can_burst, close_can_bus, open_can_bus
from isp_hil.runtime.transport.shaft import Shaft, ShaftError
from services.drive.cia402 import CiA402Drive
from services.drive.node import DriveNode
from services.sensors.encoder import EncoderModel

#: The node that produces SYNC with ``[can] sync = "drive"``.
SYNC_PRODUCER_NODE = 1
#: Why a real-time cycle k was missed: SYNC k+1 came with no RPDO since SYNC k; the
#: RPDO came over a period after SYNC k was sent (after SYNC k+1 was due, though it
#: came before it); a period with no SYNC at all (the producer was late by a period).
MISS_CAUSES = ("no_rpdo_by_next_sync", "rpdo_after_next_sync_due", "sync_not_sent")
#: Real time: the drives' monitors (RPDO watchdog, heartbeat) run at least this often
#: when nothing comes (with a shaft, no truth comes either): with no SYNC, an RPDO
#: watchdog then expires at most this late. Not shorter: each wake-up of three drive
#: processes at once costs the other processes' cycles their deadlines.
WATCH_PERIOD_S = 0.05


def consumed_ids(node_id: int) -> tuple[int, ...]:
    """What a drive consumes: NMT, SYNC, its RPDO and SDO requests, the master's
    heartbeat."""
    return (
        drive_profile.NMT_ID,
        drive_profile.SYNC_ID,
        drive_profile.rpdo_id(node_id),
        drive_profile.sdo_rx_id(node_id),
        drive_profile.heartbeat_id(drive_profile.MASTER_NODE_ID),
    )


class DriveAxis:
    """One drive of the process: its CANopen node, encoder and fault injector, on
    the process's bus."""

    def __init__(
        self, runtime: Runtime, node_id: int, bus: can.BusABC, scenario: Scenario, plan: FaultPlan
    ):
        self.runtime = runtime
        self.node_id = node_id
        self.name = f"drive{node_id}"
        cfg = runtime.config
        self.h = 1.0 / scenario.controller.rate_hz
        self.encoder = EncoderModel(
            scenario.encoder, rng_streams(scenario.seed)[f"encoder{node_id}"], joints=1
        )
        self.faults = FaultInjector(plan, scenario.seed, self.name)
        self.faulty = FaultyBus(bus, self.faults)
        self.node = DriveNode(self.faulty, node_id, CiA402Drive(), notifier=False)
        # As a commissioning tool would set them: RPDO1's transmission type and watchdog.
        rpdo1 = self.node.node.sdo[drive_profile.OD_RPDO1_COMM]
        rpdo1[2].raw = scenario.drive.rpdo_transmission_type
        self.node.set_encoder_resolution(scenario.encoder.counts_per_rev)
        if cfg.run.rpdo_timeout_ms:
            rpdo1[5].raw = cfg.run.rpdo_timeout_ms
        self.rpdo_id = drive_profile.rpdo_id(node_id)
        self.index = node_id - 1  # its joint in the plant's truth
        self.planned_faults = bool(plan.faults)
        self.sent_before = 0  # lockstep: frames put on the bus before this cycle's
        self.latencies_us = array("d")  # real time: 8 bytes a cycle, as RealTimeSchedule's
        self.cycles = 0  # real time: SYNC periods while operational
        self.missed_cycles = 0  # ... of which were missed, by each cause:
        self.missed_by_cause = dict.fromkeys(MISS_CAUSES, 0)
        self.sync_wall: float | None = None
        self.rpdo_seen = False

    def feedback(self, truth: messages.TruthJoints | messages.PlantTruth) -> None:
        i = self.index
        if self.planned_faults:
            self.encoder.offset_counts[0] = self.faults.encoder_offset(truth.t, self.node_id)
            self.faults.silent = self.faults.drive_silent(truth.t, self.node_id)
        self.node.set_feedback(*self.encoder.read_joint(truth.q[i], truth.dq[i]))

    def publish_faults(self) -> None:
        for event in self.faults.take_events():
            self.runtime.publish(keys.fault_event(), fault_event_payload(self.name, event))

    def on_sync_realtime(self, msg: can.Message) -> None:
        """CiA 301: a cycle is missed when its RPDO is not in by the next SYNC; SYNCs
        the master never sent (a gap of whole periods) are cycles missed."""
        if self.node.nmt_state == drive_profile.NMT_OPERATIONAL and self.sync_wall is not None:
            periods = max(1, round((msg.timestamp - self.sync_wall) / self.h))
            self.cycles += periods
            self.miss("sync_not_sent", periods - 1)
            self.miss("no_rpdo_by_next_sync", int(not self.rpdo_seen))
        self.rpdo_seen = False
        self.sync_wall = msg.timestamp

    def on_rpdo_realtime(self) -> None:
        if self.rpdo_seen or self.sync_wall is None:
            return
        latency = time.time() - self.sync_wall
        self.latencies_us.append(latency * 1e6)
        self.rpdo_seen = True
        if latency > self.h:  # in after SYNC k+1 was due (which may come late)
            self.miss("rpdo_after_next_sync_due")

    def miss(self, cause: str, cycles: int = 1) -> None:
        self.missed_cycles += cycles
        self.missed_by_cause[cause] += cycles

    def report(self) -> dict:
        lat = np.array(self.latencies_us)
        cycles = {
            "cycles": self.cycles,
            "missed_cycles": self.missed_cycles,
            "missed_by_cause": self.missed_by_cause,
        }
        if lat.size == 0:
            latency = {"samples": 0}
        else:
            latency = {
                "samples": int(lat.size),
                "sync_to_torque_p50_us": float(np.percentile(lat, 50)),
                "sync_to_torque_p99_us": float(np.percentile(lat, 99)),
                "sync_to_torque_max_us": float(lat.max()),
            }
        return {
            "node": self.node_id,
            **cycles,
            **latency,
            "counters": vars(self.node.counters_snapshot()),
            "faults_injected": self.faults.counts,
        }


class DriveService:
    """The drives of one process on one CAN bus, stepped by one clock."""

    def __init__(self, runtime: Runtime, node_ids: list[int]):
        self.runtime = runtime
        cfg = runtime.config
        scenario = cfg.scenario()
        self.h = 1.0 / scenario.controller.rate_hz
        self.n_steps = int(round(scenario.duration_s / self.h))
        self.lockstep = cfg.run.clock == "lockstep"
        ids = sorted({i for n in node_ids for i in consumed_ids(n)})
        # A Zenoh burst's frames as one event, no can.Message made; in real time a
        # burst holding SYNC comes as messages: on_sync_realtime reads its timestamp.
        self.bus = open_can_bus(
            runtime,
            ids,
            data_events=True,
            stamped_ids=() if self.lockstep else (drive_profile.SYNC_ID,),
        )
        plan = load_fault_plan(cfg.run.faults)  # read once for the process's drives
        self.axes = [DriveAxis(runtime, n, self.bus, scenario, plan) for n in node_ids]
        #: The drives a received frame is for: all of them for NMT, SYNC and the
        #: master's heartbeat, its own for an RPDO or SDO request.
        self.consumers: dict[int, list[DriveAxis]] = collections.defaultdict(list)
        for axis in self.axes:
            for i in consumed_ids(axis.node_id):
                self.consumers[i].append(axis)
        #: Torque on reception (255): the torque of step k is the one in effect when
        #: SYNC k+1 comes (after RPDO k), so the plant's step waits for the cycle.
        self.on_reception = scenario.drive.actuation_delay_steps == 0
        #: A rack's drives tell their torques in one message a step (``RackTorque``).
        self.rack_key = keys.rack_torque(runtime.name) if len(self.axes) > 1 else None
        self.encode_rack = messages.RackTorque.encoder(len(self.axes)) if self.rack_key else None
        #: Real time, ``[can] sync = "drive"``: the axis that sends SYNC, on its schedule.
        producing = not self.lockstep and cfg.can.sync == "drive"
        self.sync_producer = next(
            (a for a in self.axes if producing and a.node_id == SYNC_PRODUCER_NODE), None
        )
        self.schedule: RealTimeSchedule | None = None
        try:
            self.shaft = Shaft(cfg.run.shaft) if cfg.run.shaft else None
        except ShaftError as exc:
            raise ServiceError(str(exc)) from exc
        self.finished = False

    def take_truth(self, truth: messages.TruthJoints) -> bool:
        """The plant's truth to every encoder of the process; True once it is the
        last step's: the run has finished."""
        for axis in self.axes:
            axis.feedback(truth)
        s = self.runtime
        s.step, s.t = truth.step, truth.t
        if truth.step >= self.n_steps:
            self.finished = True
            s.wake.set()
            return True
        return False

    def read_shaft(self) -> None:
        """Real time with a shaft: its truth, if new, to the encoders."""
        try:
            truth = self.shaft.take_truth()
        except ShaftError as exc:
            self.runtime.reject("truth", str(exc), shaft=str(self.shaft.path))
            return
        if truth is not None:
            self.take_truth(truth)

    def publish_torques(self, step: int, t: float, frames=None) -> None:
        """The torque of step k of each drive, and the frames each sent in the cycle
        (``frames``, by drive; none in real time): one ``RackTorque`` for a rack, a
        drive's ``DriveTorque`` else."""
        if self.shaft is not None:  # real time on one host: straight to the plant
            for axis in self.axes:
                self.shaft.write_torque(axis.node_id, step, t, axis.node.torque_nm)
            return
        frames = frames or [0] * len(self.axes)
        if self.rack_key is None:
            axis = self.axes[0]
            payload = messages.DriveTorque(step, t, axis.node.torque_nm, frames[0]).encode()
            self.runtime.publish(keys.drive_torque(axis.node_id), payload)
            return
        drives = []  # flat: node id, torque, frames of each drive
        for a, f in zip(self.axes, frames, strict=True):
            drives += (a.node_id, a.node.torque_nm, f)
        self.runtime.publish(self.rack_key, self.encode_rack(step, t, drives))

    def publish_if_changed(self, step: int, t: float) -> None:
        """Real time: the torques, once one of them has changed (zero-order hold)."""
        torques = [axis.node.torque_nm for axis in self.axes]
        if torques != self.last_torques:
            self.last_torques = torques
            self.publish_torques(step, t)

    def handle(self, msg: can.Message, t: float) -> None:
        for axis in self.consumers.get(msg.arbitration_id, ()):
            axis.node.handle(msg, t)

    def handle_pair(self, frame: tuple[int, bytes], t: float) -> None:
        """``handle`` of a frame given as (COB-ID, data), a Zenoh burst's."""
        frames = (frame,)
        for axis in self.consumers.get(frame[0], ()):
            axis.node.handle_data(frames, t)

    # -- lockstep -----------------------------------------------------------------
    def run_lockstep(self) -> None:
        s = self.runtime
        self.held: collections.deque = collections.deque()  # frames from a waiting SYNC on
        self.syncs = 0  # SYNC frames received: the n-th opens cycle n - 1
        self.cycle_t = 0.0  # the time of the cycle the frames now received belong to
        self.barrier = StepBarrier(self.n_steps, lambda k: ("truth", "sync"), self.on_step)
        s.ready()
        # On reception, the last step's torque goes with the master's last SYNC.
        s.run_lockstep(
            self.on_lockstep_event,
            self.barrier,
            after=lambda: not self.on_reception or self.syncs > self.n_steps,
        )

    def on_lockstep_event(self, kind: str, key: str, payload) -> None:
        if kind == "truth":
            self.barrier.arrive("truth", payload.step, payload)
        elif kind == "can":
            self.on_lockstep_frame(payload)
        elif kind == "can_data":  # a burst's frames, as (COB-ID, data)
            for frame in payload:
                cob_id, data = frame
                if cob_id == drive_profile.SYNC_ID or self.held:
                    # Into held as the message on_step takes (lockstep reads no stamp).
                    msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
                    self.on_lockstep_frame(msg)
                else:
                    self.handle_pair(frame, self.cycle_t)

    def on_lockstep_frame(self, msg: can.Message) -> None:
        """A frame as it comes: a SYNC waits for its truth, and so does what comes
        after it; any other frame is handled at once."""
        if msg.arbitration_id == drive_profile.SYNC_ID:
            if self.on_reception and self.syncs and not self.held:
                k = self.syncs - 1  # SYNC k+1 ends cycle k: its torque is the step's
                self.publish_torques(k, k * self.h)
            self.held.append(msg)
            self.syncs += 1
            self.barrier.arrive("sync", self.syncs - 1)
        elif self.held:  # after a SYNC that waits for its truth: after it
            self.held.append(msg)
        else:
            self.handle(msg, self.cycle_t)

    def on_step(self, k: int, inputs: dict) -> None:
        """SYNC k with the truth of step k: each drive samples, applies, answers; then
        the frames that came after SYNC k, up to the next SYNC."""
        s, t = self.runtime, k * self.h
        self.cycle_t = t
        sync, truth = self.held.popleft(), inputs["truth"]
        frames = []  # what each drive sent in the cycle
        with can_burst(self.bus):  # the rack's frames of the cycle: one Zenoh sample
            for axis in self.axes:
                node, faulty = axis.node, axis.faulty
                if k == 0:  # power on in cycle 0, so the master hears the boot-up in a cycle
                    node.start(t)
                faulty.advance(k, t)
                axis.feedback(truth)
                node.sync(sync, t)
                if axis.faults.events:
                    axis.publish_faults()
                sent = faulty.sent
                frames.append(sent - axis.sent_before)
                axis.sent_before = sent
        if self.on_reception:  # the torque comes with SYNC k+1: only done for the master
            for axis, n in zip(self.axes, frames, strict=True):
                s.publish(keys.clock_done(axis.name), messages.StepDone(k, n).encode())
        else:
            self.publish_torques(k, t, frames)
        held = self.held
        while held and held[0].arbitration_id != drive_profile.SYNC_ID:
            self.handle(held.popleft(), t)
        s.step, s.t = k + 1, t + self.h
        s.health()

    # -- real time ----------------------------------------------------------------
    def run_realtime(self) -> None:
        s = self.runtime
        self.wall0 = time.monotonic()
        for axis in self.axes:
            axis.node.start(0.0)
        self.last_torques = None
        self.last_sync_t = -math.inf  # when the last SYNC was handled (t)
        s.ready()

        def watchdog() -> None:
            # The monitors must run even when nothing arrives: a drive whose master
            # and plant have gone quiet must still see its RPDO watchdog expire.
            with s.exclusive():
                if self.shaft is not None:  # the plant's last step ends the run
                    self.read_shaft()
                t = time.monotonic() - self.wall0
                for axis in self.axes:
                    axis.node.advance_to(t)
                self.publish_if_changed(s.step, t)

        if self.sync_producer is None:
            s.run_inline(
                self.on_realtime_event,
                lambda: self.finished,
                period_s=WATCH_PERIOD_S,
                on_wake=watchdog,
            )
        else:
            self.produce_sync(watchdog)

    def produce_sync(self, watchdog) -> None:
        """SYNC on an absolute schedule while the inputs are handled inline; the
        watchdog every ``WATCH_PERIOD_S``, as ``run_inline`` would."""
        s = self.runtime
        self.schedule = schedule = RealTimeSchedule(self.h)
        s.handle_inline(self.on_realtime_event)
        cycle, next_watch = 0, 0.0
        try:
            while True:
                schedule.wait(cycle)
                with s.exclusive():
                    if s.failure is not None:  # raised by a handler on a receiving thread
                        raise s.failure
                    if s.stop.is_set() or self.finished:
                        return
                    self.send_sync()
                now = time.monotonic()
                if now >= next_watch:
                    watchdog()
                    next_watch = now + WATCH_PERIOD_S
                cycle, _ = schedule.next_cycle(cycle)
        finally:
            s.end_inline()

    def send_sync(self) -> None:
        """SYNC on the bus and at once to this process's drives: its TPDOs go out in
        the same burst, right after it."""
        t = time.monotonic() - self.wall0
        sync = can.Message(
            arbitration_id=drive_profile.SYNC_ID, is_extended_id=False, timestamp=time.time()
        )
        with can_burst(self.bus):
            self.sync_producer.faulty.send_frame(drive_profile.SYNC_ID, b"")
            self.on_sync(sync, t)
        self.publish_if_changed(self.runtime.step, t)
        self.runtime.health()

    def on_sync(self, msg: can.Message, t: float) -> None:
        """SYNC at t to every drive of the process: each samples, applies, answers."""
        s = self.runtime
        self.last_sync_t = t
        if self.shaft is not None:  # the encoders sample the plant as it is now
            self.read_shaft()
        for axis in self.axes:
            axis.on_sync_realtime(msg)
            axis.faulty.advance(s.step, s.t)
            axis.node.sync(msg, t)

    def on_realtime_event(self, kind: str, key: str, payload) -> None:
        s = self.runtime
        t = time.monotonic() - self.wall0
        if kind == "truth":
            if self.take_truth(payload):
                return
            # The monitors run on the plant's steps too once SYNCs stop: a drive whose
            # master has gone quiet (no SYNC, no RPDO) must still see its watchdog
            # expire. While SYNCs come, each SYNC steps the drive, as in lockstep.
            if t - self.last_sync_t <= self.h:
                s.health()
                return
            for axis in self.axes:
                axis.node.advance_to(t)
        elif kind == "can":
            msg = payload
            cob_id = msg.arbitration_id
            with can_burst(self.bus):  # the TPDOs a SYNC brings: one Zenoh sample
                if cob_id == drive_profile.SYNC_ID:
                    self.on_sync(msg, t)
                else:
                    for axis in self.consumers.get(cob_id, ()):
                        axis.node.handle(msg, t)
                        if cob_id == axis.rpdo_id:
                            axis.on_rpdo_realtime()
        elif kind == "can_data":  # a burst's frames as (COB-ID, data); no SYNC (stamped_ids)
            with can_burst(self.bus):  # what the drives answer: one Zenoh sample
                for frame in payload:  # in order, each as its message would be
                    cob_id = frame[0]
                    for axis in self.consumers.get(cob_id, ()):
                        axis.node.handle_data((frame,), t)
                        if cob_id == axis.rpdo_id:
                            axis.on_rpdo_realtime()
        # Once an event: the torques a burst's RPDOs set (on reception) in one message.
        self.publish_if_changed(s.step, t)
        s.health()

    def close(self) -> None:
        for axis in self.axes:
            axis.node.close()
        close_can_bus(self.runtime, self.bus)


def run(runtime: Runtime) -> int:
    drives = DriveService(runtime, runtime.args.node_id)
    if drives.shaft is None:  # else the truth comes through it
        runtime.subscribe(keys.plant_truth(), "truth", messages.PlantTruth.decode_joints)
    try:
        drives.run_lockstep() if drives.lockstep else drives.run_realtime()
    finally:
        runtime.stop.set()
        drives.close()
        run_dir = runtime.config.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        for axis in drives.axes:
            report = axis.report()
            if axis is drives.sync_producer and drives.schedule is not None:
                report["sync_producer"] = True
                report.update(drives.schedule.jitter_us())
            if axis.faults.counts:
                runtime.info("faults injected", node=axis.node_id, **axis.faults.counts)
            (run_dir / f"{axis.name}_report.json").write_text(json.dumps(report, default=str))
    return 0


class _NodeIds(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        if len(set(values)) != len(values):
            parser.error(f"{option_string}: a node id given twice: {values}")
        setattr(namespace, self.dest, values)


def main(argv=None) -> int:
    return service_main(
        "drive",
        run,
        argv,
        description=__doc__,
        extra_args=lambda p: p.add_argument(
            "--node-id",
            type=int,
            nargs="+",
            action=_NodeIds,
            required=True,
            choices=drive_profile.DRIVE_NODE_IDS,
            help="CANopen node id (1..3); several: a rack of drives in this process",
        ),
        name_of=lambda args: drive_process_name(args.node_id),
    )


if __name__ == "__main__":
    sys.exit(main())
