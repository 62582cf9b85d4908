"""MCAP recording: the subject-to-schema table, the recorder, recovery of a file cut
short, the recorder service on a real Zenoh router, report and offline replay.

Every Zenoh session here comes from ``isp_hil.runtime.transport.zenoh_session``
(``open_session``, and ``ZenohCanBus``, which opens its own with it): multicast
scouting off, explicit loopback endpoints (the router of ``e2e.router``)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import can
import numpy as np
import pytest
from e2e import ROOT, free_port, router, wait_port
from mcap.reader import make_reader

from bus_schemas import can_frame, drive_profile, keys, mcap_channels, messages
from bus_schemas.mavlink_ins import InsDecoder, InsEncoder
from isp_hil.core.ins_sample import InsSample
from isp_hil.recording_cli import (
    compare_controller,
    recover_main,
    replay_main,
    report_main,
    series_from_recording,
)
from isp_hil.runtime.recording import (
    CycleOrder,
    McapRecorder,
    RecordingError,
    read_messages,
    read_samples,
    recover,
    summary_counts,
)

CAN_KEY = keys.can_frames("can0")
MAV_KEY = keys.mavlink_bytes("ins")
NS = 1_000_000_000


def frame(cob: int, data: bytes = b"", **kw) -> bytes:
    return can_frame.encode(
        can.Message(arbitration_id=cob, data=data, is_extended_id=False, **kw), timestamp=1.5
    )


def ins_sample(t: float, angle: float = 0.0) -> InsSample:
    c, s = np.cos(angle / 2), np.sin(angle / 2)
    return InsSample(
        t=t,
        q=np.array([c, s, 0.0, 0.0]),
        gyro=np.array([0.01, -0.02, 0.003]),
        accel=np.array([0.1, 0.0, 9.81]),
        position=np.array([1.0, 2.0, -0.5]),
        velocity=np.array([0.1, 0.0, 0.0]),
    )


def truth(k: int, h: float = 1e-3) -> messages.PlantTruth:
    return messages.PlantTruth(
        k, k * h, np.full(3, 0.1 * k), np.full(3, 0.01), np.array([k, -k, 0.5]), np.zeros(3)
    )


def telemetry(k: int, active: bool = True, tau=None) -> messages.ControllerTelemetry:
    nan = np.full(3, np.nan)
    tau = np.zeros(3) if tau is None else np.asarray(tau, float)
    return messages.ControllerTelemetry(
        k, k * 1e-3, active, tau, np.full(3, 1e-4), nan, nan, np.zeros(3), nan, np.full(4, 0.5)
    )


def every_kind() -> tuple[list[tuple[str, bytes]], dict]:
    """One run's worth of samples of every kind, garbage included; what to expect."""
    samples: list[tuple[str, bytes]] = []
    position = drive_profile.rad_to_counts(0.25)
    tpdo1 = (0x1237).to_bytes(2, "little") + position.to_bytes(4, "little", signed=True)
    rpdo1 = (0x000F).to_bytes(2, "little") + (-150).to_bytes(2, "little", signed=True)
    mav = b"".join(InsEncoder().encode(ins_sample(i * 0.005)) for i in range(4))
    for i in range(5):
        samples += [
            (CAN_KEY, frame(drive_profile.SYNC_ID)),
            (CAN_KEY, frame(drive_profile.tpdo_id(1), tpdo1)),
            (CAN_KEY, frame(drive_profile.rpdo_id(2), rpdo1)),
            (CAN_KEY, frame(0x7E4, b"\x01\x02")),  # LSS: not in the DBC, raw only
            (keys.plant_truth(), truth(i).encode()),
            (keys.controller_telemetry(), telemetry(i).encode()),
            (keys.drive_torque(2), messages.DriveTorque(i, i * 1e-3, 0.5).encode()),
            (keys.clock_tick(), messages.ClockTick(i, i * 1e-3).encode()),
            (keys.clock_open("ins"), messages.ClockTick(5 * i, 5 * i * 1e-3).encode()),
            (keys.clock_done("controller/drive1"), messages.StepDone(i, 3).encode()),
            (keys.health("plant"), messages.encode_health("plant", "running", i, 0.0, {"n": i})),
            (keys.vessel_motion(), messages.VesselChunk(i, np.ones((2, 25))).encode()),
            (keys.fault_event(), json.dumps({"v": 1, "service": "ins", "kind": "drop"}).encode()),
            (f"{keys.ROOT}/something/new", b"\x00\x01"),
        ]
    # MAVLink: 4 INS samples (12 messages) cut into pieces that split packets.
    cuts = [0, 7, 100, 101, 300, len(mav)]
    samples += [(MAV_KEY, mav[a:b]) for a, b in zip(cuts, cuts[1:], strict=False)]
    samples += every_kind_garbage()
    expect = {"position": position, "n_mav_pieces": len(cuts) - 1}
    return samples, expect


def every_kind_garbage() -> list[tuple[str, bytes]]:
    return [
        (keys.plant_truth(), b"\x01garbage"),
        (CAN_KEY, b"\x02not a frame"),
        (keys.health("ins"), b"{not json"),
        (keys.controller_telemetry(), b""),
        (CAN_KEY, frame(drive_profile.tpdo_id(3), b"\x00")),  # valid frame, wrong DLC for the DBC
        (MAV_KEY, b"\x00\x01garbage"),  # recorded raw; the parser reports bad data
    ]


