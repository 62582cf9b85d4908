"""Fault plans: parsing, determinism, and what the controller does under them."""

import json

import numpy as np
import pytest

from isp_hil.runtime.fault_injector import FaultInjector
from isp_hil.runtime.faults import can_object, load_fault_plan
from isp_hil.runtime.scenario import ConfigError, Scenario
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
    with pytest.raises(ConfigError, match=message):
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


def test_a_killed_controller_faults_the_drives_and_a_restarted_one_resumes(tmp_path):
    """End to end, in real time (lockstep would stop with its master): SIGKILL the
    controller at 6 s, start it again 1.5 s later. Every drive's RPDO watchdog fires:
    torque off, EMCY 0x8250, Fault in the statusword; the new controller resets the
    faults through the state machine, boots the drives and controls again."""
    from e2e import start_all

    from bus_schemas import can_frame, drive_profile, keys
    from isp_hil.runtime.recording import read_samples

    # 100 Hz: at 250 Hz the eight processes keep two cores so busy that the drives'
    # 50 ms RPDO watchdogs also fire now and then with the controller alive (19-31
    # drive faults a run here), and a run could end in one of those recoveries.
    scenario = tmp_path / "rt100.toml"
    scenario.write_text("[controller]\nrate_hz = 100.0\n")
    faults = tmp_path / "kill.toml"
    faults.write_text(
        '[[fault]]\nkind = "kill"\nservice = "controller"\nstart_s = 6.0\nrestart_after_s = 1.5\n'
    )
    run_dir, mcap = tmp_path / "run", tmp_path / "kill.mcap"
    start_all(
        # The controller may take seconds to boot the drives on a loaded host, and a
        # restarted one loads its compiled kernels first (2-5 s here): kill it at 6 s.
        "--clock", "realtime", "--duration", "20", "--scenario", str(scenario),
        "--faults", str(faults), "--record", str(mcap), "--run-dir", str(run_dir),
    )  # fmt: skip
    events = [json.loads(line) for line in (run_dir / "fault_events.jsonl").open()]
    assert [(e["kind"], e["service"]) for e in events] == [
        ("kill", "controller"),
        ("restart", "controller"),
    ]
    kill, restart = events
    plant = np.load(run_dir / "plant_series.npz")
    t, tau = plant["t"], plant["tau"]
    assert np.any(tau[(t > 1.0) & (t < kill["t"])] != 0)  # controlled before the kill
    off = t[(t > kill["t"]) & np.all(tau == 0, axis=1)]
    assert off.size and off[0] - kill["t"] < 0.5  # watchdog 50 ms, plus this busy host
    assert np.all(tau[(t > kill["t"] + 0.5) & (t < restart["t"])] == 0)
    assert np.any(tau[t > restart["t"] + 1.0] != 0)  # controlled again

    emcy: dict[int, list[int]] = {n: [] for n in (1, 2, 3)}
    states: dict[int, list[tuple[float, object]]] = {n: [] for n in (1, 2, 3)}
    recorded_faults = []
    for s in read_samples(mcap):
        if s.key == keys.fault_event():
            recorded_faults.append(json.loads(s.payload))
        if s.key != keys.can_frames("can0"):
            continue
        # When a frame was sent (its sender's clock, this host's): the recorder may get
        # the frames of the outage only once the new controller is up (seen: 3.8 s late).
        _, _, _, cob, sent, _ = can_frame.HEADER.unpack_from(s.payload)
        data, node = s.payload[can_frame.HEADER_SIZE :], cob & 0x7F
        if cob - node == drive_profile.EMCY_BASE and node in emcy and sent > kill["wall"] - 0.5:
            emcy[node].append(int.from_bytes(data[:2], "little"))  # the kill is logged late
        elif node in states and cob == drive_profile.tpdo_id(node):
            states[node].append((sent, drive_profile.state_from_statusword(data[0] | data[1] << 8)))
    S = drive_profile.Cia402State
    for n in (1, 2, 3):
        assert drive_profile.EMCY_RPDO_TIMEOUT in emcy[n], n
        # No SYNC while the master is away, so no TPDO: the first one after the restart
        # answers the new master's first SYNC, in Fault; the way back to Operation
        # enabled goes through Fault reset -> Switch on disabled.
        away = [st for w, st in states[n] if kill["wall"] + 0.5 < w < restart["wall"]]
        assert away == [], (n, away[:5])
        after = [st for w, st in states[n] if w > restart["wall"]]
        assert after[0] == S.FAULT and after[-1] == S.OPERATION_ENABLED, (n, after[:5])
        back = after.index(S.OPERATION_ENABLED)
        assert S.SWITCH_ON_DISABLED in after[:back], (n, after[:back])
    assert (run_dir / "controller.log").read_text().count("drives enabled: control on") == 2
    assert [(e["kind"], e["target"]) for e in recorded_faults if e["service"] == "start_all"] == [
        ("kill", "controller"),
        ("restart", "controller"),
    ]


