"""The rate limit on what local clients can make a run write or send (trace events from the
control socket, the live view's status messages): a token bucket."""

from __future__ import annotations

import time


class TokenBucket:
    """``burst`` at once, then ``rate`` a second.  What it refuses is counted and handed to
    the next one it lets through, so that one can say how many were held back.  Not
    thread-safe: its owner calls it under its own lock."""

    def __init__(self, burst: int, rate: float):
        self.burst, self.rate = float(burst), rate
        self._level = self.burst
        self._t = time.monotonic()
        self._held = 0

    def take(self, always: bool = False) -> int | None:
        """None when refused (and counted); otherwise how many were refused since the last
        one let through.  ``always`` lets it through past the limit (it still costs a
        token)."""
        now = time.monotonic()
        self._level = min(self.burst, self._level + (now - self._t) * self.rate)
        self._t = now
        if self._level < 1.0 and not always:
            self._held += 1
            return None
        self._level = max(0.0, self._level - 1.0)
        held, self._held = self._held, 0
        return held
