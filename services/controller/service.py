"""The controller as its own process: the CANopen master of the drives and the
STC/HOSMO (or baseline) control law, on real bus protocols only.

It sees what a real controller sees: CAN frames (TPDOs with encoder counts) and
MAVLink bytes from the INS, never the plant's truth. It boots the drives (NMT
start, CiA 402 state machine to Operation enabled), produces SYNC, and sends
the torque in RPDO1. The buses are configuration: ``[can] interface/channel``
and ``[mavlink] url`` (see isp_hil.runtime.runconfig).

Lockstep (``isp_hil.runtime.clock.StepBarrier``): cycle 0 starts (SYNC 0) on the
plant's first clock tick; cycle k runs once every drive's message of step k
(its torque, with the frames it sent in the cycle) and, on the steps the INS
samples, the INS's are in, and those frames and bytes have arrived: control,
RPDOs, telemetry, then SYNC k+1 and, if the INS samples at k+1, its word that
step k+1 is open (``keys.clock_open``: the INS is on no CAN bus). Real time:
SYNC on the absolute 1 kHz schedule (``RealTimeSchedule``), or from the bus's
cyclic task (``[can] sync = "cyclic"``: the kernel's CAN_BCM on SocketCAN), or
from a drive that produces it (``sync = "drive"``), the controller then a SYNC
consumer whose cycles open as SYNC comes; the RPDOs go out once the TPDOs are
in or at the cycle deadline with the last data.
Either way every input is handled on the thread it arrives on
(``Runtime.run_inline``).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from array import array
from collections.abc import Callable

import numpy as np

from bus_schemas import drive_profile, keys, messages
from bus_schemas.mavlink_ins import InsDecoder
from isp_hil.core import quaternion as quat
from isp_hil.core.ins_sample import InsSample
from isp_hil.runtime.clock import RealTimeSchedule, StepBarrier, ins_due_steps, next_tick_of
from isp_hil.runtime.fault_bus import FaultyBus
from isp_hil.runtime.fault_injector import FaultInjector, fault_event_payload
from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.series import SeriesWriter
from isp_hil.runtime.service import Runtime, ServiceError, drive_torques, service_main
from isp_hil.runtime.transport.can_bus import can_burst, close_can_bus, open_can_bus
from isp_hil.runtime.transport.mavlink_link import LinkError, UdpLink, ZenohLink, open_link
from isp_hil.runtime.transport.socket_reader import claim_socket_reader, read_udp_link
from services.controller.canopen_master import ENABLED, FAULT, OPERATION_ENABLED, CanopenMaster
from services.controller.controllers import make_controller
from services.controller.stc import telemetry_values
from services.controller.supervisor import ControlSupervisor

NODES = drive_profile.DRIVE_NODE_IDS
#: The columns of controller_series.npz, one row per control step (record()).
SERIES_COLUMNS = {
    "k": 1,
    "t": 1,
    "active": 1,
    "tau_cmd": 3,
    "s_x": 3,
    "s_y": 3,
    "dq_hat": 3,
    "w_int": 3,
    "rpy_err_meas": 3,
    "cycle_us": 1,
}


#: What the master consumes from each drive (EMCY, TPDO1, TPDO2, SDO answer,
#: heartbeat): COB-ID -> the drive that sent it. A lookup, as the lockstep loop
#: counts every frame.
DRIVE_OF_COB_ID = {
    cob_id(n): n
    for n in NODES
    for cob_id in (
        drive_profile.emcy_id,
        drive_profile.tpdo_id,
        lambda n: drive_profile.tpdo_id(n, 2),
        drive_profile.sdo_tx_id,
        drive_profile.heartbeat_id,
    )
}


def start_mavlink_reader(runtime: Runtime, link) -> threading.Thread | None:
    """Post what the INS link receives to the runtime: a Zenoh link hands its bytes
    over on Zenoh's thread, a UDP link's datagrams come from the process's socket
    reader (with the CAN bus's frames, on a kernel socket bus), any other link gets
    a reader thread."""
    if isinstance(link, ZenohLink):
        link.deliver_to(lambda data: runtime.post(("mavlink", "", data)))
        return None
    if isinstance(link, UdpLink) and read_udp_link(runtime, link):
        return None

    def read() -> None:
        while not runtime.stop.is_set():
            try:
                data = link.read(timeout=0.2)
            except (OSError, ValueError) as exc:
                runtime.count("mavlink_errors")
                runtime.warn("MAVLink read error", error=str(exc))
                time.sleep(0.1)
                continue
            if data:
                runtime.post(("mavlink", "", data))

    thread = threading.Thread(target=read, name="mavlink-reader", daemon=True)
    thread.start()
    return thread


#: Real time: where SYNC falls in the plant's step, as a fraction of the period.
SYNC_PHASE = 0.2


class ControllerService:
    def __init__(self, runtime: Runtime):
        self.runtime = runtime
        cfg = runtime.config
        self.scenario = cfg.scenario()
        self.h = 1.0 / self.scenario.controller.rate_hz
        self.n_steps = int(round(self.scenario.duration_s / self.h))
        #: Real time: SYNC from the bus's cyclic task (CAN_BCM on SocketCAN), not the schedule.
        self.cyclic_sync = cfg.can.sync == "cyclic"
        #: Real time: SYNC comes on the bus (the cyclic task's, or a producing drive's).
        self.bus_sync = cfg.can.sync != "controller"
        # What the master consumes: the drives' frames; and a SYNC it does not time,
        # which opens the cycle (the Zenoh bus's cyclic task is this bus).
        self.bus = open_can_bus(
            runtime,
            [*DRIVE_OF_COB_ID] + ([drive_profile.SYNC_ID] if self.bus_sync else []),
            receive_own=self.cyclic_sync,
            # A Zenoh burst's frames as one event, no can.Message made; but a cyclic
            # SYNC as its message: its timestamp is when it came. A producing drive's
            # SYNC comes first in its burst with its TPDOs, stamped as it is taken.
            data_events=True,
            stamped_ids=(drive_profile.SYNC_ID,) if self.cyclic_sync else (),
        )
        self.injector = FaultInjector(
            load_fault_plan(cfg.run.faults), self.scenario.seed, "controller"
        )
        self.faulty = FaultyBus(self.bus, self.injector)
        self.master = CanopenMaster(self.faulty, NODES, notifier=False)
        # The drives' encoders (0x608F), as commissioning knows them.
        self.master.counts_per_rev = self.scenario.encoder.counts_per_rev
        #: The master's own state of each drive, read every cycle (not copies).
        self.node_states = tuple(self.master.live_state(n) for n in NODES)
        try:
            self.link = open_link(cfg.mavlink.url, session=runtime.session)
        except (ValueError, LinkError) as exc:
            raise ServiceError(f"cannot open the INS link {cfg.mavlink.url}: {exc}") from exc
        self.decoder = InsDecoder()
        #: Over Zenoh each sample is whole packets, parsed on its own (bus_schemas.mavlink_ins).
        self.datagrams = isinstance(self.link, ZenohLink)
        self.supervisor = ControlSupervisor(
            lambda: make_controller(self.scenario.controller),
            self.scenario.controller.kind == "stc-hosmo",
        )
        self.ins = None
        self.drive_parties = tuple(f"drive{n}" for n in NODES)
        self.series = SeriesWriter(cfg.run_dir / "controller_series.f64", SERIES_COLUMNS)
        self.telemetry_key = keys.controller_telemetry()
        self.ins_open_key = keys.clock_open("ins")
        self.deadline_misses = 0
        self.skipped_cycles = 0  # real time: SYNCs not sent, the process being too late
        self.schedule: RealTimeSchedule | None = None
        self.sync_stamps = array("d")  # cyclic SYNC: when each came (the bus's stamps)
        self.faults = 0
        # Real time: the cycle open until its TPDOs are all in or its deadline passes.
        self.awaited: set[int] = set()  # the TPDOs it still waits for
        #: With a drive's SYNC, the TPDOs in while no cycle is open: a process's SYNC
        #: and another's TPDOs come over two Zenoh links, and these can come first.
        self.early: set[int] | None = set() if cfg.can.sync == "drive" else None
        self.open_cycle: tuple[int, float, float] | None = None  # (k, t, start)
        #: The TPDOs each cycle waits for.
        self.tpdos = frozenset(
            f(n)
            for n in NODES
            for f in (drive_profile.tpdo_id, lambda n: drive_profile.tpdo_id(n, 2))
        )

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernels of a cycle now, on a scratch
        supervisor: the law's, not in the cycle where the drives come on, and the joint
        hold's, not in the first cycle whose data are stale (loading it then would hold
        that cycle's RPDOs up for longer than the EDS's RPDO watchdog)."""
        c = self.scenario.controller
        law = ControlSupervisor(lambda: make_controller(c), c.kind == "stc-hosmo")
        zero = np.zeros(3)
        sample = InsSample(0.0, np.array([1.0, 0.0, 0.0, 0.0]), zero, zero, zero, zero)
        law.step(0.0, True, zero, zero, sample, True)
        law.step(self.h, False, zero, zero, sample, True)  # holding
        quat.to_rpy(np.array([1.0, 0.0, 0.0, 0.0]))

    def on_frame(self, msg, t: float) -> None:
        self.master.handle(msg, t)

    def on_mavlink(self, data: bytes) -> int:
        """Decode what the INS link gave; 1 if it held a MAVLink packet that checked
        (the INS's unit of a lockstep step), 0 for garbage, counted and dropped."""
        packets = self.decoder.packets
        for sample in self.decoder.feed(data, datagram=self.datagrams):
            self.ins = sample
        return int(self.decoder.packets > packets)

    def control(self, k: int, t: float) -> None:
        """One control step, through the supervisor: torques from the latest measurements,
        or zero while data are missing or stale."""
        enabled, times, q, dq = True, [], [], []  # one pass over the drives
        for st in self.node_states:
            enabled = enabled and st.state is OPERATION_ENABLED
            t1, t2 = st.last_tpdo1_t, st.last_tpdo2_t
            times.append(None if t1 is None or t2 is None else min(t1, t2))
            q.append(st.position_rad)
            dq.append(st.velocity_rad_s)
        ok, joints_ok = self.supervisor.fresh(t, enabled, times, self.ins)
        q, dq = np.array(q), np.array(dq)
        result = self.supervisor.step(t, ok, q, dq, self.ins, joints_ok)
        if result.event == "on":
            self.runtime.info("drives enabled: control on", t=t)
        elif result.event == "resume":
            self.runtime.info("data back: control law restarted", t=t)
        elif result.event == "law_fault":
            self.runtime.count("law_faults")
            self.runtime.warn("control law gave a non-finite torque: zero, law restarted", t=t)
        elif result.event == "hold":
            self.runtime.warn(
                "stale or missing data: holding torque at zero",
                t=t,
                ins_age_s=None if self.ins is None else t - self.ins.t,
                joint_data_t=times,
            )
        self.master.set_torques(result.tau.tolist())
        self._to_record = (k, t, ok, result.tau, result.out)
        for event in self.injector.take_events():
            self.runtime.publish(keys.fault_event(), fault_event_payload(self.runtime.name, event))

    def record(self, cycle_us: float = float("nan")) -> None:
        """Telemetry of the last control step: published once the RPDOs are out and
        before the next SYNC, so a recording has it in the cycle it belongs to.
        cycle_us: real time, from the cycle's start to its RPDOs sent."""
        k, t, active, tau, out = self._to_record
        values = telemetry_values(tau, out)
        self.runtime.publish(
            self.telemetry_key, messages.ControllerTelemetry.pack(k, t, active, values)
        )
        self.series.append((k, t, float(active), *values[:18], cycle_us))  # SERIES_COLUMNS

    def supervise(self) -> None:
        """Boot the drives: NMT start any drive heard from (boot-up or heartbeat) that
        is not started, and ask every drive for Operation enabled. A drive that
        reboots (a boot-up frame) is started again."""
        enable = False
        for n, st in zip(NODES, self.node_states, strict=True):
            if not st.started and (st.bootups > 0 or st.nmt_state is not None):
                self.master.start_nodes([n])
            if st.state == FAULT and not st.fault_reset:
                # Leave Fault only through the state machine: reset, then enable again.
                self.faults += 1
                self.runtime.warn(
                    "drive in fault: resetting",
                    node=n,
                    emcy=hex(st.last_emcy.code) if st.last_emcy else None,
                )
                self.master.fault_reset([n])
            enable = enable or st.target != ENABLED
        if enable:  # else every drive's target is Operation enabled already
            self.master.enable()

    # -- lockstep -----------------------------------------------------------------
    def run_lockstep(self) -> None:
        s = self.runtime
        self.ins_due = ins_due = ins_due_steps(self.scenario)
        drives = self.drive_parties
        with_ins = (*drives, "ins")
        self.barrier = StepBarrier(
            self.n_steps,
            lambda k: with_ins if ins_due[k] else drives,
            self.on_step,
            ready=self.cycle_arrived,
        )
        self.started = False  # SYNC 0 is out
        #: Frames received from each drive, and MAVLink datagrams, not yet in a finished cycle.
        self.frames = {n: 0 for n in NODES}
        self.mav_datagrams = 0
        s.ready()
        s.run_lockstep(
            self.on_lockstep_event,
            self.barrier,
            describe=lambda: "" if self.started else "the plant's first tick",
        )

    def on_lockstep_event(self, kind: str, key: str, payload) -> None:
        b = self.barrier
        if kind == "can":
            node = DRIVE_OF_COB_ID.get(payload.arbitration_id)
            if node is not None:
                self.frames[node] += 1
            self.on_frame(payload, b.k * self.h)
            b.advance()
        elif kind == "can_data":
            frames = self.frames
            for cob_id, _ in payload:
                node = DRIVE_OF_COB_ID.get(cob_id)
                if node is not None:
                    frames[node] += 1
            self.master.handle_data(payload, b.k * self.h)
            b.advance()
        elif kind in ("torque", "rack_torque"):
            for node, torque in drive_torques(self.runtime, kind, key, payload):
                b.arrive(f"drive{node}", torque.step, torque.frames)
        elif kind == "done":
            who = key.rsplit("/", 1)[-1]
            if who == "ins" or who in self.drive_parties:
                b.arrive(who, payload.step, payload.count)
        elif kind == "mavlink":
            self.mav_datagrams += self.on_mavlink(payload)
            b.advance()
        elif kind == "tick" and not self.started:
            # The plant's first tick says every service is up: cycle 0 starts.
            self.started = True
            self.start_cycle(0)
            self.open_ins_step(0)

    def cycle_arrived(self, k: int, got: dict) -> bool:
        """Every frame and MAVLink datagram the done messages of cycle k announced has
        arrived (on a bus other than the session's, frames may come after the done)."""
        return (
            self.started
            and all(self.frames[n] >= got[f"drive{n}"] for n in NODES)
            and self.mav_datagrams >= got.get("ins", 0)
        )

    def on_step(self, k: int, got: dict) -> None:
        with can_burst(self.bus):  # RPDOs k and SYNC k+1: one Zenoh sample
            self.run_cycle(k, got)
        self.open_ins_step(k + 1)

    def open_ins_step(self, k: int) -> None:
        """Open step k for the INS if it samples then: once SYNC k is out, so its
        sample of step k never goes out before SYNC k. The INS is on no CAN bus; this
        wakes it on its steps only, not at every SYNC."""
        if k < self.n_steps and self.ins_due[k]:
            self.runtime.publish(self.ins_open_key, messages.ClockTick(k, k * self.h).encode())

    def run_cycle(self, k: int, got: dict) -> None:
        for n in NODES:
            self.frames[n] -= got[f"drive{n}"]
        self.mav_datagrams -= got.get("ins", 0)
        t = k * self.h
        self.control(k, t)
        self.master.send_rpdos(t)
        self.record()  # before SYNC k+1: a recording keeps a cycle's telemetry in it
        s = self.runtime
        s.step, s.t = k + 1, t + self.h
        if k + 1 < self.n_steps:
            self.start_cycle(k + 1)
        elif self.scenario.drive.actuation_delay_steps == 0:
            self.master.sync(t + self.h)  # torque on reception: SYNC n ends cycle n-1
        s.health()

    def start_cycle(self, k: int) -> None:
        t = k * self.h
        self.faulty.advance(k, t)
        self.supervise()
        self.master.sync(t)

    # -- real time ----------------------------------------------------------------
    def run_realtime(self) -> None:
        """SYNC on an absolute schedule. A cycle's control runs on the thread that
        brings its last TPDO, as it comes: one thread runs Python per cycle (on two
        cores, handing the GIL to a waiting thread and back cost more than the law).
        A cycle whose TPDOs did not all come runs with what it has at its deadline:
        ``run.cycle_deadline_ms`` after SYNC, by default just before the next SYNC."""
        s = self.runtime
        self.offset = None  # plant time - wall time, from the plant's clock ticks
        s.handle_inline(self.on_realtime_event)
        s.ready()
        # Wait for the plant's clock before starting to cycle.
        while self.offset is None and not s.stop.is_set():
            s.wake.wait(1.0)
            s.health()
        try:
            if self.bus_sync:
                self.cycle_on_bus_sync()
            else:
                # SYNC in step with the plant's steps, a fifth of a period after each
                # as the plant's clock ticks here: the drives sample a fresh truth, and
                # the plant's next step comes after the cycle's frames, not among them.
                start = next_tick_of(self.offset, self.h) + SYNC_PHASE * self.h
                self.schedule = RealTimeSchedule(self.h, start)
                deadline_s = s.config.run.cycle_deadline_ms / 1000.0
                # Kernel sockets (SocketCAN, a UDP INS) are read on this thread,
                # between the cycles it times: one thread runs Python per cycle.
                reader = claim_socket_reader(s)
                self.cycle_realtime(self.schedule, deadline_s, reader and reader.serve)
        finally:
            s.end_inline()  # no cycle closes while the series is saved

    def cycle_realtime(
        self,
        schedule: RealTimeSchedule,
        deadline_s: float,
        idle: Callable[[float], None] | None = None,
    ):
        """SYNC on the schedule; ``idle(until)`` reads the sockets until then, where
        this thread reads them (else it sleeps)."""
        s = self.runtime
        cycle = 0
        while not s.stop.is_set():
            schedule.wait(cycle, idle)
            cycle_start = schedule.start_of(cycle)
            with s.exclusive():
                if s.failure is not None:  # raised by a cycle run on a receiving thread
                    raise s.failure
                self.close_late_cycle()
                t = time.monotonic() + self.offset
                if t >= self.scenario.duration_s:
                    break
                k = int(round(t / self.h))
                self.faulty.advance(k, t)
                self.open(k, t, cycle_start)
                self.master.sync(t)
                # After SYNC, which is on the critical path: what this asks of the
                # drives (NMT start, fault reset, targets) goes with the next frames.
                self.supervise()
            if deadline_s:
                if idle is not None:
                    idle(cycle_start + deadline_s)
                else:
                    time.sleep(max(0.0, cycle_start + deadline_s - time.monotonic()))
                with s.exclusive():
                    self.close_late_cycle()
            cycle, skipped = schedule.next_cycle(cycle)
            self.skipped_cycles += skipped

    def cycle_on_bus_sync(self) -> None:
        """SYNC comes on the bus: from its cyclic task (the kernel's CAN_BCM on
        SocketCAN), which this thread starts and stops, or from a producing drive.
        Each SYNC that comes opens a cycle on the thread it comes on
        (``open_cycle_at_sync``)."""
        s = self.runtime
        if self.cyclic_sync:
            with s.exclusive():
                self.master.start_sync(self.h)
        try:
            while not s.stop.wait(0.05):
                with s.exclusive():
                    if s.failure is not None:  # raised by a cycle run on a receiving thread
                        raise s.failure
                if time.monotonic() + self.offset >= self.scenario.duration_s:
                    break
        finally:
            self.master.stop_sync()

    def open_cycle_at_sync(self, stamp: float) -> None:
        """A SYNC came (at wall time ``stamp``): a cycle still open missed its deadline,
        and the next one opens, with the master's heartbeat when due."""
        self.sync_stamps.append(stamp)
        self.close_late_cycle()
        now = time.monotonic()
        t = now + self.offset
        if t >= self.scenario.duration_s:
            return
        k = int(round(t / self.h))
        self.faulty.advance(k, t)
        self.supervise()
        self.master.send_heartbeat_if_due(t)
        self.open(k, t, now)
        self.close_cycle_if_complete()  # every TPDO came before the SYNC

    def open(self, k: int, t: float, start: float) -> None:
        """Cycle k (plant time t, wall time start) waits for its TPDOs from now on."""
        self.awaited = set(self.tpdos)
        if self.early:  # they answer this SYNC
            self.awaited -= self.early
            self.early = set()
        self.open_cycle = (k, t, start)

    def cyclic_jitter_us(self) -> dict[str, float | None]:
        """p50 and p99 of the bus's SYNCs' period error as they came, us."""
        if len(self.sync_stamps) < 2:
            return {"sync_jitter_p50_us": None, "sync_jitter_p99_us": None}
        e = np.abs(np.diff(self.sync_stamps) - self.h) * 1e6
        return {
            "sync_jitter_p50_us": float(np.percentile(e, 50)),
            "sync_jitter_p99_us": float(np.percentile(e, 99)),
        }

    def close_late_cycle(self) -> None:
        """At the deadline: a cycle still open missed it, and runs with what came."""
        if self.open_cycle is not None:
            self.deadline_misses += 1
            self.close_cycle()

    def close_cycle(self) -> None:
        """The open cycle's control step, RPDOs and telemetry."""
        k, t, cycle_start = self.open_cycle
        self.open_cycle = None
        self.awaited = set()
        self.control(k, t)
        with can_burst(self.bus):  # the cycle's RPDOs: one Zenoh sample
            self.master.send_rpdos(t)
        self.record((time.monotonic() - cycle_start) * 1e6)
        s = self.runtime
        s.step, s.t = k, t
        s.health()

    def answered(self, cob_ids) -> None:
        """Frames in: the TPDOs the open cycle waits for; with a drive's SYNC, the
        cycle's other TPDOs (in already, or no cycle open) answer the next SYNC."""
        awaited, early = self.awaited, self.early
        for cob_id in cob_ids:
            if cob_id in awaited:
                awaited.discard(cob_id)
            elif early is not None and cob_id in self.tpdos:
                early.add(cob_id)
        self.close_cycle_if_complete()

    def close_cycle_if_complete(self) -> None:
        """Close the open cycle once every TPDO it waits for is in."""
        if not self.awaited and self.open_cycle is not None:
            self.close_cycle()

    def on_realtime_event(self, kind: str, key: str, payload) -> None:
        s = self.runtime
        if kind == "can":
            if self.bus_sync and payload.arbitration_id == drive_profile.SYNC_ID:
                if self.offset is not None:
                    self.open_cycle_at_sync(payload.timestamp)
                return
            # A frame that comes while a cycle is open answers its SYNC: stamped with
            # its time, not the last closed cycle's, which after a stall (cycles
            # skipped) would make fresh joint data look stale and hold the law.
            cycle = self.open_cycle
            self.on_frame(payload, s.t if cycle is None else cycle[1])
            if self.awaited or self.early is not None:
                self.answered((payload.arbitration_id,))
        elif kind == "can_data":  # a burst's frames, as (COB-ID, data)
            if self.bus_sync and payload[0][0] == drive_profile.SYNC_ID:
                # A producing drive's burst: its SYNC, then what it sampled at it.
                if self.offset is not None:
                    self.open_cycle_at_sync(time.time())
                payload = payload[1:]
                if not payload:
                    return
            cycle = self.open_cycle
            self.master.handle_data(payload, s.t if cycle is None else cycle[1])
            if self.awaited or self.early is not None:
                self.answered([cob_id for cob_id, _ in payload])
        elif kind == "mavlink":
            self.on_mavlink(payload)
        elif kind == "tick":
            if self.offset is None:
                s.wake.set()  # the plant's clock has started
            self.offset = payload.t - time.monotonic()  # the plant's clock, as of its latest tick

    def save(self) -> None:
        run_dir = self.runtime.config.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        series = self.series.save(run_dir / "controller_series.npz")
        cyc = np.asarray(series["cycle_us"])
        cyc = cyc[np.isfinite(cyc)]
        report = {
            "kind": self.scenario.controller.kind,
            "active_since_s": self.supervisor.active_since,
            "cycles": self.series.rows,
            "deadline_misses": self.deadline_misses,
            "drive_faults": self.faults,
            "holds": self.supervisor.holds,
            "law_faults": self.supervisor.law_faults,
            "faults_injected": self.injector.counts,
            "cycle_p50_us": float(np.percentile(cyc, 50)) if cyc.size else None,
            "cycle_p99_us": float(np.percentile(cyc, 99)) if cyc.size else None,
            "skipped_cycles": self.skipped_cycles,
            **(self.cyclic_jitter_us() if self.bus_sync else {}),
            **(self.schedule.jitter_us() if self.schedule else {}),
            "mavlink": self.decoder.counters(),
            "can": self.master.counters.as_dict(),
        }
        (run_dir / "controller_report.json").write_text(json.dumps(report, indent=2))

    def close(self) -> None:
        self.master.close()
        close_can_bus(self.runtime, self.bus)
        self.link.close()


def run(runtime: Runtime) -> int:
    ctl = ControllerService(runtime)
    runtime.subscribe(keys.clock_tick(), "tick", messages.ClockTick.decode)
    if runtime.config.run.clock == "lockstep":
        runtime.subscribe(keys.clock_done("ins"), "done", messages.StepDone.decode)
        if ctl.scenario.drive.actuation_delay_steps:  # a drive's torque is its done
            runtime.subscribe(keys.drive_torque_all(), "torque", messages.DriveTorque.decode)
            runtime.subscribe(keys.rack_torque_all(), "rack_torque", messages.RackTorque.decode)
        else:  # torque on reception: the drives say done apart from their torque
            for party in ctl.drive_parties:
                runtime.subscribe(keys.clock_done(party), "done", messages.StepDone.decode)
    start_mavlink_reader(runtime, ctl.link)
    ctl.warm_up()  # subscribed first: what comes meanwhile waits in the queue
    try:
        if runtime.config.run.clock == "lockstep":
            ctl.run_lockstep()
        else:
            ctl.run_realtime()
    finally:
        runtime.stop.set()
        ctl.save()
        ctl.close()
    return 0


def main(argv=None) -> int:
    return service_main("controller", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
