"""Garbage on every input key of a running lockstep emulator changes nothing.

An eleventh process, a client of the run's router, floods every key a service
reads (CAN frames of every identifier a node consumes, the truth, the torques,
the clock, the done messages, the INS's MAVLink link) with payloads no
sender would make: empty, a wrong layout version, truncated, kilobytes, broken
JSON, an invalid CAN header, random bytes, steps opened out of order, about
1000 a second. The run is slowed, never stalled, and ends with the metrics and
the plant's series of a clean run of the same seed; each service counted what it
refused.
"""

from __future__ import annotations

import itertools
import json
import random
import threading

import numpy as np
from e2e import free_port, log_tails, spawn_start_all, stop_start_all, wait_running

from bus_schemas import can_frame, keys, messages
from isp_hil.runtime.transport import zenoh_session as zs
from isp_hil.sweep import NONDETERMINISTIC

#: The CAN identifiers some node of the run consumes.
CAN_IDS = [0x000, 0x080, 0x77F] + [
    base + n for n in (1, 2, 3) for base in (0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)
]
KEYS = [keys.can_frame("can0", i) for i in CAN_IDS] + [
    keys.plant_truth(),
    *(keys.drive_torque(n) for n in (1, 2, 3)),
    keys.rack_torque("drives"),
    keys.clock_tick(),
    keys.clock_open("ins"),
    *(keys.clock_done(p) for p in ("ins", "drive1", "drive2", "drive3")),
    keys.mavlink_bytes("ins"),
]


def garbage(rnd: random.Random) -> list[bytes]:
    bad_header = can_frame.HEADER.pack(can_frame.VERSION, 0xC0, 9, 0x181, 0.0, 7) + bytes(9)
    return [
        b"",
        bytes([99]) + bytes(40),  # a layout version nobody knows
        b"\x01\x02",  # truncated
        rnd.randbytes(4096),  # kilobytes
        b'{"state": "runn',  # broken JSON
        bad_header,  # reserved flag bits, DLC 9 on a classic bus
        bytes([0xFD, 240, 0, 0, 0, 1, 200, 31, 0, 0]),  # a MAVLink header promising more
        rnd.randbytes(rnd.randint(1, 64)),
    ]


def flood(endpoint: str, stop: threading.Event, rate_hz: float = 1000.0) -> int:
    """Put every kind of garbage on every key, pair after pair, until stopped;
    returns how many."""
    rnd, sent = random.Random(3), 0
    with zs.open_session("client", [endpoint]) as session:
        pubs = [session.declare_publisher(k) for k in KEYS]
        opens = pubs[KEYS.index(keys.clock_open("ins"))]
        pairs = itertools.cycle(
            [
                *itertools.product(pubs, garbage(rnd)),
                # Well-formed, out of order: never the INS's next sampling step.
                *((opens, messages.ClockTick(k, k / 1000).encode()) for k in (1, 10**9)),
            ]
        )
        batch = 8
        while not stop.wait(batch / rate_hz):
            for pub, payload in itertools.islice(pairs, batch):
                pub.put(payload)
                sent += 1
    return sent


def run(tmp_path, name: str, with_garbage: bool) -> tuple[dict, dict, int]:
    run_dir = tmp_path / name
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--json", "--duration", "2", "--zenoh", endpoint, "--run-dir", str(run_dir)]
    proc = spawn_start_all(*args)
    stop, sent, flooder = threading.Event(), [0], None
    try:
        if with_garbage:
            wait_running(run_dir, proc)
            flooder = threading.Thread(target=lambda: sent.__setitem__(0, flood(endpoint, stop)))
            flooder.start()
        out, err = proc.communicate(timeout=900)
    finally:
        stop.set()
        if flooder is not None:
            flooder.join(30)
        stop_start_all(proc)
    assert proc.returncode == 0, err[-3000:] + log_tails(args)
    counters = {p.stem: json.loads(p.read_text()) for p in (run_dir / "counters").glob("*.json")}
    counters["mavlink"] = json.loads((run_dir / "controller_report.json").read_text())["mavlink"]
    metrics = json.loads(out)
    metrics["plant_tau"] = np.load(run_dir / "plant_series.npz")["tau"]
    return metrics, counters, sent[0]


def test_garbage_on_every_key_slows_a_lockstep_run_but_changes_nothing(tmp_path):
    clean, _, _ = run(tmp_path, "clean", with_garbage=False)
    dirty, counters, sent = run(tmp_path, "garbage", with_garbage=True)
    assert sent > 1000
    ignore = {*NONDETERMINISTIC, "cpu_s", "plant_tau"}
    assert {k: v for k, v in dirty.items() if k not in ignore} == {
        k: v for k, v in clean.items() if k not in ignore
    }
    assert np.array_equal(dirty["plant_tau"], clean["plant_tau"])
    # Every consumer counted what it refused (the services' counters files).
    for name in ("drive1", "drive2", "drive3"):
        assert counters[name].get("rejected_can_payloads", 0) > 0, name
        assert counters[name].get("rejected_truth", 0) > 0, name
    # The INS, on no CAN bus: its lockstep clock is the controller's opened steps.
    assert counters["ins"].get("rejected_open", 0) > 0
    assert counters["plant"].get("rejected_torque", 0) > 0
    ctl = counters["controller"]
    assert ctl.get("rejected_tick", 0) > 0 and ctl.get("rejected_done", 0) > 0
    assert ctl.get("rejected_torque", 0) > 0 and ctl.get("rejected_can_payloads", 0) > 0
    mav = counters["mavlink"]  # the INS link's decoder: garbage and truncated datagrams
    assert mav["rejected_garbage"] > 0 and mav["rejected_truncated"] > 0
