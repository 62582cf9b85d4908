"""MAVLink v2 INS codec (bus_schemas.mavlink_ins) and raw-byte links (mavlink_link)."""

from __future__ import annotations

import json
import math
import os
import random
import socket
import time

import numpy as np
import pytest
import zenoh
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.quaternion import Quaternion

from bus_schemas import keys, mavlink_ins
from bus_schemas.mavlink_ins import (
    COMPONENT_ID,
    IMU_FIELDS_UPDATED,
    INS_MESSAGES,
    MAVLINK_BYTES_SCHEMA,
    SCHEMAS,
    InsDecoder,
    InsEncoder,
    message_to_json,
    time_stamps,
)
from isp_hil.core import quaternion as quat
from isp_hil.core.ins_sample import InsSample
from isp_hil.runtime.transport.mavlink_link import LinkError, MavlinkLink, ZenohLink, open_link

# -- helpers ------------------------------------------------------------------


def f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def make_sample(t: float, rng: np.random.Generator) -> InsSample:
    q = rng.normal(size=4)
    return InsSample(
        t=t,
        q=q / np.linalg.norm(q),
        gyro=rng.normal(0.0, 0.5, 3),
        accel=np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 1.0, 3),
        position=rng.normal(0.0, 20.0, 3),
        velocity=rng.normal(0.0, 3.0, 3),
    )


def make_samples(n: int, seed: int = 0, t0: float = 0.0, dt: float = 0.005) -> list[InsSample]:
    rng = np.random.default_rng(seed)
    return [make_sample(t0 + k * dt, rng) for k in range(n)]


def packets(enc: InsEncoder, sample: InsSample) -> list[bytes]:
    """The sample's three packets, separately (same bytes as enc.encode)."""
    data = enc.encode(sample)
    out, pos = [], 0
    while pos < len(data):
        size = 10 + data[pos + 1] + 2
        out.append(data[pos : pos + size])
        pos += size
    return out


def assert_decoded(got: InsSample, sent: InsSample) -> None:
    """Exact to float32: the sign flips of the frame change lose nothing."""
    usec, _ = time_stamps(sent.t)
    assert got.t == usec / 1e6
    np.testing.assert_array_equal(got.q, f32(sent.q))
    np.testing.assert_array_equal(got.gyro, f32(sent.gyro))
    np.testing.assert_array_equal(got.accel, f32(sent.accel))
    np.testing.assert_array_equal(got.position, f32(sent.position))
    np.testing.assert_array_equal(got.velocity, f32(sent.velocity))


def assert_same_samples(got: list[InsSample], sent: list[InsSample]) -> None:
    assert len(got) == len(sent)
    for g, s in zip(got, sent, strict=True):
        assert_decoded(g, s)


def pymavlink_messages(sample: InsSample) -> list[mavlink.MAVLink_message]:
    """The reference: the three messages of a sample, made by pymavlink."""
    usec, ms = time_stamps(sample.t)
    w, qx, qy, qz = (float(v) for v in sample.q)
    gx, gy, gz = (float(v) for v in sample.gyro)
    ax, ay, az = (float(v) for v in sample.accel)
    px, py, pz = (float(v) for v in sample.position)
    vx, vy, vz = (float(v) for v in sample.velocity)
    zeros = [0.0] * 7  # magnetometer, pressures, altitude, temperature
    return [
        mavlink.MAVLink_attitude_quaternion_message(ms, w, qx, -qy, -qz, gx, -gy, -gz),
        mavlink.MAVLink_highres_imu_message(
            usec, ax, -ay, -az, gx, -gy, -gz, *zeros, IMU_FIELDS_UPDATED
        ),
        mavlink.MAVLink_local_position_ned_message(ms, px, -py, -pz, vx, -vy, -vz),
    ]


def pymavlink_encode(sample: InsSample, mav: mavlink.MAVLink, **pack) -> bytes:
    """The reference: the sample packed by pymavlink (``pack``: e.g. force_mavlink1)."""
    out = b""
    for msg in pymavlink_messages(sample):
        out += msg.pack(mav, **pack)
        mav.seq = (mav.seq + 1) % 256
    return out


def parse_with_pymavlink(data: bytes) -> list[mavlink.MAVLink_message]:
    """A fresh pymavlink parser, not robust: any bad CRC or framing raises."""
    return mavlink.MAVLink(None).parse_buffer(data) or []


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- encoding -----------------------------------------------------------------


def test_round_trip_is_exact_to_float32():
    sent = make_samples(200, seed=1)
    enc, dec = InsEncoder(), InsDecoder()
    got = dec.feed(b"".join(enc.encode(s) for s in sent))
    assert_same_samples(got, sent)
    assert dec.samples == 200
    assert dec.rejected == 0 and dec.incomplete == 0 and dec.ignored == 0