def write_all(path: Path, samples, step_ns: int = 1_000_000, **kw) -> McapRecorder:
    rec = McapRecorder(path, watchdog=False, **kw)
    t0 = 1_700_000_000 * NS
    for i, (key, payload) in enumerate(samples):
        rec.write(key, payload, t0 + i * step_ns)
    rec.finish()
    return rec


# --- the table and the recorder ----------------------------------------------------------------


def test_every_kind_is_recorded_and_reads_back_with_mcaps_reader(tmp_path):
    samples, expect = every_kind()
    path = tmp_path / "all.mcap"
    rec = write_all(path, samples)
    counts = rec.counts()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        stats = summary.statistics
        by_topic = {c.topic: c for c in summary.channels.values()}
        # counts equal, per topic
        assert {
            summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()
        } == counts
        assert stats.message_count == sum(counts.values())
        # schemas registered, JSON schema / JSON messages, versioned names
        names = {s.name for s in summary.schemas.values()}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        for name in (
            "CanFrame",
            "MavlinkBytes",
            "PlantTruth",
            "ControllerTelemetry",
            "DriveTorque",
            "ClockTick",
            "StepDone",
            "VesselChunk",
            "Health",
            "FaultEvent",
            "RawBytes",
            "Rejected",
            "can.TPDO1_Drive1",
            "can.RPDO1_Drive2",
            "can.SYNC",
            "mavlink.HIGHRES_IMU",
        ):
            assert f"isp_hil.v1.{name}" in names, name
        # every message matches its schema's properties
        for schema, channel, message in reader.iter_messages():
            body = json.loads(message.data)
            spec = json.loads(schema.data)
            assert set(spec.get("required", [])) <= set(body), channel.topic
            if spec.get("additionalProperties") is False:
                assert set(body) <= set(spec["properties"]), channel.topic
        assert by_topic[keys.clock_open("ins")].schema_id == by_topic[keys.clock_tick()].schema_id
        # channel metadata says what each channel is
        assert by_topic[CAN_KEY].metadata == {"key": CAN_KEY, "kind": "raw"}
        assert by_topic[f"{CAN_KEY}/decoded/SYNC"].metadata["kind"] == "decoded"
        assert by_topic[f"{CAN_KEY}/rejected"].metadata["kind"] == "rejected"

    n = 5
    assert counts[CAN_KEY] == 4 * n + 1  # the DBC-undecodable frame is a valid raw frame
    for key in (
        keys.drive_torque(2),
        keys.clock_tick(),
        keys.clock_open("ins"),
        keys.clock_done("controller/drive1"),
        keys.vessel_motion(),
        keys.fault_event(),
        f"{keys.ROOT}/something/new",
        keys.health("plant"),
        keys.plant_truth(),
        keys.controller_telemetry(),
    ):
        assert counts[key] == n, key
    # decoded DBC channel values
    got = list(read_messages(path, [f"{CAN_KEY}/decoded/TPDO1_Drive1"]))
    assert len(got) == n
    assert got[0].message["Statusword"] == 0x1237
    assert got[0].message["PositionActual"] == pytest.approx(
        0.25, abs=drive_profile.POSITION_FACTOR_RAD
    )
    assert got[0].message["PositionActual"] == pytest.approx(
        expect["position"] * drive_profile.POSITION_FACTOR_RAD, rel=1e-12
    )
    rpdo = [m.message for m in read_messages(path, [f"{CAN_KEY}/decoded/RPDO1_Drive2"])]
    assert rpdo[0] == {"Controlword": 15, "TargetTorque": pytest.approx(-150 * 0.0061)}
    assert counts[f"{CAN_KEY}/decoded/SYNC"] == n
    assert not any("7E4" in t or "LSS" in t for t in counts)
    # MAVLink decoded: 4 samples of 3 messages, across split samples
    for name in ("ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED"):
        assert counts[f"{MAV_KEY}/decoded/{name}"] == 4, name
    imu = [m.message for m in read_messages(path, [f"{MAV_KEY}/decoded/HIGHRES_IMU"])]
    assert [m["time_usec"] for m in imu] == [0, 5000, 10000, 15000]
    assert imu[1]["zacc"] == pytest.approx(-9.81, abs=1e-5)  # FLU -> FRD on the wire
    assert counts[MAV_KEY] == expect["n_mav_pieces"] + 1
    # garbage: rejected, counted, never raised
    assert counts[f"{keys.plant_truth()}/rejected"] == 1
    assert counts[f"{CAN_KEY}/rejected"] == 2
    assert counts[f"{keys.health('ins')}/rejected"] == 1
    assert keys.health("ins") not in counts
    assert counts[f"{keys.controller_telemetry()}/rejected"] == 1
    assert counts[f"{MAV_KEY}/rejected"] == 1
    assert rec.rejected == 6
    rejected = {m.topic: m.message for m in read_messages(path) if m.topic.endswith("/rejected")}
    bad_truth = rejected[f"{keys.plant_truth()}/rejected"]
    assert mcap_channels.unb64(bad_truth["data"]) == b"\x01garbage"
    assert "PlantTruth" in bad_truth["error"] and bad_truth["raw_recorded"] is False
    assert rejected[f"{MAV_KEY}/rejected"]["raw_recorded"] is True
    # the NaN of the telemetry is JSON null
    tel = next(read_messages(path, [keys.controller_telemetry()])).message
    assert tel["s_y"] == [None, None, None] and tel["active"] is True


