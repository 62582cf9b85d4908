"""The embedded run: every model in one process, no bus.

The same model, sensor and controller code as the services, with the drives'
torque quantization and their actuation delay (one SYNC for synchronous RPDOs,
``drive.rpdo_transmission_type``), so an embedded run and a lockstep
distributed run of one scenario and seed agree.

Without faults and without recording the buses are modelled by what they do
to the numbers (int32 counts, per-mille torques, the INS's float32 MAVLink
fields), in compiled kernels; once the law is on, blocks of steps run in one
compiled loop (``_fused_steps``), back in Python only at the start, a hold, a law
fault, a progress line and a vessel chunk's end. With faults or recording,
every frame is encoded, offered to the fault injectors and decoded as on the wire.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from bus_schemas.drive_profile import SYNC_ID
from bus_schemas.mavlink_ins import QUATERNION_NORM_TOLERANCE, InsDecoder, InsEncoder
from bus_schemas.pdo import RPDO1, TPDO1, TPDO2
from isp_hil.core.base_motion import (
    MOTION_A,
    MOTION_COLUMNS,
    MOTION_P,
    MOTION_R,
    MOTION_V,
    MOTION_W,
    BaseMotion,
    motion_from_row,
    motions_from_rows,
)
from isp_hil.core.ins_sample import InsSample
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.fault_injector import FaultInjector
from isp_hil.runtime.faults import FaultPlan
from isp_hil.runtime.scenario import Scenario
from isp_hil.runtime.startup import startup_done
from services.controller import kernels as K
from services.controller.controllers import make_controller
from services.controller.stc import telemetry_values
from services.controller.supervisor import INS_STALE_S, ControlSupervisor
from services.plant import chain
from services.plant.model import Plant, PlantState
from services.plant.truth import TrueErrors, initial_joints, true_errors
from services.sensors import encoder as encoder_model
from services.sensors import ins as ins_model
from services.sensors.encoder import EncoderModel
from services.sensors.ins import InsModel
from services.vessel import kernels as vessel_kernels
from services.vessel.model import VesselModel

CHUNK_S = 1.0  # vessel motion is evaluated ahead in chunks of this length
NODES = (1, 2, 3)
# The frame-by-frame path's PDOs: the EDS's COB-IDs and layouts (bus_schemas.pdo),
# the same the drives and the master use.
_TPDO1_IDS = range(TPDO1.cob_id(NODES[0]), TPDO1.cob_id(NODES[-1]) + 1)
_TPDO2_IDS = range(TPDO2.cob_id(NODES[0]), TPDO2.cob_id(NODES[-1]) + 1)
_RPDO1_IDS = range(RPDO1.cob_id(NODES[0]), RPDO1.cob_id(NODES[-1]) + 1)


class VesselFeed:
    """The vessel motion at the step boundaries and midpoints, computed a chunk
    ahead: motion rows (isp_hil.core.base_motion) and the plant's base-input rows."""

    def __init__(self, model: VesselModel, h: float):
        self.model = model
        self.h = h
        self._start = 0
        self._per_chunk = max(1, int(round(CHUNK_S / h)))
        self.motions = np.empty((0, MOTION_COLUMNS))
        self.base_rows = np.empty((0, chain.BASE_COLUMNS))
        self._bases: list[BaseMotion] | None = []

    def _fill(self, k: int) -> None:
        self._start = k
        times = (k + 0.5 * np.arange(2 * self._per_chunk + 1)) * self.h
        self.motions = vessel_kernels.motion_rows_uniform(self.model, times)
        self.base_rows = np.empty((len(times), chain.BASE_COLUMNS))
        chain.base_inputs(self.motions, chain.GRAVITY, self.base_rows)
        self._bases = None  # made when asked for: the compiled loop reads the rows

    @property
    def bases(self) -> list[BaseMotion]:
        """The rows of whole steps, t = k h, as BaseMotion."""
        if self._bases is None:
            self._bases = motions_from_rows(self.motions[::2])
        return self._bases

    @property
    def start(self) -> int:
        """The step whose motion row is the chunk's first."""
        return self._start

    @property
    def steps(self) -> int:
        """Whole steps the chunk covers: start .. start + steps - 1."""
        return (len(self.motions) - 1) // 2

    def index(self, k: int) -> int:
        """The row of t = k h; the rows of (k + 1/2) h and (k + 1) h follow it."""
        i = 2 * (k - self._start)
        if i < 0 or i + 2 >= len(self.motions):
            self._fill(k)
            i = 0
        return i

    def at(self, k: int, half: int) -> BaseMotion:
        """Motion at t = (k + half / 2) h."""
        i = 2 * (k - self._start) + half
        if i < 0 or i >= len(self.motions):
            self._fill(k)
            i = half
        return self.bases[i // 2] if i % 2 == 0 else motion_from_row(self.motions[i])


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
        if cob_id in _TPDO1_IDS:
            _, pos = TPDO1.codec.unpack(data)
            self.joint_q[i] = pos * enc.rad_per_count
            self._tpdo1[i] = t
        elif cob_id in _TPDO2_IDS:
            vel, _ = TPDO2.codec.unpack(data)
            self.joint_dq[i] = vel * enc.rad_per_count
            self._tpdo2[i] = t
        elif cob_id in _RPDO1_IDS:
            _, permille = RPDO1.codec.unpack(data)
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
        syncs = self.controller.can_frame(t, SYNC_ID, b"")
        for c, d, _ in syncs:
            self._on_bus(t, c, d)
        if not syncs:
            return
        for n, enc in zip(NODES, encoders, strict=True):
            inj = self.drives[n]
            inj.silent = inj.drive_silent(t, n)
            enc.offset_counts[0] = inj.encoder_offset(t, n)
            pos, vel = enc.read_joint(q[n - 1], dq[n - 1])
            self._offer(inj, k, t, TPDO1.cob_id(n), TPDO1.codec.pack(0x1637, _i32(pos)), enc)
            self._offer(inj, k, t, TPDO2.cob_id(n), TPDO2.codec.pack(_i32(vel), 0), enc)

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
            self._offer(self.controller, k, t, RPDO1.cob_id(n), RPDO1.codec.pack(0x000F, permille))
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
        from isp_hil.runtime.fault_injector import fault_event_payload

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
            m.PlantTruth(k, t, state.q, state.dq, self._tau, rpy_err).encode(),
        )
        if k % m.TICK_EVERY_STEPS == 0:
            self.write(t, keys.clock_tick(), m.ClockTick(k, t).encode())
        self.write(
            t,
            keys.controller_telemetry(),
            m.ControllerTelemetry.pack(k, t, active, self.telemetry_values(result)),
        )
        for n in NODES:
            self.write(t, keys.drive_torque(n), m.DriveTorque(k, t, float(tau[n - 1])).encode())
        for inj in [*self.buses.drives.values(), self.buses.controller, self.buses.ins]:
            for event in inj.take_events():
                self.write(t, keys.fault_event(), self.fault_event_payload("sim", event))
        self._tau = tau

    _tau = np.zeros(3)

    def telemetry_values(self, result) -> list[float]:
        return telemetry_values(result.tau, result.out)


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


