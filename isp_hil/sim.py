"""The embedded run: every model in one process, no bus.

The same model, sensor and controller code as the services, with the drives'
torque quantization and their one-SYNC actuation delay, so an embedded run and
a lockstep distributed run of one scenario and seed agree.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from dataclasses import dataclass

import numpy as np

from bus_schemas.mavlink_ins import InsDecoder, InsEncoder
from isp_hil import quaternion as quat
from isp_hil.faults import FaultInjector, FaultPlan
from isp_hil.scenario import Scenario, rng_streams
from isp_hil.truth import TrueErrors
from services.controller.controllers import make_controller
from services.controller.nominal import camera_in_base, joints_for_orientation
from services.controller.reference import reference_at
from services.controller.supervisor import ControlSupervisor
from services.plant.model import Plant
from services.sensors.encoder import EncoderModel
from services.sensors.ins import InsModel
from services.vessel.model import VesselModel
from services.vessel.motion import BaseMotion

CHUNK_S = 1.0  # vessel motion is evaluated ahead in chunks of this length
NODES = (1, 2, 3)
# PDO layouts of bus_schemas/cia402_drive.eds, as the drives put them on the wire.
TPDO1 = struct.Struct("<Hi")  # statusword, position actual (counts)
TPDO2 = struct.Struct("<ih")  # velocity actual (counts/s), torque actual (per mille)
RPDO1 = struct.Struct("<Hh")  # controlword, target torque (per mille)


def initial_joints(scenario: Scenario, base: BaseMotion) -> np.ndarray:
    """Joint angles pointing the camera at the target at t = 0, then offset by the
    scenario's pointing error, split equally over pan and tilt."""
    q = np.zeros(3)
    for _ in range(3):  # the camera position depends weakly on q
        R_0c, p_0c = camera_in_base(q)
        ref = reference_at(0.0, scenario.controller.target, base.p + base.R @ p_0c, base.v, base.a)
        q = joints_for_orientation(base.R.T @ ref.R)
    offset = math.radians(scenario.initial.pointing_offset_deg) / math.sqrt(2.0)
    return q + np.array([offset, offset, 0.0])


class VesselFeed:
    """The vessel motion at the step boundaries and midpoints, computed a chunk ahead."""

    def __init__(self, model: VesselModel, h: float):
        self.model = model
        self.h = h
        self._start = 0
        self._motions: list[BaseMotion] = []
        self._per_chunk = max(1, int(round(CHUNK_S / h)))

    def at(self, k: int, half: int) -> BaseMotion:
        """Motion at t = (k + half / 2) h."""
        i = 2 * (k - self._start) + half
        if i >= len(self._motions):
            self._start = k
            times = (k + 0.5 * np.arange(2 * self._per_chunk + 1)) * self.h
            self._motions = self.model.evaluate_many(times)
            i = half
        return self._motions[i]