def test_the_samples_come_back_byte_for_byte_for_replay(tmp_path):
    samples, _ = every_kind()
    path = tmp_path / "all.mcap"
    write_all(path, samples)
    back = [(s.key, s.payload) for s in read_samples(path)]
    # everything but the DBC-undecodable frame's and the MAVLink garbage's rejected twins
    assert back == samples
    assert summary_counts(path)[CAN_KEY] == 21


def test_the_decoder_never_raises(tmp_path):
    decoder = mcap_channels.SampleDecoder()
    rng = np.random.default_rng(3)
    for key in (
        CAN_KEY,
        MAV_KEY,
        keys.plant_truth(),
        keys.health("x"),
        keys.clock_done("ins"),
        keys.clock_open("ins"),
        "not/an/isp/key",
    ):
        for _ in range(200):
            payload = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
            records = decoder.channel_for(key, payload)
            assert records and all(isinstance(r.message, dict) for r in records)
            for r in records:
                mcap_channels.to_json_bytes(r.message)
    assert decoder.channel_for("not/an/isp/key", b"x")[0].schema_name == "isp_hil.v1.RawBytes"


# --- CAN bursts: recorded as their frames ------------------------------------------------------

BURST_KEY = keys.can_burst("can0")


def drive_cycles(n: int) -> list[tuple[bytes, list[list[bytes]]]]:
    """n cycles: the SYNC, then per drive its TPDO1 and TPDO2, stamped after the SYNC."""
    out = []
    for k in range(n):
        t = 1.7e9 + k * 1e-3
        sync = can_frame.encode(
            can.Message(arbitration_id=drive_profile.SYNC_ID, is_extended_id=False, timestamp=t)
        )
        drives = [
            [
                can_frame.encode(
                    can.Message(
                        arbitration_id=cob,
                        is_extended_id=False,
                        data=bytes([k, node] * 3),
                        timestamp=t + 1e-4,
                    ),
                    sender=node,
                )
                for cob in (drive_profile.tpdo_id(node), 0x280 + node)
            ]
            for node in drive_profile.DRIVE_NODE_IDS
        ]
        out.append((sync, drives))
    return out


def test_a_burst_is_recorded_as_its_frames_one_by_one(tmp_path):
    """The same cycles, sent frame by frame or a burst per drive, arriving in another
    order: through the recorder's CycleOrder, the same file but for its name."""
    t0 = 1_700_000_000 * NS
    files = {}
    for way in ("frames", "bursts"):
        path = files[way] = tmp_path / f"{way}.mcap"
        rec, order = McapRecorder(path, watchdog=False), CycleOrder()
        for k, (sync, drives) in enumerate(drive_cycles(6)):
            t = t0 + k * NS // 1000
            pushed = [(CAN_KEY, sync)]
            if way == "frames":
                pushed += [(CAN_KEY, f) for frames in drives for f in frames]
            else:  # drive 3 first: arrival order is not bus order
                pushed += [(BURST_KEY, can_frame.encode_burst(f)) for f in drives[::-1]]
            pushed.append((keys.plant_truth(), truth(k).encode()))
            for key, payload in pushed:
                for item in order.push(key, payload, t):
                    rec.write(*item)
        for item in order.flush():
            rec.write(*item)
        rec.finish()
    got = {way: list(read_messages(path)) for way, path in files.items()}
    assert got["bursts"] == got["frames"]
    assert summary_counts(files["bursts"]) == summary_counts(files["frames"])
    assert summary_counts(files["bursts"])[CAN_KEY] == 6 * 7
    assert not any("burst" in topic for topic in summary_counts(files["bursts"]))
    ids = [
        can_frame.decode(s.payload).arbitration_id
        for s in read_samples(files["bursts"])
        if s.key == CAN_KEY
    ]
    assert ids == [0x080, 0x181, 0x182, 0x183, 0x281, 0x282, 0x283] * 6  # the bus's order


