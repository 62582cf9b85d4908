"""The vessel service: serves the seeded vessel motion to whoever asks, a chunk at a time.

The motion is a function of time, so it is served ahead on demand (a Zenoh
queryable, ``?chunk=N``): the plant and the INS fetch the chunk they need,
which needs no start-up ordering and no flow control.
"""

from __future__ import annotations

import sys

import numpy as np

from bus_schemas import keys, messages
from isp_hil.core.random_streams import rng_streams
from isp_hil.runtime.service import Runtime, service_main
from isp_hil.runtime.transport.vessel_feed import chunk_half_steps
from services.vessel.model import VesselModel


def build_chunk(model: VesselModel, n: int, h: float) -> messages.VesselChunk:
    per = chunk_half_steps(1.0 / h)
    first = n * per
    times = (first + np.arange(per + 1)) * (h / 2)
    return messages.VesselChunk(first, model.motion_rows(times))


def run(runtime: Runtime) -> int:
    scenario = runtime.config.scenario()
    model = VesselModel(scenario.vessel, rng_streams(scenario.seed)["vessel"])
    h = 1.0 / scenario.controller.rate_hz

    def on_query(query) -> None:
        runtime.events.put(("query", "", query))

    queryable = runtime.session.declare_queryable(keys.vessel_motion(), on_query)
    cache: dict[int, bytes] = {}
    runtime.info(
        "serving vessel motion",
        significant_roll_pitch_deg=list(np.rad2deg(model.significant_amplitudes()[:2])),
    )
    runtime.ready()
    try:
        while not runtime.stop.is_set():
            event = runtime.next_event(HEALTH_TIMEOUT)
            if event is None:
                runtime.health()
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
                runtime.count("bad_queries")
                query.reply_err(f"bad selector parameters {query.parameters!s}: need chunk=N >= 0")
                query.drop()
                continue
            if n not in cache:  # the plant and the INS ask for the same chunks
                cache[n] = build_chunk(model, n, h).encode()
                for old in [c for c in cache if c < n - 2]:
                    del cache[old]
            query.reply(keys.vessel_motion(), cache[n])
            query.drop()
            runtime.count("chunks_served")
            runtime.health()
    finally:
        queryable.undeclare()
    return 0


HEALTH_TIMEOUT = 1.0


def main(argv=None) -> int:
    return service_main("vessel", run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
