"""The transports' event queue, bounded in bytes (:class:`Inbox`)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

from kcfed.protocol.transport import Event

log = logging.getLogger(__name__)

__all__ = ["INBOX_MIN_BYTES", "Inbox"]


INBOX_MIN_BYTES = 4 << 20
"""The smallest inbox budget: :class:`Inbox` holds at most about this much of undecided messages,
or four of the largest message seen, whichever is more."""


class Inbox:
    """The transport's event queue, bounded in bytes: back-pressure instead of a growing backlog.

    zenoh's callback threads :meth:`reserve` a message's bytes *before* copying it out of zenoh;
    while the queued messages already hold the budget, the callback waits, so the payload stays
    in zenoh's receive path and the sender's ``BLOCK`` publisher slows down, instead of replies
    piling up decoded in the receiver's memory. The bytes are given back when the consumer takes
    the event. The budget is ``max_bytes``, or adaptively ``max(INBOX_MIN_BYTES, 4 × the largest
    message seen)``. A message is always admitted when the queue holds no bytes (so one larger
    than the budget still passes), and a wait is bounded by ``max_wait_s``: past it the message
    is admitted anyway (counted in ``overflows``), so a stalled consumer can never stall zenoh's
    threads long enough to cost a session its lease (a blocked receive thread reads nothing from
    its link, keep-alives included; 0.5 s is well under the shortest lease kcfed's tests use).
    Membership events carry no bytes and never wait. ``close`` releases every waiter.
    """

    def __init__(self, max_bytes: int | None = None, *, max_wait_s: float = 0.5) -> None:
        self.max_bytes = max_bytes
        self.max_wait_s = float(max_wait_s)
        self._q: deque[tuple[Event, int]] = deque()
        self._cv = threading.Condition()
        self._closed = False
        self.queued_bytes = 0
        self.peak_bytes = 0
        self.largest = 0
        self.waits = 0
        self.overflows = 0

    def budget(self) -> int:
        if self.max_bytes is not None:
            return int(self.max_bytes)
        return max(INBOX_MIN_BYTES, 4 * self.largest)

    def reserve(self, nbytes: int) -> None:
        """Wait (bounded) until ``nbytes`` more fit the budget, then count them as queued."""
        with self._cv:
            self.largest = max(self.largest, nbytes)
            limit = self.budget()
            if self.queued_bytes > 0 and self.queued_bytes + nbytes > limit and not self._closed:
                self.waits += 1
                deadline = time.monotonic() + self.max_wait_s
                while self.queued_bytes > 0 and self.queued_bytes + nbytes > limit:
                    left = deadline - time.monotonic()
                    if self._closed:
                        break
                    if left <= 0:
                        self.overflows += 1
                        log.debug("inbox over budget for %.1f s: admitting %d bytes",
                                  self.max_wait_s, nbytes)
                        break
                    self._cv.wait(left)
            self.queued_bytes += nbytes
            self.peak_bytes = max(self.peak_bytes, self.queued_bytes)

    def put(self, ev: Event, nbytes: int = 0) -> None:
        """Queue ``ev``; ``nbytes`` is what :meth:`reserve` counted for it (given back on get)."""
        with self._cv:
            self._q.append((ev, nbytes))
            self._cv.notify_all()

    def get(self, timeout: float) -> Event | None:
        deadline = time.monotonic() + max(0.0, timeout)
        with self._cv:
            while not self._q:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            ev, nbytes = self._q.popleft()
            if nbytes:
                self.queued_bytes -= nbytes
                self._cv.notify_all()
            return ev

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def stats(self) -> dict[str, int]:
        """Budget, peak queued bytes, waits and overflows so far."""
        with self._cv:
            return {"budget_bytes": self.budget(), "peak_bytes": self.peak_bytes,
                    "waits": self.waits, "overflows": self.overflows}