# Columns of the run's series table (one row a step): where each 3-vector starts.
COL_T, COL_Q, COL_DQ, COL_TAU, COL_TAU_CMD, COL_RPY_ERR = 0, 1, 4, 7, 10, 13
COL_RPY_ERR_MEAS, COL_S_X, COL_S_Y, COL_S_X_MEAS, COL_S_Y_MEAS, COL_DQ_ERR = 16, 19, 22, 25, 28, 31
SERIES_WIDTH = 34
SERIES_COLUMNS = {  # name: (first column, width)
    "t": (COL_T, 1),
    "q": (COL_Q, 3),
    "dq": (COL_DQ, 3),
    "tau": (COL_TAU, 3),
    "tau_cmd": (COL_TAU_CMD, 3),
    "rpy_err": (COL_RPY_ERR, 3),
    "rpy_err_meas": (COL_RPY_ERR_MEAS, 3),
    "s_x": (COL_S_X, 3),
    "s_y": (COL_S_Y, 3),
    "s_x_meas": (COL_S_X_MEAS, 3),
    "s_y_meas": (COL_S_Y_MEAS, 3),
    "dq_err": (COL_DQ_ERR, 3),
}
PROGRESS_EVERY_S = 1.0  # wall time between progress lines
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


#: The encoder's formula, compiled for the fused loop (the drives run it as Python).
_counts = njit(cache=True)(encoder_model.counts)