def test_yaw_30_deg_nwu_is_yaw_minus_30_deg_ned():
    # +30 deg about up (nose from north towards west) is -30 deg heading in NED.
    q_nwu = quat.from_matrix(quat.rot_z(math.radians(30.0)))
    sample = InsSample(0.0, q_nwu, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    att = parse_with_pymavlink(InsEncoder().encode(sample))[0]
    assert att.get_type() == "ATTITUDE_QUATERNION"
    c, s = math.cos(math.radians(15.0)), math.sin(math.radians(15.0))
    np.testing.assert_allclose([att.q1, att.q2, att.q3, att.q4], [c, 0.0, 0.0, -s], atol=1e-7)
    roll, pitch, yaw = Quaternion([att.q1, att.q2, att.q3, att.q4]).euler
    np.testing.assert_allclose(np.degrees([roll, pitch, yaw]), [0.0, 0.0, -30.0], atol=1e-5)


def test_roll_pitch_yaw_nwu_to_ned_euler():
    # Roll keeps its sign; pitch (nose up in FRD, nose down in FLU) and yaw flip.
    r, p, y = np.radians([10.0, 20.0, 30.0])
    q_nwu = quat.from_matrix(quat.rot_z(y) @ quat.rot_y(p) @ quat.rot_x(r))
    sample = InsSample(0.0, q_nwu, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    att = parse_with_pymavlink(InsEncoder().encode(sample))[0]
    euler = Quaternion([att.q1, att.q2, att.q3, att.q4]).euler
    np.testing.assert_allclose(np.degrees(euler), [10.0, -20.0, -30.0], atol=1e-5)


def test_vectors_on_the_wire_are_ned_frd():
    sample = InsSample(
        t=1.25,
        q=quat.IDENTITY,
        gyro=np.array([0.1, 0.2, 0.3]),
        accel=np.array([0.0, 0.0, 9.81]),  # level and still: specific force up
        position=np.array([1.0, 2.0, 3.0]),
        velocity=np.array([0.4, 0.5, 0.6]),
    )
    att, imu, pos = parse_with_pymavlink(InsEncoder().encode(sample))
    np.testing.assert_allclose([att.rollspeed, att.pitchspeed, att.yawspeed], [0.1, -0.2, -0.3])
    np.testing.assert_allclose([imu.xgyro, imu.ygyro, imu.zgyro], [0.1, -0.2, -0.3])
    np.testing.assert_allclose([imu.xacc, imu.yacc, imu.zacc], [0.0, 0.0, -9.81], rtol=1e-7)
    np.testing.assert_allclose([pos.x, pos.y, pos.z], [1.0, -2.0, -3.0])
    np.testing.assert_allclose([pos.vx, pos.vy, pos.vz], [0.4, -0.5, -0.6], rtol=1e-7)
    assert (att.time_boot_ms, imu.time_usec, pos.time_boot_ms) == (1250, 1_250_000, 1250)


def test_bytes_are_valid_mavlink_v2():
    enc = InsEncoder()
    data = enc.encode(make_samples(1)[0]) + enc.encode(make_samples(2)[1])
    msgs = parse_with_pymavlink(data)
    assert [m.get_msgId() for m in msgs] == [31, 105, 32] * 2
    assert [m.get_type() for m in msgs[:3]] == list(INS_MESSAGES)
    for seq, m in enumerate(msgs):
        buf = m.get_msgbuf()
        assert buf[0] == 0xFD  # MAVLink v2 start byte, unsigned, no incompatible flags
        assert buf[2] == 0
        header = m.get_header()
        assert (header.seq, header.srcSystem, header.srcComponent) == (seq, 1, COMPONENT_ID)
        crc = mavlink.x25crc(bytes(buf[1:-2]) + bytes([m.crc_extra]))
        assert m.get_crc() == crc.crc == int.from_bytes(buf[-2:], "little")
    assert COMPONENT_ID == mavlink.MAV_COMP_ID_IMU == 200
    assert msgs[1].fields_updated == IMU_FIELDS_UPDATED == 0x3F
    assert msgs[4].time_usec == 5000 and msgs[3].time_boot_ms == msgs[5].time_boot_ms == 5


def test_encoding_is_deterministic_and_sequence_wraps():
    sent = make_samples(100, seed=3)
    a, b = InsEncoder(), InsEncoder()
    assert b"".join(a.encode(s) for s in sent) == b"".join(b.encode(s) for s in sent)
    assert a.seq == 300 % 256
    c = InsEncoder(seq=254)
    msgs = parse_with_pymavlink(b"".join(c.encode(s) for s in sent[:2]))
    assert [m.get_header().seq for m in msgs] == [254, 255, 0, 1, 2, 3]


def test_time_stamps():
    assert time_stamps(0.0) == (0, 0)
    assert time_stamps(0.0049996) == (5000, 5)  # rounded to the microsecond
    t = 2**32 / 1000 + 2.5  # past the uint32 wrap of time_boot_ms (49.7 days)
    usec, ms = time_stamps(t)
    assert ms == 2500 and usec == round(t * 1e6)
    sent = make_samples(5, t0=t)
    got = InsDecoder().feed(b"".join(InsEncoder().encode(s) for s in sent))
    assert [g.t for g in got] == [time_stamps(s.t)[0] / 1e6 for s in sent]
    for bad in (-0.001, math.nan, math.inf):
        with pytest.raises(ValueError):
            time_stamps(bad)


def test_encoder_rejects_values_out_of_float32_range():
    sample = make_samples(1)[0]
    huge = InsSample(
        sample.t, sample.q, sample.gyro, sample.accel, np.full(3, 1e40), sample.velocity
    )
    with pytest.raises(ValueError, match="LOCAL_POSITION_NED"):
        InsEncoder().encode(huge)


# -- streaming and robustness -------------------------------------------------


def test_stream_split_at_every_point():
    sent = make_samples(2, seed=4)
    data = b"".join(InsEncoder().encode(s) for s in sent)
    for cut in range(len(data) + 1):
        dec = InsDecoder()
        got = dec.feed(data[:cut]) + dec.feed(data[cut:])
        assert_same_samples(got, sent)


def test_stream_in_random_chunks_and_byte_by_byte():
    sent = make_samples(50, seed=5)
    data = b"".join(InsEncoder().encode(s) for s in sent)
    rnd = random.Random(5)
    dec, got, pos = InsDecoder(), [], 0
    while pos < len(data):
        size = rnd.randint(0, 200)
        got += dec.feed(memoryview(data)[pos : pos + size])
        pos += size
    assert_same_samples(got, sent)
    dec = InsDecoder()
    got = [s for i in range(len(data)) for s in dec.feed(data[i : i + 1])]
    assert_same_samples(got, sent)


@pytest.mark.parametrize("which", [0, 1, 2])
@pytest.mark.parametrize("where", ["payload", "crc"])
def test_bad_crc_is_counted_and_next_packets_decode(which, where):
    sent = make_samples(10, seed=6)
    enc = InsEncoder()
    chunks = [packets(enc, s) for s in sent]
    bad = bytearray(chunks[3][which])
    bad[12 if where == "payload" else -1] ^= 0x01
    chunks[3][which] = bytes(bad)
    dec = InsDecoder()
    got = dec.feed(b"".join(b"".join(c) for c in chunks))
    assert_same_samples(got, sent[:3] + sent[4:])
    assert dec.rejected == 1 and dict(dec.reasons) == {"bad_crc": 1}
    assert dec.incomplete == 1  # the rest of sample 3


def test_corrupted_length_byte_loses_only_its_packet():
    # pymavlink's own robust parser would drop the next 255 + 12 bytes with it.
    sent = make_samples(10, seed=7)
    enc = InsEncoder()
    chunks = [packets(enc, s) for s in sent]
    bad = bytearray(chunks[2][0])
    bad[1] = 255
    chunks[2][0] = bytes(bad)
    dec = InsDecoder()
    got = dec.feed(b"".join(b"".join(c) for c in chunks))
    assert_same_samples(got, sent[:2] + sent[3:])
    assert dec.rejected == 1 and dec.reasons["bad_crc"] == 1


def test_garbage_between_samples_is_counted_and_skipped():
    sent = make_samples(40, seed=8)
    enc = InsEncoder()
    rnd = random.Random(8)
    stream = bytearray()
    for s in sent:
        junk = bytearray(rnd.randbytes(rnd.randint(1, 60)))
        for _ in range(rnd.randint(0, 3)):  # start bytes in the junk, to tempt the framer
            junk[rnd.randrange(len(junk))] = rnd.choice([0xFD, 0xFE])
        stream += junk + enc.encode(s)
    dec = InsDecoder()
    got = dec.feed(bytes(stream))
    assert_same_samples(got, sent)
    assert dec.rejected >= len(sent) // 2
    assert dec.rejected == sum(dec.reasons.values())
    assert set(dec.reasons) <= {"garbage", "bad_crc", "bad_header", "bad_frame", "unknown_msgid"}


# A header that promises a 240-byte payload: a stream waits for it, swallowing what follows.
FALSE_HEADER = bytes([0xFD, 240, 0, 0, 0, 1, 200, 105, 0, 0])


def test_a_garbage_datagram_never_swallows_the_next_one():
    """Over Zenoh one sample is whole packets parsed on its own: a garbage sample
    that ends inside a would-be frame is dropped and counted, and the genuine
    sample after it decodes at once. As a stream, the same bytes lose that sample
    (the decoder finds it again only once the false frame fails its CRC)."""
    sent = make_samples(3, seed=11)
    enc = InsEncoder()
    datagrams = [enc.encode(sent[0]), FALSE_HEADER, b"", enc.encode(sent[1]), b"\x00" * 3000]
    datagrams.append(enc.encode(sent[2]))
    dec = InsDecoder()
    got = [dec.feed(d, datagram=True) for d in datagrams]
    assert [len(g) for g in got] == [1, 0, 0, 1, 0, 1]
    assert_same_samples([g[0] for g in got if g], sent)
    assert dec.reasons["truncated"] == 1 and dec.reasons["garbage"] == 1
    assert dec.packets == 9 and dec.bytes_discarded == len(FALSE_HEADER) + 3000

    stream = InsDecoder()
    assert [len(stream.feed(d)) for d in datagrams[:4]] == [1, 0, 0, 0]


def test_random_and_mutated_streams_never_raise_and_are_chunk_independent():
    enc = InsEncoder()
    clean = b"".join(enc.encode(s) for s in make_samples(30, seed=9))
    for seed in range(30):
        rnd = random.Random(seed)
        if seed % 3 == 0:
            data = rnd.randbytes(5000)
        else:
            data = bytearray(clean)
            for _ in range(rnd.randint(1, 20)):
                op, i = rnd.randrange(3), rnd.randrange(len(data))
                if op == 0:
                    data[i] = rnd.randrange(256)
                elif op == 1:
                    data[i:i] = rnd.randbytes(rnd.randint(1, 30))
                else:
                    del data[i : i + rnd.randint(1, 30)]
            data = bytes(data)
        whole = InsDecoder()
        got_whole = whole.feed(data)
        chunked = InsDecoder()
        got_chunked, pos = [], 0
        while pos < len(data):
            size = rnd.randint(1, 64)
            got_chunked += chunked.feed(data[pos : pos + size])
            pos += size
        assert whole.counters() == chunked.counters()
        assert [g.t for g in got_whole] == [g.t for g in got_chunked]
        assert whole.rejected == sum(whole.reasons.values())
        if seed % 3:
            assert whole.rejected >= 1


@pytest.mark.parametrize("field", ["q", "gyro", "accel", "position", "velocity"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_value_rejects_the_sample(field, value):
    sent = make_samples(3, seed=10)
    vec = getattr(sent[1], field).copy()
    vec[1] = value
    fields = {f: getattr(sent[1], f) for f in ("t", "q", "gyro", "accel", "position", "velocity")}
    bad = InsSample(**{**fields, field: vec})
    enc = InsEncoder()  # NaN goes on the wire as it is (fault injection may send it)
    dec = InsDecoder()
    got = dec.feed(enc.encode(sent[0]) + enc.encode(bad) + enc.encode(sent[2]))
    assert_same_samples(got, [sent[0], sent[2]])
    assert dec.rejected == 1 and dict(dec.reasons) == {"non_finite": 1}
    assert dec.incomplete == 0


def test_bad_quaternion_is_rejected():
    s = make_samples(1)[0]
    zero_q = InsSample(s.t, np.zeros(4), s.gyro, s.accel, s.position, s.velocity)
    dec = InsDecoder()
    assert dec.feed(InsEncoder().encode(zero_q)) == []
    assert dict(dec.reasons) == {"bad_quaternion": 1}


def test_highres_imu_without_accel_and_gyro_flags_is_rejected():
    enc = InsEncoder()
    att, imu, pos = (bytearray(p) for p in packets(enc, make_samples(1)[0]))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=COMPONENT_ID)
    mav.seq = 1
    no_flags = mav.highres_imu_encode(0, *([0.0] * 13), fields_updated=0).pack(mav)
    dec = InsDecoder()
    assert dec.feed(bytes(att) + no_flags + bytes(pos)) == []
    assert dict(dec.reasons) == {"imu_fields_missing": 1}


def test_lost_message_costs_one_sample():
    sent = make_samples(6, seed=11)
    enc = InsEncoder()
    chunks = [packets(enc, s) for s in sent]
    del chunks[2][1]  # HIGHRES_IMU of sample 2 never arrives
    dec = InsDecoder()
    got = dec.feed(b"".join(b"".join(c) for c in chunks))
    assert_same_samples(got, sent[:2] + sent[3:])
    assert dec.incomplete == 1 and dec.rejected == 0


def test_messages_of_a_sample_in_any_order():
    sent = make_samples(6, seed=12)
    enc = InsEncoder()
    order = [(2, 0, 1), (1, 2, 0), (0, 1, 2), (2, 1, 0), (1, 0, 2), (0, 2, 1)]
    data = b"".join(
        b"".join(p[i] for i in o)
        for o, p in zip(order, (packets(enc, s) for s in sent), strict=True)
    )
    dec = InsDecoder()
    assert_same_samples(dec.feed(data), sent)


def test_other_messages_and_other_sources_are_ignored():
    sent = make_samples(4, seed=13)
    enc = InsEncoder()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = mav.heartbeat_encode(
        mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
    )
    data = b"".join(heartbeat.pack(mav) + enc.encode(s) for s in sent)
    dec = InsDecoder()
    assert_same_samples(dec.feed(data), sent)
    assert dec.ignored == 4 and dec.rejected == 0
    other = InsDecoder(system_id=2)
    assert other.feed(data) == [] and other.ignored == 16 and other.rejected == 0
    mine = InsDecoder(system_id=1, component_id=COMPONENT_ID)
    assert len(mine.feed(data)) == 4 and mine.ignored == 4


def test_rejections_are_logged_rate_limited(caplog):
    dec = InsDecoder()
    with caplog.at_level("WARNING", logger="bus_schemas.mavlink_ins"):
        for _ in range(100):
            dec.feed(b"\x00\x01\x02")
            dec.feed(InsEncoder().encode(make_samples(1)[0]))  # ends each garbage run
    assert dec.reasons["garbage"] == 100
    assert len(caplog.records) == 7  # the 1st, 2nd, 4th, ..., 64th


def test_json_schemas_match_the_messages():
    s = make_samples(1)[0]
    s = InsSample(s.t, s.q, np.array([math.nan, 0.0, 0.0]), s.accel, s.position, s.velocity)
    for msg in pymavlink_messages(s) + parse_with_pymavlink(InsEncoder().encode(s)):
        schema = SCHEMAS[msg.get_type()]
        record = message_to_json(msg)
        json.dumps(record, allow_nan=False)
        assert list(record) == schema["required"] == list(schema["properties"])
        for name, value in record.items():
            prop = schema["properties"][name]
            if "const" in prop:
                assert value == prop["const"]
            elif prop["type"] == "integer":
                assert isinstance(value, int) and prop["minimum"] <= value <= prop["maximum"]
            elif prop["type"] == "array":
                assert len(value) == prop["minItems"] == prop["maxItems"]
            else:
                assert value is None or isinstance(value, (int, float))
    assert message_to_json(pymavlink_messages(s)[0])["rollspeed"] is None
    assert MAVLINK_BYTES_SCHEMA["properties"]["data"]["contentEncoding"] == "base64"


# -- fast path: the codec against pymavlink -----------------------------------
# The three INS messages are packed and unpacked by the codec itself; pymavlink
# is the reference, and the decoder's path for every other frame.

INS_CLASSES = (
    mavlink.MAVLink_attitude_quaternion_message,
    mavlink.MAVLink_highres_imu_message,
    mavlink.MAVLink_local_position_ned_message,
)


def odd_samples(n: int, seed: int) -> list[InsSample]:
    """Samples with zeros (the v2 truncation of trailing zero bytes), -0.0, NaN and inf."""
    rng = np.random.default_rng(seed)
    zero = np.array([0.0, -0.0, -0.0])  # all zero bytes in NED
    out = [InsSample(0.0, quat.IDENTITY, zero, zero, zero, zero)]  # a 1-byte LOCAL_POSITION_NED
    for k in range(1, n):
        sample = make_sample(k * 0.002, rng)
        vectors = [sample.q, sample.gyro, sample.accel, sample.position, sample.velocity]
        for v in vectors:
            r = rng.random(len(v))
            v[r < 0.2] = 0.0
            v[(r >= 0.2) & (r < 0.4)] = -0.0  # zero bytes once its sign is flipped
            v[(r >= 0.4) & (r < 0.42)] = rng.choice([math.nan, math.inf, -math.inf])
        norm = np.linalg.norm(sample.q)
        if 0 < norm < math.inf:
            sample.q[:] /= norm  # keeps its zeros, of either sign
        out.append(InsSample(sample.t, *vectors))
    return out


def frame_lengths(data: bytes) -> list[int]:
    out, pos = [], 0
    while pos < len(data):
        out.append(data[pos + 1])
        pos += 12 + data[pos + 1]
    return out


def v2_frame(cls, payload: bytes, seq: int = 0, system: int = 1, component: int = COMPONENT_ID):
    """An unsigned v2 frame with any payload length, its CRC right."""
    body = bytes([len(payload), 0, 0, seq, system, component]) + cls.id.to_bytes(3, "little")
    crc = mavlink.x25crc(body + payload + bytes([cls.crc_extra])).crc
    return b"\xfd" + body + payload + crc.to_bytes(2, "little")


def decode(chunks, datagram: bool = False, fast: bool = True, **kwargs):
    """Samples and counters of a decoder fed ``chunks``; ``fast=False``: all through pymavlink."""
    dec = InsDecoder(**kwargs)
    with pytest.MonkeyPatch.context() as mp:
        if not fast:
            mp.setattr(mavlink_ins, "_BY_ID", {})
        got = [s for c in chunks for s in dec.feed(c, datagram=datagram)]
    return got, dec.counters()


def assert_as_pymavlink(chunks, datagram: bool = False, **kwargs):
    """The fast decoder gives the same samples and counters as pymavlink's path."""
    got, counters = decode(chunks, datagram, **kwargs)
    ref, ref_counters = decode(chunks, datagram, fast=False, **kwargs)
    assert counters == ref_counters
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        assert g.t == r.t
        for name in ("q", "gyro", "accel", "position", "velocity"):
            np.testing.assert_array_equal(getattr(g, name), getattr(r, name))
    return got, counters


def spy_on_pymavlink(dec: InsDecoder, monkeypatch) -> list[bytes]:
    """The frames that dec hands to pymavlink's decode, as a list that fills up."""
    calls, decode_ = [], dec._mav.decode

    def spy(buf):
        calls.append(bytes(buf))
        return decode_(buf)

    monkeypatch.setattr(dec._mav, "decode", spy)
    return calls


def test_x25crc_is_pymavlinks():
    rnd = random.Random(20)
    for n in [*range(64), 255, 280]:
        data = rnd.randbytes(n)
        assert mavlink_ins.x25crc(data) == mavlink.x25crc(data).crc
        assert mavlink_ins.x25crc(bytearray(data)) == mavlink.x25crc(data).crc


@pytest.mark.parametrize("seed", range(4))
def test_fast_encoder_bytes_are_pymavlinks(seed):
    system, component, seq = [(1, COMPONENT_ID, 0), (0, 0, 255), (255, 255, 250), (7, 1, 128)][seed]
    enc = InsEncoder(system, component, seq)
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    lengths = set()
    for sample in odd_samples(300, seed) + make_samples(100, seed=seed, t0=2**32 / 1000):
        data = enc.encode(sample)
        assert data == pymavlink_encode(sample, mav)
        assert enc.seq == mav.seq  # 1200 packets: it wraps
        lengths.update(zip((31, 105, 32), frame_lengths(data), strict=True))
    # Truncation happened, down to the one byte v2 keeps of an all-zero payload.
    full = {cls.id: cls.unpacker.size for cls in INS_CLASSES}
    assert {msgid for msgid, n in lengths if n < full[msgid]} == set(full)
    assert (32, 1) in lengths


def test_encoder_keeps_its_sequence_when_a_sample_fails():
    sample = make_samples(1)[0]
    huge = InsSample(
        sample.t, sample.q, sample.gyro, sample.accel, sample.position, np.full(3, 1e39)
    )
    enc = InsEncoder(seq=7)
    with pytest.raises(ValueError, match="LOCAL_POSITION_NED"):
        enc.encode(huge)
    assert enc.seq == 7


def test_fast_decoder_as_pymavlink_on_clean_streams(monkeypatch):
    sent = odd_samples(60, seed=21)
    enc = InsEncoder()
    chunks = [enc.encode(s) for s in sent]
    got, counters = assert_as_pymavlink([b"".join(chunks)])
    assert counters["packets"] == 180 and counters["incomplete"] == 0
    reasons = {k for k in counters if k.startswith("rejected_")}
    assert reasons <= {"rejected_non_finite", "rejected_bad_quaternion"}  # of the odd values
    assert counters["samples"] == len(got) > 30
    assert_as_pymavlink(chunks)
    assert_as_pymavlink(chunks, datagram=True)
    assert_as_pymavlink(chunks, system_id=1, component_id=COMPONENT_ID)
    assert_as_pymavlink(chunks, system_id=2)
    dec = InsDecoder()
    calls = spy_on_pymavlink(dec, monkeypatch)
    assert len(dec.feed(b"".join(chunks))) == len(got)
    assert calls == []  # every frame took the fast path


def test_fast_decoder_as_pymavlink_split_at_every_byte():
    data = b"".join(InsEncoder().encode(s) for s in odd_samples(3, seed=22))
    for cut in range(len(data) + 1):
        assert_as_pymavlink([data[:cut], data[cut:]])
        assert_as_pymavlink([data[:cut], data[cut:]], datagram=True)  # the cut frame is lost


@pytest.mark.parametrize("which", [0, 1, 2])
@pytest.mark.parametrize("where", ["payload", "crc"])
def test_fast_decoder_as_pymavlink_on_a_flipped_bit(which, where):
    sent = make_samples(6, seed=23)
    enc = InsEncoder()
    chunks = [packets(enc, s) for s in sent]
    for bit in range(8):
        bad = [list(c) for c in chunks]
        frame = bytearray(bad[2][which])
        frame[11 if where == "payload" else -2 + bit % 2] ^= 1 << bit
        bad[2][which] = bytes(frame)
        stream = b"".join(b"".join(c) for c in bad)
        got, counters = assert_as_pymavlink([stream])
        assert_same_samples(got, sent[:2] + sent[3:])
        assert counters["rejected"] == counters["rejected_bad_crc"] == 1
        assert_as_pymavlink([b"".join(c) for c in bad], datagram=True)


def test_fast_decoder_as_pymavlink_on_truncated_and_overlong_payloads(monkeypatch):
    sample = make_samples(1, seed=24)[0]
    # The untruncated frames (what a C sender may send), each then cut at every length.
    att, imu, pos = (
        v2_frame(cls, frame[10:-2].ljust(cls.unpacker.size, b"\0"), seq=k)
        for k, (cls, frame) in enumerate(
            zip(INS_CLASSES, packets(InsEncoder(), sample), strict=True)
        )
    )
    assert len(att) - 12 == 48 and len(imu) - 12 == 63
    got, _ = assert_as_pymavlink([att + imu + pos])
    assert_same_samples(got, [sample])
    for cls, frame in zip(INS_CLASSES, (att, imu, pos), strict=True):
        for mlen in range(cls.unpacker.size + 1):
            cut = v2_frame(cls, frame[10 : 10 + mlen])
            assert_as_pymavlink([att + imu + pos + cut + att + imu + pos])
    short_pos = v2_frame(INS_CLASSES[2], pos[10:26])  # time and x, y, z only
    (got,) = InsDecoder().feed(att + imu + short_pos)
    np.testing.assert_array_equal(got.position, f32(sample.position))
    np.testing.assert_array_equal(got.velocity, np.zeros(3))
    # Longer than the message: pymavlink takes the front; the fast path leaves it to pymavlink.
    long_pos = v2_frame(INS_CLASSES[2], pos[10:-2] + b"\x55" * 9)
    dec = InsDecoder()
    calls = spy_on_pymavlink(dec, monkeypatch)
    assert_same_samples(dec.feed(att + imu + long_pos), [sample])
    assert calls == [long_pos]
    assert_as_pymavlink([att + imu + long_pos])


def test_fast_decoder_as_pymavlink_with_garbage_between_frames():
    sent = odd_samples(40, seed=25)
    enc = InsEncoder()
    rnd = random.Random(25)
    stream = bytearray()
    for s in sent:
        for p in packets(enc, s):
            junk = bytearray(rnd.randbytes(rnd.randint(0, 40)))
            for _ in range(rnd.randint(0, 3) if junk else 0):
                junk[rnd.randrange(len(junk))] = rnd.choice([0xFD, 0xFE])
            stream += junk + p
    got, counters = assert_as_pymavlink([bytes(stream)])
    assert counters["rejected_garbage"] > 0 and len(got) > 20
    pieces, pos = [], 0
    while pos < len(stream):
        size = rnd.randint(1, 100)
        pieces.append(bytes(stream[pos : pos + size]))
        pos += size
    assert_as_pymavlink(pieces)
    assert_as_pymavlink(pieces, datagram=True)


def test_v1_and_signed_frames_go_through_pymavlink(monkeypatch):
    sent = make_samples(9, seed=26)
    v2 = mavlink.MAVLink(None, srcSystem=1, srcComponent=COMPONENT_ID)
    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=COMPONENT_ID)
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=COMPONENT_ID)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.timestamp = 1
    chunks = [
        pymavlink_encode(s, v2)
        if k % 3 == 0
        else pymavlink_encode(s, v1, force_mavlink1=True)
        if k % 3 == 1
        else pymavlink_encode(s, signed)
        for k, s in enumerate(sent)
    ]
    assert chunks[1][0] == 0xFE and chunks[2][2] == mavlink.MAVLINK_IFLAG_SIGNED
    got, counters = assert_as_pymavlink([b"".join(chunks)])
    assert_same_samples(got, sent)
    assert counters["rejected"] == 0 and counters["packets"] == 27
    assert_as_pymavlink(chunks, datagram=True)
    bad = bytearray(chunks[2])
    bad[12] ^= 0x10  # a signed frame's bad CRC, counted by pymavlink's path
    got, counters = assert_as_pymavlink([b"".join([*chunks[:2], bytes(bad), *chunks[3:]])])
    assert counters["rejected_bad_crc"] == 1 and len(got) == 8
    dec = InsDecoder()
    calls = spy_on_pymavlink(dec, monkeypatch)
    assert_same_samples(dec.feed(b"".join(chunks)), sent)
    assert len(calls) == 18 and all(c[0] == 0xFE or c[2] for c in calls)


def test_fast_decoder_as_pymavlink_on_mutated_streams():
    enc = InsEncoder()
    clean = b"".join(enc.encode(s) for s in odd_samples(30, seed=27))
    for seed in range(40):
        rnd = random.Random(seed)
        data = bytearray(clean)
        for _ in range(rnd.randint(1, 20)):
            op, i = rnd.randrange(4), rnd.randrange(len(data))
            if op == 0:
                data[i] = rnd.randrange(256)
            elif op == 1:
                data[i] ^= 1 << rnd.randrange(8)
            elif op == 2:
                data[i:i] = rnd.randbytes(rnd.randint(1, 30))
            else:
                del data[i : i + rnd.randint(1, 30)]
        data = bytes(data)
        pieces, pos = [], 0
        while pos < len(data):
            size = rnd.randint(1, 120)
            pieces.append(data[pos : pos + size])
            pos += size
        assert_as_pymavlink([data])
        assert_as_pymavlink(pieces)
        assert_as_pymavlink(pieces, datagram=True)


# -- links --------------------------------------------------------------------


def read_samples(link: MavlinkLink, dec: InsDecoder, count: int, timeout: float, t_min=0.0):
    got: list[InsSample] = []
    deadline = time.monotonic() + timeout
    while len(got) < count and time.monotonic() < deadline:
        got += [s for s in dec.feed(link.read(timeout=0.05)) if s.t >= t_min]
    return got


def test_udp_loopback_link():
    port = free_port(socket.SOCK_DGRAM)
    sent = make_samples(30, seed=20)
    enc, dec = InsEncoder(), InsDecoder()
    with open_link(f"udpin:127.0.0.1:{port}") as rx, open_link(f"udpout:127.0.0.1:{port}") as tx:
        assert rx.read(timeout=0) == b""
        for s in sent:
            tx.write(enc.encode(s))
        assert_same_samples(read_samples(rx, dec, len(sent), timeout=5.0), sent)
        rx.write(b"reply")  # udpin answers the peer it has heard from
        assert tx.read(timeout=2.0) == b"reply"
    assert rx.closed and tx.closed
    with pytest.raises(ValueError, match="closed"):
        rx.write(b"x")
    rx.close()  # twice is fine


def zenoh_config(mode: str, *, listen=(), connect=()) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def test_zenoh_link_through_an_in_process_router():
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    client = zenoh.open(zenoh_config("client", connect=[endpoint]))
    try:
        tx = open_link("zenoh:ins", session=client)
        rx = open_link("zenoh:ins", zenoh_connect=[endpoint])  # opens its own client session
        assert isinstance(rx, ZenohLink) and rx.key == keys.mavlink_bytes("ins")
        enc, dec = InsEncoder(), InsDecoder()
        # Until the router has the subscription, writes are lost: send until one arrives.
        deadline = time.monotonic() + 10.0
        warmup = iter(make_samples(10_000, seed=21))
        while not dec.feed(rx.read(timeout=0.02)):
            assert time.monotonic() < deadline, "no data through the Zenoh router"
            tx.write(enc.encode(next(warmup)))
        sent = make_samples(50, seed=22, t0=1000.0)
        for s in sent:
            data = enc.encode(s)
            tx.write(data[:50])  # chunks need not be whole packets
            tx.write(data[50:])
        assert_same_samples(read_samples(rx, dec, len(sent), 5.0, t_min=1000.0), sent)
        assert dec.rejected == 0
        deadline = time.monotonic() + 10.0
        back = b""
        while not back:  # and back: rx's publisher is also a fresh declaration
            assert time.monotonic() < deadline, "no data back through the Zenoh router"
            rx.write(b"ack")
            back = tx.read(timeout=0.1)
        assert back.startswith(b"ack")
        rx.close()
        tx.close()
        client.put("isp/v1/probe", b"session passed in stays open")
    finally:
        client.close()
        router.close()


def test_zenoh_link_without_router_is_a_link_error():
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with pytest.raises(LinkError, match="Zenoh"):
        open_link("zenoh:ins", zenoh_connect=[endpoint])


@pytest.mark.parametrize(
    "url",
    [
        "",
        "ins",
        "foo:bar",
        "tcp:127.0.0.1:5760",
        "zenoh:",
        "zenoh:a/b",
        "zenoh:**",
        "udpin:127.0.0.1",
        "udpin:127.0.0.1:0",
        "udpout:127.0.0.1:70000",
        "udpout:host:port",
        "/dev/ttyUSB0,fast",
        "serial::57600",
    ],
)
def test_bad_urls_are_value_errors(url):
    with pytest.raises(ValueError):
        open_link(url)


def test_unopenable_ports_are_link_errors():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))  # without SO_REUSEADDR: a udpin cannot share it
        port = held.getsockname()[1]
        with pytest.raises(LinkError, match=str(port)):
            open_link(f"udpin:127.0.0.1:{port}")
    port = free_port(socket.SOCK_DGRAM)
    with open_link(f"udpin:127.0.0.1:{port}"), pytest.raises(LinkError, match="in use"):
        open_link(f"udpin:127.0.0.1:{port}")  # would silently steal the first one's data
    for url in ("serial:/dev/no-such-tty:57600", "/dev/no-such-tty,115200", "/dev/no-such-tty"):
        with pytest.raises(LinkError, match="no-such-tty"):
            open_link(url)


def test_serial_link_on_a_pty():
    pytest.importorskip("serial")
    master, slave = os.openpty()
    try:
        sent = make_samples(10, seed=23)
        enc, dec = InsEncoder(), InsDecoder()
        with open_link(f"serial:{os.ttyname(slave)}:57600") as link:
            for s in sent:
                os.write(master, enc.encode(s))
            assert_same_samples(read_samples(link, dec, len(sent), timeout=5.0), sent)
            link.write(b"to the INS")
            assert os.read(master, 100) == b"to the INS"
    finally:
        os.close(master)
        os.close(slave)
