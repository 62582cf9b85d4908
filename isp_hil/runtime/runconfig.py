"""The run configuration every service reads: which scenario, which clock, which
buses. Pointing the controller at real hardware is a change here only:
``[can] interface = "socketcan", channel = "can0"`` and
``[mavlink] url = "/dev/ttyUSB0,115200"`` (or ``udpin:0.0.0.0:14550``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import tomli_w

from bus_schemas.drive_profile import DRIVE_NODE_IDS
from isp_hil.runtime.scenario import ConfigError, Scenario, _build, load_scenario
from isp_hil.runtime.tomlfile import read_toml

CLOCKS = ("lockstep", "realtime")
#: How the drives run: separate, a process per drive (drive1..3); rack, one process
#: carrying the three nodes (drives), as a multi-axis drive does.
DRIVE_LAYOUTS = ("separate", "rack")


def drive_process_name(node_ids) -> str:
    """The service name of a drive process: drive2 for one node, drives for a rack."""
    return f"drive{node_ids[0]}" if len(node_ids) == 1 else "drives"


def drive_processes(layout: str = "separate") -> dict[str, tuple[int, ...]]:
    """The drive processes of a layout and the nodes each carries."""
    if layout == "rack":
        return {drive_process_name(DRIVE_NODE_IDS): DRIVE_NODE_IDS}
    return {drive_process_name((n,)): (n,) for n in DRIVE_NODE_IDS}


def service_names(drives: str = "separate") -> tuple[str, ...]:
    """Every service of a run, with its drives laid out as ``drives`` says."""
    return ("vessel", "plant", *drive_processes(drives), "ins", "controller")


SERVICES = service_names()


@dataclass
class RunSettings:
    clock: str = "lockstep"
    duration_s: float = 20.0
    seed: int = 1
    controller: str = "stc"
    scenario: str = ""  # scenario TOML; empty: the paper's scenario
    run_dir: str = "runs/latest"
    faults: str = ""  # fault plan TOML (isp_hil.runtime.faults); empty: none
    record: str = ""  # MCAP file a recorder service writes; empty: no recording
    #: Real time: a cycle whose TPDOs did not all come this long after SYNC runs with
    #: what came (a deadline miss); 0: just before the next SYNC.
    cycle_deadline_ms: float = 0.0
    #: The emulated drives' RPDO watchdog (0x1400 sub5), ms; 0 keeps the EDS's 3 ms.
    rpdo_timeout_ms: int = 0
    #: Give up when a lockstep step waits longer than this (a service died).
    step_timeout_s: float = 10.0
    #: The control (SYNC) rate, Hz; 0: the scenario's (1 kHz, the paper's).
    rate_hz: float = 0.0
    #: The scenario's preset (isp_hil.runtime.scenario.PRESETS); empty: the scenario file's
    #: ``preset`` key, else hardware.
    preset: str = ""
    #: One process per drive (separate) or one for the three (rack): DRIVE_LAYOUTS.
    drives: str = "separate"
    #: Real time, every service on one host: the shared file through which the plant
    #: and the drives pass the truth and the torques (isp_hil.runtime.transport.shaft),
    #: not Zenoh. Empty: over Zenoh.
    shaft: str = ""


@dataclass
class ZenohSettings:
    """The endpoints of a service's Zenoh session. The session itself comes from
    ``zenoh_session.open_session``, which disables multicast scouting: a service
    reaches only these explicit endpoints."""

    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    #: client: every sample through the router. peer: a mesh of peers, each listening
    #: on ``listen`` and meeting the others through the router's gossip (its
    #: ``isp-hil router --gossip``); samples then go straight from peer to peer.
    mode: str = "client"
    listen: list[str] = field(default_factory=list)
    #: A secured run's certificate folder (isp-hil certs): mutual TLS, each service
    #: presenting the certificate of its own name. Empty: plain TCP.
    certs: str = ""


SYNC_PRODUCERS = ("controller", "cyclic", "drive")


@dataclass
class CanSettings:
    interface: str = "zenoh"  # any python-can interface: zenoh, socketcan, virtual, ...
    channel: str = "can0"
    #: Real time: who times SYNC. controller: the controller's absolute schedule.
    #: cyclic: the bus's cyclic send task (python-can's send_periodic), which on
    #: SocketCAN is the kernel's broadcast manager (CAN_BCM), as Linux masters use;
    #: the controller opens each cycle as the SYNC comes. drive: drive node 1 is the
    #: SYNC producer (CiA 301 allows any node to be: object 0x1005 bit 30) on its own
    #: absolute schedule, and sends SYNC with the TPDOs it samples at it; the
    #: controller, a SYNC consumer, opens each cycle as the SYNC comes.
    sync: str = "controller"


@dataclass
class MavlinkSettings:
    #: The controller's INS link: zenoh:<link>, udpin:HOST:PORT, udpout:HOST:PORT,
    #: /dev/ttyUSB0,115200 or serial:DEV:BAUD.
    url: str = "zenoh:ins"
    #: The INS emulator's end of the link (udpout:... when the controller has udpin:...).
    ins_url: str = "zenoh:ins"


@dataclass
class RunConfig:
    run: RunSettings = field(default_factory=RunSettings)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    can: CanSettings = field(default_factory=CanSettings)
    mavlink: MavlinkSettings = field(default_factory=MavlinkSettings)

    def validate(self) -> None:
        r = self.run
        if r.clock not in CLOCKS:
            raise ConfigError(f"run.clock must be one of {', '.join(CLOCKS)}, got {r.clock!r}")
        if not r.duration_s > 0:
            raise ConfigError(f"run.duration_s must be > 0, got {r.duration_s}")
        if not (r.cycle_deadline_ms == 0 or 0.05 <= r.cycle_deadline_ms <= 100):
            raise ConfigError(
                f"run.cycle_deadline_ms must be 0 (the next SYNC) or within 0.05..100, "
                f"got {r.cycle_deadline_ms}"
            )
        if not 0 <= r.rpdo_timeout_ms <= 65535:
            raise ConfigError(
                f"run.rpdo_timeout_ms must be within 0..65535, got {r.rpdo_timeout_ms}"
            )
        if not r.step_timeout_s > 0:
            raise ConfigError("run.step_timeout_s must be > 0")
        if not (r.rate_hz == 0 or 1 <= r.rate_hz <= 10000):
            raise ConfigError(
                f"run.rate_hz must be 0 (the scenario's) or 1..10000, got {r.rate_hz}"
            )
        if r.drives not in DRIVE_LAYOUTS:
            raise ConfigError(
                f"run.drives must be one of {', '.join(DRIVE_LAYOUTS)}, got {r.drives!r}"
            )
        if r.shaft and r.clock != "realtime":
            raise ConfigError(
                "run.shaft needs run.clock realtime: in lockstep the drives' torques "
                "are the plant's barrier, on Zenoh"
            )
        if self.can.sync not in SYNC_PRODUCERS:
            raise ConfigError(
                f"can.sync must be one of {', '.join(SYNC_PRODUCERS)}, got {self.can.sync!r}"
            )
        if self.can.sync != "controller" and r.clock != "realtime":
            raise ConfigError(
                f"can.sync = {self.can.sync} needs run.clock realtime: in lockstep SYNC is the step"
            )
        if self.can.sync != "controller" and r.cycle_deadline_ms:
            raise ConfigError(
                "run.cycle_deadline_ms needs can.sync controller: with a SYNC the "
                "controller does not time, a cycle closes at the next SYNC"
            )
        if self.zenoh.mode not in ("client", "peer"):
            raise ConfigError(f"zenoh.mode must be client or peer, got {self.zenoh.mode!r}")
        if self.zenoh.certs and self.zenoh.mode != "client":
            # A peer link bypasses the routers, and with them the access control.
            raise ConfigError("zenoh.certs (a secured run) needs zenoh.mode client")
        if (self.zenoh.mode == "peer") != bool(self.zenoh.listen):
            raise ConfigError(
                "zenoh.listen: a peer needs listen endpoints (the other peers connect to "
                "them), a client has none"
            )
        from isp_hil.runtime.transport.zenoh_session import ZenohConfigError, parse_endpoints

        try:
            parse_endpoints(self.zenoh.listen)
            parse_endpoints(self.zenoh.connect)
        except ZenohConfigError as exc:
            raise ConfigError(f"zenoh.connect: {exc}") from exc

    def scenario(self) -> Scenario:
        """The scenario with this run's duration, seed and controller."""
        overrides = {"controller": {"rate_hz": self.run.rate_hz}} if self.run.rate_hz else {}
        scenario = load_scenario(
            self.run.scenario or None, preset=self.run.preset or None, overrides=overrides
        )
        scenario.duration_s = self.run.duration_s
        scenario.seed = self.run.seed
        scenario.controller.kind = self.run.controller
        scenario.validate()
        return scenario

    @property
    def run_dir(self) -> Path:
        return Path(self.run.run_dir)

    def to_toml(self) -> str:
        """Every setting, one table per section: what :func:`load_run_config` reads."""
        return tomli_w.dumps(asdict(self))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())


def load_run_config(path: str | Path) -> RunConfig:
    config = _build(RunConfig, read_toml(path, "run config", ConfigError), "")
    config.validate()
    config.scenario()  # fail now, not in the middle of a run
    from isp_hil.runtime.faults import load_fault_plan

    load_fault_plan(config.run.faults)
    return config
