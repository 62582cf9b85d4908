"""Across hosts: two network namespaces joined by a veth pair, the controller on one
and every other service on the other, each with its own Zenoh router."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
from e2e import start_all

pytestmark = [pytest.mark.slow, pytest.mark.netns]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for ip netns")
    tag = f"{os.getpid() % 100000}"
    ns = (f"isp-ship-{tag}", f"isp-lab-{tag}")
    veth = (f"vs{tag}", f"vl{tag}")
    addrs = ("10.231.7.1", "10.231.7.2")  # exist only inside the two namespaces
    try:
        for n in ns:
            ip("netns", "add", n)
        ip("link", "add", veth[0], "type", "veth", "peer", "name", veth[1])
        for n, v, a in zip(ns, veth, addrs, strict=True):
            ip("link", "set", v, "netns", n)
            ip("-n", n, "addr", "add", f"{a}/24", "dev", v)
            ip("-n", n, "link", "set", v, "up")
            ip("-n", n, "link", "set", "lo", "up")
        yield ns, addrs
    finally:
        for n in ns:  # deleting a namespace deletes its end of the veth pair too
            subprocess.run(["ip", "netns", "del", n], capture_output=True)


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
