"""``isp-hil group``: several services of a run in one process.

::

    isp-hil group --config run.toml plant drives ins

Each service runs as ``isp-hil service`` would run it, with its own name,
health, tokens, counters and reports, but all share one Zenoh session, so what
one publishes reaches the others in the process as a local delivery: no socket,
no other process to wake (``isp_hil.runtime.service.group_main``). The bus
cannot tell: the frames, MAVLink bytes and messages are the same. Names: the
service names of a run (``drives`` is the rack of the three drives, ``driveN``
one drive); the recorder records apart.
"""

from __future__ import annotations

import argparse
import importlib

from isp_hil.runtime.runconfig import drive_processes

#: The service modules a group can hold (the recorder's command line is its own).
MODULES = {
    "vessel": "services.vessel.service",
    "plant": "services.plant.service",
    "ins": "services.sensors.ins_service",
    "controller": "services.controller.service",
}
DRIVE_MODULE = "services.drive.service"
#: A drive process's name -> its nodes (drive1..3, and drives: the rack).
DRIVES = {**drive_processes("separate"), **drive_processes("rack")}


def group_name(names: list[str]) -> str:
    """The process's name, for its log, its CPU time and start_all: ``plant+drives+ins``."""
    return "+".join(names)


def check_members(names: list[str]) -> None:
    """ValueError for a name that is no service a group can hold, a name given
    twice, or a drive given alone and in the rack."""
    unknown = [n for n in names if n not in MODULES and n not in DRIVES]
    if unknown:
        choices = ", ".join([*MODULES, *DRIVES])
        raise ValueError(f"no such service for a group: {', '.join(unknown)} (one of {choices})")
    nodes = [node for n in names for node in DRIVES.get(n, ())]
    if len(set(names)) != len(names) or len(set(nodes)) != len(nodes):
        raise ValueError(f"a service or drive given twice: {' '.join(names)}")
    if len(names) < 2:
        raise ValueError("a group holds two services or more")


def members(names: list[str]) -> list[tuple[str, object, argparse.Namespace]]:
    out = []
    for name in names:
        if name in DRIVES:
            module, args = DRIVE_MODULE, argparse.Namespace(node_id=list(DRIVES[name]))
        else:
            module, args = MODULES[name], argparse.Namespace()
        out.append((name, importlib.import_module(module).run, args))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="isp-hil group", description=__doc__)
    parser.add_argument("--config", required=True, metavar="FILE", help="run config (TOML)")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("names", nargs="+", metavar="SERVICE", help="e.g. plant drives ins")
    args = parser.parse_args(argv)
    try:
        check_members(args.names)
    except ValueError as exc:
        parser.error(str(exc))
    from isp_hil.runtime.service import group_main

    return group_main(group_name(args.names), members(args.names), args.config, args.log_level)