def test_the_distributed_controller_holds_through_ins_and_drive_outages(tmp_path):
    """End to end in lockstep: the INS silent 1.5-2.0 s (the joints are held where
    they were), drive 2 silent 3.0-3.2 s (no joint data: zero torque); the law
    restarts each time the data come back."""
    from e2e import start_all

    faults = tmp_path / "outages.toml"
    faults.write_text(
        '[[fault]]\nkind = "ins_outage"\nstart_s = 1.5\nend_s = 2.0\n'
        '[[fault]]\nkind = "drive_outage"\nnode = 2\nstart_s = 3.0\nend_s = 3.2\n'
    )
    run_dir = tmp_path / "run"
    start_all("--duration", "4.5", "--faults", str(faults), "--run-dir", str(run_dir))
    report = json.loads((run_dir / "controller_report.json").read_text())
    assert report["holds"] == 2
    log = (run_dir / "controller.log").read_text()
    assert log.count("stale or missing data") == 2
    assert log.count("data back: control law restarted") == 2
    computed = np.load(run_dir / "controller_series.npz")
    t, active, tau = computed["t"], computed["active"], computed["tau_cmd"]
    ins_out = (t > 1.56) & (t < 2.0)  # the INS is stale 50 ms after its last sample
    drive_out = (t > 3.03) & (t < 3.2)  # a drive's data 20 ms after its last TPDO
    assert not active[ins_out].any() and not active[drive_out].any()
    assert np.all(tau[drive_out] == 0)
    assert active[t > 3.3].all()
    plant = np.load(run_dir / "plant_series.npz")
    held = (plant["t"] > 1.6) & (plant["t"] < 2.0)
    q = plant["q"][held]
    assert np.max(np.abs(q - q[0])) < np.deg2rad(1.0)  # held in joint space (0.58 deg measured)


def test_a_drive_killed_in_a_run_with_a_shaft_leaves_no_torque_behind(tmp_path):
    """End to end, real time on one host (unrecorded: the truth and the torques go
    through the shaft): SIGKILL drive 2 at 4 s, start it again 2 s later. Its torque
    is off at the plant from its loss on, not its last one written to the shaft,
    and the restarted drive's torques reach the plant through the shaft again."""
    from e2e import start_all

    from bus_schemas import drive_profile
    from isp_hil.runtime.runconfig import load_run_config

    scenario = tmp_path / "rt100.toml"
    scenario.write_text("[controller]\nrate_hz = 100.0\n")  # as the chaos test, for two cores
    faults = tmp_path / "kill.toml"
    faults.write_text(
        '[[fault]]\nkind = "kill"\nservice = "drive2"\nstart_s = 4.0\nrestart_after_s = 2.0\n'
    )
    run_dir = tmp_path / "run"
    start_all(
        "--clock", "realtime", "--duration", "14", "--scenario", str(scenario),
        "--faults", str(faults), "--run-dir", str(run_dir),
    )  # fmt: skip
    assert load_run_config(run_dir / "run-local.toml").run.shaft
    events = [json.loads(line) for line in (run_dir / "fault_events.jsonl").open()]
    kill, restart = events
    assert (kill["kind"], restart["kind"]) == ("kill", "restart")
    plant = np.load(run_dir / "plant_series.npz")
    t, tau = plant["t"], plant["tau"][:, 1]
    assert np.any(tau[(t > 1.0) & (t < kill["t"])] != 0)  # controlled before the kill
    heartbeat_s = drive_profile.PRODUCER_HEARTBEAT_MS / 1000.0
    gone = tau[(t > kill["t"] + 3 * heartbeat_s) & (t < restart["t"])]
    assert gone.size and np.all(gone == 0), gone[gone != 0][:5]
    assert np.any(tau[t > restart["t"] + 3.0] != 0)  # its torque comes through again
    assert json.loads((run_dir / "counters" / "plant.json").read_text())["drives_lost"] == 1
