"""The shaft: the plant's truth and the drives' torques through a shared file, as a
real-time run on one host passes them (isp_hil.runtime.transport.shaft).

Real files, mapped by two ``Shaft`` objects as by two processes.
"""

from __future__ import annotations

import math

import pytest

from bus_schemas import shaft as layout
from bus_schemas.shaft import ShaftError
from isp_hil.runtime.transport.shaft import Shaft, create


@pytest.fixture
def path(tmp_path):
    p = tmp_path / "shaft"
    create(p)
    return p


def test_what_is_written_is_taken_once_and_each_slot_apart(path):
    plant, drive = Shaft(path), Shaft(path)
    assert drive.take_truth() is None and plant.take_torque(2) is None  # never written
    plant.write_truth(7, 0.007, (0.1, -0.2, 0.3), (1.0, 2.0, -3.0))
    truth = drive.take_truth()
    assert (truth.step, truth.t, truth.q, truth.dq) == (
        7,
        0.007,
        (0.1, -0.2, 0.3),
        (1.0, 2.0, -3.0),
    )
    assert drive.take_truth() is None  # nothing new since
    drive.write_torque(2, 7, 0.007, -1.25)
    assert plant.take_torque(1) is None and plant.take_torque(3) is None
    torque = plant.take_torque(2)
    assert (torque.step, torque.t, torque.tau_nm) == (7, 0.007, -1.25)
    for k in range(8, 12):  # the newest of several writes
        plant.write_truth(k, k / 1000, (0.0,) * 3, (0.0,) * 3)
    assert drive.take_truth().step == 11


def test_a_copy_caught_mid_write_leaves_the_newer_one_to_read(path):
    """A writer preempted while it overwrites the older copy: the reader takes the
    newer, whole one, and counts nothing bad."""
    plant, drive = Shaft(path), Shaft(path)
    plant.write_truth(1, 0.001, (1.0,) * 3, (0.0,) * 3)  # copy 1
    plant.write_truth(2, 0.002, (2.0,) * 3, (0.0,) * 3)  # copy 0
    older = layout.truth_copies()[1]  # where value 3 goes
    with open(path, "r+b") as f:
        f.seek(older + 4)
        f.write(b"\xff\xff")  # half of a copy: its CRC no longer matches
    assert drive.take_truth().step == 2


def test_a_slot_with_both_copies_bad_is_an_error_not_a_value(path):
    drive, plant = Shaft(path), Shaft(path)
    drive.write_torque(1, 1, 0.001, 0.5)
    drive.write_torque(1, 2, 0.002, 0.6)
    with open(path, "r+b") as f:
        for at in layout.torque_copies(1):
            f.seek(at)
            f.write(b"garbage!")
    with pytest.raises(ShaftError, match="CRC"):
        plant.take_torque(1)


def test_a_non_finite_value_is_refused(path):
    with open(path, "r+b") as f:
        f.seek(layout.torque_copies(3)[1])
        f.write(layout.encode_torque(1, 1, 0.001, math.nan))
    with pytest.raises(ShaftError, match="non-finite"):
        Shaft(path).take_torque(3)


def test_a_restarted_writer_goes_on_from_the_slot_and_is_heard(path):
    plant = Shaft(path)
    first = Shaft(path)
    for k in range(5):
        first.write_torque(2, k, k / 1000, 1.0)
    assert plant.take_torque(2).step == 4
    again = Shaft(path)  # the drive's process, restarted
    again.write_torque(2, 0, 0.0, -2.0)
    assert plant.take_torque(2).tau_nm == -2.0


def test_a_file_that_is_not_a_shaft_is_refused_with_a_clear_error(tmp_path):
    with pytest.raises(ShaftError, match="cannot map"):
        Shaft(tmp_path / "missing")
    short = tmp_path / "short"
    short.write_bytes(layout.new_file()[:-1])
    with pytest.raises(ShaftError, match="expected"):
        Shaft(short)
    other = tmp_path / "other"
    other.write_bytes(b"X" * layout.SIZE)
    with pytest.raises(ShaftError, match="not a shaft"):
        Shaft(other)
    create(tmp_path / "ok")
    with pytest.raises(ShaftError, match="no drive 4"):
        Shaft(tmp_path / "ok").write_torque(4, 0, 0.0, 0.0)
