"""The distributed emulator end to end: the real services, real Zenoh sessions,
real CAN frames, real MAVLink bytes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from e2e import spawn_start_all, start_all, stop_start_all

from bus_schemas import can_frame, keys, messages
from isp_hil.runtime.clock import ins_due_steps
from isp_hil.runtime.recording import read_samples
from isp_hil.runtime.runconfig import load_run_config, service_names
from isp_hil.runtime.scenario import Scenario
from isp_hil.sim import run as run_embedded

pytestmark = pytest.mark.slow
# Every session start_all opens comes from isp_hil.runtime.transport.zenoh_session:
# multicast scouting off, explicit loopback endpoints.


def test_lockstep_closed_loop_through_every_service_agrees_with_embedded(tmp_path):
    metrics, _ = start_all(
        "--duration", "20", "--controller", "stc", "--seed", "1", "--run-dir", str(tmp_path / "run")
    )
    assert metrics["controller"] == "stc" and metrics["clock"] == "lockstep"
    assert max(metrics["rpy_err_max_deg"]) <= 0.03, metrics
    assert metrics["control_on_at_s"] is not None and metrics["control_on_at_s"] < 0.05
    # The same scenario and seed embedded, in one process.
    embedded = run_embedded(Scenario(duration_s=20.0, seed=1), progress=False)
    for name in ("rpy_err_max_deg", "rpy_err_rms_deg"):
        np.testing.assert_allclose(metrics[name], embedded.metrics[name], rtol=0.05)
    plant = np.load(tmp_path / "run" / "plant_series.npz")
    dtau = np.abs(plant["tau"] - embedded.series["tau"][: len(plant["tau"])])
    print(
        f"largest torque difference embedded vs distributed: {dtau.max():.4f} N m; "
        f"distributed real-time factor {metrics['real_time_factor']:.3f}"
    )
    for f in ("vessel", "plant", "drive1", "drive2", "drive3", "ins", "controller"):
        log = (tmp_path / "run" / f"{f}.log").read_text().splitlines()
        assert all(json.loads(line)["service"] == f for line in log if line.startswith("{"))


def test_peer_to_peer_and_through_the_router_close_the_same_loop(tmp_path):
    """On one host the services link to each other directly by default (fewer hops,
    no router in the path); through the router (client sessions) the lockstep run is
    the same, torque for torque."""
    taus = []
    for mode in ("peer", "client"):
        run_dir = tmp_path / mode
        start_all("--duration", "1", "--zenoh-mode", mode, "--run-dir", str(run_dir))
        assert f'mode = "{mode}"' in (run_dir / "run-local.toml").read_text()
        taus.append(np.load(run_dir / "plant_series.npz")["tau"])
    assert len(taus[0]) == 1000 and np.abs(taus[0]).max() > 0
    np.testing.assert_array_equal(taus[0], taus[1])


def test_peers_on_one_host_listen_on_unix_sockets_of_their_own(tmp_path):
    """One host, peers (the default): each service listens on a Unix stream socket
    named after it, in a folder made for the run and removed after it; no peer
    listens on TCP."""
    run_dir = tmp_path / "run"
    proc = spawn_start_all("--json", "--duration", "3", "--run-dir", str(run_dir))
    try:
        config, deadline = run_dir / "run-local.toml", time.monotonic() + 120
        while not config.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "no run config"
            time.sleep(0.05)
        (listen,) = load_run_config(config).zenoh.listen
        assert listen.startswith("unixsock-stream//") and listen.endswith("/{service}.sock")
        folder = Path(listen.removeprefix("unixsock-stream/")).parent
        sockets = [folder / f"{name}.sock" for name in service_names("separate")]
        while not all(path.is_socket() for path in sockets):
            assert proc.poll() is None and time.monotonic() < deadline, (
                f"listening: {sorted(p.name for p in folder.glob('*.sock'))}"
            )
            time.sleep(0.05)
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
    finally:
        stop_start_all(proc)
    assert json.loads(out.strip().splitlines()[-1])["cycles"] == 3000
    assert not folder.exists()


def bus_traffic(mcap) -> tuple[list[tuple[int, bytes]], bytes]:
    """The CAN frames (identifier, data) of a recording in its file order, which is the
    bus's (a cycle: SYNC, then its frames by identifier), and the MAVLink bytes."""
    frames, mavlink = [], b""
    for sample in read_samples(mcap, include_rejected=False):
        if sample.key == keys.can_frames("can0"):
            _, _, cob_id, _, _, data = can_frame.unpack(sample.payload)
            frames.append((cob_id, data))
        elif sample.key == keys.mavlink_bytes("ins"):
            mavlink += sample.payload
    return frames, mavlink


