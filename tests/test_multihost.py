"""Across hosts: two network namespaces joined by a veth pair, the controller on one
and every other service on the other, each with its own Zenoh router."""

from __future__ import annotations

import pytest
from e2e import start_all

pytestmark = [pytest.mark.slow, pytest.mark.netns]


@pytest.mark.parametrize(("security", "drives"), [("plain", "separate"), ("secure", "rack")])
def test_closed_loop_across_two_hosts(tmp_path, two_hosts, security, drives):
    """The same RPY target over plain TCP with a process per drive, and over mutual
    TLS with access control and the drives in one process (start_all --secure: the
    hosts' endpoints are then tls/, certificates in the run folder, each router
    naming its host's address; the rack's certificate is ``drives``)."""
    (ship, lab), (ship_ip, lab_ip) = two_hosts
    hosts = tmp_path / "hosts"
    drive_services = "drives" if drives == "rack" else "drive1,drive2,drive3"
    hosts.write_text(
        f"host ship tcp/{ship_ip}:7447 ip netns exec {ship}\n"
        f"host lab  tcp/{lab_ip}:7447  ip netns exec {lab}\n"
        f"service vessel,plant,{drive_services},ins ship\n"
        "service controller lab\n"
    )
    secure = ["--secure"] if security == "secure" else []
    metrics, _ = start_all(
        "--duration", "20", "--hosts", str(hosts), "--run-dir", str(tmp_path / "run"),
        "--drives", drives, *secure,
    )  # fmt: skip
    assert metrics["hosts"] == 2
    if secure:
        assert (tmp_path / "run" / "certs" / "router-lab.pem").exists()
        assert "tls/" in (tmp_path / "run" / "zenoh.env").read_text()
    assert max(metrics["rpy_err_max_deg"]) <= 0.03, metrics
    print(f"two hosts, {security}: real-time factor {metrics['real_time_factor']:.3f}")
