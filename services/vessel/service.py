"""The vessel service: serves the seeded vessel motion to whoever asks, a chunk at a time.

The motion is a function of time, so it is served ahead on demand (a Zenoh
queryable, ``?chunk=N``): the plant and the INS fetch the chunk they need,
which needs no start-up ordering and no flow control.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

import numpy as np
import zenoh

from bus_schemas import keys, messages
from isp_hil.base_motion import motion_from_row
from isp_hil.random_streams import rng_streams
from isp_hil.service import Service, ServiceError, service_main
from services.vessel.model import VesselModel

log = logging.getLogger(__name__)

CHUNK_S = 1.0
QUERY_TIMEOUT_S = 30.0


def chunk_half_steps(rate_hz: float) -> int:
    return max(1, int(round(CHUNK_S * rate_hz * 2)))


def build_chunk(model: VesselModel, n: int, h: float) -> messages.VesselChunk:
    per = chunk_half_steps(1.0 / h)
    first = n * per
    times = (first + np.arange(per + 1)) * (h / 2)
    return messages.VesselChunk(first, model.motion_rows(times))


class VesselFeedClient:
    """The vessel motion at step boundaries and midpoints, fetched chunk by chunk
    from the vessel service (the same ``at(k, half)`` as the embedded feed). The
    next chunk is asked for as soon as a chunk is first used, so a real-time loop
    does not wait for it."""

    # 300 s: in an emulated VM the vessel service may still be loading its compiled
    # kernels when the plant first asks (a stop ends the wait at once).
    def __init__(self, session, rate_hz: float, timeout_s: float = 300.0, stop=None):
        self.session = session
        self.stop = stop if stop is not None else threading.Event()  # set: waits give up
        self.h = 1.0 / rate_hz
        self.per = chunk_half_steps(rate_hz)
        self.timeout = timeout_s
        self._chunks: dict[int, np.ndarray] = {}
        self._asked: set[int] = set()
        self._lock = threading.Condition()
        self._current = -1
        #: The last motion handed out, (half-step index, motion): a step asks for the
        #: same instants more than once (its truth, then its integration).
        self._last = (-1, None)

    def _ask(self, n: int) -> None:
        if n in self._asked:
            return
        self._asked.add(n)

        def on_reply(reply) -> None:
            if reply.ok is None:
                return  # refused or timed out: on_done lets it be asked again
            try:
                chunk = messages.VesselChunk.decode(reply.ok.payload.to_bytes())
            except messages.MessageError as exc:  # on_done lets it be asked again
                log.warning("rejected vessel chunk %d: %s", n, exc)
                return
            with self._lock:
                self._chunks[n] = chunk.rows
                self._lock.notify_all()

        def on_done() -> None:  # the query is over: answered, refused, timed out, or no one
            with self._lock:
                if n not in self._chunks:
                    self._asked.discard(n)
                self._lock.notify_all()

        self.session.get(
            f"{keys.vessel_motion()}?chunk={n}",
            zenoh.handlers.Callback(on_reply, on_done),
            timeout=QUERY_TIMEOUT_S,
        )

    def _chunk(self, n: int) -> np.ndarray:
        deadline = time.monotonic() + self.timeout
        with self._lock:
            while n not in self._chunks:
                self._ask(n)  # the vessel service may still be starting
                # A query that fails or times out un-asks itself (on_done), no re-ask here:
                # a slow vessel service must not be flooded with duplicate queries.
                self._lock.wait(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
                if self.stop.is_set():
                    raise ServiceError(f"stopped while waiting for vessel motion chunk {n}")
                if time.monotonic() >= deadline:
                    raise ServiceError(
                        f"no vessel service answered for chunk {n} within {self.timeout:g} s"
                    )
            if n != self._current:
                self._current = n
                # Keep the chunk before: another thread may still be on its last step
                # (the plant's main thread fetches k + 1 while a callback integrates k).
                # A chunk dropped here and needed again is asked for again.
                for old in [c for c in self._chunks if c < n - 1]:
                    del self._chunks[old]
                    self._asked.discard(old)
                self._ask(n + 1)
            return self._chunks[n]

    def ready(self, k: int, half: int = 0) -> bool:
        """Whether ``at(k, half)`` would answer without waiting (if not, the chunk
        is asked for): a Zenoh callback must never wait for the vessel's reply,
        which arrives on the same thread."""
        i = 2 * k + half
        n = i // self.per
        with self._lock:
            rows = self._chunks.get(n)
            if rows is not None and i - n * self.per >= len(rows):
                n += 1
                rows = self._chunks.get(n)
            if rows is None:
                self._ask(n)
            return rows is not None

    def at(self, k: int, half: int):
        i = 2 * k + half
        last_i, motion = self._last  # one tuple: read and replaced atomically
        if last_i == i:
            return motion
        n = i // self.per
        rows = self._chunk(n)
        if i - n * self.per >= len(rows):  # pragma: no cover - chunks overlap by one row
            rows = self._chunk(n + 1)
            n += 1
        motion = motion_from_row(rows[i - n * self.per])
        self._last = (i, motion)
        return motion


def run(service: Service) -> int:
    scenario = service.config.scenario()
    model = VesselModel(scenario.vessel, rng_streams(scenario.seed)["vessel"])
    h = 1.0 / scenario.controller.rate_hz

    def on_query(query) -> None:
        service.events.put(("query", "", query))

    queryable = service.session.declare_queryable(keys.vessel_motion(), on_query)
    cache: dict[int, bytes] = {}
    service.info(
        "serving vessel motion",
        significant_roll_pitch_deg=list(np.rad2deg(model.significant_amplitudes()[:2])),
    )
    service.ready()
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
            if n not in cache:  # the plant and the INS ask for the same chunks
                cache[n] = build_chunk(model, n, h).encode()
                for old in [c for c in cache if c < n - 2]:
                    del cache[old]
            query.reply(keys.vessel_motion(), cache[n])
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
