"""The vessel service: serves the seeded vessel motion to whoever asks, a chunk at a time.

The motion is a function of time, so it is served ahead on demand (a Zenoh
queryable, ``?chunk=N``): the plant and the INS fetch the chunk they need,
which needs no start-up ordering and no flow control.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from bus_schemas import keys, messages
from isp_hil.scenario import rng_streams
from isp_hil.service import Service, ServiceError, service_main
from services.vessel.model import VesselModel

CHUNK_S = 1.0


def chunk_half_steps(rate_hz: float) -> int:
    return max(1, int(round(CHUNK_S * rate_hz * 2)))


def build_chunk(model: VesselModel, n: int, h: float) -> messages.VesselChunk:
    per = chunk_half_steps(1.0 / h)
    first = n * per
    times = (first + np.arange(per + 1)) * (h / 2)
    rows = np.array([messages.motion_row(m) for m in model.evaluate_many(times)])
    return messages.VesselChunk(first, rows)


class VesselFeedClient:
    """The vessel motion at step boundaries and midpoints, fetched chunk by chunk
    from the vessel service (the same ``at(k, half)`` as the embedded feed)."""

    def __init__(self, session, rate_hz: float, timeout_s: float = 60.0):
        self.session = session
        self.h = 1.0 / rate_hz
        self.per = chunk_half_steps(rate_hz)
        self.timeout = timeout_s
        self._chunk = None
        self._first = 0

    def _fetch(self, n: int) -> None:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:  # the vessel service may still be starting
            for reply in self.session.get(f"{keys.vessel_motion()}?chunk={n}", timeout=1.0):
                if reply.ok is None:
                    raise ServiceError(
                        f"vessel service refused chunk {n}: {reply.err.payload.to_string()}"
                    )
                chunk = messages.VesselChunk.decode(reply.ok.payload.to_bytes())
                self._chunk = chunk.rows
                self._first = chunk.first_index
                return
            time.sleep(0.1)
        raise ServiceError(f"no vessel service answered for chunk {n} within {self.timeout} s")

    def at(self, k: int, half: int):
        i = 2 * k + half
        if self._chunk is None or not (self._first <= i < self._first + len(self._chunk)):
            self._fetch(i // self.per)
        return messages.motion_from_row(self._chunk[i - self._first])


def run(service: Service) -> int:
    scenario = service.config.scenario()
    model = VesselModel(scenario.vessel, rng_streams(scenario.seed)["vessel"])
    h = 1.0 / scenario.controller.rate_hz

    def on_query(query) -> None:
        service.events.put(("query", "", query))

    queryable = service.session.declare_queryable(keys.vessel_motion(), on_query)
    service.info(
        "serving vessel motion",
        significant_roll_pitch_deg=list(np.rad2deg(model.significant_amplitudes()[:2])),
    )
    service.health("ready")
    try:
        while not service.stop.is_set():
            event = service.next_event(HEALTH_TIMEOUT)
            if event is None:
                service.health()
                continue
            kind, _, query = event
            if kind != "query":
                continue
            try:
                n = int(
                    dict(p.split("=", 1) for p in str(query.parameters).split(";") if p).get(
                        "chunk", "x"
                    )
                )
                if n < 0:
                    raise ValueError
            except ValueError:
                service.count("bad_queries")
                query.reply_err(f"bad selector parameters {query.parameters!s}: need chunk=N >= 0")
                query.drop()
                continue
            query.reply(keys.vessel_motion(), build_chunk(model, n, h).encode())
            query.drop()
            service.count("chunks_served")
            service.health()
    finally:
        queryable.undeclare()
    return 0


HEALTH_TIMEOUT = 1.0


def main(argv=None) -> int:
    return service_main("vessel", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
