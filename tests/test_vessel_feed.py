"""The vessel service and its client, as the plant and the INS use them: a real
router, the real vessel service process, and a VesselFeedClient in this process.

All three open Zenoh through isp_hil.runtime.transport.zenoh_session (the router by
``isp-hil router``, the service by service_main, the client by open_session),
whose every config disables multicast scouting and lists its endpoints: here one
loopback TCP endpoint on a free port."""

import sys
import threading
import time

import numpy as np
import pytest
from e2e import background, free_port, router, wait_port

from isp_hil.core.base_motion import MOTION_COLUMNS, MOTION_T, motion_row
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.scenario import load_scenario
from isp_hil.runtime.service import ServiceError
from isp_hil.runtime.transport.vessel_feed import VesselFeedClient
from isp_hil.runtime.transport.zenoh_session import open_session
from services.vessel.model import VesselModel

SEED = 3


@pytest.fixture(scope="module")
def feed(tmp_path_factory):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = tmp_path_factory.mktemp("vessel") / "run.toml"
    config.write_text(
        f'[run]\nseed = {SEED}\nrun_dir = "{config.parent}"\n'
        f'[zenoh]\nconnect = ["{endpoint}"]\nmode = "client"\n'
    )
    vessel_cmd = [sys.executable, "-m", "isp_hil.cli", "service", "vessel", "--config", str(config)]
    with router(port):
        wait_port(port)
        with background(vessel_cmd):
            session = open_session("client", [endpoint], wait=10.0)
            try:
                # A short timeout: a motion no one will send must fail the test quickly.
                yield VesselFeedClient(session, rate_hz=1000.0, timeout_s=8.0)
            finally:
                session.close()


def expected(t: float):
    scenario = load_scenario(None)
    return VesselModel(scenario.vessel, rng_streams(SEED)["vessel"]).evaluate(t)


def assert_motion_at(feed, k: int, half: int) -> None:
    got, want = feed.at(k, half), expected((2 * k + half) * 0.0005)
    assert got.t == pytest.approx(want.t)
    np.testing.assert_allclose(got.R, want.R, atol=1e-12)
    np.testing.assert_allclose(got.w, want.w, atol=1e-12)


def test_a_step_on_the_boundary_is_served_from_both_chunks(feed):
    """The plant's step k uses k and k + 1: another thread may already be on the
    next chunk (k + 1 = 1000) while step 999 still needs the one before."""
    assert_motion_at(feed, 0, 0)
    assert_motion_at(feed, 1000, 0)  # first use of chunk 1
    assert feed.ready(999, 1)
    assert_motion_at(feed, 999, 1)
    assert_motion_at(feed, 1000, 1)


def test_rows_are_the_motions_half_a_step_apart_within_a_chunk_and_across_two(feed):
    """What the plant integrates a step over: the rows at k h, (k + 1/2) h, (k + 1) h,
    the same motions ``at`` gives, also where they span two chunks (chunk 1 starts
    at step 1000)."""
    for k, count in ((7, 3), (999, 3), (998, 6), (1000, 1)):
        rows = feed.rows(k, count)
        assert rows.shape == (count, MOTION_COLUMNS)
        for i, row in enumerate(rows):
            motion = feed.at(k + i // 2, i % 2)
            np.testing.assert_array_equal(row, motion_row(motion))
            assert row[MOTION_T] == pytest.approx((2 * k + i) * 0.0005)


def test_a_chunk_dropped_long_ago_is_fetched_again(feed):
    assert_motion_at(feed, 3500, 1)  # chunks 0 and 1 are dropped
    assert_motion_at(feed, 10, 0)
    assert_motion_at(feed, 3501, 0)


def test_a_stop_ends_the_wait_for_a_vessel_that_does_not_answer():
    """No vessel service: a stopped plant gives up at once, not after the timeout."""
    port = free_port()
    with router(port):
        wait_port(port)
        session = open_session("client", [f"tcp/127.0.0.1:{port}"], wait=10.0)
        try:
            stop = threading.Event()
            feed = VesselFeedClient(session, rate_hz=1000.0, timeout_s=120.0, stop=stop)
            threading.Timer(0.5, stop.set).start()
            started = time.monotonic()
            with pytest.raises(ServiceError, match="stopped while waiting for vessel motion"):
                feed.at(0, 0)
            assert time.monotonic() - started < 10.0
        finally:
            session.close()
