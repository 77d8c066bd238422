"""The fleet's slots: at most n holders at once across forked processes, none leaked by a death."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from kcfed.client.fleet import Slots, TakingTurns, default_slots

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="fork")


def _fork(fn) -> int:  # type: ignore[no-untyped-def]
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            fn()
            code = 0
        finally:
            os._exit(code)
    return pid


def _holder(slots: Slots, marker: Path, seconds: float):  # type: ignore[no-untyped-def]
    """A child's body: hold a slot, say so with ``marker``, keep it ``seconds``."""
    def hold() -> None:
        with slots.hold():
            marker.touch()
            time.sleep(seconds)
    return hold


def _wait_for(path: Path, timeout: float = 10) -> bool:
    end = time.monotonic() + timeout
    while not path.exists() and time.monotonic() < end:
        time.sleep(0.01)
    return path.exists()


def _wait_all(pids: list[int], timeout: float = 30) -> list[int]:
    end, codes = time.monotonic() + timeout, {}
    while len(codes) < len(pids) and time.monotonic() < end:
        for pid in pids:
            if pid not in codes:
                done, st = os.waitpid(pid, os.WNOHANG)
                if done:
                    codes[pid] = os.waitstatus_to_exitcode(st)
        time.sleep(0.01)
    for pid in pids:
        if pid not in codes:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
    return [codes.get(p, -9) for p in pids]


@pytest.mark.parametrize("n", [1, 2])
def test_at_most_n_hold_at_once(tmp_path: Path, n: int) -> None:
    slots = Slots(tmp_path, n)
    log = tmp_path / "log"

    def work() -> None:
        for _ in range(3):
            with slots.hold():
                with open(log, "a") as f:
                    f.write(f"+ {time.monotonic()}\n")
                time.sleep(0.02)
                with open(log, "a") as f:
                    f.write(f"- {time.monotonic()}\n")

    pids = [_fork(work) for _ in range(5)]
    assert _wait_all(pids) == [0] * 5
    events = sorted((float(t), kind) for kind, t in (line.split() for line in log.read_text()
                                                     .splitlines()))
    inside = peak = 0
    for _, kind in events:
        inside += 1 if kind == "+" else -1
        peak = max(peak, inside)
    assert len(events) == 5 * 3 * 2
    assert peak == n  # never more than n; and n at some moment (5 workers compete)


def test_a_killed_holder_gives_its_slot_back(tmp_path: Path) -> None:
    slots = Slots(tmp_path, 1)
    held = tmp_path / "held"
    pid = _fork(_holder(slots, held, 60))
    assert _wait_for(held)
    got = tmp_path / "got"
    waiter = _fork(lambda: slots.hold().__enter__() and got.touch())
    time.sleep(0.2)
    assert not got.exists()  # the slot is taken
    os.kill(pid, signal.SIGKILL)
    assert _wait_all([waiter], timeout=10) == [0]
    assert got.exists()
    os.waitpid(pid, 0)


def test_waiters_take_whichever_slot_frees(tmp_path: Path) -> None:
    """One slot is held for 3 s; four waiters of 0.2 s each all go through the other one."""
    slots = Slots(tmp_path, 2)
    held, done = tmp_path / "held", tmp_path / "done"

    def short() -> None:
        with slots.hold():
            time.sleep(0.2)
        with open(done, "a") as f:
            f.write(f"{time.monotonic()}\n")

    holder = _fork(_holder(slots, held, 3))
    _wait_for(held)
    t0 = time.monotonic()
    pids = [_fork(short) for _ in range(4)]
    assert _wait_all(pids) == [0] * 4
    finished = sorted(float(x) for x in done.read_text().split())
    assert len(finished) == 4
    assert finished[-1] - t0 < 2.5  # never waited for the held slot
    assert finished[-1] - t0 >= 0.8 - 0.05  # and one at a time through the free one
    assert _wait_all([holder]) == [0]


def test_taking_turns_wraps_fit_and_evaluate(tmp_path: Path) -> None:
    class C:
        name = "c"

        def get_parameters(self, config):  # type: ignore[no-untyped-def]
            return {"w": 1}

        def fit(self, parameters, config):  # type: ignore[no-untyped-def]
            return parameters, 3, {"slot_free": slots_free()}

        def evaluate(self, parameters, config):  # type: ignore[no-untyped-def]
            return 0.5, 3, {"slot_free": slots_free()}

    slots = Slots(tmp_path, 1)

    def slots_free() -> bool:
        import fcntl

        fd = os.open(tmp_path / "slot-0.lock", os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False
        finally:
            os.close(fd)

    c = TakingTurns(C(), slots)
    assert c.name == "c" and c.get_parameters({}) == {"w": 1}
    assert c.fit({}, {})[2] == {"slot_free": False}  # held during fit
    assert c.evaluate({}, {})[2] == {"slot_free": False}
    assert slots_free()  # and released after


def test_default_slots_is_the_cores() -> None:
    assert default_slots() == len(os.sched_getaffinity(0))
    with pytest.raises(ValueError):
        Slots("/tmp", 0)


def test_a_release_wakes_the_head_waiter_without_its_poll(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import kcfed.client.fleet as fleet

    monkeypatch.setattr(fleet, "_POLL_MAX", 600.0)  # its own look would come far too late
    slots = Slots(tmp_path, 1)
    held = tmp_path / "held"

    def waiter() -> None:
        _wait_for(held)
        with slots.hold():  # only the holder's word on the FIFO can wake it in time
            (tmp_path / "got").touch()

    pids = [_fork(_holder(slots, held, 0.5)), _fork(waiter)]
    assert _wait_all(pids, timeout=20) == [0, 0]
    assert (tmp_path / "got").exists()
    slots.close()
    slots._released()  # after close: a no-op, never an error