class EmbeddedBuses:
    """What the CAN bus and the INS link do to the data in an embedded run, with the
    same fault plan, the same per-service random streams and the same frame order
    as the distributed run: SYNC from the controller, then per drive TPDO1
    (statusword + position) and TPDO2 (velocity + torque), then RPDO1 per drive.
    Frames are encoded as on the wire, so a corrupted byte corrupts the value.
    Not modelled here: heartbeats, NMT and a corrupted statusword (the drives stay
    enabled)."""

    def __init__(self, plan: FaultPlan, seed: int):
        self.drives = {n: FaultInjector(plan, seed, f"drive{n}") for n in NODES}
        self.controller = FaultInjector(plan, seed, "controller")
        self.ins = FaultInjector(plan, seed, "ins")
        self.joint_q = np.zeros(3)
        self.joint_dq = np.zeros(3)
        self._tpdo1: list[float | None] = [None] * 3  # time of each drive's last TPDO1
        self._tpdo2: list[float | None] = [None] * 3
        self.torque = np.zeros(3)
        self._late: list[tuple[int, int, bytes]] = []  # (cycle due, cob_id, data)
        #: Called with (t, cob_id, data) for every frame that goes on the bus (recording).
        self.on_frame = None
        self.fault_counts: dict[str, int] = {}

    def _deliver(self, k: int, cob_id: int, data: bytes, t: float, enc: EncoderModel | None):
        node = cob_id & 0x7F
        i = node - 1
        if 0x180 < cob_id <= 0x183:
            _, pos = TPDO1.unpack(data)
            self.joint_q[i] = pos * enc.rad_per_count
            self._tpdo1[i] = t
        elif 0x280 < cob_id <= 0x283:
            vel, _ = TPDO2.unpack(data)
            self.joint_dq[i] = vel * enc.rad_per_count
            self._tpdo2[i] = t
        elif 0x200 < cob_id <= 0x203:
            _, permille = RPDO1.unpack(data)
            self.torque[i] = permille * self.rated / 1000.0

    def _offer(self, inj: FaultInjector, k: int, t: float, cob_id: int, data: bytes, enc=None):
        for c, d, delay in inj.can_frame(t, cob_id, data):
            if delay:
                self._late.append((k + delay, c, d))
            else:
                self._on_bus(t, c, d)
                self._deliver(k, c, d, t, enc)

    def _on_bus(self, t: float, cob_id: int, data: bytes) -> None:
        if self.on_frame is not None:
            self.on_frame(t, cob_id, data)

    def cycle(
        self, k: int, t: float, encoders: list[EncoderModel], q: np.ndarray, dq: np.ndarray
    ) -> None:
        """SYNC and the TPDOs of cycle k: updates the measurements the controller has."""
        for _, c, d in [x for x in self._late if x[0] <= k]:
            self._on_bus(t, c, d)
            self._deliver(k, c, d, t, encoders[(c & 0x7F) - 1])
        self._late = [x for x in self._late if x[0] > k]
        syncs = self.controller.can_frame(t, 0x080, b"")
        for c, d, _ in syncs:
            self._on_bus(t, c, d)
        if not syncs:
            return
        for n, enc in zip(NODES, encoders, strict=True):
            inj = self.drives[n]
            inj.silent = inj.drive_silent(t, n)
            enc.offset_counts[0] = inj.encoder_offset(t, n)
            r = enc.read(q[n - 1 : n], dq[n - 1 : n])
            pos, vel = int(r.position_counts[0]), int(r.velocity_cps[0])
            self._offer(inj, k, t, 0x180 + n, TPDO1.pack(0x1637, _i32(pos)), enc)
            self._offer(inj, k, t, 0x280 + n, TPDO2.pack(_i32(vel), 0), enc)

    @property
    def joint_t(self) -> list[float | None]:
        """Per joint, the age of its older TPDO, as the master judges freshness."""
        return [
            None if a is None or b is None else min(a, b)
            for a, b in zip(self._tpdo1, self._tpdo2, strict=True)
        ]

    def command(self, k: int, t: float, tau_cmd: np.ndarray) -> np.ndarray:
        """The RPDOs of cycle k; returns the torque each drive applies from now."""
        for n in NODES:
            permille = int(np.clip(np.rint(tau_cmd[n - 1] / self.rated * 1000.0), -32768, 32767))
            self._offer(self.controller, k, t, 0x200 + n, RPDO1.pack(0x000F, permille))
        return np.clip(self.torque.copy(), -self.limit, self.limit)

    def counts(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for inj in [*self.drives.values(), self.controller, self.ins]:
            for key, v in inj.counts.items():
                total[key] = total.get(key, 0) + v
        return total


def _i32(x: int) -> int:
    return max(-(2**31), min(2**31 - 1, x))


class Recording:
    """The embedded run's samples, as the services would publish them."""

    def __init__(self, recorder, buses: EmbeddedBuses):
        from bus_schemas import can_frame, keys, messages
        from isp_hil.faults import fault_event_payload

        self.recorder, self.keys, self.messages = recorder, keys, messages
        self.can_key = keys.can_frames("can0")
        self.fault_event_payload = fault_event_payload
        self.buses = buses

        def on_frame(t, cob_id, data):
            msg = _CanMessage(cob_id, data)
            self.write(t, self.can_key, can_frame.encode(msg, timestamp=t))

        buses.on_frame = on_frame

    def write(self, t: float, key: str, payload: bytes) -> None:
        self.recorder.write(key, payload, int(round(t * 1e9)))

    def step(self, k, t, state, tau, rpy_err, active, result) -> None:
        m, keys = self.messages, self.keys
        self.write(
            t,
            keys.plant_truth(),
            m.PlantTruthMsg(k, t, state.q, state.dq, self._tau, rpy_err).encode(),
        )
        if k % m.TICK_EVERY_STEPS == 0:
            self.write(t, keys.clock_tick(), m.ClockTick(k, t).encode())
        self.write(
            t,
            keys.controller_telemetry(),
            m.ControllerTelemetry.from_output(
                k, t, active, result.tau, result.out, quat.to_rpy
            ).encode(),
        )
        for n in NODES:
            self.write(t, keys.drive_torque(n), m.DriveTorque(k, t, float(tau[n - 1])).encode())
        for inj in [*self.buses.drives.values(), self.buses.controller, self.buses.ins]:
            for event in inj.take_events():
                self.write(t, keys.fault_event(), self.fault_event_payload("sim", event))
        self._tau = tau

    _tau = np.zeros(3)


class _CanMessage:
    """The attributes of a can.Message that can_frame.encode reads."""

    is_extended_id = is_remote_frame = is_error_frame = is_fd = False
    bitrate_switch = error_state_indicator = False

    def __init__(self, cob_id: int, data: bytes):
        self.arbitration_id, self.data, self.dlc = cob_id, data, len(data)


@dataclass
class RunResult:
    scenario: Scenario
    series: dict[str, np.ndarray]
    metrics: dict
    wall_s: float


def run(
    scenario: Scenario,
    progress: bool = True,
    stream=sys.stderr,
    faults: FaultPlan | None = None,
    recorder=None,
) -> RunResult:
    """The embedded run. ``recorder`` (an isp_hil.recording.McapRecorder) gets the
    samples the services would publish, on the same keys: CAN frames, MAVLink
    bytes, plant truth, clock, drive torques, controller telemetry, fault events."""
    from isp_hil.metrics import compute_metrics

    scenario.validate()
    c = scenario.controller
    h = 1.0 / c.rate_hz
    n = int(round(scenario.duration_s / h))
    rngs = rng_streams(scenario.seed)
    vessel = VesselFeed(VesselModel(scenario.vessel, rngs["vessel"]), h)
    ins = InsModel(scenario.ins, rngs["ins"])
    # One encoder per drive, each with its own stream, as the drive services have.
    encoders = [EncoderModel(scenario.encoder, rngs[f"encoder{n}"], joints=1) for n in (1, 2, 3)]
    base0 = vessel.at(0, 0)
    plant = Plant(
        initial_joints(scenario, base0),
        scenario.plant.friction,
        scenario.plant.torque_limit_nm,
        scenario.plant.friction_enabled,
    )
    observer = c.kind == "stc-hosmo"
    supervisor = ControlSupervisor(lambda: make_controller(c), observer)
    truth_errors = TrueErrors(scenario)
    buses = EmbeddedBuses(faults or FaultPlan(), scenario.seed)
    buses.rated = scenario.drive.rated_torque_nm
    buses.limit = scenario.plant.torque_limit_nm
    base_attitude_bias = ins.attitude_bias.copy()
    pending = [np.zeros(3)] * c.actuation_delay_steps
    rec = Recording(recorder, buses) if recorder is not None else None
    ins_encoder, ins_decoder = InsEncoder(), InsDecoder()
    sliding = c.kind in ("stc", "stc-hosmo")

    cols = {
        "t": 1,
        "q": 3,
        "dq": 3,
        "tau": 3,
        "tau_cmd": 3,
        "rpy_err": 3,
        "rpy_err_meas": 3,
        "s_x": 3,
        "s_y": 3,
        "s_x_meas": 3,
        "s_y_meas": 3,
        "dq_err": 3,
    }
    series = {k: np.full((n, w), np.nan) if w > 1 else np.zeros(n) for k, w in cols.items()}
    latest_ins = None
    wall0 = time.perf_counter()
    next_report = 5.0
    for k in range(n):
        t = k * h
        base = vessel.at(k, 0)
        state = plant.state
        ins.extra_gyro_bias = buses.ins.gyro_bias(t)
        ins.attitude_bias = base_attitude_bias + buses.ins.attitude_bias(t)
        sample = ins.sample(base)
        if sample is not None and buses.ins.mavlink_sample(sample.t):
            # Through the MAVLink wire (float32 fields), as the controller service gets it.
            data = ins_encoder.encode(sample)
            latest_ins = ins_decoder.feed(data)[-1]
            if rec:
                rec.write(t, rec.keys.mavlink_bytes("ins"), data)
        buses.cycle(k, t, encoders, state.q, state.dq)
        ok = supervisor.ok(t, True, buses.joint_t, latest_ins)
        joints_ok = supervisor.joints_ok(t, True, buses.joint_t)
        result = supervisor.step(
            t, ok, buses.joint_q.copy(), buses.joint_dq.copy(), latest_ins, joints_ok
        )
        out = result.out
        tau_cmd = buses.command(k, t, result.tau)
        pending.append(tau_cmd)
        tau = pending.pop(0)
        rpy_err, s_y_true = truth_errors.evaluate(t, state.q, state.dq, base)
        if rec:
            rec.step(k, t, state, tau, rpy_err, ok, result)
        series["t"][k] = t
        series["q"][k] = state.q
        series["dq"][k] = state.dq
        series["tau"][k] = tau
        series["tau_cmd"][k] = tau_cmd
        series["rpy_err"][k] = rpy_err
        if out is not None:
            series["rpy_err_meas"][k] = quat.to_rpy(out.e)
        if sliding and out is not None:
            series["s_x"][k] = state.dq - out.w_int
            series["s_y"][k] = s_y_true
            series["s_x_meas"][k] = out.s_x
            series["s_y_meas"][k] = out.s_y
        if observer and out is not None:
            series["dq_err"][k] = state.dq - out.dq_hat
        plant.step(h, tau, base, vessel.at(k, 1), vessel.at(k + 1, 0))
        if progress and t >= next_report:
            rate = t / (time.perf_counter() - wall0)
            print(
                f"  t = {t:5.1f} / {scenario.duration_s:g} s  ({rate:.1f}x real time)",
                file=stream,
                flush=True,
            )
            next_report += 5.0
    wall = time.perf_counter() - wall0
    metrics = compute_metrics(series, c.kind, scenario.plant.torque_limit_nm, wall)
    if faults is not None and faults.faults:
        metrics["faults_injected"] = buses.counts()
        metrics["holds"] = supervisor.holds
    return RunResult(scenario, series, metrics, wall)
