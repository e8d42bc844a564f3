"""Rate limits of what a peer can make the vehicle send: refusal texts and parameter lists.

A hostile or broken peer must not turn small requests into a stream of replies (amplification):
each refused request still gets its one COMMAND_ACK / MISSION_ACK / PARAM_VALUE (the protocol's
answer), but the STATUSTEXT explaining it is limited, per peer (link) and per kind of refusal:

- at most one text per ``(link, kind)`` per ``interval_us`` of simulated time, and
- at most ``per_link`` texts per link in any ``interval_us`` (so many kinds do not add up).

The sans-I/O link layer has simulated time only: at ``--speedup S`` one wall second holds S
simulated seconds. Memory is bounded: keys older than the interval are forgotten when the table
reaches ``max_keys``, and while it is full of fresh keys new ones are refused.
"""

from __future__ import annotations

from collections.abc import Hashable

__all__ = ["RateLimiter"]


class RateLimiter:
    """``allow(link, kind, now_us)``: True if a text may go out now (and counts it)."""

    def __init__(self, interval_us: int = 1_000_000, per_link: int = 5,
                 max_keys: int = 4096) -> None:
        if interval_us <= 0 or per_link < 1 or max_keys < 1:
            raise ValueError(f"bad rate limit {interval_us}, {per_link}, {max_keys}")
        self.interval_us = interval_us
        self.per_link = per_link
        self.max_keys = max_keys
        self._last: dict[tuple[Hashable, Hashable], int] = {}  # (link, kind) -> last allowed
        self._window: dict[Hashable, tuple[int, int]] = {}  # link -> (window start, count)
        self.suppressed = 0

    def allow(self, link: Hashable, kind: Hashable, now_us: int) -> bool:
        key = (link, kind)
        last = self._last.get(key)
        if last is not None and now_us - last < self.interval_us:
            self.suppressed += 1
            return False
        start, count = self._window.get(link, (now_us, 0))
        if now_us - start >= self.interval_us:
            start, count = now_us, 0
        if count >= self.per_link:
            self.suppressed += 1
            return False
        if key not in self._last and len(self._last) >= self.max_keys:
            self._prune(now_us)
            if len(self._last) >= self.max_keys:
                self.suppressed += 1
                return False
        self._last[key] = now_us
        self._window[link] = (start, count + 1)
        return True

    def _prune(self, now_us: int) -> None:
        cutoff = now_us - self.interval_us
        self._last = {k: t for k, t in self._last.items() if t > cutoff}
        self._window = {k: w for k, w in self._window.items() if w[0] > cutoff}

    def __len__(self) -> int:
        return len(self._last)