def test_lockstep_runs_put_the_same_bytes_on_the_buses(tmp_path):
    """Two runs, same seed: the same CAN frames in every cycle, in arbitration order
    (lowest identifier first, as a real bus orders the frames of one cycle: the drives
    answer SYNC in parallel), and the same MAVLink bytes in the same order."""
    captures = []
    for i in range(2):
        mcap = tmp_path / f"run{i}.mcap"
        start_all(
            "--duration", "0.3", "--record", str(mcap), "--run-dir", str(tmp_path / f"run{i}")
        )
        captures.append(bus_traffic(mcap))
    (frames_a, mav_a), (frames_b, mav_b) = captures
    assert len(frames_a) > 2500  # ~10 a cycle (SYNC, 6 TPDOs, 3 RPDOs) plus boot-up and NMT
    syncs = [i for i, (cob_id, _) in enumerate(frames_a) if cob_id == 0x080]
    assert len(syncs) == 300
    for start, end in zip(syncs, syncs[1:], strict=False):
        ids = [cob_id for cob_id, _ in frames_a[start + 1 : end]]
        assert ids == sorted(ids)
    assert frames_a == frames_b
    assert len(mav_a) > 1000 and mav_a == mav_b
    # The INS is on no CAN bus: the controller opens its sampling steps only (200 Hz,
    # a fifth of the SYNCs), and nothing else wakes it.
    opened = [
        messages.ClockTick.decode(sample.payload).step
        for sample in read_samples(tmp_path / "run0.mcap")
        if sample.key == keys.clock_open("ins")
    ]
    assert opened == [k for k, due in enumerate(ins_due_steps(Scenario(duration_s=0.3))) if due]
    ins = json.loads((tmp_path / "run0" / "counters" / "ins.json").read_text())
    assert ins["clock_inputs"] == ins["samples"] == len(opened) == 60, ins


def test_a_rack_of_drives_puts_the_same_bytes_on_the_buses_as_a_process_per_drive(tmp_path):
    """--drives rack: one process carries the three CANopen nodes. The bus cannot tell:
    the same frames in every cycle and the same MAVLink bytes as three drive processes,
    one report per drive, and the rack's log under its own name. The rack tells the
    plant and the controller its torques in one message a step."""
    captures, torque_keys = [], []
    for drives in ("separate", "rack"):
        mcap, run_dir = tmp_path / f"{drives}.mcap", tmp_path / drives
        metrics, _ = start_all(
            "--duration", "0.3", "--drives", drives, "--record", str(mcap),
            "--run-dir", str(run_dir),
        )  # fmt: skip
        captures.append(bus_traffic(mcap))
        torque_keys.append(sorted(s.key for s in read_samples(mcap) if s.key.endswith("/torque")))
        for n in (1, 2, 3):
            report = json.loads((run_dir / f"drive{n}_report.json").read_text())
            assert report["node"] == n and report["counters"]["sent"] > 500, report
    assert torque_keys[0] == sorted(keys.drive_torque(n) for n in (1, 2, 3) for _ in range(300))
    assert torque_keys[1] == [keys.rack_torque("drives")] * 300
    (frames_a, mav_a), (frames_b, mav_b) = captures
    assert len(frames_a) > 2500 and frames_a == frames_b
    assert len(mav_a) > 1000 and mav_a == mav_b
    assert not (tmp_path / "rack" / "drive1.log").exists()
    log = (tmp_path / "rack" / "drives.log").read_text().splitlines()
    assert all(json.loads(line)["service"] == "drives" for line in log if line.startswith("{"))


def test_a_group_in_one_process_puts_the_same_bytes_on_the_buses(tmp_path):
    """--group plant,drives,ins: three services in one process, one Zenoh session,
    their messages to each other delivered in the process. The bus cannot tell: the
    same frames in every cycle and the same MAVLink bytes as a process each; each
    service keeps its reports and its name in the group's log; the process's CPU
    time is counted once, under the group's name."""
    captures = []
    for layout in ("apart", "grouped"):
        mcap, run_dir = tmp_path / f"{layout}.mcap", tmp_path / layout
        group = ["--group", "plant,drives,ins"] if layout == "grouped" else []
        metrics, _ = start_all(
            "--duration", "0.3", "--drives", "rack", *group, "--record", str(mcap),
            "--run-dir", str(run_dir),
        )  # fmt: skip
        captures.append(bus_traffic(mcap))
    (frames_a, mav_a), (frames_b, mav_b) = captures
    assert len(frames_a) > 2500 and frames_a == frames_b
    assert len(mav_a) > 1000 and mav_a == mav_b
    grouped = tmp_path / "grouped"
    assert sorted(p.stem for p in (grouped / "cpu").glob("*.json")) == [
        "controller", "plant+drives+ins", "recorder", "router-local", "vessel",
    ]  # fmt: skip
    for n in (1, 2, 3):
        assert json.loads((grouped / f"drive{n}_report.json").read_text())["node"] == n
    lines = [json.loads(x) for x in (grouped / "plant+drives+ins.log").read_text().splitlines()]
    said = {line["service"] for line in lines}
    assert {"plant", "drives"} <= said and not (grouped / "plant.log").exists()
    assert any(e["service"] == "plant" and e["msg"] == "finished" for e in lines)


