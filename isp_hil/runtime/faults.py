"""Fault plans: the faults real buses and sensors have, injected on purpose.

A plan is TOML; every fault has a kind, a time window and its parameters::

    seed = 7                      # optional: default, the run's seed
    [[fault]]
    kind = "can_drop"             # also can_duplicate, can_corrupt, can_delay
    objects = ["TPDO"]            # SYNC, TPDO, RPDO, NMT, HEARTBEAT, EMCY, SDO
    nodes = [1, 2, 3]             # drive nodes (for node objects)
    fraction = 0.05               # of the matching frames
    start_s = 0.0                 # window, simulated time
    end_s = 1e9
    [[fault]]
    kind = "mavlink_drop"         # a fraction of the INS samples
    fraction = 0.2
    [[fault]]
    kind = "gyro_bias"            # added to the INS gyro from start_s
    dps = [0.05, 0.0, 0.0]
    start_s = 20.0
    [[fault]]
    kind = "attitude_bias"        # added to the INS attitude, deg
    deg = [0.02, 0.0, 0.0]
    [[fault]]
    kind = "encoder_offset"       # counts added to one drive's position
    node = 2
    counts = 4096
    [[fault]]
    kind = "ins_outage"           # the INS sends nothing in the window
    start_s = 20.0
    end_s = 22.0
    [[fault]]
    kind = "drive_outage"         # one drive sends nothing in the window
    node = 3
    [[fault]]
    kind = "kill"                 # SIGKILL a service at start_s (real time only)
    service = "controller"
    start_s = 3.0
    restart_after_s = 1.5         # start it again; < 0: never

``can_delay`` holds a frame for ``cycles`` control cycles (lockstep) before it
goes on the bus. Decisions are drawn from a random stream per fault, in the
order frames are offered, so in lockstep a plan gives the same faults in every
run. Every injected fault is logged and published on ``isp/v1/fault/event``.
Plain code: the services call it (``isp_hil.runtime.fault_injector``), it touches no bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from bus_schemas import drive_profile
from isp_hil.runtime.scenario import ConfigError
from isp_hil.runtime.tomlfile import read_toml

CAN_KINDS = ("can_drop", "can_duplicate", "can_corrupt", "can_delay")
KINDS = CAN_KINDS + (
    "mavlink_drop",
    "gyro_bias",
    "attitude_bias",
    "encoder_offset",
    "ins_outage",
    "drive_outage",
    "kill",
)
#: Services a ``kill`` fault may end (ops/start_all.sh carries it out, in real time).
KILLABLE = ("controller", "ins", "drive1", "drive2", "drive3", "drives", "vessel")

OBJECTS = ("SYNC", "TPDO", "RPDO", "NMT", "HEARTBEAT", "EMCY", "SDO")


def can_object(cob_id: int) -> tuple[str, int | None]:
    """(object, node) of a CANopen frame by its COB-ID (pre-defined connection set).

    The object is the one ``drive_profile.describe_cob_id`` names, without its number or
    direction (TPDO2 -> TPDO, SDO_TX -> SDO); node None for the broadcast objects.
    """
    described = drive_profile.describe_cob_id(cob_id)
    if described is None:
        return "OTHER", None
    name, node = described
    return name.split("_")[0].rstrip("1234"), node or None


@dataclass
class Fault:
    kind: str
    start_s: float = 0.0
    end_s: float = math.inf
    fraction: float = 1.0
    objects: list[str] = field(default_factory=lambda: list(OBJECTS))
    nodes: list[int] = field(default_factory=lambda: [1, 2, 3])
    node: int = 0
    cycles: int = 1
    counts: int = 0
    dps: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    service: str = ""
    restart_after_s: float = -1.0  # kill: start the service again this long after; < 0: never

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def describe(self) -> dict:
        out = {"kind": self.kind, "start_s": self.start_s}
        if math.isfinite(self.end_s):
            out["end_s"] = self.end_s
        return out


@dataclass
class FaultPlan:
    faults: list[Fault] = field(default_factory=list)
    seed: int | None = None

    def of(self, *kinds: str) -> list[tuple[int, Fault]]:
        return [(i, f) for i, f in enumerate(self.faults) if f.kind in kinds]


def _fault_from_dict(i: int, d: dict) -> Fault:
    where = f"fault[{i}]"
    if not isinstance(d, dict) or "kind" not in d:
        raise ConfigError(f"{where} needs a kind (one of {', '.join(KINDS)})")
    known = set(Fault.__dataclass_fields__)
    unknown = set(d) - known
    if unknown:
        raise ConfigError(f"unknown key(s) in {where}: {', '.join(sorted(unknown))}")
    f = Fault(
        **{k: (float(v) if isinstance(v, int) and k.endswith("_s") else v) for k, v in d.items()}
    )
    if f.kind not in KINDS:
        raise ConfigError(f"{where}.kind must be one of {', '.join(KINDS)}, got {f.kind!r}")
    if not (isinstance(f.fraction, (int, float)) and 0 <= f.fraction <= 1):
        raise ConfigError(f"{where}.fraction must be within 0..1, got {f.fraction!r}")
    if not (
        isinstance(f.start_s, float)
        and isinstance(f.end_s, float)
        and f.start_s <= f.end_s
        and not math.isnan(f.start_s)
    ):
        raise ConfigError(f"{where}: start_s and end_s must be numbers, start_s <= end_s")
    bad = [o for o in f.objects if o not in OBJECTS]
    if bad:
        raise ConfigError(f"{where}.objects: unknown {', '.join(bad)} (use {', '.join(OBJECTS)})")
    if f.kind in ("encoder_offset", "drive_outage") and f.node not in (1, 2, 3):
        raise ConfigError(f"{where}.node must be 1, 2 or 3")
    if f.kind == "kill" and f.service not in KILLABLE:
        raise ConfigError(f"{where}.service must be one of {', '.join(KILLABLE)}")
    if not isinstance(f.restart_after_s, (int, float)) or math.isnan(f.restart_after_s):
        raise ConfigError(f"{where}.restart_after_s must be a number")
    if not (isinstance(f.cycles, int) and 0 <= f.cycles <= 1000):
        raise ConfigError(f"{where}.cycles must be an integer within 0..1000")
    for name in ("dps", "deg"):
        vec = getattr(f, name)
        if len(vec) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in vec):
            raise ConfigError(f"{where}.{name} must be 3 finite numbers")
    return f


def load_fault_plan(path: str | Path | None) -> FaultPlan:
    if not path:
        return FaultPlan()
    data = read_toml(path, "fault plan", ConfigError)
    unknown = set(data) - {"fault", "seed"}
    if unknown:
        raise ConfigError(f"unknown key(s) in fault plan: {', '.join(sorted(unknown))}")
    faults = data.get("fault", [])
    if not isinstance(faults, list):
        raise ConfigError("fault plan: use [[fault]] tables")
    seed = data.get("seed")
    if seed is not None and not isinstance(seed, int):
        raise ConfigError("fault plan seed must be an integer")
    return FaultPlan([_fault_from_dict(i, d) for i, d in enumerate(faults)], seed)
