"""Outside tools join a running emulator, in both clocks: python-can's logger and
viewer, and a canopen-library master reading the drives' object dictionaries, each
finding the run and its CAN bus through RUN_DIR/zenoh.env (the `zenoh` interface
in lockstep, `udp_loopback` in real time on one host)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

import can
import canopen
import pytest
from e2e import START_ALL, log_tails

from bus_schemas import drive_profile

pytestmark = pytest.mark.slow


def join_env(run_dir) -> dict[str, str]:
    """The environment an outside tool gets from sourcing RUN_DIR/zenoh.env."""
    env = dict(os.environ)
    for line in (run_dir / "zenoh.env").read_text().splitlines():
        key, _, value = line.removeprefix("export ").partition("=")
        env[key] = value
    return env


@pytest.fixture(scope="module", params=["lockstep", "realtime"])
def running(request, tmp_path_factory):
    """A run of every service, long enough for the tools; stopped afterwards."""
    run_dir = tmp_path_factory.mktemp(f"run-{request.param}")
    args = ["--clock", request.param, "--duration", "60", "--run-dir", str(run_dir)]
    proc = subprocess.Popen(
        ["bash", str(START_ALL), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 600
        log = run_dir / "plant.log"
        while not (log.exists() and '"running"' in log.read_text()):
            assert proc.poll() is None, proc.stderr.read()[-3000:] + log_tails(args)
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.2)
        yield run_dir, join_env(run_dir)
        assert proc.poll() is None, "the run ended before the tools were done"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # start_all stops its services
        proc.communicate(timeout=120)


def test_a_run_says_how_to_join_it(running):
    run_dir, env = running
    assert env["ISP_HIL_ZENOH"].startswith("tcp/127.0.0.1:")
    if "realtime" in run_dir.name:  # python-can's own variables, which its tools read
        assert env["CAN_INTERFACE"] == "udp_loopback" and os.path.isdir(env["CAN_CHANNEL"])
    else:
        assert (env["CAN_INTERFACE"], env["CAN_CHANNEL"]) == ("zenoh", "can0")


def test_can_logger_records_the_bus(running, tmp_path):
    _, env = running
    log = tmp_path / "bus.asc"
    cmd = [sys.executable, "-m", "can.logger", "-f", str(log)]  # the bus: CAN_INTERFACE, ...
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(6.0)
        proc.send_signal(signal.SIGINT)  # can.logger flushes its file on SIGINT
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:  # it did not stop: not left behind
            proc.kill()
            proc.communicate(timeout=10)
    frames = list(can.ASCReader(str(log)))
    ids = {m.arbitration_id for m in frames}
    assert drive_profile.SYNC_ID in ids and drive_profile.tpdo_id(1) in ids, (
        len(frames),
        err[-2000:],
    )


def test_can_viewer_shows_the_bus(running):
    _, env = running
    master, slave = os.openpty()
    env = env | {"TERM": "xterm", "LINES": "40", "COLUMNS": "120"}
    # The viewer wants its channel on the command line: the join file's.
    cmd = [sys.executable, "-m", "can.viewer", "-i", env["CAN_INTERFACE"], "-c", env["CAN_CHANNEL"]]
    proc = subprocess.Popen(cmd, env=env, stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    screen = b""
    try:
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and b"0x181" not in screen.upper().replace(b"0X", b"0x"):
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    screen += os.read(master, 65536)
                except OSError:
                    break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        os.close(master)
    assert b"0x181" in screen.upper().replace(b"0X", b"0x"), screen[-2000:]


def test_a_canopen_master_reads_every_drive(running, monkeypatch):
    _, env = running
    # The bus and the zenoh interface's endpoint from the environment, as a tool's.
    for name in ("ISP_HIL_ZENOH", "CAN_INTERFACE", "CAN_CHANNEL"):
        monkeypatch.setenv(name, env[name])
    network = canopen.Network()
    network.connect()
    try:
        for n in drive_profile.DRIVE_NODE_IDS:
            node = canopen.RemoteNode(n, str(drive_profile.EDS_PATH))
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = 2.0
            device_type = node.sdo[0x1000].raw
            mode = node.sdo[0x6061].raw  # modes of operation display
            assert device_type & 0xFFFF == 402, hex(device_type)  # a CiA 402 drive
            assert mode == 10, mode  # cyclic synchronous torque
    finally:
        network.disconnect()
