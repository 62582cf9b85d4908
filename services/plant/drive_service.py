"""One motor drive as its own process: a CiA 402 node on the CAN bus whose encoder
reads the plant's truth and whose torque acts on the plant.

Lockstep, cycle k: the drive holds SYNC k until it has the plant's truth of
step k, and SYNC k+1 until it is done with cycle k; drives answer in node order
(drive n sends after drive n-1 has said it is done), which makes the frame order
on the bus the same in every run; once the controller has said it is done with
cycle k, the drive tells the plant the torque it applies during step k. Real
time: frames are handled as they come and the torque is published as soon as an
RPDO is actuated. Either way every input is handled on the thread it arrives
on (``Service.run_inline``).
"""

from __future__ import annotations

import json
import sys
import threading
import time

import can
import numpy as np

from bus_schemas import canopen as wire
from bus_schemas import keys, messages
from isp_hil.fault_bus import FaultyBus
from isp_hil.faults import FaultInjector, fault_event_payload, load_fault_plan
from isp_hil.scenario import rng_streams
from isp_hil.service import Service, ServiceError, service_main
from services.plant.cia402 import CiA402Drive
from services.plant.drive_node import DriveNode
from services.sensors.encoder import EncoderModel


def open_can_bus(service: Service, ids: list[int]) -> can.BusABC:
    """The CAN bus of the run config, receiving only the frames with these ids into
    the service's event queue: any python-can interface; the Zenoh one shares the
    service's session and filters in its callback, others get a reader thread."""
    c = service.config.can
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    kwargs = {}
    if c.interface == "zenoh":
        kwargs = {
            "session": service.session,
            "on_receive": lambda msg: service.post(("can", "", msg)),
        }
    try:
        bus = can.Bus(interface=c.interface, channel=c.channel, can_filters=filters, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise ServiceError(f"cannot open CAN bus {c.interface}:{c.channel}: {exc}") from exc
    if c.interface != "zenoh":
        start_can_reader(service, bus)
    return bus


def close_can_bus(service: Service, bus: can.BusABC) -> None:
    """Shut the bus down, keeping what it counted: the frames it sent (for the
    recorder's nothing-lost check) and the payloads on its keys that were no frame."""
    sent = getattr(bus, "sent_frames", None)
    if sent is not None:
        service.published[keys.can_frames(service.config.can.channel)] = sent
    rejected = getattr(bus, "rejected_frames", 0)
    if rejected:
        service.count("rejected_can_payloads", rejected)
    bus.shutdown()


def start_can_reader(service: Service, bus: can.BusABC) -> threading.Thread:
    """A thread that moves received frames into the service's event queue."""

    def read() -> None:
        while not service.stop.is_set():
            try:
                msg = bus.recv(timeout=0.2)
            except can.CanError as exc:
                if service.stop.is_set():
                    return
                service.count("can_errors")
                service.warn("CAN receive error", error=str(exc))
                continue
            if msg is not None:
                service.post(("can", "", msg))

    thread = threading.Thread(target=read, name="can-reader", daemon=True)
    thread.start()
    return thread


class GatedBus:
    """Holds back what the drive node sends until the drive's turn in the cycle."""

    def __init__(self, bus: FaultyBus):
        self.bus = bus
        self.closed = False
        self.held: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.closed:
            self.held.append(msg)
        else:
            self.bus.send(msg, timeout)

    def release(self, cycle: int, t: float) -> int:
        """Send what the cycle holds (after the fault plan); returns the frames sent."""
        n = self.bus.advance(cycle, t)
        for msg in self.held:
            n += self.bus.send(msg)
        self.held.clear()
        return n


class DriveService:
    def __init__(self, service: Service, node_id: int):
        self.service = service
        self.node_id = node_id
        cfg = service.config
        scenario = cfg.scenario()
        self.h = 1.0 / scenario.controller.rate_hz
        self.n_steps = int(round(scenario.duration_s / self.h))
        self.lockstep = cfg.run.clock == "lockstep"
        self.encoder = EncoderModel(
            scenario.encoder, rng_streams(scenario.seed)[f"encoder{node_id}"], joints=1
        )
        # What a drive consumes: NMT, SYNC, its RPDO and SDO requests, the master's heartbeat.
        self.bus = open_can_bus(
            service,
            [
                0x000,
                0x080,
                wire.rpdo_id(node_id),
                wire.sdo_rx_id(node_id),
                wire.heartbeat_id(wire.MASTER_NODE_ID),
            ],
        )
        self.faults = FaultInjector(
            load_fault_plan(cfg.run.faults), scenario.seed, f"drive{node_id}"
        )
        self.faulty = FaultyBus(self.bus, self.faults)
        self.gate = GatedBus(self.faulty)
        self.gate.closed = self.lockstep
        self.node = DriveNode(self.gate, node_id, CiA402Drive(), notifier=False)
        if cfg.run.rpdo_timeout_ms:  # as a commissioning tool would set it
            self.node.node.sdo[wire.OD_RPDO1_COMM][5].raw = cfg.run.rpdo_timeout_ms
        self.truth: dict[int, messages.PlantTruthMsg] = {}
        self.latencies_us: list[float] = []
        self._sync_wall = None

    # -- shared -----------------------------------------------------------------
    def feedback(self, truth: messages.PlantTruthMsg) -> None:
        i = self.node_id - 1
        self.encoder.offset_counts[0] = self.faults.encoder_offset(truth.t, self.node_id)
        self.faults.silent = self.faults.drive_silent(truth.t, self.node_id)
        reading = self.encoder.read(truth.q[i : i + 1], truth.dq[i : i + 1])
        self.node.set_feedback(int(reading.position_counts[0]), int(reading.velocity_cps[0]))

    def publish_faults(self) -> None:
        for event in self.faults.take_events():
            self.service.publish(keys.fault_event(), fault_event_payload(self.service.name, event))

    def publish_torque(self, step: int, t: float) -> None:
        self.service.publish(
            keys.drive_torque(self.node_id),
            messages.DriveTorque(step, t, self.node.torque_nm).encode(),
        )

    # -- lockstep -----------------------------------------------------------------
    def run_lockstep(self) -> None:
        s = self.service
        self.done_prev: set[int] = set()  # steps drive n-1 is done with
        self.master_done: dict[int, int] = {}  # step -> frames the master sent us in it
        self.held: list[can.Message] = []  # frames that wait for the truth of their cycle
        self.k, self.master_frames, self.synced, self.turn_taken = 0, 0, False, False
        self.node.start(0.0)
        s.health("ready")
        s.run_inline(
            self.on_lockstep_event,
            lambda: self.k >= self.n_steps,
            stall_timeout=s.step_timeout,
            describe=lambda: (
                f"truth {self.k in self.truth}, SYNC {self.synced}, "
                f"master done {self.k in self.master_done}"
            ),
        )

    def on_lockstep_event(self, kind: str, key: str, payload) -> None:
        if kind == "truth":
            self.truth[payload.step] = payload
        elif kind == "done_prev":
            self.done_prev.add(payload.step)
        elif kind == "done_master":
            self.master_done[payload.step] = payload.count
        elif kind == "can":
            self.held.append(payload)
        # Work through what this cycle can do now, in order.
        s, held = self.service, self.held
        progress = True
        while progress and self.k < self.n_steps:
            progress = False
            k = self.k
            t = k * self.h
            # SYNC k waits for the truth of step k; SYNC k+1 for the end of cycle k.
            while held and (
                held[0].arbitration_id != 0x080 or (k in self.truth and not self.synced)
            ):
                msg = held.pop(0)
                self.master_frames += 1  # the bus passes only what the master sends us
                if msg.arbitration_id == 0x080:
                    self.feedback(self.truth[k])
                    self.node.tick(t)
                    self.synced = True
                self.node.handle(msg, t)
                progress = True
            if self.synced and not self.turn_taken and (self.node_id == 1 or k in self.done_prev):
                count = self.gate.release(k, t)
                self.publish_faults()
                s.publish(
                    keys.clock_done(f"drive{self.node_id}"), messages.StepDone(k, count).encode()
                )
                self.turn_taken = True
                progress = True
            if self.turn_taken and self.master_done.get(k) == self.master_frames:
                self.publish_torque(k, t)
                self.truth.pop(k, None)
                self.master_done.pop(k)
                self.done_prev.discard(k)
                self.k, self.master_frames, self.synced, self.turn_taken = k + 1, 0, False, False
                s.step, s.t = k + 1, (k + 1) * self.h
                s.health()
                progress = True

    # -- real time ----------------------------------------------------------------
    def run_realtime(self) -> None:
        s = self.service
        self.wall0 = time.monotonic()
        self.node.start(0.0)
        s.health("ready")
        self.last_torque = None
        self.finished = False

        def watchdog() -> None:
            # The monitors must run even when nothing arrives: a drive whose master
            # and plant have gone quiet must still see its RPDO watchdog expire.
            with s.exclusive():
                t = time.monotonic() - self.wall0
                self.node.tick(t)
                self._publish_if_changed(t)

        s.run_inline(self.on_realtime_event, lambda: self.finished, period_s=0.05, on_wake=watchdog)

    def on_realtime_event(self, kind: str, key: str, payload) -> None:
        s = self.service
        t = time.monotonic() - self.wall0
        if kind == "truth":
            self.feedback(payload)
            s.step, s.t = payload.step, payload.t
            if payload.step >= self.n_steps:
                self.finished = True
                s.wake.set()
                return
            # The monitors run on the plant's steps too: a drive whose master has
            # gone quiet (no SYNC, no RPDO) must still see its watchdog expire.
            self.node.tick(t)
        elif kind == "can":
            msg = payload
            if msg.arbitration_id == 0x080:
                self._sync_wall = msg.timestamp
                self.faulty.advance(s.step, s.t)
                self.node.tick(t)
            self.node.handle(msg, t)
            if msg.arbitration_id == wire.rpdo_id(self.node_id) and self._sync_wall:
                self.latencies_us.append((time.time() - self._sync_wall) * 1e6)
                self._sync_wall = None
        self._publish_if_changed(t)
        s.health()

    def _publish_if_changed(self, t: float) -> None:
        if self.node.torque_nm != self.last_torque:
            self.last_torque = self.node.torque_nm
            self.publish_torque(self.service.step, t)

    def latency_report(self) -> dict:
        lat = np.array(self.latencies_us)
        if lat.size == 0:
            return {"node": self.node_id, "samples": 0}
        return {
            "node": self.node_id,
            "samples": int(lat.size),
            "sync_to_torque_p50_us": float(np.percentile(lat, 50)),
            "sync_to_torque_p99_us": float(np.percentile(lat, 99)),
            "sync_to_torque_max_us": float(lat.max()),
        }

    def close(self) -> None:
        self.node.close()
        close_can_bus(self.service, self.bus)


def run(service: Service) -> int:
    node_id = service.args.node_id
    drive = DriveService(service, node_id)
    service.subscribe(keys.plant_truth(), "truth", messages.PlantTruthMsg.decode)
    if drive.lockstep:
        done = messages.StepDone.decode
        if node_id > 1:
            service.subscribe(keys.clock_done(f"drive{node_id - 1}"), "done_prev", done)
        service.subscribe(keys.clock_done(f"controller/drive{node_id}"), "done_master", done)
    try:
        drive.run_lockstep() if drive.lockstep else drive.run_realtime()
    finally:
        service.stop.set()
        drive.close()
        report = drive.latency_report() | {
            "counters": vars(drive.node.counters_snapshot()),
            "faults_injected": drive.faults.counts,
        }
        if drive.faults.counts:
            service.info("faults injected", **drive.faults.counts)
        run_dir = service.config.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / f"drive{node_id}_report.json").write_text(json.dumps(report, default=str))
    return 0


def main(argv=None) -> int:
    return service_main(
        "drive",
        run,
        argv,
        description=__doc__,
        extra_args=lambda p: p.add_argument(
            "--node-id",
            type=int,
            required=True,
            choices=wire.DRIVE_NODE_IDS,
            help="CANopen node id (1..3)",
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
