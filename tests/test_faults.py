"""Fault plans: parsing, determinism, and what the controller does under them."""

import numpy as np
import pytest

from isp_hil.faults import FaultInjector, can_object, load_fault_plan
from isp_hil.scenario import Scenario, ScenarioError
from isp_hil.sim import run


def plan(tmp_path, text):
    path = tmp_path / "faults.toml"
    path.write_text(text)
    return load_fault_plan(path)


def test_cob_ids_map_to_canopen_objects():
    assert can_object(0x080) == ("SYNC", None)
    assert can_object(0x182) == ("TPDO", 2)
    assert can_object(0x283) == ("TPDO", 3)
    assert can_object(0x201) == ("RPDO", 1)
    assert can_object(0x701) == ("HEARTBEAT", 1)
    assert can_object(0x081) == ("EMCY", 1)


@pytest.mark.parametrize(
    "text, message",
    [
        ('[[fault]]\nkind = "meteor"\n', "kind must be one of"),
        ('[[fault]]\nkind = "can_drop"\nfraction = 1.5\n', "fraction"),
        ('[[fault]]\nkind = "can_drop"\nobjects = ["PDO"]\n', "objects"),
        ('[[fault]]\nkind = "can_drop"\nfrac = 0.1\n', "unknown key"),
        ('[[fault]]\nkind = "encoder_offset"\nnode = 7\n', "node"),
        ('[[fault]]\nkind = "kill"\nservice = "plant"\n', "service"),
        ("[[fault]\n", "not valid TOML"),
    ],
)
def test_bad_plans_are_refused_with_a_clear_message(tmp_path, text, message):
    with pytest.raises(ScenarioError, match=message):
        plan(tmp_path, text)


def test_same_seed_same_decisions_and_fraction_respected(tmp_path):
    p = plan(tmp_path, '[[fault]]\nkind = "can_drop"\nobjects = ["TPDO"]\nfraction = 0.2\n')
    a, b = FaultInjector(p, 3, "drive1"), FaultInjector(p, 3, "drive1")
    da = [len(a.can_frame(k * 1e-3, 0x181, b"\x00" * 6)) for k in range(5000)]
    db = [len(b.can_frame(k * 1e-3, 0x181, b"\x00" * 6)) for k in range(5000)]
    assert da == db
    assert np.mean(np.array(da) == 0) == pytest.approx(0.2, abs=0.02)
    # Other objects are untouched.
    assert all(len(a.can_frame(0.0, 0x201, b"\x00" * 4)) == 1 for _ in range(100))
    assert a.counts["can_drop"] == da.count(0)


def test_duplicate_corrupt_and_delay(tmp_path):
    p = plan(
        tmp_path,
        '[[fault]]\nkind = "can_duplicate"\nobjects = ["RPDO"]\n'
        '[[fault]]\nkind = "can_corrupt"\nobjects = ["TPDO"]\n'
        '[[fault]]\nkind = "can_delay"\nobjects = ["SYNC"]\ncycles = 3\n',
    )
    inj = FaultInjector(p, 1, "x")
    assert len(inj.can_frame(0.0, 0x202, b"\x0f\x00\x10\x00")) == 2
    ((_, data, _),) = inj.can_frame(0.0, 0x182, b"\x00" * 6)
    assert data != b"\x00" * 6 and len(data) == 6
    assert inj.can_frame(0.0, 0x080, b"") == [(0x080, b"", 3)]


def test_windows_and_biases_report_start_and_end(tmp_path):
    p = plan(
        tmp_path, '[[fault]]\nkind = "gyro_bias"\ndps = [0.1, 0, 0]\nstart_s = 1.0\nend_s = 2.0\n'
    )
    inj = FaultInjector(p, 1, "ins")
    assert not inj.gyro_bias(0.5).any()
    assert inj.gyro_bias(1.5)[0] == pytest.approx(np.deg2rad(0.1))
    assert not inj.gyro_bias(2.5).any()
    assert [e.get("phase") for e in inj.take_events()] == ["start", "end"]


def test_ins_outage_holds_the_joints_then_tracking_recovers(tmp_path):
    p = plan(tmp_path, '[[fault]]\nkind = "ins_outage"\nstart_s = 12.0\nend_s = 14.0\n')
    r = run(Scenario(duration_s=22.0), progress=False, faults=p)
    assert r.metrics["holds"] == 1
    t, q = r.series["t"], r.series["q"]
    held = (t > 12.1) & (t < 14.0)
    # The joints stay where they were (the camera moves with the ship, nothing falls).
    assert np.max(np.abs(q[held] - q[held][0])) < np.deg2rad(0.5)
    rpy = np.rad2deg(np.abs(r.series["rpy_err"]))
    peak = rpy[held].max()
    assert peak < 10.0
    # Tracking comes back on the sliding surface's 2 s time constant (K_c = 1).
    assert rpy[t > 21.0].max() < 0.05 * peak


def test_dropped_tpdos_degrade_tracking_gracefully(tmp_path):
    p = plan(tmp_path, '[[fault]]\nkind = "can_drop"\nobjects = ["TPDO"]\nfraction = 0.05\n')
    r = run(Scenario(duration_s=4.0), progress=False, faults=p)
    assert r.metrics["faults_injected"]["can_drop"] > 500
    assert r.metrics["holds"] == 0
    rpy = np.rad2deg(np.abs(r.series["rpy_err"]))
    assert rpy[-1].max() < rpy[0].max() / 2  # still converging from the initial offset
