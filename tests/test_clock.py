"""The runtime's clock policy: the lockstep barrier, the real-time schedule, and
the order a recording puts a cycle's frames in."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from bus_schemas import can_frame, keys, messages
from isp_hil.runtime.clock import RealTimeSchedule, StepBarrier, ins_due_steps, next_tick_of
from isp_hil.runtime.recording import CycleOrder
from isp_hil.runtime.scenario import Scenario
from services.sensors.ins import InsModel


def test_a_step_runs_once_every_party_of_it_is_in_and_in_order():
    ran = []
    barrier = StepBarrier(
        3, lambda k: ("a", "b") if k % 2 == 0 else ("a",), lambda k, got: ran.append((k, got))
    )
    barrier.arrive("a", 1, "a1")  # a later step waits its turn
    barrier.arrive("a", 0, "a0")
    assert ran == []
    barrier.arrive("b", 0, "b0")
    assert ran == [(0, {"a": "a0", "b": "b0"}), (1, {"a": "a1"})]  # step 1 needs a only
    assert barrier.missing() == ["a", "b"]
    assert not barrier.arrive("a", 0, "late")  # a step already run
    barrier.arrive("a", 2)
    assert not barrier.arrive("a", 2)  # one done per party per step
    barrier.arrive("b", 2)
    assert barrier.finished and [k for k, _ in ran] == [0, 1, 2]


def test_a_step_waits_for_its_own_condition_too():
    frames = {"n": 0}
    ran = []
    barrier = StepBarrier(
        2,
        lambda k: ("drive",),
        lambda k, got: ran.append(k),
        ready=lambda k, got: frames["n"] >= got["drive"],
    )
    barrier.arrive("drive", 0, 2)  # announces two frames
    frames["n"] = 1
    barrier.advance()
    assert ran == []
    frames["n"] = 2
    barrier.advance()
    assert ran == [0]


def test_what_a_step_sends_may_come_back_inside_it():
    """Zenoh delivers a session's own samples at once, on the publishing thread."""
    ran = []

    def on_step(k, got):
        ran.append(k)
        if k + 1 < 3:
            barrier.arrive("self", k + 1)

    barrier = StepBarrier(3, lambda k: ("self",), on_step)
    barrier.arrive("self", 0)
    assert ran == [0, 1, 2] and barrier.finished


def test_the_real_time_schedule_is_absolute_and_does_not_drift():
    period = 0.002
    schedule = RealTimeSchedule(period)
    for k in range(50):
        schedule.wait(k)
        if k == 10:
            time.sleep(0.005)  # a late cycle: the next ones stay on the grid
    assert time.monotonic() - schedule.t0 == pytest.approx(49 * period, abs=0.003)
    jitter = schedule.jitter_us()
    assert 0 <= jitter["sync_jitter_p50_us"] <= jitter["sync_jitter_p99_us"]
    assert max(schedule.errors_s) >= 0.002  # cycle 11 started late, and it says so


def frame(cob_id: int, data: bytes = b"", stamp: float = 0.0) -> bytes:
    import can

    msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, timestamp=stamp)
    return can_frame.encode(msg)


def test_a_cycle_is_recorded_in_arbitration_order_after_its_sync():
    can_key, other = keys.can_frames("can0"), keys.controller_telemetry()
    order = CycleOrder()
    arrivals = [
        (can_key, frame(0x080)),
        (can_key, frame(0x183, b"3")),
        (other, b"telemetry"),
        (can_key, frame(0x181, b"a")),
        (can_key, frame(0x201, b"r")),
        (can_key, frame(0x181, b"b")),  # one identifier: arrival order
        (can_key, frame(0x000, b"n")),  # NMT before the next SYNC: in this cycle
        (can_key, frame(0x080)),
        (can_key, frame(0x182)),
    ]
    out = []
    for i, (key, payload) in enumerate(arrivals):
        out += order.push(key, payload, i)
    out += order.flush()
    ids = [can_frame.unpack(p)[2] if k == can_key else p.decode() for k, p, _ in out]
    assert ids == [0x080, 0x000, 0x181, 0x181, 0x183, 0x201, "telemetry", 0x080, 0x182]
    assert [can_frame.unpack(p)[5] for k, p, _ in out if k == can_key][2:4] == [b"a", b"b"]


def test_a_frame_that_overtook_its_sync_or_lagged_behind_the_next_is_in_its_own_cycle():
    """A router may hand SYNC k to a drive before it hands it to the recorder, or a
    frame of cycle k to the master before the recorder: the senders' stamps say
    which cycle each frame was sent in."""
    can_key = keys.can_frames("can0")
    order = CycleOrder()
    arrivals = [
        frame(0x080, stamp=1.0),
        frame(0x181, b"0", stamp=1.1),
        frame(0x182, b"1", stamp=2.2),  # answers SYNC 2, which comes after it
        frame(0x080, stamp=2.0),
        frame(0x183, b"0", stamp=1.2),  # cycle 1's, after SYNC 2
        frame(0x181, b"1", stamp=2.1),
        frame(0x080, stamp=3.0),
        frame(0x181, b"2", stamp=3.1),
    ]
    out = []
    for i, payload in enumerate(arrivals):
        out += order.push(can_key, payload, i)
    assert len(out) == 3  # cycle 1 is complete once SYNC 3 is in
    out += order.flush()
    frames = [can_frame.unpack(p) for _, p, _ in out]
    assert [(f[2], f[5]) for f in frames] == [
        (0x080, b""),
        (0x181, b"0"),
        (0x183, b"0"),
        (0x080, b""),
        (0x181, b"1"),
        (0x182, b"1"),
        (0x080, b""),
        (0x181, b"2"),
    ]


