"""zenoh_session.keep_thread_states: a service's Zenoh callback thread keeps one Python
thread state, so what a callback leaves in thread-local storage is there for the next.

Run in a child process that ends with os._exit, as the services do: a kept thread
state must not outlive the interpreter's finalization."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from e2e import free_port

CHILD = textwrap.dedent(
    """
    import os, sys, threading, time
    from isp_hil.runtime.transport import zenoh_session as zs

    if sys.argv[2] == "keep":
        zs.keep_thread_states()
    endpoint = f"tcp/127.0.0.1:{sys.argv[1]}"
    local, seen, done = threading.local(), [], threading.Event()

    def on_sample(sample):
        seen.append(getattr(local, "mark", None))
        local.mark = "set by an earlier callback"
        if len(seen) == 5:
            done.set()

    with zs.open_session("peer", [], listen=[endpoint]) as sub_side:
        sub = sub_side.declare_subscriber("test/keep", zs.on_zenoh_thread(on_sample))
        with zs.open_session("peer", [endpoint]) as pub_side:
            time.sleep(0.5)
            for _ in range(5):
                pub_side.put("test/keep", b"x")
                time.sleep(0.05)
            done.wait(10)
        sub.undeclare()
    print(sum(m is not None for m in seen), len(seen), flush=True)
    os._exit(0)
    """
)


def kept_marks(mode: str) -> tuple[int, int]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(free_port()), mode],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    kept, seen = map(int, out.stdout.split())
    return kept, seen


def test_a_kept_thread_state_keeps_thread_local_storage_between_callbacks():
    assert kept_marks("keep") == (4, 5)  # the first callback set it, the next four saw it


def test_without_it_each_callback_gets_a_fresh_thread_state():
    assert kept_marks("default") == (0, 5)
