"""The transports' bounded inbox (``kcfed.protocol.inbox.Inbox``), without a network."""

from __future__ import annotations

import threading
import time

from kcfed.protocol.inbox import INBOX_MIN_BYTES, Inbox
from kcfed.protocol.transport import Event

MB = 1 << 20


def _producer(inbox: Inbox, sizes: list[int], done: list[float]) -> threading.Thread:
    def run() -> None:
        for n in sizes:
            inbox.reserve(n)
            inbox.put(Event("message", "c", key=str(n)), n)
            done.append(time.monotonic())

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_budget_is_adaptive_with_a_floor() -> None:
    inbox = Inbox()
    assert inbox.budget() == INBOX_MIN_BYTES
    inbox.reserve(3 * MB)
    assert inbox.budget() == 12 * MB  # four of the largest message seen
    assert Inbox(max_bytes=5).budget() == 5


def test_a_full_inbox_holds_the_producer_until_the_consumer_takes_events() -> None:
    inbox = Inbox(max_bytes=10 * MB, max_wait_s=30)
    done: list[float] = []
    t = _producer(inbox, [4 * MB] * 5, done)
    deadline = time.monotonic() + 5
    while len(done) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    assert len(done) == 2  # the third would make 12 MB > 10 MB: it waits
    assert inbox.queued_bytes == 8 * MB and inbox.waits == 1
    got = [inbox.get(5) for _ in range(5)]
    t.join(5)
    assert [e.key for e in got if e] == [str(4 * MB)] * 5
    assert inbox.queued_bytes == 0 and inbox.peak_bytes <= 10 * MB and inbox.overflows == 0


def test_an_empty_inbox_admits_a_message_larger_than_the_budget() -> None:
    inbox = Inbox(max_bytes=MB, max_wait_s=30)
    t0 = time.monotonic()
    inbox.reserve(50 * MB)
    assert time.monotonic() - t0 < 1 and inbox.queued_bytes == 50 * MB


def test_a_wait_is_bounded_and_counted_as_an_overflow() -> None:
    inbox = Inbox(max_bytes=MB, max_wait_s=0.2)
    inbox.reserve(MB)
    inbox.put(Event("message", "a"), MB)
    t0 = time.monotonic()
    inbox.reserve(MB)  # nobody consumes
    waited = time.monotonic() - t0
    assert 0.15 < waited < 2 and inbox.overflows == 1 and inbox.queued_bytes == 2 * MB


def test_close_releases_a_waiting_producer_and_membership_events_never_wait() -> None:
    inbox = Inbox(max_bytes=MB, max_wait_s=60)
    inbox.reserve(MB)
    inbox.put(Event("message", "a"), MB)
    inbox.put(Event("joined", "b"))  # no bytes: never waits
    done: list[float] = []
    t = _producer(inbox, [MB], done)
    time.sleep(0.2)
    assert not done
    inbox.close()
    t.join(5)
    assert done
    assert inbox.get(1).kind == "message" and inbox.get(1).kind == "joined"
    assert inbox.get(0.05) is not None and inbox.get(0.05) is None
    assert inbox.stats()["waits"] == 1