def test_the_controller_expects_the_ins_on_the_steps_it_samples():
    scenario = Scenario(duration_s=0.1)
    model = InsModel(scenario.ins, np.random.default_rng(0))
    h = 1.0 / scenario.controller.rate_hz
    due = []
    for k in range(100):
        due.append(model.due(k * h))
        if due[-1]:
            model._next_t += model._period
    assert ins_due_steps(scenario) == due and sum(due) == 20


def test_a_drive_torque_says_how_many_frames_came_with_it_and_old_layouts_still_decode():
    msg = messages.DriveTorque(7, 0.007, -1.5, 2)
    assert messages.DriveTorque.decode(msg.encode()) == msg
    old = msg.encode()[:-4]  # recorded before the frames count
    assert messages.DriveTorque.decode(old) == messages.DriveTorque(7, 0.007, -1.5, 0)


def test_a_rack_tells_its_drives_torques_in_one_message_and_garbage_does_not_decode():
    msg = messages.RackTorque(7, 0.007, ((1, -1.5, 2), (2, 0.25, 2), (3, 0.0, 3)))
    assert messages.RackTorque.decode(msg.encode()) == msg
    assert msg.torques()[1] == (2, messages.DriveTorque(7, 0.007, 0.25, 2))
    bad = {
        "truncated": msg.encode()[:-1],
        "no drive": messages.RackTorque(7, 0.007, ()).encode(),
        "a node twice": messages.RackTorque(7, 0.0, ((1, 1.0, 2), (1, 2.0, 2))).encode(),
        "NaN": messages.RackTorque(7, 0.0, ((1, math.nan, 2),)).encode(),
        "another version": b"\x02" + msg.encode()[1:],
    }
    for what, payload in bad.items():
        with pytest.raises(messages.MessageError, match="RackTorque"):
            messages.RackTorque.decode(payload)
            pytest.fail(f"decoded a rack torque with {what}")


def test_a_racks_one_struct_encoder_gives_the_bytes_of_encode():
    """The rack packs its step's message with one struct (``RackTorque.encoder``):
    the same bytes as ``encode``, for any number of drives."""
    for drives in (((1, -1.5, 2),), ((1, -1.5, 2), (2, 0.25, 0), (3, 12.2, 7))):
        msg = messages.RackTorque(123456789, 123.456, drives)
        flat = [x for d in drives for x in d]
        assert messages.RackTorque.encoder(len(drives))(msg.step, msg.t, flat) == msg.encode()


def test_the_drives_read_of_the_truth_has_its_joints_and_refuses_what_decode_refuses():
    truth = messages.PlantTruth(
        9, 0.009, np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0]), np.zeros(3), np.ones(3)
    )
    joints = messages.PlantTruth.decode_joints(truth.encode())
    assert (joints.step, joints.t) == (9, 0.009)
    assert joints.q == (0.1, -0.2, 0.3) and joints.dq == (1.0, 2.0, -3.0)
    for payload in (truth.encode()[:-1], b"\x02" + truth.encode()[1:], b""):
        for decode in (messages.PlantTruth.decode, messages.PlantTruth.decode_joints):
            with pytest.raises(messages.MessageError, match="PlantTruth"):
                decode(payload)


def test_a_truth_packed_from_its_fields_is_its_layout():
    """``PlantTruth.pack`` (the plant's step, no PlantTruth made) writes the layout:
    version, step, t and the twelve values in order, from arrays or sequences."""
    import struct

    q, dq, tau, rpy = [0.1, -0.2, 0.3], [1.0, 2.0, -3.0], [4.5, 0.0, -1e-9], [1e-5, 2e-5, 3e-5]
    want = struct.pack("<BQd12d", messages.LAYOUT_VERSION, 42, 0.042, *q, *dq, *tau, *rpy)
    arrays = [np.array(v) for v in (q, dq, tau, rpy)]
    assert messages.PlantTruth.pack(42, 0.042, *arrays) == want
    assert messages.PlantTruth.pack(42, 0.042, q, dq, tau, rpy) == want
    assert messages.PlantTruth(42, 0.042, *arrays).encode() == want
    with pytest.raises(struct.error):
        messages.PlantTruth.pack(42, 0.042, q[:2], dq, tau, rpy)


def test_a_schedule_behind_by_whole_periods_skips_back_to_the_grid():
    schedule = RealTimeSchedule(1.0, t0=time.monotonic() - 5.5)  # now in cycle 5
    assert schedule.next_cycle(6) == (7, 0)  # ahead of the clock: the next one
    assert schedule.next_cycle(4) == (5, 0)  # in time for cycle 5
    assert schedule.next_cycle(1) == (6, 3)  # 2, 3 and 4 are past: skipped


def test_a_schedule_in_step_with_another_clock_starts_at_its_next_whole_period():
    """The controller's SYNC in step with the plant's steps: the plant's clock reads
    3.2037 s when this one reads 100.0 s, so its next step (3.204 s) is 0.3 ms away."""
    start = next_tick_of(3.2037 - 100.0, 0.001, now=100.0)
    assert start == pytest.approx(100.0003, abs=1e-9)
    assert next_tick_of(-100.0, 0.001, now=100.0) == pytest.approx(100.0)  # on a tick now
    for offset in np.random.default_rng(1).uniform(-1e4, 1e4, 100):
        start = next_tick_of(offset, 0.002, now=50.0)
        assert 50.0 <= start < 50.002
        ticks = (start + offset) / 0.002
        assert abs(ticks - round(ticks)) < 1e-6