@njit(cache=True)
def _joint_feedback(x, rad_per_count, bias, noise_counts, velocity_noise_cps, z, r):
    """(q, dq) as the master decodes the drives' TPDOs: each drive's encoder counts
    (its own draws z[drive, r]), int32 on the wire, times the resolution."""
    q = np.empty(3)
    dq = np.empty(3)
    for j in range(3):
        pos, vel = _counts(
            x[j], x[3 + j], rad_per_count, bias[j], 0.0, noise_counts, velocity_noise_cps,
            z[j, r, 0], z[j, r, 1],
        )  # fmt: skip
        q[j] = min(max(pos, INT32_MIN), INT32_MAX) * rad_per_count
        dq[j] = min(max(vel, INT32_MIN), INT32_MAX) * rad_per_count
    return q, dq


@njit(cache=True)
def _through_mavlink(out) -> bool:
    """An INS measurement row as the controller gets it through the MAVLink wire:
    every field a float32 (the frame flips NWU/FLU <-> NED/FRD are exact and undo
    each other). False when the decoder would drop it: a non-finite value or a
    quaternion norm off by more than the decoder's tolerance."""
    total = 0.0
    for i in range(ins_model.OUT_COLUMNS):
        out[i] = np.float32(out[i])
        total += out[i]
    if not math.isfinite(total):
        return False
    norm = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
    return abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE


class InsPlan:
    """The fast path's INS outputs over one vessel chunk, as the controller gets them.

    The INS does not depend on the loop (it samples the vessel's motion), so its
    samples are made a chunk ahead, in the order and with the draws of one step at a
    time: per step of the chunk, whether a sample arrives (``valid``), its row of
    float32 MAVLink fields (``rows``) and its wire time (HIGHRES_IMU.time_usec)."""

    def __init__(self, ins: InsModel, h: float):
        self.ins = ins
        self.h = h
        self.start = -1
        self.rows = np.empty((0, ins_model.OUT_COLUMNS))
        self.valid = np.zeros(0, dtype=np.bool_)
        self.wire_t = np.empty(0)

    def index(self, k: int, vessel: VesselFeed, n: int) -> int:
        """The plan's entry of step k, planning vessel's chunk when it is a new one
        (steps from vessel.index(k), which must be called first)."""
        if self.start != vessel.start:
            self._plan(vessel, min(vessel.steps, n - vessel.start))
        return k - self.start

    def _plan(self, vessel: VesselFeed, steps: int) -> None:
        ins, motions = self.ins, vessel.motions
        self.start = vessel.start
        self.rows = np.empty((steps, ins_model.OUT_COLUMNS))
        self.valid = np.zeros(steps, dtype=np.bool_)
        self.wire_t = np.round(motions[0 : 2 * steps : 2, 0] * 1e6) / 1e6  # HIGHRES_IMU.time_usec
        for p in range(steps):
            if ins.due((self.start + p) * self.h):
                ins.advance()
                ins.measure_row(motions[2 * p], self.rows[p])
                self.valid[p] = _through_mavlink(self.rows[p])

    def sample(self, p: int) -> InsSample:
        return ins_model.sample_from_row(self.wire_t[p], self.rows[p])


