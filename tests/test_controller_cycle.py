"""The controller's real-time cycle, on its own: which data a cycle takes as fresh.

A real controller service (its CANopen master, supervisor and law) on a python-can
``virtual`` bus, handed real TPDO frames and MAVLink bytes as its receiving thread
would hand them, with the cycles opened as its schedule opens them.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bus_schemas import drive_profile
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.core.ins_sample import InsSample
from isp_hil.launcher import free_port
from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime
from services.controller.canopen_master import _TPDO_FIELDS
from services.controller.service import ControllerService

_channels = itertools.count()
ROOT = Path(__file__).resolve().parents[1]
OPERATION_ENABLED = 0x0027  # statusword


def make_controller(tmp_path, sync: str = "controller"):
    config = RunConfig()
    config.run.clock = "realtime"
    config.run.run_dir = str(tmp_path)
    config.can.interface = "virtual"
    config.can.channel = f"test-controller-cycle-{next(_channels)}"
    config.mavlink.url = f"udpin:127.0.0.1:{free_port()}"
    config.can.sync = sync
    runtime = Runtime("controller", config, session=None)
    published: list[str] = []
    runtime.publish = lambda key, payload: published.append(key)  # no session to publish on
    runtime.health = lambda *a, **k: None
    service = ControllerService(runtime)
    for st in service.node_states:
        st.started = True  # as after NMT start
    yield service
    runtime.stop.set()  # the bus's reader thread ends
    service.bus.shutdown()
    service.link.close()


@pytest.fixture
def controller(tmp_path):
    yield from make_controller(tmp_path)


@pytest.fixture
def sync_consumer(tmp_path):
    """The controller of ``[can] sync = "drive"``: drive node 1 produces SYNC."""
    yield from make_controller(tmp_path, "drive")


def tpdos(service: ControllerService) -> list[can.Message]:
    """The six TPDOs of a cycle: every drive enabled, at rest at zero."""
    frames = []
    for cob_id, (_, _, codec, fields) in sorted(service.master._tpdo_codecs.items()):
        values = [0] * len(codec.format.lstrip("<"))
        sw = fields[_TPDO_FIELDS.index(drive_profile.OD_STATUSWORD)]
        if sw is not None:
            values[sw] = OPERATION_ENABLED
        frames.append(
            can.Message(arbitration_id=cob_id, data=codec.pack(*values), is_extended_id=False)
        )
    return frames


def ins_bytes(encoder: InsEncoder, t: float) -> bytes:
    zero = np.zeros(3)
    return encoder.encode(InsSample(t, np.array([1.0, 0.0, 0.0, 0.0]), zero, zero, zero, zero))


def run_cycle(
    service: ControllerService, encoder: InsEncoder, k: int, bursts: bool = False
) -> None:
    """Cycle k as the real-time loop runs it: opened at its SYNC, closed by its last
    TPDO. ``bursts``: each drive's TPDOs come as one ``can_data`` event (a Zenoh
    burst's frames as pairs), else each as a message."""
    t = k * service.h
    service.open(k, t, 0.0)
    service.on_realtime_event("mavlink", "", ins_bytes(encoder, t))
    frames = tpdos(service)
    if bursts:
        by_drive = sorted(frames, key=lambda m: m.arbitration_id & 0x7F)  # node id
        pairs = [(m.arbitration_id, bytes(m.data)) for m in by_drive]
        for start in range(0, len(pairs), 2):
            assert service.open_cycle is not None, "closed before its last TPDO"
            service.on_realtime_event("can_data", "", pairs[start : start + 2])
    else:
        for frame in frames:
            service.on_realtime_event("can", "", frame)
    assert service.open_cycle is None, "the cycle's last TPDO closes it"


@pytest.mark.parametrize("bursts", [False, True], ids=["messages", "bursts"])
def test_after_a_stall_the_tpdos_answering_the_open_sync_are_fresh(controller, bursts):
    """A process stalled for longer than the joints' staleness limit skips cycles;
    the TPDOs that answer the next SYNC are that cycle's data, not stale ones: the
    law runs on, with no hold and no restart."""
    encoder = InsEncoder()
    for k in range(1000, 1005):
        run_cycle(controller, encoder, k, bursts)
    supervisor = controller.supervisor
    assert supervisor.active_since == pytest.approx(1.0)
    law = supervisor.law
    run_cycle(controller, encoder, 1100, bursts)  # 95 cycles skipped: a 95 ms stall
    assert supervisor.holds == 0
    assert supervisor.law is law, "the law was restarted"
    k, t, active, _, _ = controller._to_record
    assert (k, active) == (1100, True)


