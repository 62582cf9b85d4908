"""Bad input into a running emulator: every service counts and logs what it rejects,
nothing crashes, and the recording keeps every sample, the garbage included.

A real-time run (lockstep would count the injected frames as the cycle's own)
with a recorder; a tenth process, a client of the run's router, puts on the
buses what a broken or hostile node would: CAN frames with a wrong length or an
unknown identifier, payloads that are no CAN frame, MAVLink with a bad CRC, and
garbage, NaN and out-of-range values on the services' own keys.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import time

import can
import numpy as np
import pytest
from e2e import free_port, log_tails, spawn_start_all, stop_start_all, wait_running

from bus_schemas import keys, messages
from bus_schemas.mavlink_ins import InsEncoder
from isp_hil.core.ins_sample import InsSample
from isp_hil.runtime.recording import read_samples
from isp_hil.runtime.transport import zenoh_session as zs

GARBAGE = b"\x01garbage, not a message"


def frame(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def bad_crc_packet() -> bytes:
    sample = InsSample(0.5, np.array([1.0, 0.0, 0.0, 0.0]), *np.zeros((4, 3)))
    packet = bytearray(InsEncoder().encode(sample))
    packet[-1] ^= 0xFF  # the last packet's CRC
    return bytes(packet)


def inject(endpoint: str) -> dict[str, list[bytes]]:
    """Put the bad input on the buses a few times; returns the Zenoh payloads by key."""
    torque_nan = struct.pack("<BQdd", 1, 10, 0.01, math.nan)
    torque_huge = messages.DriveTorque(10, 0.01, 1.0e6).encode()
    torque_nobody = messages.DriveTorque(10, 0.01, 1.0).encode()
    rack_nobody = messages.RackTorque(10, 0.01, ((1, 1.0, 2), (2, 1.0, 2))).encode()
    rack_not_its = messages.RackTorque(10, 0.01, ((2, 1.0, 2),)).encode()
    sent: dict[str, list[bytes]] = {}
    # open_session disables multicast scouting and uses the explicit endpoint.
    with zs.open_session("client", [endpoint]) as session:
        bus = can.Bus(interface="zenoh", channel="can0", session=session)
        assert bus.wait_for_receivers(10.0)
        raw = {
            keys.can_frame("can0", 0x201): GARBAGE,  # to drive 1: no CAN frame
            keys.can_frame("can0", 0x181): GARBAGE,  # to the controller
            keys.plant_truth(): GARBAGE,  # to the drives
            keys.drive_torque(1): torque_nan,  # to the plant
            keys.drive_torque(2): torque_huge,
            keys.drive_torque(9): torque_nobody,
            keys.rack_torque("drives"): rack_nobody,  # no rack in this run
            keys.rack_torque("drive1"): rack_not_its,  # drive1 has no node 2
            keys.rack_torque("drive2"): GARBAGE,
            keys.clock_tick(): GARBAGE,  # to the controller and the INS
            keys.health("plant"): GARBAGE,  # read by no service: recorded, as it came
            keys.mavlink_bytes("ins"): bad_crc_packet(),  # to the controller
        }
        for _ in range(3):
            bus.send(frame(0x201, b"\x0f\x00\x10"))  # RPDO1 of drive 1, 3 bytes of 4
            bus.send(frame(0x080, b"\x00" * 5))  # SYNC with 5 bytes
            bus.send(frame(0x181, b"\x37\x02"))  # TPDO1 of drive 1, 2 bytes of 6
            bus.send(frame(0x555, b"\xde\xad\xbe\xef"))  # no node consumes 0x555
            for key, payload in raw.items():
                session.put(key, payload)
                sent.setdefault(key, []).append(payload)
            time.sleep(0.3)
        bus.shutdown()
    return sent


def counters(run_dir, name: str) -> dict:
    return json.loads((run_dir / "counters" / f"{name}.json").read_text())


def test_bad_input_is_counted_logged_and_recorded_and_nothing_crashes(tmp_path):
    run_dir, mcap = tmp_path / "run", tmp_path / "bad.mcap"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    args = [
        "--json",
        "--clock",
        "realtime",
        "--duration",
        "8",
        "--zenoh",
        endpoint,
        "--record",
        str(mcap),
        "--run-dir",
        str(run_dir),
    ]
    proc = spawn_start_all(*args)
    try:
        wait_running(run_dir, proc)
        sent = inject(endpoint)
        out, err = proc.communicate(timeout=600)
    finally:
        stop_start_all(proc)
    assert proc.returncode == 0, err[-3000:] + log_tails(args)
    metrics = json.loads(out)
    assert metrics["cycles"] > 1000  # the controller kept cycling through it all

    # Each consumer counted what it refused.
    drive1 = json.loads((run_dir / "drive1_report.json").read_text())["counters"]
    assert drive1["bad_dlc"] >= 6  # RPDO1 of 3 bytes, SYNC of 5, three times each
    assert counters(run_dir, "drive1")["rejected_can_payloads"] >= 3
    for name in ("drive1", "drive2", "drive3"):
        assert counters(run_dir, name)["rejected_truth"] >= 3, name
    assert counters(run_dir, "ins")["rejected_tick"] >= 3
    plant = counters(run_dir, "plant")
    assert plant["rejected_torque"] >= 15  # NaN, 1e6 N m, drive 9, two racks of no such nodes
    assert plant["rejected_rack_torque"] >= 3  # garbage
    ctl = counters(run_dir, "controller")
    assert ctl["rejected_tick"] >= 3 and ctl["rejected_can_payloads"] >= 3
    report = json.loads((run_dir / "controller_report.json").read_text())
    assert report["can"]["bad_dlc"] >= 3  # TPDO1 of 2 bytes
    assert report["mavlink"]["rejected_bad_crc"] >= 3
    # ... and said so in its log.
    assert "rejected torque" in (run_dir / "plant.log").read_text()
    assert "rejected tick" in (run_dir / "ins.log").read_text()

    # The recording is complete and holds every sample, the rejected ones too.
    recorded: dict[str, list[bytes]] = {}
    for s in read_samples(mcap):
        recorded.setdefault(s.key, []).append(s.payload)
    for key, payloads in sent.items():
        for payload in payloads:
            assert payload in recorded.get(keys.gathered(key), []), key
    cobs = [
        struct.unpack_from("<I", p, 3)[0] for p in recorded[keys.can_frames("can0")] if len(p) > 7
    ]
    assert cobs.count(0x555) == 3 and cobs.count(0x080) > 1000


def test_a_wrong_config_value_is_a_clear_error_naming_the_key(tmp_path):
    """Exit code 2 and one log line that names the key; never a traceback."""
    import sys

    cases = [
        ("plant", [], "[run]\nduration_s = -1\n", "run.duration_s"),
        ("drive", ["--node-id", "1"], '[run]\nclock = "sometimes"\n', "run.clock"),
        ("drive", ["--node-id", "7"], "", "--node-id"),
        ("drive", ["--node-id", "1", "2", "1"], "", "a node id given twice"),
        ("plant", [], '[run]\ndrives = "pairs"\n', "run.drives must be one of separate, rack"),
        ("controller", [], '[zenoh]\nconnect = ["nonsense"]\n', "zenoh.connect"),
        ("controller", [], '[zenoh]\nmode = "peer"\n', "zenoh.listen"),
        ("ins", [], '[run]\ncontroller = "pid"\n', "controller"),
        ("vessel", [], "[run\n", "not valid TOML"),
        ("controller", [], '[can]\nsync = "bcm"\n', "can.sync"),
        ("controller", [], '[can]\nsync = "cyclic"\n', "can.sync = cyclic needs run.clock"),
        ("drive", ["--node-id", "1"], '[can]\nsync = "drive"\n', "can.sync = drive needs run."),
    ]
    for name, extra, text, needle in cases:
        config = tmp_path / f"{name}.toml"
        config.write_text(text)
        p = subprocess.run(
            [sys.executable, "-m", "isp_hil.cli", "service", name, "--config", str(config), *extra],
            capture_output=True,
            text=True,
            timeout=60,
        )
        out = p.stdout + p.stderr
        assert needle in out and "Traceback" not in out, (name, out)
        assert p.returncode == 2, (name, p.returncode, out)


def test_peer_sessions_are_refused_where_the_routers_must_carry_the_samples(capsys):
    """start_all --zenoh-mode peer only on one host with its own router, unrecorded:
    elsewhere it says why and starts nothing."""
    from isp_hil import launcher

    for extra, reason in (
        (["--record", "x.mcap"], "--record needs the bus order"),
        (["--secure"], "--secure needs them for the access"),
        (["--no-router", "--zenoh", "tcp/127.0.0.1:7447"], "--no-router may not gossip"),
    ):
        with pytest.raises(SystemExit) as exc:
            launcher.main(["--zenoh-mode", "peer", *extra])
        assert exc.value.code == 2
        assert reason in " ".join(capsys.readouterr().err.split())


def test_a_kill_fault_must_name_a_service_of_the_run(tmp_path, capsys):
    """With --drives rack the three drives are one process, drives: a plan that kills
    drive2 is refused before anything starts, and one that kills the rack is taken."""
    from isp_hil import launcher

    plan = tmp_path / "kill.toml"
    plan.write_text('[[fault]]\nkind = "kill"\nservice = "drive2"\nstart_s = 1.0\n')
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--clock", "realtime", "--drives", "rack", "--faults", str(plan)])
    assert exc.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "kill faults name drive2, not a service of this run" in err
    assert "vessel, plant, drives, ins, controller" in err


@pytest.mark.parametrize("sync", ["cyclic", "drive"])
def test_a_sync_the_controller_does_not_time_is_refused_where_it_cannot_be(tmp_path, capsys, sync):
    """start_all --sync cyclic or drive: real time only (in lockstep SYNC is the step),
    and never with CAN faults on SYNC, which only the controller's SYNC passes."""
    from isp_hil import launcher

    plan = tmp_path / "sync_drop.toml"
    plan.write_text('[[fault]]\nkind = "can_drop"\nobjects = ["SYNC"]\nfraction = 0.1\n')
    for extra, reason in (
        ([], f"--sync {sync} needs --clock realtime"),
        (["--clock", "realtime", "--faults", str(plan)], "CAN faults on SYNC need --sync"),
    ):
        with pytest.raises(SystemExit) as exc:
            launcher.main(["--sync", sync, *extra])
        assert exc.value.code == 2
        assert reason in " ".join(capsys.readouterr().err.split())


def test_a_group_must_be_services_of_the_run_that_can_share_a_process(tmp_path, capsys):
    """start_all --group: refused before anything starts for a name that is no service
    of the run, a drive given twice, one service alone, a secured run (one certificate
    per service) and a kill fault on a grouped service."""
    from isp_hil import launcher

    plan = tmp_path / "kill.toml"
    plan.write_text('[[fault]]\nkind = "kill"\nservice = "ins"\nstart_s = 1.0\n')
    for extra, reason in (
        (["--group", "plant,recorder"], "--group: no such service for a group: recorder"),
        (["--group", "plant,drives"], "--group: drives: not a service of this run"),
        (["--drives", "rack", "--group", "drives,drive2"], "a service or drive given twice"),
        (["--group", "plant"], "a group holds two services or more"),
        (["--group", "plant,ins", "--secure"], "--group cannot run --secure"),
        (
            ["--group", "plant,ins", "--clock", "realtime", "--faults", str(plan)],
            "kill faults name ins, which --group runs in one process",
        ),
    ):
        with pytest.raises(SystemExit) as exc:
            launcher.main(extra)
        assert exc.value.code == 2
        assert reason in " ".join(capsys.readouterr().err.split())
