"""The controller service alone at 1 kHz: CPU per cycle (target <= 250 us), the
figure that says it can drive real hardware.

A lockstep run is recorded first (or --recording FILE). Then the real
controller service runs in real time against a router, fed by this script as its
drives and INS would: on each SYNC the controller sends, the drive frames
(boot-up, heartbeats, TPDOs, EMCY) and the MAVLink bytes of the next recorded
cycle go out on the Zenoh CAN channel and link, and the plant's clock ticks
every 10 cycles with the recorded time of the cycle fed (so the INS samples stay
fresh and the law runs: ``active_fraction``). The controller's CPU time from
/proc over the fed cycles, divided by the cycles, is the figure; medians of
--repeat runs.

Usage: python bench/bench_controller.py [--duration 10] [--repeat 3] [--recording FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import launch
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bus_schemas import can_frame, keys, messages  # noqa: E402
from isp_hil.launcher import free_port, wait_for_port  # noqa: E402
from isp_hil.runtime.recording import read_samples  # noqa: E402
from isp_hil.runtime.service import process_cpu_s  # noqa: E402

# open_session disables multicast scouting and sets every endpoint explicitly.
from isp_hil.runtime.transport.zenoh_session import open_session  # noqa: E402

CONTROLLER_IDS = {0x000, 0x080, 0x201, 0x202, 0x203, 0x601, 0x602, 0x603, 0x77F}


def recorded_cycles(mcap: Path) -> list[tuple[list[can.Message], list[bytes]]]:
    """Per SYNC interval of a recording: the drives' frames and the MAVLink bytes."""
    cycles: list[tuple[list[can.Message], list[bytes]]] = [([], [])]
    for sample in read_samples(mcap, include_rejected=False):
        if sample.key == keys.can_frames("can0"):
            msg = can_frame.decode(sample.payload)
            if msg.arbitration_id == 0x080:
                cycles.append(([], []))
            elif msg.arbitration_id not in CONTROLLER_IDS:
                cycles[-1][0].append(msg)
        elif sample.key == keys.mavlink_bytes("ins"):
            cycles[-1][1].append(sample.payload)
    return cycles[1:]


def run_once(mcap: Path, duration: float, workdir: Path) -> dict:
    cycles = recorded_cycles(mcap)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    isp = [sys.executable, "-m", "isp_hil.cli"]
    router = subprocess.Popen(isp + ["router", "--listen", endpoint], stdout=subprocess.DEVNULL)
    controller = None
    try:
        wait_for_port(endpoint, [], 20.0)
        config = workdir / "controller.toml"
        config.write_text(
            f'[run]\nclock = "realtime"\nduration_s = {duration}\nrun_dir = "{workdir}"\n'
            f'rpdo_timeout_ms = 50\n[zenoh]\nconnect = ["{endpoint}"]\nmode = "client"\n'
        )
        session = open_session("client", [endpoint], wait=5.0)
        bus = can.Bus(interface="zenoh", channel="can0", session=session)
        mav = session.declare_publisher(keys.mavlink_bytes("ins"))
        tick = session.declare_publisher(keys.clock_tick())
        fed = {"cycles": 0, "cpu0": None}
        lock = threading.Lock()

        def on_frame(msg: can.Message) -> None:
            if msg.arbitration_id != 0x080:
                return
            with lock:
                k = fed["cycles"]
                if k >= len(cycles):
                    return
                if k == 100:  # past the start: the measured window opens
                    fed["cpu0"], fed["t0"] = process_cpu_s(controller.pid), time.monotonic()
                frames, mavlink = cycles[k]
                if k % 10 == 0:  # the plant's clock: the recorded time of this cycle
                    tick.put(messages.ClockTick(k, k * 1e-3).encode())
                for frame in frames:
                    bus.send(frame)
                for data in mavlink:
                    mav.put(data)
                fed["cycles"] = k + 1

        bus_rx = can.Bus(
            interface="zenoh",
            channel="can0",
            session=session,
            can_filters=[{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}],
            on_receive=on_frame,
        )
        controller = subprocess.Popen(
            isp + ["service", "controller", "--config", str(config)],
            stdout=open(workdir / "controller.log", "wb"),  # noqa: SIM115
            stderr=subprocess.STDOUT,
        )
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration - 1.0 or fed["cpu0"] is None:
            if controller.poll() is not None or time.monotonic() - t0 > duration + 120:
                raise SystemExit(f"the controller did not run: see {workdir / 'controller.log'}")
            if fed["cycles"] == 0:  # the plant's clock starts the controller's cycles
                tick.put(messages.ClockTick(0, 0.0).encode())
            time.sleep(0.1)
        with lock:
            cpu = process_cpu_s(controller.pid) - fed["cpu0"]
            n = fed["cycles"] - 100
            wall = time.monotonic() - fed["t0"]
        controller.terminate()
        try:
            controller.wait(60)  # it saves its series first
        except subprocess.TimeoutExpired:
            log = workdir / "controller.log"
            raise SystemExit(f"the controller did not stop: see {log}") from None
        bus_rx.shutdown()
        bus.shutdown()
        session.close()
        series = workdir / "controller_series.npz"
        if not series.exists():
            log = (workdir / "controller.log").read_text()[-3000:]
            raise SystemExit(f"the controller saved no series; its log ends:\n{log}")
        active = np.load(series)["active"]
        return {
            "cpu_us_per_cycle": cpu / n * 1e6,
            "cycles": n,
            "cycles_per_s": n / wall,
            "active_fraction": float(active.mean()) if len(active) else 0.0,
        }
    finally:
        for proc in (controller, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--recording", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mcap = args.recording
        if mcap is None:
            mcap = tmp / "lockstep.mcap"
            p = launch.start_all(
                "--duration",
                str(args.duration + 1),
                "--record",
                str(mcap),
                "--run-dir",
                str(tmp / "rec"),
                timeout=3600,
            )
            if p.returncode != 0:
                sys.exit(f"recording failed:\n{p.stderr[-2000:]}")
        runs = []
        for i in range(args.repeat):
            workdir = tmp / f"ctl{i}"
            workdir.mkdir()
            runs.append(run_once(mcap, args.duration, workdir))
    per_cycle = [r["cpu_us_per_cycle"] for r in runs]
    print(json.dumps(runs))
    print(
        f"controller alone, fed at 1 kHz: CPU per cycle median "
        f"{statistics.median(per_cycle):.0f} us "
        f"(runs {', '.join(f'{x:.0f}' for x in per_cycle)}; target <= 250 us)"
    )


if __name__ == "__main__":
    main()
