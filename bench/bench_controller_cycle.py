"""CPU time of one controller cycle's Python, warm, in one process: the controller
service's own handlers (CANopen master, supervisor, law, RPDOs, telemetry) fed a
cycle as a producing drive sends it, with no other process.

The service runs on the Zenoh CAN carrier and MAVLink link, over a Zenoh session
that reaches no other (no endpoint, no scouting): what it sends takes its whole
path and goes nowhere. Each cycle is one ``can_data`` event, SYNC then the six
TPDOs of three enabled drives, and every 5th cycle an INS sample's MAVLink bytes
(made beforehand) first (200 Hz under 1 kHz control), handed to
``on_realtime_event`` as the bus's receiving thread hands them (``[can] sync =
"drive"``), cycle k at plant time k ms.
Prints us of thread CPU time per cycle, the median of --repeat runs of --cycles
cycles each.

In the running system the same code costs 2.5-3 times this (bench_controller.py:
each cycle starts from caches that other processes emptied); this figure is the
one to compare interpreters and changes to the cycle's Python by.
Usage: python bench/bench_controller_cycle.py [--cycles 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bus_schemas import drive_profile
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.core.ins_sample import InsSample
from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime
from isp_hil.runtime.transport.zenoh_session import open_session
from services.controller.canopen_master import _TPDO_FIELDS
from services.controller.service import ControllerService

STATUS_OPERATION_ENABLED = 0x0027
WARM_CYCLES = 2000


def controller(run_dir: Path, session, cycles: int) -> ControllerService:
    """The service on the Zenoh CAN carrier and MAVLink link, over a session that
    reaches nobody: every publication takes its whole path and goes nowhere. Its
    run lasts past ``cycles`` cycles (a SYNC after the run's end opens none)."""
    config = RunConfig()
    config.run.clock = "realtime"
    config.run.duration_s = (cycles + 1) / 1000.0 + 1.0
    config.run.run_dir = str(run_dir)
    config.can.sync = "drive"
    runtime = Runtime("controller", config, session=session)
    runtime.health = lambda *a, **k: None
    service = ControllerService(runtime)
    for st in service.node_states:
        st.started = True  # as after NMT start
    return service


def alone():
    """A Zenoh session with no endpoint and no scouting: no other session can reach it."""
    return open_session("peer", connect=[], listen=[])


def cycle_frames(service: ControllerService) -> list[tuple[int, bytes]]:
    """SYNC and the six TPDOs of a cycle, node by node, as drive 1 of a rack sends them."""
    frames = []
    for cob_id, (_, _, codec, fields) in service.master._tpdo_codecs.items():
        values = [0] * len(codec.format.lstrip("<"))
        sw = fields[_TPDO_FIELDS.index(drive_profile.OD_STATUSWORD)]
        if sw is not None:
            values[sw] = STATUS_OPERATION_ENABLED
        frames.append((cob_id, codec.pack(*values)))
    frames.sort(key=lambda f: (f[0] & 0x7F, f[0]))
    return [(drive_profile.SYNC_ID, b""), *frames]


def run(cycles: int) -> float:
    with tempfile.TemporaryDirectory() as tmp, contextlib.closing(alone()) as session:
        service = controller(Path(tmp), session, WARM_CYCLES + cycles)
        try:
            burst, h, zero = cycle_frames(service), service.h, np.zeros(3)
            level = np.array([1.0, 0.0, 0.0, 0.0])
            encoder = InsEncoder()
            # The INS's bytes made beforehand: cycle k at plant time k * h.
            ins = [
                encoder.encode(InsSample(k * h, level, zero, zero, zero, zero))
                for k in range(0, WARM_CYCLES + cycles, 5)
            ]
            handle = service.on_realtime_event

            def cycle(k: int) -> None:
                service.offset = k * h - time.monotonic()  # the cycle's plant time: k * h
                if k % 5 == 0:
                    handle("mavlink", "", ins[k // 5])
                handle("can_data", "", list(burst))

            for k in range(WARM_CYCLES):
                cycle(k)
            if service.supervisor.active_since is None or service.deadline_misses:
                sys.exit("the law did not run every cycle: the figure would not be a cycle's")
            rows, start = service.series.rows, time.thread_time()
            for k in range(WARM_CYCLES, WARM_CYCLES + cycles):
                cycle(k)
            elapsed = time.thread_time() - start
            closed = service.series.rows - rows
            if service.supervisor.holds or service.deadline_misses or closed != cycles:
                sys.exit(
                    f"{closed} of {cycles} cycles closed by their TPDOs, "
                    f"{service.supervisor.holds} holds: the figure would not be a cycle's"
                )
            return elapsed / cycles * 1e6
        finally:
            service.runtime.stop.set()
            service.bus.shutdown()
            service.link.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    runs = [run(args.cycles) for _ in range(args.repeat)]
    print(
        f"controller cycle, warm, in process ({platform.python_implementation()} "
        f"{platform.python_version()}, {sys.executable}): median "
        f"{statistics.median(runs):.1f} us of CPU per cycle "
        f"(runs {', '.join(f'{x:.1f}' for x in runs)})"
    )


if __name__ == "__main__":
    main()
