"""A drive's real-time cycle accounting, on its own: which cycles it counts as
missed, and why.

A real drive service (its CANopen node) on a python-can ``virtual`` bus, handed
SYNC frames with the stamps a SYNC producer gives them and RPDOs as they come.
"""

from __future__ import annotations

import itertools
import time

import can
import pytest

from bus_schemas import drive_profile
from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime, ServiceError
from services.drive.service import MISS_CAUSES, DriveService

_channels = itertools.count()
H = 1e-3  # the SYNC period, s


def drive_runtime(tmp_path, shaft: str = "") -> Runtime:
    """A real-time drive1's runtime on a virtual bus of its own, with no session."""
    config = RunConfig()
    config.run.clock = "realtime"
    config.run.run_dir = str(tmp_path)
    config.run.shaft = shaft
    config.can.interface = "virtual"
    config.can.channel = f"test-drive-cycle-{next(_channels)}"
    return Runtime("drive1", config, session=None)


@pytest.fixture
def axis(tmp_path):
    runtime = drive_runtime(tmp_path)
    runtime.publish = lambda key, payload: None  # no session to publish on
    drives = DriveService(runtime, [1])
    axis = drives.axes[0]
    axis.node.start(0.0)
    start = can.Message(
        arbitration_id=drive_profile.NMT_ID,
        data=bytes((drive_profile.NMT_START, 1)),
        is_extended_id=False,
    )
    axis.node.handle(start, 0.0)
    assert axis.node.nmt_state == drive_profile.NMT_OPERATIONAL
    yield axis
    runtime.stop.set()  # the bus's reader thread ends
    drives.close()


def sync(axis, stamp: float) -> None:
    axis.on_sync_realtime(
        can.Message(arbitration_id=drive_profile.SYNC_ID, is_extended_id=False, timestamp=stamp)
    )


def test_each_missed_cycle_is_counted_once_under_its_cause(axis):
    w = time.time()
    sync(axis, w)  # SYNC 0: the first, no cycle before it
    axis.on_rpdo_realtime()  # RPDO 0 at once
    sync(axis, w + H)  # SYNC 1: cycle 0 made it
    assert (axis.cycles, axis.missed_cycles) == (1, 0)

    sync(axis, w + 2 * H)  # SYNC 2 and no RPDO 1 before it
    assert axis.missed_by_cause["no_rpdo_by_next_sync"] == 1

    axis.on_rpdo_realtime()  # RPDO 2
    sync(axis, w + 5 * H)  # SYNC 5: SYNCs 3 and 4 never came
    assert axis.missed_by_cause["sync_not_sent"] == 2
    assert axis.missed_by_cause["no_rpdo_by_next_sync"] == 1  # RPDO 2 came before it

    axis.on_rpdo_realtime()  # RPDO 5
    while time.time() < w + 7.5 * H:  # let SYNC 6's stamp fall 1.5 periods behind
        time.sleep(H)
    sync(axis, w + 6 * H)  # SYNC 6
    axis.on_rpdo_realtime()  # RPDO 6, before SYNC 7 but after it was due
    axis.on_rpdo_realtime()  # a second RPDO in the cycle counts nothing more
    assert axis.missed_by_cause["rpdo_after_next_sync_due"] == 1

    report = axis.report()
    assert report["cycles"] == 1 + 1 + 3 + 1
    assert report["missed_by_cause"] == {
        "no_rpdo_by_next_sync": 1,
        "rpdo_after_next_sync_due": 1,
        "sync_not_sent": 2,
    }
    assert report["missed_cycles"] == sum(report["missed_by_cause"].values()) == 4
    assert set(report["missed_by_cause"]) == set(MISS_CAUSES)


def test_a_shaft_that_is_not_there_stops_the_drive_with_a_clear_error(tmp_path):
    runtime = drive_runtime(tmp_path, shaft=str(tmp_path / "no-shaft"))
    with pytest.raises(ServiceError, match="cannot map the shaft"):
        DriveService(runtime, [1])
    runtime.stop.set()
