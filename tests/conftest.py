import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

# A suite started in the background of a shell without job control (`cmd &` in a
# script, nohup) inherits SIGINT ignored, and so would every process it starts:
# can.logger and `isp-hil sweep` would not stop on the SIGINT the tests send them.
# A handler here is reset to the default in each child at exec; an ignored
# signal is not.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair, for tests across hosts: yields
    their names and their addresses."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for ip netns")
    tag = f"{os.getpid() % 100000}"
    ns = (f"isp-a-{tag}", f"isp-b-{tag}")
    veth = (f"va{tag}", f"vb{tag}")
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
