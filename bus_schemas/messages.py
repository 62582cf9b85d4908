"""Payload layouts of the messages between ISP-HIL services (all but CAN frames and
MAVLink bytes, which have layouts of their own in can_frame and mavlink_ins).

Every payload starts with a one-byte layout version; numbers are little-endian.
Each message has ``encode``/``decode`` and a JSON form with a JSON schema, which
the MCAP recorder registers. A payload that does not decode raises
``MessageError`` naming the message.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from isp_hil.core.base_motion import MOTION_COLUMNS

LAYOUT_VERSION = 1


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind."""


def _check_version(name: str, payload: bytes) -> memoryview:
    view = memoryview(payload)
    if len(view) < 1 or view[0] != LAYOUT_VERSION:
        got = view[0] if len(view) else "none"
        raise MessageError(f"{name}: unknown layout version {got}")
    return view


def _unpack(name: str, fmt: struct.Struct, payload: bytes) -> tuple:
    view = _check_version(name, payload)
    if len(view) != fmt.size:
        raise MessageError(f"{name}: {len(view)} bytes, expected {fmt.size}")
    values = fmt.unpack(view)
    if not all(map(math.isfinite, values)):  # integers are always finite
        raise MessageError(f"{name}: non-finite value")
    return values[1:]


def _vec(n: int, desc: str) -> dict:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "description": desc,
    }


def _schema(title: str, props: dict) -> dict:
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


# --- lockstep clock --------------------------------------------------------------

_TICK = struct.Struct("<BQd")

#: The plant ticks at step 0 (every service is up: the run starts) and every this
#: many steps: the simulated time, for those who must not see the truth (the
#: controller). Not every step: a sample less per step on the lockstep critical path.
TICK_EVERY_STEPS = 100


@dataclass(frozen=True)
class ClockTick:
    """A clock is at step k, time t: the plant's tick (every TICK_EVERY_STEPS steps,
    ``keys.clock_tick``), or the controller opening a lockstep step for a party that
    acts on some steps only (``keys.clock_open``)."""

    step: int
    t: float

    def encode(self) -> bytes:
        return _TICK.pack(LAYOUT_VERSION, self.step, self.t)

    @staticmethod
    def decode(payload: bytes) -> ClockTick:
        return ClockTick(*_unpack("ClockTick", _TICK, payload))

    def to_json(self) -> dict:
        return {"step": self.step, "t": self.t}

    SCHEMA = _schema("ClockTick", {"step": {"type": "integer"}, "t": {"type": "number"}})


_DONE = struct.Struct("<BQI")


@dataclass(frozen=True)
class StepDone:
    """A service has sent everything it sends in step k: ``count`` frames (a drive) or
    MAVLink datagrams (the INS)."""

    step: int
    count: int

    def encode(self) -> bytes:
        return _DONE.pack(LAYOUT_VERSION, self.step, self.count)

    @staticmethod
    def decode(payload: bytes) -> StepDone:
        return StepDone(*_unpack("StepDone", _DONE, payload))

    def to_json(self) -> dict:
        return {"step": self.step, "count": self.count}

    SCHEMA = _schema("StepDone", {"step": {"type": "integer"}, "count": {"type": "integer"}})


# --- vessel ----------------------------------------------------------------------

_CHUNK_HEAD = struct.Struct("<BQI")


@dataclass(frozen=True)
class VesselChunk:
    """Base motion at half-step instants first_index, first_index + 1, ...:
    t = index * h / 2. Rows as ``isp_hil.core.base_motion`` lays them out: t, R (row-major),
    p, v, a, w, dw."""

    first_index: int
    rows: np.ndarray  # (n, 25) float64

    def encode(self) -> bytes:
        rows = np.ascontiguousarray(self.rows, dtype="<f8")
        return _CHUNK_HEAD.pack(LAYOUT_VERSION, self.first_index, rows.shape[0]) + rows.tobytes()

    @staticmethod
    def decode(payload: bytes) -> VesselChunk:
        view = _check_version("VesselChunk", payload)
        if len(view) < _CHUNK_HEAD.size:
            raise MessageError("VesselChunk: short payload")
        _, first, n = _CHUNK_HEAD.unpack(view[: _CHUNK_HEAD.size])
        body = view[_CHUNK_HEAD.size :]
        if len(body) != n * MOTION_COLUMNS * 8:
            raise MessageError(f"VesselChunk: {len(body)} bytes of rows, expected {n} rows")
        rows = np.frombuffer(body, dtype="<f8").reshape(n, MOTION_COLUMNS)
        if not np.all(np.isfinite(rows)):
            raise MessageError("VesselChunk: non-finite value")
        return VesselChunk(first, rows)

    def to_json(self) -> dict:
        return {
            "first_index": self.first_index,
            "n": int(self.rows.shape[0]),
            "t0": float(self.rows[0, 0]) if len(self.rows) else None,
        }

    SCHEMA = _schema(
        "VesselChunk",
        {"first_index": {"type": "integer"}, "n": {"type": "integer"}, "t0": {"type": "number"}},
    )


