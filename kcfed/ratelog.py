"""Rate-limited warnings, so a flood of rejected messages cannot flood (or stall) the log.

A peer under a storm of malformed messages logs the first few of each reason in full, then only a
periodic one-line summary of what it suppressed::

    warn = RateLimitedWarnings(log, first=5, every_s=10.0)
    warn("not_msgpack", "rejected a message from %s (%s): %s", cid, reason, detail)
    ...
    warn.flush()   # the last summary, e.g. at exit
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Any

__all__ = ["RateLimitedWarnings"]


class RateLimitedWarnings:
    """Log the first ``first`` warnings of each reason, then a summary every ``every_s`` seconds."""

    def __init__(self, logger: logging.Logger, *, first: int = 5, every_s: float = 10.0) -> None:
        self.log = logger
        self.first = int(first)
        self.every_s = float(every_s)
        self.seen: Counter[str] = Counter()
        self._suppressed: Counter[str] = Counter()
        self._last_summary = time.monotonic()

    def __call__(self, reason: str, msg: str, *args: Any) -> None:
        self.seen[reason] += 1
        if self.seen[reason] <= self.first:
            suffix = " (further ones summarised)" if self.seen[reason] == self.first else ""
            self.log.warning(msg + suffix, *args)
        else:
            self._suppressed[reason] += 1
        if self._suppressed and time.monotonic() - self._last_summary >= self.every_s:
            self.flush()

    def flush(self) -> None:
        """Log what was suppressed since the last summary (nothing if nothing was)."""
        self._last_summary = time.monotonic()
        if not self._suppressed:
            return
        parts = ", ".join(f"{k}={v}" for k, v in sorted(self._suppressed.items()))
        self.log.warning(
            "%d more rejected messages not logged one by one: %s",
            sum(self._suppressed.values()),
            parts,
        )
        self._suppressed.clear()