def test_a_burst_written_directly_is_its_frames_and_a_malformed_one_is_rejected(tmp_path, caplog):
    sync, drives = drive_cycles(1)[0]
    frames = [sync, *drives[0]]
    direct, one_by_one = tmp_path / "direct.mcap", tmp_path / "frames.mcap"
    bad = can_frame.encode_burst(frames)[:-1]  # its last frame cut short
    rec = McapRecorder(direct, watchdog=False)
    assert rec.write(BURST_KEY, can_frame.encode_burst(frames), NS) == 3 + 3  # raw + decoded
    with caplog.at_level("WARNING", logger="isp_hil.runtime.recording"):
        assert rec.write(BURST_KEY, bad, 2 * NS) == 1
        assert rec.write(BURST_KEY, b"", 2 * NS) == 1
    assert rec.write(CAN_KEY, frames[0], 3 * NS) == 2  # still recording
    assert rec.samples == 3 + 2 + 1 and rec.rejected == 2
    rec.finish()
    assert "malformed CAN burst" in caplog.text and "cut short" in caplog.text
    ref = McapRecorder(one_by_one, watchdog=False)
    for f in frames:
        ref.write(CAN_KEY, f, NS)
    ref.write(CAN_KEY, frames[0], 3 * NS)
    ref.finish()
    counts = summary_counts(direct)
    assert counts == {**summary_counts(one_by_one), f"{CAN_KEY}/rejected": 2}
    assert [m for m in read_messages(direct) if not m.topic.endswith("rejected")] == list(
        read_messages(one_by_one)
    )
    rejected = [m.message for m in read_messages(direct, [f"{CAN_KEY}/rejected"])]
    assert [mcap_channels.unb64(r["data"]) for r in rejected] == [bad, b""]
    assert all(r["key"] == CAN_KEY and "CAN burst" in r["error"] for r in rejected)
    assert not any("burst" in topic for topic in counts)
    with open(direct, "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    kinds = {c.topic: c.metadata for c in channels}
    assert kinds[f"{CAN_KEY}/rejected"] == {"key": CAN_KEY, "kind": "rejected"}
    # replay sends the frames on their identifiers' keys and the bad burst on the channel's
    samples = [(s.key, s.payload) for s in read_samples(direct)]
    assert samples == [(CAN_KEY, f) for f in frames] + [
        (CAN_KEY, bad),
        (CAN_KEY, b""),
        (CAN_KEY, frames[0]),
    ]


def test_write_is_thread_safe(tmp_path):
    """Four threads at once, the watchdog closing chunks meanwhile: nothing lost, and
    the MAVLink stream of the one thread that writes it decodes whole."""
    import threading

    path = tmp_path / "threads.mcap"
    rec = McapRecorder(path, chunk_seconds=0.01)
    mav = InsEncoder().encode(ins_sample(0.0)) * 50

    def work(i: int) -> None:
        for k in range(500):
            t = time.time_ns()
            if i == 0:
                rec.write(MAV_KEY, mav[k * 7 : k * 7 + 7], t)
            else:
                rec.write(keys.drive_torque(i), messages.DriveTorque(k, 0.0, 1.0).encode(), t)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    counts = rec.finish()
    assert counts == summary_counts(path)
    assert all(counts[keys.drive_torque(i)] == 500 for i in (1, 2, 3))
    assert counts[MAV_KEY] == 500 and f"{MAV_KEY}/rejected" not in counts
    assert counts[f"{MAV_KEY}/decoded/HIGHRES_IMU"] == 3500 // 157  # whole packets in 3500 B
    assert rec.chunks_closed > 1


def test_chunks_close_every_chunk_seconds_of_log_time(tmp_path):
    path = tmp_path / "chunks.mcap"
    rec = McapRecorder(path, chunk_seconds=0.5, watchdog=False)
    for k in range(300):  # 3 s at 100 Hz
        rec.write(keys.clock_tick(), messages.ClockTick(k, k * 0.01).encode(), k * NS // 100)
    rec.finish()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) == 6
    assert all(c.message_end_time - c.message_start_time < NS // 2 for c in chunks)


def test_the_watchdog_closes_a_quiet_chunk(tmp_path):
    path = tmp_path / "quiet.mcap"
    rec = McapRecorder(path, chunk_seconds=0.2)
    try:
        rec.write(keys.clock_tick(), messages.ClockTick(0, 0.0).encode(), time.time_ns())
        size = path.stat().st_size
        deadline = time.monotonic() + 2.0
        while path.stat().st_size == size and time.monotonic() < deadline:
            time.sleep(0.02)
        assert path.stat().st_size > size and rec.chunks_closed == 1
    finally:
        rec.finish()


def test_compression_falls_back_with_a_warning(monkeypatch, tmp_path):
    from mcap import writer as mcap_writer

    from isp_hil.runtime.recording import compression_type

    monkeypatch.setattr(mcap_writer, "zstandard", None)
    with pytest.warns(RuntimeWarning, match="zstd unavailable"):
        assert compression_type("zstd") == mcap_writer.CompressionType.LZ4
    monkeypatch.setattr(mcap_writer, "lz4", None)
    with pytest.warns(RuntimeWarning):
        assert compression_type("zstd") == mcap_writer.CompressionType.NONE
    rec = write_all(tmp_path / "plain.mcap", every_kind()[0], compression="none")
    assert summary_counts(tmp_path / "plain.mcap") == rec.counts()


# --- recovery of a file cut short ---------------------------------------------------------------

WRITER_SCRIPT = """
import sys, time
import numpy as np
from bus_schemas import keys, messages
from isp_hil.runtime.recording import McapRecorder
rec = McapRecorder(sys.argv[1], chunk_seconds=0.5)
nan = np.full(3, np.nan)
k = 0
start = time.monotonic()
while True:
    msg = messages.ControllerTelemetry(k, k * 1e-3, True, np.zeros(3), nan, nan, nan, nan,
                                       nan, np.full(4, np.nan))
    rec.write(keys.controller_telemetry(), msg.encode(), time.time_ns())
    print(k, flush=True)
    k += 1
    time.sleep(max(0.0, start + k / 200 - time.monotonic()))
"""


def test_a_recorder_killed_by_sigkill_loses_at_most_about_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        first = proc.stdout.readline()  # started writing
        assert first.strip() == "0"
        time.sleep(2.0)
    finally:
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=10)
    written = int(out.split()[-1]) + 1
    assert written > 300  # ~2 s at 200 Hz
    with pytest.raises(RecordingError, match="recover"):
        list(read_messages(path))
    report = recover(path, tmp_path / "fixed.mcap")
    assert not report["complete"]
    steps = [m.message["step"] for m in read_messages(tmp_path / "fixed.mcap")]
    assert steps == list(range(len(steps)))  # a prefix, in order
    lost = written - len(steps)
    print(f"written {written}, recovered {len(steps)}, lost {lost} ({lost / 200:.2f} s)")
    assert 0 <= lost <= 200  # at most 1 s at 200 Hz
    assert report["messages"] == len(steps) and report["chunks"] >= 3


def test_recover_keeps_exactly_the_complete_chunks_of_a_cut_file(tmp_path):
    samples, _ = every_kind()
    samples = samples * 20
    full = tmp_path / "full.mcap"
    write_all(full, samples, step_ns=NS // 100, metadata={"run": "x"})  # 0.5 s = 50 samples
    data = full.read_bytes()
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 5
    all_messages = list(read_messages(full))
    for cut in (
        chunks[2].chunk_start_offset + chunks[2].chunk_length,  # at a boundary
        chunks[3].chunk_start_offset + 40,  # inside a chunk's header
        chunks[3].chunk_start_offset + chunks[3].chunk_length - 1,  # one byte short
        len(data) // 2,
        len(data) - 30,  # in the footer
    ):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        fixed = tmp_path / f"fixed{cut}.mcap"
        report = recover(cut_path, fixed)
        whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        expected = sum(_messages_in(full, c) for c in whole)  # chunks wholly before the cut
        got = list(read_messages(fixed))
        assert len(got) == expected == report["messages"], cut
        assert got == all_messages[: len(got)]
        assert report["metadata"] == 1
    # a complete file is rewritten as it is
    report = recover(full, tmp_path / "again.mcap")
    assert report["complete"] and report["messages"] == len(all_messages)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"junk")
    with pytest.raises(RecordingError):
        recover(junk, tmp_path / "x.mcap")


def _messages_in(path: Path, chunk_index) -> int:
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as f:
        f.seek(chunk_index.chunk_start_offset)
        record = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
    assert isinstance(record, Chunk)
    return sum(isinstance(r, Message) for r in breakup_chunk(record))


def test_recover_cli_default_output_name(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    write_all(path, every_kind()[0])
    assert recover_main([str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["output"] == str(tmp_path / "run.recovered.mcap")
    assert summary_counts(tmp_path / "run.recovered.mcap") == summary_counts(path)


# --- the recorder service on a real Zenoh router ------------------------------------------------


def _stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def _recorder_health(session, recorder: subprocess.Popen) -> tuple[list[dict], object]:
    """The recorder's health as it comes (a list that grows) and its subscriber, once
    the recorder has said ready."""
    health: list[dict] = []
    sub = session.declare_subscriber(
        keys.health("recorder"), lambda s: health.append(json.loads(s.payload.to_bytes()))
    )
    deadline = time.monotonic() + 30
    while not any(h["state"] == "ready" for h in health):
        assert time.monotonic() < deadline, "the recorder never said ready"
        assert recorder.poll() is None, "the recorder died"
        time.sleep(0.05)
    return health, sub


@contextmanager
def _recorder_on_a_router(tmp_path: Path, out: Path, run_section: str = "", **kw):
    """A router on a free port and the recorder service on it, recording to out, for a
    with-block: yields (router endpoint, recorder process). The recorder, if still
    running, is killed at the end, then the router stopped."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = tmp_path / "recorder.toml"
    config.write_text(f'{run_section}[zenoh]\nconnect = ["{endpoint}"]\n')
    with router(port):
        wait_port(port)
        recorder = subprocess.Popen(
            [sys.executable, "-m", "services.recorder.service", "--config", str(config)]
            + ["--out", str(out), "--log-level", "WARNING"],
            cwd=ROOT,
            **kw,
        )
        try:
            yield endpoint, recorder
        finally:
            _stop(recorder, signal.SIGKILL)


def test_the_recorder_service_records_every_sample_of_every_key(tmp_path):
    from isp_hil.runtime.transport.zenoh_session import open_session

    out = tmp_path / "f.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run_section = f'[run]\nrun_dir = "{tmp_path}"\n'
    with _recorder_on_a_router(tmp_path, out, run_section, env=env) as (endpoint, recorder):
        session = open_session("client", [endpoint])
        try:
            health, sub = _recorder_health(session, recorder)
            samples, _ = every_kind()
            n = 40
            published: dict[str, int] = {}
            pubs = {}
            import zenoh

            for _ in range(n // 5):
                for key, payload in samples:
                    if key not in pubs:
                        pubs[key] = session.declare_publisher(
                            key, congestion_control=zenoh.CongestionControl.BLOCK
                        )
                    pubs[key].put(payload)
                    published[key] = published.get(key, 0) + 1
            total = sum(published.values())
            deadline = time.monotonic() + 30
            while not health or health[-1]["counters"]["samples"] < total:
                assert time.monotonic() < deadline, f"recorded {health[-1]['counters']} of {total}"
                time.sleep(0.1)
            sub.undeclare()
            assert _stop(recorder) == 0
        finally:
            session.close()
    counts = json.loads((tmp_path / "f.mcap.counts.json").read_text())
    assert counts == summary_counts(out)
    # what the same samples give offline, in the order they were published
    decoder = mcap_channels.SampleDecoder()
    expected: dict[str, int] = {}
    for _ in range(n // 5):
        for key, payload in samples:
            for r in decoder.channel_for(key, payload):
                expected[r.topic] = expected.get(r.topic, 0) + 1
    assert counts == expected
    clean = {k for k, _ in samples} - {k for k, _ in every_kind_garbage()}
    for key in clean:
        assert counts[key] == published[key] == n, key


def test_the_recorder_service_records_bursts_as_their_frames(tmp_path):
    """Drives that send a cycle's frames one by one, then as a burst per drive: the
    recording is the same frames in the bus's order, counted as the buses sent them."""
    from isp_hil.runtime.transport.can_zenoh import ZenohCanBus
    from isp_hil.runtime.transport.zenoh_session import open_session

    out = tmp_path / "b.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run_section = f'[run]\nrun_dir = "{tmp_path}"\n'
    cycles = 10
    with _recorder_on_a_router(tmp_path, out, run_section, env=env) as (endpoint, recorder):
        session = open_session("client", [endpoint])
        open_bus = lambda: ZenohCanBus(  # noqa: E731
            "can0", connect=[endpoint], mode="client", preserve_timestamps=True
        )
        master, rack = open_bus(), open_bus()
        try:
            health, sub = _recorder_health(session, recorder)
            assert master.wait_for_receivers(10) and rack.wait_for_receivers(10)
            for k, (sync, drives) in enumerate(drive_cycles(cycles)):
                master.send(can_frame.decode(sync))
                for frames in drives:
                    with rack.burst() if k >= cycles // 2 else contextlib.nullcontext():
                        for f in frames:
                            rack.send(can_frame.decode(f))
                time.sleep(0.002)
            session.put(BURST_KEY, b"\x01\x02not a burst")  # rejected, and recording goes on
            master.send(can_frame.decode(drive_cycles(cycles + 1)[-1][0]))  # the next SYNC
            sent = master.sent_frames + rack.sent_frames
            assert sent == cycles * 7 + 1
            deadline = time.monotonic() + 30
            while not health or health[-1]["counters"]["samples"] < sent + 1:
                assert time.monotonic() < deadline, f"recorded {health[-1]['counters']} of {sent}"
                time.sleep(0.1)
            assert health[-1]["counters"]["rejected"] == 1
            sub.undeclare()
            assert _stop(recorder) == 0
        finally:
            master.shutdown()
            rack.shutdown()
            session.close()
    counts = json.loads((tmp_path / "b.mcap.counts.json").read_text())
    assert counts[CAN_KEY] == sent  # the nothing-lost check: frames recorded = frames sent
    assert counts[f"{CAN_KEY}/rejected"] == 1
    assert not any("burst" in topic for topic in counts)
    ids = [
        can_frame.decode(s.payload).arbitration_id
        for s in read_samples(out, include_rejected=False)
        if s.key == CAN_KEY
    ]
    assert ids == [0x080, 0x181, 0x182, 0x183, 0x281, 0x282, 0x283] * cycles + [0x080]


# --- report ------------------------------------------------------------------------------------


def synthetic_run(path: Path, steps: int = 1200, h: float = 0.01) -> dict:
    """Truth and telemetry of a 12 s run at 100 Hz: known RPY errors and torques."""
    rng = np.random.default_rng(1)
    rpy = rng.normal(0, 1e-4, (steps + 1, 3))
    tau = rng.normal(0, 1, (steps + 1, 3))
    dq = rng.normal(0, 1e-3, (steps + 1, 3))
    w_int = dq - 2e-4  # s_x = dq - w_int = 2e-4
    rec = McapRecorder(path, watchdog=False)
    t0 = 1_700_000_000 * NS
    for k in range(steps + 1):
        applied = tau[k - 1] if k else np.zeros(3)  # truth k: the torque of step k - 1
        msg = messages.PlantTruth(k, k * h, np.zeros(3), dq[k], applied, rpy[k])
        rec.write(keys.plant_truth(), msg.encode(), t0 + k * 2 * int(h * NS))  # RTF 0.5
        if k < steps:
            tel = messages.ControllerTelemetry(
                k,
                k * h,
                k >= 3,
                tau[k],
                np.full(3, 3e-4),
                np.full(3, 5e-4 if k * h < 8 else 1e-5),
                np.full(3, np.nan),
                w_int[k],
                rpy[k],
                np.full(4, 0.5),
            )
            rec.write(keys.controller_telemetry(), tel.encode(), t0 + k * 2 * int(h * NS) + 1)
    rec.finish()
    return {"rpy": rpy[:steps], "tau": tau[:steps], "h": h}


def test_report_builds_the_series_and_metrics_of_a_recording(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    truth_data = synthetic_run(path)
    series, info = series_from_recording(path)
    np.testing.assert_array_equal(series["tau"], truth_data["tau"])  # shifted back one step
    np.testing.assert_array_equal(series["rpy_err"], truth_data["rpy"])
    np.testing.assert_allclose(series["s_x"], 2e-4, rtol=1e-9)
    assert info["kind"] == "stc" and info["steps"] == 1200 and info["missing_steps"] == 0
    assert info["control_on_at_s"] == pytest.approx(0.03)
    assert info["wall_s"] == pytest.approx(24.0, rel=1e-6)
    assert report_main([str(path), "--out", str(tmp_path / "rep"), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    settled = truth_data["rpy"][np.arange(1200) * 0.01 >= 10.0]
    np.testing.assert_allclose(
        metrics["rpy_err_max_deg"], np.rad2deg(np.abs(settled)).max(axis=0), rtol=1e-12
    )
    assert metrics["sliding_accuracy"] == pytest.approx(5e-4)  # s_y measured, t >= 5 s
    assert metrics["sliding_accuracy_measured"] == pytest.approx(5e-4)
    assert metrics["real_time_factor"] == pytest.approx(11.99 / 24.0, rel=1e-3)
    assert (tmp_path / "rep" / "metrics.json").exists()
    assert (tmp_path / "rep" / "rpy_error.png").stat().st_size > 1000
    assert (tmp_path / "rep" / "sliding.png").exists()


# --- offline replay through the controller ------------------------------------------------------


def controller_config(kind: str = "stc"):
    from isp_hil.runtime.scenario import load_scenario

    config = load_scenario(None).controller
    config.kind = kind
    return config


def synthetic_controller_recording(
    path: Path, kind: str = "stc", cycles: int = 120, hold=(50, 60), restart: bool = True
):
    """SYNC, TPDOs, INS bytes, telemetry and RPDO1s of a controller cycle by cycle, the
    torques from a reference law fed what the replay will decode."""
    from services.controller.controllers import make_controller
    from services.controller.supervisor import ControlSupervisor

    config = controller_config(kind)
    h = 1.0 / config.rate_hz
    if restart:
        sup = ControlSupervisor(lambda: make_controller(config), kind == "stc-hosmo")
    else:  # a controller that keeps its law across a hold
        law = make_controller(config)
        sup = None
    enc, dec = InsEncoder(), InsDecoder()
    ins = None
    rec = McapRecorder(path, watchdog=False)
    t_ns = 1_700_000_000 * NS

    def put(key, payload):
        nonlocal t_ns
        t_ns += 10_000
        rec.write(key, payload, t_ns)

    for k in range(cycles):
        t = k * h
        put(CAN_KEY, frame(drive_profile.SYNC_ID))
        q = np.array([0.02 * np.sin(3 * t), -0.01 + 0.005 * t, 0.03 * np.cos(2 * t)])
        dq = np.array([0.06 * np.cos(3 * t), 0.005, -0.06 * np.sin(2 * t)])
        counts = [drive_profile.rad_to_counts(x) for x in q]
        rates = [drive_profile.rad_s_to_counts_s(x) for x in dq]
        for i, n in enumerate(drive_profile.DRIVE_NODE_IDS):
            sw = (0x1237).to_bytes(2, "little")
            put(
                CAN_KEY,
                frame(
                    drive_profile.tpdo_id(n, 1), sw + counts[i].to_bytes(4, "little", signed=True)
                ),
            )
            put(
                CAN_KEY,
                frame(
                    drive_profile.tpdo_id(n, 2),
                    rates[i].to_bytes(4, "little", signed=True) + b"\0\0",
                ),
            )
        if k % 5 == 0:
            data = enc.encode(ins_sample(t, 0.01 * np.sin(t)))
            put(MAV_KEY, data)  # one Zenoh sample: the INS sample's whole packets
            for s in dec.feed(data, datagram=True):
                ins = s
        q_meas = np.array([drive_profile.counts_to_rad(c) for c in counts])
        dq_meas = np.array([drive_profile.counts_s_to_rad_s(c) for c in rates])
        active = k >= 3 and not (hold[0] <= k < hold[1])
        if sup is not None:
            tau = sup.step(t, active, q_meas, dq_meas, ins).tau
        else:
            tau = law.step(t, q_meas, dq_meas, ins).tau if active else np.zeros(3)
        put(keys.controller_telemetry(), telemetry(k, active, tau).encode())
        for i, n in enumerate(drive_profile.DRIVE_NODE_IDS):
            torque = drive_profile.torque_nm_to_permille(float(tau[i])) if active else 0
            payload = (0x000F).to_bytes(2, "little") + torque.to_bytes(2, "little", signed=True)
            put(CAN_KEY, frame(drive_profile.rpdo_id(n, 1), payload))
        put(keys.drive_torque(1), messages.DriveTorque(k, t, 0.0).encode())
    rec.finish()
    return cycles - 3 - (hold[1] - hold[0])


@pytest.mark.parametrize("kind", ["stc", "stc-hosmo", "ppi"])
def test_replay_through_the_controller_matches_a_consistent_recording(tmp_path, kind):
    path = tmp_path / "ctl.mcap"
    active = synthetic_controller_recording(path, kind)
    result = compare_controller(path, controller_config(kind))
    assert result.ok, result.as_dict()
    assert result.compared == result.identical == result.active_cycles == active
    assert result.restarts == 1 and result.missing_rpdo == 0 and result.skipped_no_ins == 0
    assert result.telemetry_max_abs_diff_nm == 0.0


def test_replay_finds_the_first_differing_cycle(tmp_path):
    path = tmp_path / "ctl.mcap"
    synthetic_controller_recording(path)
    # the same recording with one RPDO's target torque off by one unit at cycle 70
    tampered = tmp_path / "tampered.mcap"
    rec = McapRecorder(tampered, watchdog=False)
    step = None
    done = False
    for s in read_samples(path):
        payload = s.payload
        if s.key == keys.controller_telemetry():
            step = messages.ControllerTelemetry.decode(payload).step
        elif s.key == CAN_KEY and step == 70 and not done:
            msg = can_frame.decode(payload)
            if msg.arbitration_id == drive_profile.rpdo_id(2):
                torque = int.from_bytes(msg.data[2:4], "little", signed=True) + 1
                payload = frame(
                    msg.arbitration_id,
                    bytes(msg.data[:2]) + torque.to_bytes(2, "little", signed=True),
                )
                done = True
        rec.write(s.key, payload, s.log_time_ns)
    rec.finish()
    result = compare_controller(tampered, controller_config())
    assert not result.ok and result.differing == 1
    assert result.first_difference["step"] == 70
    assert result.max_abs_diff_permille == 1
    assert result.max_abs_diff_nm == pytest.approx(0.0061)
    # the CLI: exit 1, and the JSON report
    report = tmp_path / "cmp.json"
    assert replay_main([str(tampered), "--controller", "stc", "--report", str(report)]) == 1
    assert json.loads(report.read_text())["first_difference"]["step"] == 70
    assert replay_main([str(path), "--controller", "stc"]) == 0


def test_replay_restarts_the_law_after_a_hold_as_the_service_does(tmp_path):
    path = tmp_path / "no_restart.mcap"
    synthetic_controller_recording(path, restart=False)
    result = compare_controller(path, controller_config())
    assert not result.ok
    assert result.first_difference["step"] == 60  # the first cycle after the hold


@contextmanager
def _gathering(session, count: int):
    """The (key, payload) samples session receives on every key during a with-block,
    and after it until count have arrived (10 s at most)."""
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(
        keys.ALL, lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
    )
    time.sleep(0.5)  # for the subscription to reach the router
    try:
        yield got
        deadline = time.monotonic() + 10
        while len(got) < count and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.undeclare()


def test_replay_republishes_every_sample_on_its_key(tmp_path):
    """At speed max onto a real router, received by a client session in order."""
    from isp_hil.recording_cli import republish
    from isp_hil.runtime.transport.zenoh_session import open_session

    samples, _ = every_kind()
    path = tmp_path / "all.mcap"
    write_all(path, samples, step_ns=NS // 1000)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with router(port):
        wait_port(port)
        rx, tx = open_session("client", [endpoint]), open_session("client", [endpoint])
        try:
            with _gathering(rx, len(samples)) as got:
                bus = can.Bus(
                    interface="virtual", channel="replay-test", receive_own_messages=False
                )
                peer = can.Bus(interface="virtual", channel="replay-test")
                try:
                    t0 = time.monotonic()
                    stats = republish(path, 20.0, tx, bus)  # 86 ms of log time at 20x
                    assert time.monotonic() - t0 < 2.0
                    frames = []
                    while (m := peer.recv(0.2)) is not None:
                        frames.append(m)
                finally:
                    bus.shutdown()
                    peer.shutdown()
        finally:
            rx.close()
            tx.close()
        assert [(keys.gathered(k), p) for k, p in got] == samples
        for k, p in got:  # a frame travels on the key of its identifier
            if keys.gathered(k) == CAN_KEY and k != CAN_KEY:
                assert k == keys.can_frame("can0", can_frame.decode(p).arbitration_id)
        assert sum(k != CAN_KEY and keys.gathered(k) == CAN_KEY for k, _ in got) > 0
        assert stats["samples"] == len(samples)
        # the command line: as fast as possible onto the router
        rx = open_session("client", [endpoint])
        try:
            with _gathering(rx, len(samples)) as got:
                assert replay_main([str(path), "--speed", "max", "--connect", endpoint]) == 0
        finally:
            rx.close()
        assert [(keys.gathered(k), p) for k, p in got] == samples
        n_can = sum(1 for k, p in samples if k == CAN_KEY and p[:1] == b"\x01")
        assert stats["can_sent"] == len(frames) == n_can


# --- end to end: a real lockstep run, recorded, replayed offline --------------------------------


@pytest.mark.slow
def test_a_recorded_lockstep_run_replays_identically_through_the_controller(tmp_path):
    out = tmp_path / "run.mcap"
    with _recorder_on_a_router(tmp_path, out) as (endpoint, recorder):
        time.sleep(3.0)
        run = subprocess.run(
            ["bash", str(ROOT / "ops" / "start_all.sh"), "--no-router", "--zenoh", endpoint]
            + ["--duration", "1", "--run-dir", str(tmp_path / "run"), "--json"],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert run.returncode == 0, run.stderr[-3000:]
        assert _stop(recorder) == 0
    result = compare_controller(out, controller_config("stc"))
    assert result.ok and result.compared >= 990, result.as_dict()
    series, info = series_from_recording(out)
    plant = np.load(tmp_path / "run" / "plant_series.npz")
    for name in ("q", "dq", "tau", "rpy_err"):
        np.testing.assert_array_equal(series[name], plant[name][: info["steps"]])