# --- plant -----------------------------------------------------------------------

_TRUTH = struct.Struct("<BQd" + "d" * 12)


class TruthJoints(NamedTuple):
    """The joints of a ``PlantTruth`` (``PlantTruth.decode_joints``): the drives'."""

    step: int
    t: float
    q: tuple[float, ...]
    dq: tuple[float, ...]


@dataclass(frozen=True)
class PlantTruth:
    """The plant's truth at step k: for the drive and sensor emulators, never the controller."""

    step: int
    t: float
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray  # torque applied during the previous step
    rpy_err: np.ndarray  # true camera orientation error (roll, pitch, yaw), rad

    def encode(self) -> bytes:
        return PlantTruth.pack(self.step, self.t, self.q, self.dq, self.tau, self.rpy_err)

    @staticmethod
    def pack(step: int, t: float, q, dq, tau, rpy_err) -> bytes:
        """The wire bytes of a truth from its fields, with no PlantTruth made (the
        plant's step): its twelve values as floats in one go."""
        values = np.concatenate((q, dq, tau, rpy_err), dtype=float).tolist()
        return _TRUTH.pack(LAYOUT_VERSION, step, t, *values)

    @staticmethod
    def decode(payload: bytes) -> PlantTruth:
        v = _unpack("PlantTruth", _TRUTH, payload)
        a = np.array(v[2:])
        return PlantTruth(v[0], v[1], a[0:3], a[3:6], a[6:9], a[9:12])

    @staticmethod
    def decode_joints(payload: bytes) -> TruthJoints:
        """What a drive reads of the truth (step, t, q, dq as tuples of floats), with
        the checks of ``decode``: the same payloads refused, no arrays made."""
        v = _unpack("PlantTruth", _TRUTH, payload)
        return TruthJoints(v[0], v[1], v[2:5], v[5:8])

    def to_json(self) -> dict:
        return {
            "step": self.step,
            "t": self.t,
            "q_rad": list(self.q),
            "dq_rad_s": list(self.dq),
            "tau_nm": list(self.tau),
            "rpy_err_deg": list(np.rad2deg(self.rpy_err)),
        }

    SCHEMA = _schema(
        "PlantTruth",
        {
            "step": {"type": "integer"},
            "t": {"type": "number"},
            "q_rad": _vec(3, "joint angles"),
            "dq_rad_s": _vec(3, "joint rates"),
            "tau_nm": _vec(3, "applied torque"),
            "rpy_err_deg": _vec(3, "true RPY error"),
        },
    )


_TORQUE = struct.Struct("<BQddI")
_TORQUE_WITHOUT_FRAMES = struct.Struct("<BQdd")  # the layout before ``frames``


@dataclass(frozen=True)
class DriveTorque:
    """The torque a drive applies to its joint during step k (after saturation), and
    the CAN frames it put on the bus in cycle k: its one message of a step, the
    plant's input and, in lockstep, the drive's done for the controller."""

    step: int
    t: float
    tau_nm: float
    frames: int = 0

    def encode(self) -> bytes:
        return _TORQUE.pack(LAYOUT_VERSION, self.step, self.t, self.tau_nm, self.frames)

    @staticmethod
    def decode(payload: bytes) -> DriveTorque:
        if len(payload) == _TORQUE_WITHOUT_FRAMES.size:  # recordings made before ``frames``
            return DriveTorque(*_unpack("DriveTorque", _TORQUE_WITHOUT_FRAMES, payload))
        return DriveTorque(*_unpack("DriveTorque", _TORQUE, payload))

    def to_json(self) -> dict:
        return {"step": self.step, "t": self.t, "tau_nm": self.tau_nm, "frames": self.frames}

    SCHEMA = _schema(
        "DriveTorque",
        {
            "step": {"type": "integer"},
            "t": {"type": "number"},
            "tau_nm": {"type": "number"},
            "frames": {"type": "integer"},
        },
    )