def test_realtime_loop_closes_and_reports_latency(tmp_path):
    # At 1 kHz the eight processes need 3-5 times the CPU two cores have (see
    # bench/bench_distributed.py): the drives' RPDO watchdogs fire and control never
    # comes on. 250 Hz is what this machine sustains.
    scenario = tmp_path / "rt250.toml"
    scenario.write_text("[controller]\nrate_hz = 250.0\n")
    metrics, _ = start_all(
        "--duration", "10", "--clock", "realtime", "--scenario", str(scenario),
        "--run-dir", str(tmp_path / "rt"),
    )  # fmt: skip
    assert metrics["clock"] == "realtime"
    assert metrics["control_on_at_s"] is not None  # drives booted and enabled
    assert metrics["cycles"] > 1000  # the controller kept cycling on the wall clock (of 2500)
    for key in (
        "sync_to_torque_p50_us",
        "sync_to_torque_p99_us",
        "deadline_miss_rate",
        "cycle_p50_us",
        "cycle_p99_us",
    ):
        assert metrics[key] is not None and np.isfinite(metrics[key]), key
    # The worst drive's misses, each under its cause (services/drive/service.py).
    assert sum(metrics["deadline_misses_by_cause"].values()) == metrics["deadline_misses"]
    # One host, real time: the truth and the torques went through the shaft, not Zenoh
    # (the plant publishes the truth all the same), and the shaft is gone after.
    config = load_run_config(tmp_path / "rt" / "run-local.toml")
    assert config.run.shaft and not Path(config.run.shaft).exists()
    # ... and the CAN frames went as loopback datagrams, not on Zenoh; their channel's
    # member folder is gone after the run.
    assert config.can.interface == "udp_loopback" and not Path(config.can.channel).exists()
    controller = json.loads((tmp_path / "rt" / "controller_report.json").read_text())
    assert controller["can"]["handled"] > 2000, controller["can"]
    sent = {
        name: json.loads((tmp_path / "rt" / "published" / f"{name}.json").read_text())
        for name in ("drive1", "drive2", "drive3", "plant")
    }
    assert not any(
        "torque" in key or key.startswith(keys.can_frames("")) for v in sent.values() for key in v
    ), sent
    assert sent["plant"][keys.plant_truth()] > 2000
    plant = np.load(tmp_path / "rt" / "plant_series.npz")
    assert np.all(np.isfinite(plant["q"])) and np.any(plant["tau"] != 0)
    # The INS keeps a schedule of its own at its rate (200 Hz, 2000 periods in the
    # 10 s) on the plant's clock, which it hears in ticks (one every 100 steps), not
    # in the plant's truth at every step; a period it wakes too late for is skipped.
    ins = json.loads((tmp_path / "rt" / "counters" / "ins.json").read_text())
    assert ins["clock_inputs"] <= 10 * 250 / 100 + 1, ins
    assert 1900 <= ins["samples"] + ins.get("skipped_periods", 0) <= 2000, ins
    assert ins["samples"] >= 1000, ins
    published = json.loads((tmp_path / "rt" / "published" / "ins.json").read_text())
    assert published[keys.mavlink_bytes("ins")] == ins["samples"]
    print(
        "realtime:",
        {
            k: metrics[k]
            for k in (
                "sync_to_torque_p50_us",
                "sync_to_torque_p99_us",
                "deadline_miss_rate",
                "real_time_factor",
            )
        },
    )


def test_a_cyclic_sync_opens_the_controllers_cycles_in_real_time(tmp_path):
    """--sync cyclic: the bus's cyclic task sends SYNC (CAN_BCM on SocketCAN; on this
    Zenoh bus python-can's thread), the controller opens a cycle as each comes, and
    the loop closes as with the controller's own schedule."""
    run_dir = tmp_path / "rt"
    metrics, _ = start_all(
        "--duration", "4", "--clock", "realtime", "--rate", "100", "--sync", "cyclic",
        "--run-dir", str(run_dir),
    )  # fmt: skip
    assert 'sync = "cyclic"' in (run_dir / "run-local.toml").read_text()
    assert metrics["control_on_at_s"] is not None
    report = json.loads((run_dir / "controller_report.json").read_text())
    assert report["cycles"] >= 300  # of 400 SYNCs, one cycle each
    drives = [json.loads((run_dir / f"drive{n}_report.json").read_text()) for n in (1, 2, 3)]
    assert all(d["cycles"] >= 300 for d in drives)
    assert metrics["sync_jitter_p50_us"] is not None and metrics["sync_jitter_p50_us"] < 5000
    plant = np.load(run_dir / "plant_series.npz")
    assert np.any(plant["tau"] != 0)


