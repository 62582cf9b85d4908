"""Runtime.run_inline: every input handled once, in order, one at a time, on the
thread it arrives on; what the handler raises, or a stall, ends the wait."""

from __future__ import annotations

import threading
import time

import pytest

from isp_hil.runtime.runconfig import RunConfig
from isp_hil.runtime.service import Runtime, ServiceError


def make_runtime() -> Runtime:
    runtime = Runtime("test", RunConfig(), session=None)
    runtime.health = lambda *a, **k: None  # no session to publish on
    return runtime


def test_queued_events_go_first_then_each_is_handled_once_in_order():
    runtime = make_runtime()
    runtime.post(("x", "", 0))
    runtime.post(("x", "", 1))
    seen: list[int] = []

    def handler(kind, key, n):
        seen.append(n)
        if n < 5:
            # What a handler publishes and its own session delivers back at once (on
            # this thread): handled after this event and what came before, never inside it.
            runtime.post(("x", "", n + 10))
            assert seen[-1] == n

    def feed():
        for n in range(2, 5):
            runtime.post(("x", "", n))

    threading.Timer(0.05, feed).start()
    runtime.run_inline(handler, lambda: len(seen) >= 10, period_s=0.01)
    assert seen == [0, 1, 10, 11, 2, 12, 3, 13, 4, 14]  # in the order they came


def test_events_from_two_threads_are_handled_one_at_a_time():
    runtime = make_runtime()
    inside = []
    count = [0]

    def handler(kind, key, payload):
        inside.append(1)
        assert len(inside) == 1, "two events handled at once"
        count[0] += 1
        inside.pop()

    def feed():
        for _ in range(2000):
            runtime.post(("x", "", None))

    threads = [threading.Thread(target=feed) for _ in range(2)]
    runtime.handle_inline(handler)
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with runtime.exclusive():
        assert count[0] == 4000


def test_a_handler_error_is_raised_by_run_inline_and_later_events_are_dropped():
    runtime = make_runtime()
    seen = []

    def handler(kind, key, n):
        seen.append(n)
        if n == 1:
            raise ServiceError("bad step")

    def feed():
        for n in range(3):
            runtime.post(("x", "", n))

    threading.Timer(0.05, feed).start()
    with pytest.raises(ServiceError, match="bad step"):
        runtime.run_inline(handler, lambda: False, period_s=0.01)
    assert seen == [0, 1]
    runtime.post(("x", "", 9))  # after the wait: ignored, not queued, not raised
    assert seen == [0, 1] and runtime.events.empty()


def test_a_stall_ends_the_wait_with_where_it_stood():
    runtime = make_runtime()
    start = time.monotonic()
    with pytest.raises(ServiceError, match=r"stalled in cycle 0 \(waiting for x\)"):
        runtime.run_inline(
            lambda *e: None,
            lambda: False,
            period_s=0.05,
            stall_timeout=lambda: 0.3,
            describe=lambda: "waiting for x",
        )
    assert 0.3 <= time.monotonic() - start < 5.0


def test_a_stop_signal_ends_the_wait():
    runtime = make_runtime()
    threading.Timer(0.1, lambda: (runtime.stop.set(), runtime.wake.set())).start()
    runtime.run_inline(lambda *e: None, lambda: False, period_s=5.0)
    assert runtime.stop.is_set()
