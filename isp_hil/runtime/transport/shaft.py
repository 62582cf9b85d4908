"""The shaft of a real-time run on one host: the plant's truth and the drives'
torques through a shared file mapped into each process (layout:
``bus_schemas.shaft``), in place of their Zenoh keys.

Each sample there costs its sender and every receiver a Zenoh delivery (a system
call and a thread wake-up each end); on two cores running eight processes at
1 kHz, the truth and the torques were six of a cycle's sixteen. Through the shaft
a drive reads the newest truth when its encoder samples (at SYNC), and the plant
the newest torques when it steps, with no wake-up at all. Across hosts, and in
lockstep (where the torques are the plant's barrier), they stay on Zenoh.

::

    shaft = Shaft(path)                    # the launcher made the file (create)
    shaft.write_torque(2, step, t, tau)    # a drive
    torque = shaft.take_torque(2)          # the plant: new since its last take, or None
"""

from __future__ import annotations

import mmap
from pathlib import Path

from bus_schemas import shaft as layout
from bus_schemas.drive_profile import DRIVE_NODE_IDS
from bus_schemas.messages import DriveTorque, TruthJoints
from bus_schemas.shaft import ShaftError

#: Reads of a slot whose two copies both fail their CRC before it counts as bad.
READ_TRIES = 3


def create(path: Path) -> None:
    """A new shaft file at path, nothing written to it yet."""
    Path(path).write_bytes(layout.new_file())


class _Slot:
    """One value of the shaft: its two copies, their codec, and what this process
    last wrote and took of it."""

    def __init__(self, copies: tuple[int, int], size: int, encode, decode):
        self.copies, self.size, self.encode, self.decode = copies, size, encode, decode
        self.written: int | None = None  # the last sequence number written
        self.taken: int | None = None  # ... and taken


class Shaft:
    """A shaft file, mapped: write a slot (one writer per slot), or take a slot's
    newest value once (None until it changes again). A slot whose copies are both
    bad raises ShaftError."""

    def __init__(self, path: str | Path):
        try:
            with open(path, "r+b") as f:
                self._map = mmap.mmap(f.fileno(), 0)
        except (OSError, ValueError) as exc:
            raise ShaftError(f"cannot map the shaft {path}: {exc}") from exc
        size = len(self._map)
        if size != layout.SIZE:
            self._map.close()
            raise ShaftError(f"shaft {path}: {size} bytes, expected {layout.SIZE}")
        try:
            layout.check_header(self._map[: layout.TRUTH_OFFSET])
        except ShaftError as exc:
            self._map.close()
            raise ShaftError(f"shaft {path}: {exc}") from exc
        self.path = Path(path)
        self._truth = _Slot(
            layout.truth_copies(), layout.TRUTH_COPY, layout.encode_truth, layout.decode_truth
        )
        self._torques = {
            n: _Slot(
                layout.torque_copies(n),
                layout.TORQUE_COPY,
                layout.encode_torque,
                layout.decode_torque,
            )
            for n in DRIVE_NODE_IDS
        }

    def write_truth(self, step: int, t: float, q, dq) -> None:
        self._write(self._truth, step, t, q, dq)

    def take_truth(self) -> TruthJoints | None:
        return self._take(self._truth)

    def write_torque(self, node_id: int, step: int, t: float, tau_nm: float) -> None:
        self._write(self._torque(node_id), step, t, tau_nm)

    def take_torque(self, node_id: int) -> DriveTorque | None:
        return self._take(self._torque(node_id))

    def _torque(self, node_id: int) -> _Slot:
        slot = self._torques.get(node_id)
        if slot is None:
            raise ShaftError(f"no drive {node_id} on the shaft")
        return slot

    def _write(self, slot: _Slot, *values) -> None:
        seq = slot.written
        if seq is None:  # a writer that restarted goes on from the slot's number
            try:
                newest = self._read(slot)
            except ShaftError:
                newest = None
            seq = 0 if newest is None else newest[0]
        slot.written = seq = seq + 1
        at = slot.copies[seq % 2]  # the older copy: the newer stays whole meanwhile
        self._map[at : at + slot.size] = slot.encode(seq, *values)

    def _read(self, slot: _Slot):
        """(sequence number, value) of the newer whole copy, None if neither was
        written; ShaftError if neither is whole, READ_TRIES times."""
        for _ in range(READ_TRIES):
            newest, error = None, None
            for at in slot.copies:
                try:
                    got = slot.decode(self._map[at : at + slot.size])
                except ShaftError as exc:
                    error = exc
                    continue
                if got is not None and (newest is None or got[0] > newest[0]):
                    newest = got
            if newest is not None or error is None:
                return newest
        raise error

    def _take(self, slot: _Slot):
        got = self._read(slot)
        if got is None or got[0] == slot.taken:
            return None
        slot.taken = got[0]
        return got[1]