@pytest.mark.parametrize("drives", ["separate", "rack"])
def test_a_drive_that_produces_sync_times_the_loop_in_real_time(tmp_path, drives):
    """--sync drive: drive node 1 is the bus's SYNC producer (CiA 301 0x1005) and sends
    each SYNC with the TPDOs it samples at it. Every SYNC on the recorded bus is its
    process's; the controller and the other drives run a cycle per SYNC, and the loop
    closes."""
    run_dir = tmp_path / "rt"
    metrics, _ = start_all(
        "--duration", "4", "--clock", "realtime", "--rate", "100", "--sync", "drive",
        "--drives", drives, "--run-dir", str(run_dir), "--record", str(tmp_path / "rt.mcap"),
    )  # fmt: skip
    assert 'sync = "drive"' in (run_dir / "run-local.toml").read_text()
    assert metrics["control_on_at_s"] is not None
    senders: dict[int, set[int]] = {}
    for sample in read_samples(tmp_path / "rt.mcap", include_rejected=False):
        if sample.key == keys.can_frames("can0"):
            msg, sender = can_frame.decode_with_sender(sample.payload)
            senders.setdefault(msg.arbitration_id, set()).add(sender)
    assert senders[0x080] == senders[0x181]  # SYNC: node 1's process, and nobody else
    assert not senders[0x080] & senders[0x201]  # not the controller's
    report = json.loads((run_dir / "controller_report.json").read_text())
    assert report["cycles"] >= 300  # of 400 SYNCs, one cycle each
    drive_reports = [json.loads((run_dir / f"drive{n}_report.json").read_text()) for n in (1, 2, 3)]
    assert all(d["cycles"] >= 300 for d in drive_reports)
    assert drive_reports[0]["sync_producer"] and not drive_reports[1].get("sync_producer")
    assert metrics["sync_jitter_p50_us"] == drive_reports[0]["sync_jitter_p50_us"]
    assert metrics["deadline_miss_rate"] < 0.2
    plant = np.load(run_dir / "plant_series.npz")
    assert np.any(plant["tau"] != 0)


def assert_replays_through_stc(mcap: Path) -> None:
    """``isp-hil replay --controller stc``: a fresh controller gives the recorded torques."""
    p = subprocess.run(
        [sys.executable, "-m", "isp_hil.cli", "replay", str(mcap), "--controller", "stc"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stdout + p.stderr


def test_start_all_records_every_published_sample_and_it_replays(tmp_path):
    run_dir, mcap = tmp_path / "run", tmp_path / "run.mcap"
    metrics, _ = start_all("--duration", "1", "--record", str(mcap), "--run-dir", str(run_dir))
    published: dict[str, int] = {}
    for path in (run_dir / "published").glob("*.json"):
        for key, n in json.loads(path.read_text()).items():
            published[key] = published.get(key, 0) + n
    recorded = json.loads((tmp_path / "run.mcap.counts.json").read_text())
    for key, n in published.items():
        if "/health/" not in key:  # health is periodic: it goes on after the recorder stops
            assert recorded.get(key) == n, key
    assert published["isp/v1/can/can0"] > 9000
    # The recording feeds a fresh controller: the same torque commands, cycle for cycle.
    assert_replays_through_stc(mcap)
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "isp_hil.cli",
            "report",
            str(mcap),
            "--out",
            str(tmp_path / "report"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "report" / "rpy_error.png").exists()
    # isp-hil sim --record writes the same channels with the same schemas.
    sim_mcap = tmp_path / "sim.mcap"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "isp_hil.cli",
            "sim",
            "--duration",
            "1",
            "--quiet",
            "--record",
            str(sim_mcap),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr

    def channels(path):
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        # Lockstep plumbing, and the boot (NMT) and heartbeats the embedded run does not model.
        skip = ("/health/", "/clock/done/", "/clock/open/", "/decoded/NMT", "/decoded/Heartbeat")
        return {
            (c.topic, summary.schemas[c.schema_id].name)
            for c in summary.channels.values()
            if not any(x in c.topic for x in skip)
        }

    assert channels(sim_mcap) == channels(mcap)
    assert_replays_through_stc(sim_mcap)
