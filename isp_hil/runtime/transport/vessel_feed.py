"""The vessel's motion as its service's clients get it: chunk by chunk, on demand
(a Zenoh query, ``?chunk=N``); the plant and the INS read theirs here."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from bus_schemas import keys, messages
from isp_hil.core.base_motion import motion_from_row
from isp_hil.runtime.service import ServiceError

log = logging.getLogger(__name__)

CHUNK_S = 1.0
QUERY_TIMEOUT_S = 30.0


def chunk_half_steps(rate_hz: float) -> int:
    """The half steps one chunk spans: how the vessel service cuts its motion and
    its clients find a step in it."""
    return max(1, int(round(CHUNK_S * rate_hz * 2)))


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

    def rows(self, k: int, count: int = 3) -> np.ndarray:
        """``count`` motion rows from t = k h on, half a step apart (isp_hil.core.
        base_motion layout), each the row ``at`` gives: those a step integrates over,
        the last also the next step's start. A view into a chunk, or a copy where
        they reach into the next (``at`` takes a chunk's overlapping last row from
        the next chunk, as its first: the two may differ in the last bit)."""
        return self._rows_from(2 * k, count)

    def _rows_from(self, i: int, count: int) -> np.ndarray:
        n = i // self.per
        rows = self._chunk(n)
        j = i - n * self.per
        if j + count <= self.per:
            return rows[j : j + count]
        rest = self.per - j
        return np.concatenate((rows[j : self.per], self._rows_from(i + rest, count - rest)))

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