# The laws the compiled loop runs, by their kernels' codes.
LAW_CODES = {"stc": 0, "stc-hosmo": 1, "ppi": 2, "ctpid": 3}
LAW_STC, LAW_STC_HOSMO, LAW_PPI = 0, 1, 2
# Why the compiled loop returned: its steps done, the INS stale before a step (the
# supervisor holds: Python's step), the law's torque not finite (the step done with
# zero torque; the supervisor starts the law afresh), the plant's step failed.
FUSED_DONE, FUSED_INS_STALE, FUSED_LAW_FAULT, FUSED_PLANT_FAULT = 0, 1, 2, 3
# Steps per call of the compiled loop: a progress line is at most this late, and the
# encoders' noise blocks (NOISE_BLOCK, a multiple of it) start at a call's first step.
FUSED_BLOCK = 512


@njit(cache=True)
def _fused_steps(
    k0, k1, h, law, cfg, law_body, law_state, ins_vec, ins_start, ins_rows, ins_valid,
    ins_wire_t, rad_per_count, encoder_bias, noise_counts, velocity_noise_cps, noise,
    table, rated, drive_limit, held, delay, sliding, observer, target, k_c,
    motions, vessel_start, base_rows, body, friction, use_friction, plant_limit, x,
):  # fmt: skip
    """Steps k0 .. k1 - 1 of the fast path with the law on, all in one compiled loop:
    INS sample (from the plan) -> encoders -> supervisor's check -> law -> truth
    errors -> series row and plant step, as the per-step path does them. Returns
    (why it returned, the next step to run, the plan entry of the latest INS sample
    it used or -1). The law's state and ``ins_vec`` (its packed INS sample) are
    advanced in place; ``law``: a LAW_CODES value."""
    latest = -1
    R0 = np.empty((3, 3))
    zero = np.zeros(3)
    for k in range(k0, k1):
        t = k * h
        p = k - ins_start
        if ins_valid[p]:
            row = ins_rows[p]
            ins_vec[K.INS_T] = ins_wire_t[p]
            ins_vec[K.INS_Q : K.INS_Q + 4] = row[ins_model.OUT_Q : ins_model.OUT_Q + 4]
            for j in range(3):
                ins_vec[K.INS_GYRO + j] = row[ins_model.OUT_GYRO + j]
                ins_vec[K.INS_ACCEL + j] = row[ins_model.OUT_ACCEL + j]
                ins_vec[K.INS_POS + j] = row[ins_model.OUT_POSITION + j]
                ins_vec[K.INS_VEL + j] = row[ins_model.OUT_VELOCITY + j]
            latest = p
        if t - ins_vec[K.INS_T] > INS_STALE_S:
            return FUSED_INS_STALE, k, latest
        q_meas, dq_meas = _joint_feedback(
            x, rad_per_count, encoder_bias, noise_counts, velocity_noise_cps, noise,
            k % encoder_model.NOISE_BLOCK,
        )  # fmt: skip
        if law == LAW_STC:
            out = K.stc_step(t, q_meas, dq_meas, ins_vec, cfg, law_body, law_state)
        elif law == LAW_STC_HOSMO:
            out = K.stc_hosmo_step(t, q_meas, ins_vec, cfg, law_body, law_state)
        elif law == LAW_PPI:
            out = K.ppi_step(t, q_meas, dq_meas, ins_vec, cfg, law_body, law_state)
        else:
            out = K.ctpid_step(t, q_meas, dq_meas, ins_vec, cfg, law_body, law_state)
        finite = True
        for j in range(3):
            finite = finite and math.isfinite(out[K.OUT_TAU + j])
        i = 2 * (k - vessel_start)
        m = motions[i]
        for j in range(9):
            R0[j // 3, j % 3] = m[MOTION_R + j]
        rpy_err, s_y_true = true_errors(
            t, x[0:3], x[3:6], R0, m[MOTION_P : MOTION_P + 3], m[MOTION_V : MOTION_V + 3],
            m[MOTION_A : MOTION_A + 3], m[MOTION_W : MOTION_W + 3], target, k_c,
        )  # fmt: skip
        stepped = _record_and_step(
            table, k, out[K.OUT_TAU : K.OUT_TAU + 3] if finite else zero, True, rated,
            drive_limit, held, delay, rpy_err, s_y_true, finite,
            out[K.OUT_RPY_ERR : K.OUT_RPY_ERR + 3],
            out[K.OUT_S_X : K.OUT_S_X + 3], out[K.OUT_S_Y : K.OUT_S_Y + 3],
            out[K.OUT_W_INT : K.OUT_W_INT + 3], out[K.OUT_DQ_HAT : K.OUT_DQ_HAT + 3],
            sliding, observer, body, friction, use_friction, plant_limit, h, base_rows, i, x,
        )  # fmt: skip
        if not stepped:
            return FUSED_PLANT_FAULT, k, latest
        if not finite:
            return FUSED_LAW_FAULT, k + 1, latest
    return FUSED_DONE, k1, latest


@njit(cache=True)
def _record_and_step(
    table, k, tau_in, quantize, rated, drive_limit, held, delay, rpy_err, s_y_true, has_out,
    rpy_meas, s_x_meas, s_y_meas, w_int, dq_hat, sliding, observer,
    body, friction, use_friction, plant_limit, h, base_rows, i, x,
) -> bool:  # fmt: skip
    """The torque the drives apply, the step's row of the series, then the plant's step.

    ``quantize``: tau_in is the law's torque, sent as RPDO1 (per mille of the rated
    torque, int16) and limited by the drives; else it is already what they apply.
    ``delay`` 1 (synchronous RPDO): the drives apply the torque of the cycle
    before, ``held``, and hold this one for the next SYNC. The base motion of the
    step: rows i, i + 1, i + 2 of ``base_rows``."""
    row = table[k]
    tau_cmd = np.empty(3)
    for j in range(3):
        v = tau_in[j]
        if quantize:
            permille = min(max(np.rint(v / rated * 1000.0), -32768.0), 32767.0)
            v = min(max(permille * rated / 1000.0, -drive_limit), drive_limit)
        tau_cmd[j] = v
        row[COL_TAU_CMD + j] = v
    for j in range(3):
        tau = tau_cmd[j]
        if delay:
            tau = held[j]
            held[j] = tau_cmd[j]
        tau_cmd[j] = tau  # from here: the torque applied during this step
        row[COL_Q + j] = x[j]
        row[COL_DQ + j] = x[3 + j]
        row[COL_TAU + j] = tau
        row[COL_RPY_ERR + j] = rpy_err[j]
    if has_out:
        row[COL_RPY_ERR_MEAS : COL_RPY_ERR_MEAS + 3] = rpy_meas  # the law's, of its error
        if sliding:
            for j in range(3):
                row[COL_S_X + j] = x[3 + j] - w_int[j]
                row[COL_S_Y + j] = s_y_true[j]
                row[COL_S_X_MEAS + j] = s_x_meas[j]
                row[COL_S_Y_MEAS + j] = s_y_meas[j]
        if observer:
            for j in range(3):
                row[COL_DQ_ERR + j] = x[3 + j] - dq_hat[j]
    base3 = base_rows[i : i + 3]
    return chain.rk4_step(body, friction, use_friction, plant_limit, h, tau_cmd, base3, x)


_NO_VALUE = np.zeros(3)  # stands in for an output the law does not have


def _fresh_machine(dispatchers) -> bool:
    """Whether the numba cache lacks any of these kernels (a first run, or changed code)."""
    try:
        return any(not d._cache._cache_file._load_index() for d in dispatchers)
    except (AttributeError, OSError):  # numba's cache internals moved: assume compiled
        return False


def _warm_up(scenario: Scenario, plant: Plant, feed: VesselFeed, truth_errors) -> None:
    """Compile (or load from numba's cache) every kernel the loop calls, on scratch
    data: no stream is drawn from and no state is changed."""
    c = scenario.controller
    i = feed.index(0)
    x = np.zeros(4 * chain.NQ)
    x[:3] = plant.state.q
    q, dq = _joint_feedback(x, 1e-6, np.zeros(3), 0.0, 0.0, np.zeros((3, 1, 2)), 0)
    row = np.empty(ins_model.OUT_COLUMNS)
    ins_model.measure(
        feed.motions[i], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(5), 1e-6,
        np.zeros(ins_model.DRAWS), row,
    )  # fmt: skip
    _through_mavlink(row.copy())
    sample = ins_model.sample_from_row(0.0, row)
    law = ControlSupervisor(lambda: make_controller(c), c.kind == "stc-hosmo")
    law.step(0.0, True, q, dq, sample, True)
    base = feed.at(0, 0)
    rpy_err, s_y = truth_errors.evaluate(0.0, q, dq, base)
    _record_and_step(
        np.empty((1, SERIES_WIDTH)), 0, np.zeros(3), True, 1.0, 1.0, np.zeros(3), 1, rpy_err,
        s_y, True, _NO_VALUE, _NO_VALUE, _NO_VALUE, _NO_VALUE, _NO_VALUE, True, True,
        plant.body, plant.friction_params, plant.enable_friction, plant.torque_limit, 1e-3,
        feed.base_rows, i, x,
    )  # fmt: skip
    plan_rows, plan_valid = np.zeros((1, ins_model.OUT_COLUMNS)), np.zeros(1, dtype=np.bool_)
    _fused_steps(
        0, 0, 1e-3, LAW_CODES[c.kind], law.law.cfg, law.law.body, law.law.state,
        np.zeros(K.INS_SIZE), 0, plan_rows, plan_valid, np.zeros(1), 1e-6, np.zeros(3), 0.0,
        0.0, np.zeros((3, 1, 2)), np.empty((1, SERIES_WIDTH)), 1.0, 1.0, np.zeros(3), 1, True,
        True, truth_errors.target, truth_errors.k_c, feed.motions, 0, feed.base_rows,
        plant.body, plant.friction_params, plant.enable_friction, plant.torque_limit, x,
    )  # fmt: skip


_KERNELS = (
    chain.rk4_step,
    chain.base_inputs,
    ins_model.measure,
    _counts,
    _joint_feedback,
    _through_mavlink,
    _record_and_step,
    _fused_steps,
)


def _report_progress(stream, t: float, wall: float, duration: float) -> None:
    print(f"  t = {t:5.1f} / {duration:g} s  ({t / wall:.1f}x real time)", file=stream, flush=True)


def run(
    scenario: Scenario,
    progress: bool = True,
    stream=sys.stderr,
    faults: FaultPlan | None = None,
    recorder=None,
    started_at: float | None = None,
    fused: bool = True,
) -> RunResult:
    """The embedded run. ``recorder`` (an isp_hil.runtime.recording.McapRecorder) gets the
    samples the services would publish, on the same keys: CAN frames, MAVLink
    bytes, plant truth, clock, drive torques, controller telemetry, fault events.
    ``started_at`` (a time.perf_counter value, default: now) is where the metric
    ``startup_s`` counts from, to the start of the loop. ``fused`` False: the fast
    path one step a Python iteration, the reference the compiled loop must equal."""
    from isp_hil.metrics import compute_metrics

    started_at = time.perf_counter() if started_at is None else started_at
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
        initial_joints(scenario.controller.target, scenario.initial.pointing_offset_deg, base0),
        scenario.plant.friction,
        scenario.plant.torque_limit_nm,
        scenario.plant.friction_enabled,
    )
    observer = c.kind == "stc-hosmo"
    supervisor = ControlSupervisor(lambda: make_controller(c), observer)
    truth_errors = TrueErrors(scenario.controller)
    plan = faults or FaultPlan()
    buses = EmbeddedBuses(plan, scenario.seed)
    buses.rated = scenario.drive.rated_torque_nm
    buses.limit = scenario.plant.torque_limit_nm
    rec = Recording(recorder, buses) if recorder is not None else None
    # The fast path: nothing to inject and nothing to record, so no frame is built.
    fast = rec is None and not plan.faults
    sliding = c.kind in ("stc", "stc-hosmo")

    if _fresh_machine(_KERNELS):
        print("compiling numeric kernels (first run on this machine)...", file=stream, flush=True)
    _warm_up(scenario, plant, vessel, truth_errors)

    table = np.full((n, SERIES_WIDTH), np.nan)
    table[:, COL_T] = np.arange(n) * h
    x = np.zeros(4 * chain.NQ)  # the plant's kernel state: q, dq, ddq, tau
    x[:3] = plant.state.q
    q_true, dq_true = x[0:3], x[3:6]  # views: the kernel advances x in place
    held = np.zeros(3)  # synchronous RPDOs: the torques the drives apply at the next SYNC
    delay = c.actuation_delay_steps
    rated, drive_limit = scenario.drive.rated_torque_nm, scenario.plant.torque_limit_nm
    body, friction = plant.body, plant.friction_params
    use_friction, plant_limit = plant.enable_friction, plant.torque_limit
    rad_per_count = encoders[0].rad_per_count
    encoder_bias = np.array([enc.bias[0] for enc in encoders])
    enc_cfg = scenario.encoder
    block = encoder_model.NOISE_BLOCK
    noise = np.empty((3, 0, 2))
    ins_plan = InsPlan(ins, h)
    law_code = LAW_CODES[c.kind]
    target, k_c = truth_errors.target, truth_errors.k_c
    base_attitude_bias = ins.attitude_bias.copy()
    ins_encoder, ins_decoder = InsEncoder(), InsDecoder()
    fresh = [0.0, 0.0, 0.0]  # every drive's TPDOs of this cycle arrived (no faults)
    latest_ins: InsSample | None = None
    supervisor_fresh, supervisor_step = supervisor.fresh, supervisor.step
    evaluate = truth_errors.evaluate

    startup_done()
    wall0 = time.perf_counter()
    startup_s = wall0 - started_at
    next_report = wall0 + PROGRESS_EVERY_S
    k = 0
    while k < n:
        t = k * h
        i = vessel.index(k)
        if fast:
            r = k % block
            if r == 0:
                noise = np.stack([enc.noise_block(block) for enc in encoders])
            p = ins_plan.index(k, vessel, n)
            if (
                fused
                and supervisor.active_since is not None
                and not supervisor.holding
                and latest_ins is not None
            ):
                # The law is on: the compiled loop runs up to the next block or chunk end.
                k_end = min(n, (k // FUSED_BLOCK + 1) * FUSED_BLOCK, vessel.start + vessel.steps)
                law = supervisor.law
                why, k_next, latest = _fused_steps(
                    k, k_end, h, law_code, law.cfg, law.body, law.state,
                    law.ins_vector(latest_ins), ins_plan.start, ins_plan.rows, ins_plan.valid,
                    ins_plan.wire_t, rad_per_count, encoder_bias, enc_cfg.noise_counts,
                    enc_cfg.velocity_noise_cps, noise, table, rated, drive_limit, held, delay,
                    sliding, observer, target, k_c, vessel.motions, vessel.start,
                    vessel.base_rows, body, friction, use_friction, plant_limit, x,
                )  # fmt: skip
                if latest >= 0:
                    latest_ins = ins_plan.sample(latest)
                if why == FUSED_PLANT_FAULT:
                    raise ValueError(f"non-finite state at t = {k_next * h}")
                if why == FUSED_LAW_FAULT:
                    supervisor.law_fault()
                if progress:
                    now = time.perf_counter()
                    if now >= next_report:
                        _report_progress(stream, k_next * h, now - wall0, scenario.duration_s)
                        next_report = now + PROGRESS_EVERY_S
                if why != FUSED_INS_STALE or k_next > k:
                    k = k_next
                    continue
                # The INS is stale at step k: the supervisor holds, in Python.
            if ins_plan.valid[p]:
                latest_ins = ins_plan.sample(p)
            q_meas, dq_meas = _joint_feedback(
                x, rad_per_count, encoder_bias, enc_cfg.noise_counts,
                enc_cfg.velocity_noise_cps, noise, r,
            )  # fmt: skip
            fresh[0] = fresh[1] = fresh[2] = t
            ok, _ = supervisor_fresh(t, True, fresh, latest_ins)
            result = supervisor_step(t, ok, q_meas, dq_meas, latest_ins, True)
        else:
            ins.extra_gyro_bias = buses.ins.gyro_bias(t)
            ins.attitude_bias = base_attitude_bias + buses.ins.attitude_bias(t)
            sample = ins.sample(vessel.bases[i // 2])
            if sample is not None and buses.ins.mavlink_sample(sample.t):
                # Through the MAVLink wire (float32 fields), as the controller service gets it.
                data = ins_encoder.encode(sample)
                decoded = ins_decoder.feed(data, datagram=True)
                latest_ins = decoded[-1] if decoded else latest_ins
                if rec:
                    rec.write(t, rec.keys.mavlink_bytes("ins"), data)
            buses.cycle(k, t, encoders, q_true, dq_true)
            ok, joints_ok = supervisor.fresh(t, True, buses.joint_t, latest_ins)
            result = supervisor.step(
                t, ok, buses.joint_q.copy(), buses.joint_dq.copy(), latest_ins, joints_ok
            )
        out = result.out
        rpy_err, s_y_true = evaluate(t, q_true, dq_true, vessel.bases[i // 2])
        tau_in = result.tau if fast else buses.command(k, t, result.tau)
        if out is None:
            rpy_meas, s_x_meas, s_y_meas, w_int, dq_hat = (_NO_VALUE,) * 5
        else:
            rpy_meas = out.vector[K.OUT_RPY_ERR : K.OUT_RPY_ERR + 3]
            # Each field read once: a view of the output vector, made as it is read.
            s_x_meas, s_y_meas, w_int, dq_hat = out.s_x, out.s_y, out.w_int, out.dq_hat
            s_x_meas = _NO_VALUE if s_x_meas is None else s_x_meas
            s_y_meas = _NO_VALUE if s_y_meas is None else s_y_meas
            w_int = _NO_VALUE if w_int is None else w_int
            dq_hat = _NO_VALUE if dq_hat is None else dq_hat
        stepped = _record_and_step(
            table, k, tau_in, fast, rated, drive_limit, held, delay, rpy_err, s_y_true,
            out is not None, rpy_meas, s_x_meas, s_y_meas, w_int, dq_hat, sliding, observer,
            body, friction, use_friction, plant_limit, h, vessel.base_rows, i, x,
        )  # fmt: skip
        if not stepped:
            raise ValueError(f"non-finite torque {tau_in} at t = {t}")
        if rec:
            row = table[k]
            state = PlantState(t, row[COL_Q : COL_Q + 3], row[COL_DQ : COL_DQ + 3])
            rec.step(k, t, state, row[COL_TAU : COL_TAU + 3].copy(), rpy_err, ok, result)
        if progress and k & 127 == 127:
            now = time.perf_counter()
            if now >= next_report:
                _report_progress(stream, t + h, now - wall0, scenario.duration_s)
                next_report = now + PROGRESS_EVERY_S
        k += 1
    wall = time.perf_counter() - wall0
    plant.state = PlantState(n * h, x[0:3].copy(), x[3:6].copy())
    series = {
        name: table[:, col] if width == 1 else table[:, col : col + width]
        for name, (col, width) in SERIES_COLUMNS.items()
    }
    metrics = compute_metrics(series, c.kind, scenario.plant.torque_limit_nm, wall)
    metrics["startup_s"] = startup_s
    if faults is not None and faults.faults:
        metrics["faults_injected"] = buses.counts()
        metrics["holds"] = supervisor.holds
    return RunResult(scenario, series, metrics, wall)