def test_a_cycle_whose_tpdos_do_not_come_runs_on_the_old_data_and_holds(controller):
    """The other side: the joint data of cycles long past are stale at the deadline."""
    encoder = InsEncoder()
    for k in range(1000, 1005):
        run_cycle(controller, encoder, k)
    controller.open(1100, 1.1, 0.0)
    controller.on_realtime_event("mavlink", "", ins_bytes(encoder, 1.1))
    controller.close_late_cycle()
    assert controller.supervisor.holds == 1
    assert controller.deadline_misses == 1
    assert controller._to_record[2] is False


def test_tpdos_that_come_before_a_drives_sync_answer_it(sync_consumer):
    """With a drive's SYNC, drive 1's process sends SYNC (with its TPDOs) and the
    other drives' processes their TPDOs, over other Zenoh links: those can come
    before the SYNC they answer, before or after the last cycle closed. They answer
    that SYNC: each cycle closes with its last TPDO, none at the next SYNC."""
    c = sync_consumer
    c.offset = 1.0 - time.monotonic()  # the plant's clock: t = 1 s now
    c.on_realtime_event("mavlink", "", ins_bytes(InsEncoder(), 1.0))
    node = {n: [(m.arbitration_id, bytes(m.data)) for m in tpdos(c) if m.arbitration_id & 0x7F == n]
            for n in (1, 2, 3)}  # fmt: skip
    sync = (drive_profile.SYNC_ID, b"")
    c.on_realtime_event("can_data", "", node[2])  # before SYNC k, no cycle open
    c.on_realtime_event("can_data", "", [sync, *node[1]])
    assert c.open_cycle is not None  # it waits for drive 3 only
    c.on_realtime_event("can_data", "", node[3])
    assert c.open_cycle is None
    c.on_realtime_event("can_data", "", [sync, *node[1]])  # SYNC k+1
    c.on_realtime_event("can_data", "", node[2])
    c.on_realtime_event("can_data", "", node[2])  # k+2's, before drive 3's of k+1
    c.on_realtime_event("can_data", "", node[3])
    assert c.open_cycle is None
    c.on_realtime_event("can_data", "", [sync, *node[1]])  # SYNC k+2
    c.on_realtime_event("can_data", "", node[3])
    assert c.open_cycle is None
    assert c.deadline_misses == 0 and len(c.sync_stamps) == 3
    assert c.series.rows == 3


WARM_UP_CHECK = """
import sys, tempfile
from isp_hil.launcher import free_port
from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime
from isp_hil.core import quaternion
from services.controller import kernels
from services.controller.service import ControllerService

config = RunConfig()
config.run.clock = "realtime"
config.run.controller = sys.argv[1]
config.run.run_dir = tempfile.mkdtemp()
config.can.interface = "virtual"
config.can.channel = "test-controller-warm-up"
config.mavlink.url = f"udpin:127.0.0.1:{free_port()}"
service = ControllerService(Runtime("controller", config, session=None))
law = kernels.stc_hosmo_step if sys.argv[1] == "stc-hosmo" else kernels.stc_step
cycle = {"law": law, "joint hold": kernels.joint_hold, "to_rpy": quaternion.to_rpy}
before = sorted(name for name, kernel in cycle.items() if kernel.signatures)
service.warm_up()
after = sorted(name for name, kernel in cycle.items() if not kernel.signatures)
print(before, after)
service.bus.shutdown()
service.link.close()
"""


@pytest.mark.parametrize("kind", ["stc", "stc-hosmo"])
def test_warm_up_loads_every_kernel_a_cycle_can_call(kind):
    """In a fresh process (numba loads a cached kernel at its first call): after
    ``warm_up`` no kernel is left for a cycle to load, neither the law's nor the
    joint hold's, which the first cycle with stale data calls: waiting for numba's
    cache there would hold that cycle's RPDOs up past the EDS's RPDO watchdog."""
    out = subprocess.run(
        [sys.executable, "-c", WARM_UP_CHECK, kind],
        capture_output=True, text=True, timeout=120, cwd=ROOT, check=True,
    ).stdout  # fmt: skip
    assert out.split("\n")[-2] == "[] []"  # none loaded before, none left after