_RACK_HEAD = struct.Struct("<BQdB")  # version, step, t, how many drives
_RACK_DRIVE = struct.Struct("<BdI")  # node id, torque N m, frames


@dataclass(frozen=True)
class RackTorque:
    """The ``DriveTorque`` of step k of every drive of one process (a rack), in one
    message: what each drive applies and the frames it sent, by node id. One sample
    a step instead of one per drive, for the plant and the controller alike."""

    step: int
    t: float
    drives: tuple[tuple[int, float, int], ...]  # (node id, tau_nm, frames), nodes distinct

    def encode(self) -> bytes:
        return _RACK_HEAD.pack(LAYOUT_VERSION, self.step, self.t, len(self.drives)) + b"".join(
            _RACK_DRIVE.pack(*d) for d in self.drives
        )

    @staticmethod
    def decode(payload: bytes) -> RackTorque:
        view = _check_version("RackTorque", payload)
        if len(view) < _RACK_HEAD.size:
            raise MessageError(f"RackTorque: {len(view)} bytes, shorter than its header")
        _, step, t, n = _RACK_HEAD.unpack_from(view)
        if n == 0 or len(view) != _RACK_HEAD.size + n * _RACK_DRIVE.size:
            raise MessageError(f"RackTorque: {len(view)} bytes for {n} drives")
        drives = tuple(_RACK_DRIVE.iter_unpack(view[_RACK_HEAD.size :]))
        if len({d[0] for d in drives}) != n:
            raise MessageError("RackTorque: a node id given twice")
        if not math.isfinite(t) or not all(math.isfinite(d[1]) for d in drives):
            raise MessageError("RackTorque: non-finite value")
        return RackTorque(step, t, drives)

    @staticmethod
    def encoder(n: int) -> Callable[[int, float, Sequence], bytes]:
        """``encode`` for racks of n drives, as ``pack(step, t, drives)`` with ``drives``
        flat (node id, tau_nm, frames, node id, ...): the same bytes, from one struct."""
        packer = struct.Struct(_RACK_HEAD.format + _RACK_DRIVE.format.lstrip("<") * n).pack

        def pack(step: int, t: float, drives: Sequence) -> bytes:
            return packer(LAYOUT_VERSION, step, t, n, *drives)

        return pack

    def torques(self):
        """Each drive's ``(node id, DriveTorque)``, as if it had come on its own key."""
        return [(n, DriveTorque(self.step, self.t, tau, f)) for n, tau, f in self.drives]

    def to_json(self) -> dict:
        return {
            "step": self.step,
            "t": self.t,
            "drives": [{"node": n, "tau_nm": tau, "frames": f} for n, tau, f in self.drives],
        }

    SCHEMA = _schema(
        "RackTorque",
        {
            "step": {"type": "integer"},
            "t": {"type": "number"},
            "drives": {
                "type": "array",
                "minItems": 1,
                "items": _schema(
                    "DriveOfRack",
                    {
                        "node": {"type": "integer"},
                        "tau_nm": {"type": "number"},
                        "frames": {"type": "integer"},
                    },
                ),
            },
        },
    )


# --- controller ------------------------------------------------------------------

_TELEMETRY = struct.Struct("<BQdB" + "d" * 22)
_NAN_3, _NAN_7, _NAN_19 = [math.nan] * 3, [math.nan] * 7, [math.nan] * 19


