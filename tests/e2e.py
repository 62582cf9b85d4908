"""Helpers for end-to-end tests: start the real processes, clean up after them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from isp_hil.launcher import free_port  # noqa: F401 - the tests import it from here

ROOT = Path(__file__).resolve().parents[1]
START_ALL = ROOT / "ops" / "start_all.sh"


def spawn_start_all(*args: str) -> subprocess.Popen:
    """ops/start_all.sh with args, in a session of its own, its output piped."""
    return subprocess.Popen(
        ["bash", str(START_ALL), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def stop_start_all(proc: subprocess.Popen) -> None:
    """Stop a start_all still running (it stops its services on SIGTERM)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=60)


def start_all(*args: str, timeout: float = 900.0) -> tuple[dict, subprocess.CompletedProcess]:
    """Run ops/start_all.sh --json with args; return (metrics, process)."""
    proc = spawn_start_all("--json", *args)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)  # start_all stops its services on SIGTERM
        out, err = proc.communicate(timeout=30)
        raise AssertionError(f"start_all timed out:\n{err[-3000:]}") from None
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    assert proc.returncode == 0, (
        f"start_all failed ({proc.returncode}):\n{err[-4000:]}" + log_tails(args)
    )
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1, f"stdout must be the JSON object alone, got:\n{out}"
    return json.loads(lines[0]), done


def log_tails(args, lines: int = 8) -> str:
    """The last lines of every service log of the run folder named in args."""
    if "--run-dir" not in args:
        return ""
    run_dir = Path(args[list(args).index("--run-dir") + 1])
    parts = []
    for log in sorted(run_dir.glob("*.log")):
        tail = log.read_text(errors="replace").splitlines()[-lines:]
        parts.append(f"--- {log.name}\n" + "\n".join(tail))
    return "\n" + "\n".join(parts)


@contextmanager
def background(cmd: list[str], **kw):
    """A process for the duration of a with-block, stopped by SIGINT (then killed)."""
    proc = subprocess.Popen(cmd, start_new_session=True, **kw)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


def router(port: int):
    return background(
        [sys.executable, "-m", "isp_hil.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
    )


def wait_port(port: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on port {port}")


def wait_running(run_dir, proc, timeout: float = 300.0) -> None:
    """Until the plant says it runs (every service is up)."""
    deadline = time.monotonic() + timeout
    log = run_dir / "plant.log"
    while time.monotonic() < deadline:
        assert proc.poll() is None, "start_all ended before the run started"
        if log.exists() and '"msg": "running"' in log.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise AssertionError("the plant never started running")
