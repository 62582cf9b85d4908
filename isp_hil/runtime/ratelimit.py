"""How often a flood of the same event is logged: a line per interval, not per event."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Hashable


class RateLimit:
    """Admits at most one event of each key per ``interval_s`` seconds (monotonic
    time) and counts the ones it holds back. Thread-safe: events come from Zenoh's
    and python-can's threads."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last: dict[Hashable, float] = {}
        self._held: dict[Hashable, int] = {}
        self._lock = threading.Lock()

    def admit(self, key: Hashable = None) -> int | None:
        """None if an event of ``key`` was admitted less than ``interval_s`` ago (this
        one is held back and counted); else how many were held back since then."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self.interval_s:
                self._held[key] = self._held.get(key, 0) + 1
                return None
            self._last[key] = now
            return self._held.pop(key, 0)

    def warning(
        self, logger: logging.Logger, fmt: str, *args: object, key: Hashable = None
    ) -> None:
        """``logger.warning(fmt, *args)`` if admitted, with how many were held back."""
        held = self.admit(key)
        if held is None:
            return
        if held:
            fmt += " (%d more since the last report)"
            args = (*args, held)
        logger.warning(fmt, *args)