@dataclass(frozen=True)
class ControllerTelemetry:
    """What the controller computed at step k (NaN where its controller has no such signal)."""

    step: int
    t: float
    active: bool  # control law running (drives enabled, data fresh)
    tau_cmd: np.ndarray
    s_x: np.ndarray
    s_y: np.ndarray
    dq_hat: np.ndarray
    w_int: np.ndarray
    rpy_err_meas: np.ndarray
    e: np.ndarray  # quaternion error, 4

    @staticmethod
    def output_values(tau, out, rpy_of) -> list[float]:
        """The 22 values of a telemetry record in wire order (tau_cmd, s_x, s_y, dq_hat,
        w_int, rpy_err_meas, e) from a controller's output (None while it holds), NaN
        where it has no such signal; ``rpy_of`` turns the quaternion error into roll,
        pitch, yaw. Plain floats, so a cycle packs them without numpy."""
        values = np.asarray(tau, dtype=float).tolist()
        if out is None:
            return values + _NAN_19
        for x in (out.s_x, out.s_y, out.dq_hat, out.w_int):
            values += _NAN_3 if x is None else np.asarray(x, dtype=float).tolist()
        if out.e is None:
            return values + _NAN_7
        e = np.asarray(out.e, dtype=float)
        return values + rpy_of(e).tolist() + e.tolist()

    @staticmethod
    def pack(step: int, t: float, active: bool, values: list[float]) -> bytes:
        """The wire bytes of a record from its :meth:`output_values`."""
        return _TELEMETRY.pack(LAYOUT_VERSION, step, t, int(active), *values)

    @staticmethod
    def from_values(step: int, t: float, active: bool, values) -> ControllerTelemetry:
        a = np.array(values, dtype=float)
        return ControllerTelemetry(
            step, t, active, a[0:3], a[3:6], a[6:9], a[9:12], a[12:15], a[15:18], a[18:22]
        )

    def encode(self) -> bytes:
        vals = np.concatenate(
            (self.tau_cmd, self.s_x, self.s_y, self.dq_hat, self.w_int, self.rpy_err_meas, self.e)
        )
        return ControllerTelemetry.pack(self.step, self.t, self.active, vals.tolist())

    @staticmethod
    def decode(payload: bytes) -> ControllerTelemetry:
        view = _check_version("ControllerTelemetry", payload)
        if len(view) != _TELEMETRY.size:
            raise MessageError(f"ControllerTelemetry: {len(view)} bytes")
        v = _TELEMETRY.unpack(view)
        return ControllerTelemetry.from_values(v[1], v[2], bool(v[3]), v[4:])

    def to_json(self) -> dict:
        def clean(x):
            return [None if not np.isfinite(v) else float(v) for v in x]

        return {
            "step": self.step,
            "t": self.t,
            "active": self.active,
            "tau_cmd_nm": clean(self.tau_cmd),
            "s_x": clean(self.s_x),
            "s_y": clean(self.s_y),
            "dq_hat_rad_s": clean(self.dq_hat),
            "rpy_err_meas_deg": clean(np.rad2deg(self.rpy_err_meas)),
        }

    SCHEMA = _schema(
        "ControllerTelemetry",
        {
            "step": {"type": "integer"},
            "t": {"type": "number"},
            "active": {"type": "boolean"},
            "tau_cmd_nm": _vec(3, "commanded torque"),
            "s_x": _vec(3, "inner sliding variable"),
            "s_y": _vec(3, "outer sliding variable"),
            "dq_hat_rad_s": _vec(3, "observer rate"),
            "rpy_err_meas_deg": _vec(3, "RPY error as the controller sees it"),
        },
    )


# --- health ----------------------------------------------------------------------

HEALTH_SCHEMA = _schema(
    "Health",
    {
        "service": {"type": "string"},
        "state": {"type": "string"},
        "step": {"type": "integer"},
        "t": {"type": "number"},
        "counters": {"type": "object"},
    },
)


def encode_health(service: str, state: str, step: int, t: float, counters: dict) -> bytes:
    return json.dumps(
        {
            "v": LAYOUT_VERSION,
            "service": service,
            "state": state,
            "step": step,
            "t": t,
            "counters": counters,
        }
    ).encode()


def decode_health(payload: bytes) -> dict:
    try:
        obj = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"Health: not JSON ({exc})") from exc
    if not isinstance(obj, dict) or obj.get("v") != LAYOUT_VERSION:
        raise MessageError("Health: unknown layout")
    return obj
