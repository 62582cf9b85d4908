"""On a real vcan0 (SocketCAN): the drives and the controller speak CANopen on vcan0,
the rest of the run talks over Zenoh, and a bridge carries vcan0 onto the Zenoh CAN
channel, where python-can's logger sees the same frames. Run in a VM by ops/vcan_vm.sh."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from e2e import background, free_port, router, start_all, wait_port
from test_vcan_socketcan import vcan0_unavailable_reason

pytestmark = pytest.mark.vcan


def test_drives_and_controller_on_vcan0_bridged_to_zenoh(tmp_path):
    reason = vcan0_unavailable_reason()
    if reason:
        pytest.skip(reason)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "bridged.asc"
    with router(port):
        wait_port(port, timeout=60)
        bridge = background(
            [
                sys.executable,
                "-m",
                "isp_hil.runtime.transport.can_bridge",
                "--can-interface",
                "socketcan",
                "--can-channel",
                "vcan0",
                "--zenoh-channel",
                "can0",
                "--connect",
                endpoint,
            ]
        )
        logger = background(
            [sys.executable, "-m", "can.logger", "-i", "zenoh", "-c", "can0", "-f", str(log)],
            env={"ISP_HIL_ZENOH": endpoint, "PATH": "/usr/bin:/bin"},
            stdout=subprocess.DEVNULL,
        )
        with bridge, logger:
            time.sleep(5.0)
            # 1.5 s: second-order sliding sets in at 1.4 s (seed 1), and the run crosses
            # the vessel's first motion chunk (1 s), where a race once hung the plant.
            metrics, _ = start_all(
                "--duration",
                "1.5",
                "--zenoh",
                endpoint,
                "--no-router",
                "--can-interface",
                "socketcan",
                "--can-channel",
                "vcan0",
                "--run-dir",
                str(tmp_path / "run"),
                # In the emulated guest the services start in about 400 s and a
                # step takes about 0.26 s: 800 s for this run.
                "--timeout",
                "1400",
                timeout=1500,
            )
            time.sleep(2.0)
    assert metrics["control_on_at_s"] is not None and metrics["control_on_at_s"] < 0.05
    assert metrics["sosm_time_s"] is not None and metrics["sosm_time_s"] <= 2.0
    rx = [
        line.split()[2]
        for line in log.read_text().splitlines()
        if len(line.split()) > 3 and line.split()[3] == "Rx"
    ]
    assert rx.count("80") > 1000  # SYNC frames of the run, seen through the bridge
    assert {"181", "182", "183", "201", "202", "203"} <= set(rx)
