"""Held replies (protocol 2): the server bounds the model-sized replies in flight.

The engine over the in-memory transport with clients answering through
:class:`kcfed.client.runtime.HeldReplies` (what every real client's loop does), and
``HeldReplies`` on its own.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from kcfed.client import NumPyClient, handle_task
from kcfed.client.runtime import HOLD_MIN_BYTES, HeldReplies
from kcfed.protocol import Reply, Task, decode, encode
from kcfed.server import FedAvg, MemoryTransport, RoundEngine

SIZE = 40_000  # float32 values: a 160 kB model, above HOLD_MIN_BYTES
MODEL_BYTES = 4 * (SIZE + 2)


class Stepper(NumPyClient):
    def __init__(self, step: float, n: int = 10) -> None:
        self.step, self.n = step, n

    def get_parameters(self, config):
        return {"w": np.zeros(SIZE, np.float32), "b": np.zeros(2, np.float32)}

    def fit(self, parameters, config):
        return {k: v + self.step for k, v in parameters.items()}, self.n, {}

    def evaluate(self, parameters, config):
        return 0.5, self.n, {}


class Watching(MemoryTransport):
    """Counts full fit replies queued for the engine and not yet taken (their peak), and every
    task by (hold_reply, upload)."""

    def __init__(self) -> None:
        super().__init__()
        self.queued = self.peak = 0
        self.tasks: list[tuple[str, bool, bool]] = []

    def send(self, client_id, frame):
        msg = decode(bytes(frame))
        if isinstance(msg, Task):
            self.tasks.append((client_id, msg.hold_reply, msg.upload))
        super().send(client_id, frame)

    def inject(self, client_id, frame, key=None):
        if _is_full_fit_reply(frame):
            self.queued += 1
            self.peak = max(self.peak, self.queued)
        super().inject(client_id, frame, key)

    def next_event(self, timeout):
        ev = super().next_event(timeout)
        if ev is not None and ev.kind == "message" and isinstance(ev.message, Reply):
            if ev.message.status == "ok" and ev.message.op == "fit":
                self.queued -= 1
        return ev


def _is_full_fit_reply(frame) -> bool:
    try:
        msg = decode(bytes(frame))
    except Exception:
        return False
    return isinstance(msg, Reply) and msg.op == "fit" and msg.status == "ok"


def _holding(client, cid):
    held = HeldReplies()
    return lambda task: held.answer(client, task, cid)


def _run(transport, n, **kw) -> tuple[RoundEngine, dict]:
    init = {"w": np.zeros(SIZE, np.float32), "b": np.zeros(2, np.float32)}
    eng = RoundEngine(FedAvg(initial_parameters=init, evaluate_every=0), transport,
                      num_rounds=kw.pop("num_rounds", 2), min_clients=n,
                      round_timeout=kw.pop("round_timeout", 10), join_timeout=5, **kw)
    return eng, eng.run()


def _expected(steps, ns, rounds=2) -> float:
    return rounds * sum(s * n for s, n in zip(steps, ns, strict=True)) / sum(ns)


@pytest.mark.parametrize(("models", "peak"), [(1, 1), (2.5, 2), (None, 5)])
def test_the_budget_bounds_replies_in_flight_and_the_model_is_the_same(models, peak) -> None:
    t = Watching()
    steps, ns = [1.0, 2.0, 3.0, 4.0, 5.0], [10, 20, 30, 40, 50]
    for i, (s, n) in enumerate(zip(steps, ns, strict=True)):
        t.add_client(f"c{i}", _holding(Stepper(s, n), f"c{i}"))
    budget = None if models is None else int(models * MODEL_BYTES)
    eng, out = _run(t, 5, max_inflight_bytes=budget)
    np.testing.assert_allclose(out["global"]["w"], _expected(steps, ns), rtol=1e-6)
    assert sum(eng.failures.values()) == 0 and not eng.rejections
    assert t.peak == peak
    fits = [x for x in t.tasks if not x[2]]
    holds = sum(h for _, h, _ in fits)
    assert holds == eng.holds == 2 * (5 - peak)  # per round, all but the first `peak` hold
    assert sum(u for _, _, u in t.tasks) == holds  # each held answer pulled once


def test_auto_budget_never_holds_small_models() -> None:
    t = Watching()
    for i in range(4):
        t.add_client(f"c{i}", _holding(Stepper(1.0), f"c{i}"))
    eng, _ = _run(t, 4)
    assert eng.max_inflight_bytes == "auto" and eng.holds == 0 and t.peak == 4


def test_a_client_that_ignores_hold_is_still_accepted() -> None:
    t = Watching()
    for i in range(3):  # handle_task alone: an older-style client that answers at once
        t.add_client(f"c{i}", lambda task, i=i: handle_task(Stepper(2.0), task, f"c{i}"))
    eng, out = _run(t, 3, max_inflight_bytes=1)
    np.testing.assert_allclose(out["global"]["w"], 4.0)
    assert eng.holds == 4 and sum(eng.failures.values()) == 0
    assert not any(u for _, _, u in t.tasks)  # nothing was held, nothing pulled


def test_held_answers_of_a_client_that_leaves_or_loses_it_are_failures() -> None:
    t = Watching()
    t.add_client("a", _holding(Stepper(1.0), "a"))
    lost = HeldReplies()

    def forgetful(task):
        frame = lost.answer(Stepper(5.0), task, "b")
        lost._held.clear()  # the answer is gone before the server pulls it
        return frame

    t.add_client("b", forgetful)
    gone = HeldReplies()

    def leaves(task):
        frame = gone.answer(Stepper(9.0), task, "c")
        if task.hold_reply:
            t.remove_client("c")
        return frame

    t.add_client("c", leaves)
    eng, out = _run(t, 3, num_rounds=1, max_inflight_bytes=1)
    np.testing.assert_allclose(out["global"]["w"], 1.0)  # only a's answer came
    assert eng.failures == {"client_error": 1, "disconnected": 1}


def test_an_answer_not_pulled_before_the_deadline_times_out() -> None:
    t = Watching()
    t.add_client("a", lambda task: None)  # first: takes the budget and never answers
    t.add_client("b", _holding(Stepper(1.0), "b"))
    t0 = time.monotonic()
    eng, _ = _run(t, 2, num_rounds=1, round_timeout=0.5, max_inflight_bytes=1)
    assert eng.failures == {"timeout": 2} and eng.holds == 1
    assert time.monotonic() - t0 < 5
    assert not any(u for _, _, u in t.tasks)


def test_bad_held_replies_are_rejected_or_fail() -> None:
    t = MemoryTransport()
    seen: dict[str, Task] = {}
    t.add_client("a", lambda task: seen.setdefault("a", task) and None)
    t.add_client("b", _holding(Stepper(1.0), "b"))
    init = {"w": np.zeros(SIZE, np.float32), "b": np.zeros(2, np.float32)}
    eng = RoundEngine(FedAvg(initial_parameters=init, evaluate_every=0), t, num_rounds=1,
                      min_clients=2, round_timeout=0.5, join_timeout=5, max_inflight_bytes=1)

    def notice(task: Task, **kw) -> bytes:
        return encode(Reply(task_id=task.task_id, server_round=task.server_round,
                            client_id="a", op=task.op, status="held", held_bytes=10, **kw))

    real_next = t.next_event
    injected = []

    def next_event(timeout):
        if "a" in seen and not injected:
            injected.append(True)
            t.inject("a", notice(seen["a"]))
            t.inject("a", notice(seen["a"]))  # a second held reply to the same task
        return real_next(timeout)

    t.next_event = next_event  # type: ignore[method-assign]
    eng.run()
    assert eng.rejections["duplicate"] == 1
    # a's held answer was pulled (10 bytes fit once b's reply was in) and never came
    assert eng.failures == {"timeout": 1}


def test_held_replies_hold_then_upload_once() -> None:
    held = HeldReplies()
    task = Task(task_id="t1", server_round=1, op="fit", timeout_s=60, hold_reply=True,
                models={"global": {"w": np.ones(SIZE, np.float32)}})
    full = encode(handle_task(Stepper(1.0), task.model_copy(update={"hold_reply": False}), "me"))
    notice = decode(held.answer(Stepper(1.0), task, "me"))
    assert notice.status == "held" and notice.results == {} and notice.held_bytes == len(full)
    assert len(held) == 1
    up = Task(task_id="t1", server_round=1, op="fit", timeout_s=60, upload=True)
    got, want = decode(held.answer(Stepper(1.0), up, "me")), decode(full)
    assert got.model_copy(update={"duration_s": 0.0, "results": {}}) == want.model_copy(
        update={"duration_s": 0.0, "results": {}})  # the answer it would have sent at once
    np.testing.assert_array_equal(got.results["global"].arrays["w"],
                                  want.results["global"].arrays["w"])
    assert got.results["global"].num_examples == want.results["global"].num_examples
    again = decode(held.answer(Stepper(1.0), up, "me"))
    assert again.status == "error" and "no answer is held" in again.error and len(held) == 0


def test_held_replies_send_small_and_error_answers_at_once() -> None:
    held = HeldReplies()
    small = Task(task_id="s", server_round=1, op="fit", timeout_s=60, hold_reply=True,
                 models={"global": {"w": np.ones(8, np.float32)}})
    assert 4 * 8 < HOLD_MIN_BYTES
    assert decode(held.answer(Stepper(1.0), small, "me")).status == "ok"

    class Broken(Stepper):
        def fit(self, parameters, config):
            raise RuntimeError("disk full")

    big = small.model_copy(update={"task_id": "b", "models": {"global": {
        "w": np.ones(SIZE, np.float32)}}})
    assert decode(held.answer(Broken(1.0), big, "me")).status == "error"
    assert len(held) == 0


def test_held_replies_expire_with_their_task_and_with_a_later_round() -> None:
    held = HeldReplies()
    w = {"global": {"w": np.ones(SIZE, np.float32)}}
    quick = Task(task_id="q", server_round=1, op="fit", timeout_s=0.05, hold_reply=True, models=w)
    slow = Task(task_id="s", server_round=1, op="fit", timeout_s=60, hold_reply=True, models=w)
    held.answer(Stepper(1.0), quick, "me")
    held.answer(Stepper(1.0), slow, "me")
    time.sleep(0.1)
    up = Task(task_id="q", server_round=1, op="fit", timeout_s=60, upload=True)
    assert decode(held.answer(Stepper(1.0), up, "me")).status == "error"  # expired
    assert len(held) == 1
    later = Task(task_id="n", server_round=2, op="evaluate", timeout_s=60, models=w)
    held.answer(Stepper(1.0), later, "me")
    assert len(held) == 0  # round 2 began: round 1's answer can no longer be wanted


def test_parse_inflight_mb_and_the_engines_check() -> None:
    from kcfed.server.engine import parse_inflight_mb

    assert parse_inflight_mb("auto") == "auto" and parse_inflight_mb(" AUTO ") == "auto"
    assert parse_inflight_mb("0") is None
    assert parse_inflight_mb("1.5") == 3 << 19
    assert parse_inflight_mb("0.0000001") == 1
    for bad in ("-1", "x", "inf", "nan", ""):
        with pytest.raises(ValueError, match="expected auto"):
            parse_inflight_mb(bad)
    for bad in (0, -5, True, 1.5, "big"):
        with pytest.raises(ValueError, match="max_inflight_bytes"):
            RoundEngine(FedAvg(), MemoryTransport(), num_rounds=1, max_inflight_bytes=bad)


def test_clients_whose_replies_come_in_shared_memory_are_not_held() -> None:
    """After its first large reply through shared memory a client is out of the budget."""
    import dataclasses

    from kcfed.protocol.transport import SHM_MIN_BYTES

    class Near(Watching):  # "c0" is on the server's host: its replies arrive in shared memory
        def next_event(self, timeout):
            ev = super().next_event(timeout)
            if ev is not None and ev.kind == "message" and isinstance(ev.message, Reply):
                ev = dataclasses.replace(ev, nbytes=SHM_MIN_BYTES,
                                         shm=ev.client_id == "c0")
            return ev

    t = Near()
    for i in range(3):
        t.add_client(f"c{i}", _holding(Stepper(1.0), f"c{i}"))
    eng, out = _run(t, 3, num_rounds=3, max_inflight_bytes=1)
    np.testing.assert_allclose(out["global"]["w"], 3.0)
    held = [(cid, h) for cid, h, u in t.tasks if not u]
    # round 1: c0 goes first, c1 and c2 hold; from round 2 c0 is exempt and c1 goes first
    assert [h for _, h in held[:3]] == [False, True, True]
    assert dict(held[3:6]) == {"c0": False, "c1": False, "c2": True}
    assert dict(held[6:9]) == {"c0": False, "c1": False, "c2": True}
    assert eng.holds == 4 and sum(eng.failures.values()) == 0


def test_a_client_that_lies_about_its_held_answer_cannot_stall_the_others() -> None:
    """The budget counts what an answer must hold, not what its client announces."""
    t = Watching()
    steps = {"c0": 1.0, "c1": 2.0, "c3": 3.0, "c4": 4.0}
    for cid, step in steps.items():
        t.add_client(cid, _holding(Stepper(step), cid))

    def liar(task: Task):
        if task.upload:
            return None  # pulled, and never uploads
        return encode(Reply(task_id=task.task_id, server_round=task.server_round,
                            client_id="c2", op=task.op, status="held", held_bytes=10**12))

    t.add_client("c2", liar)
    eng, out = _run(t, 5, num_rounds=1, round_timeout=0.5,
                    max_inflight_bytes=int(2.5 * MODEL_BYTES))
    np.testing.assert_allclose(out["global"]["w"], np.mean(list(steps.values())), rtol=1e-6)
    assert eng.failures == {"timeout": 1}  # only the liar
    assert [c for c, _, u in t.tasks if u] == ["c2", "c3", "c4"]  # all pulled


def test_the_transport_checks_reply_arrays_for_nan_as_it_decodes() -> None:
    """Off the engine's thread: the decode step names the first bad array; the engine trusts
    it (and checks by itself when an event comes unchecked, as from the in-memory transport)."""
    from kcfed.protocol import Keys
    from kcfed.protocol.inbox import Inbox
    from kcfed.protocol.messages import first_nonfinite
    from kcfed.protocol.zenoh_transport import _decode_event

    keys = Keys("f")
    task = Task(task_id="t", server_round=1, op="fit", timeout_s=9,
                models={"global": {"w": np.zeros(SIZE, np.float32)}})
    good = handle_task(Stepper(1.0), task, "c0")
    w = np.ones(SIZE, np.float32)
    w[123] = np.nan
    bad = good.model_copy(update={"results": {"global": good.results["global"].model_copy(
        update={"arrays": {"w": w}})}})
    assert first_nonfinite(good) is None and first_nonfinite(bad) == "global/w"

    class Payload:
        def __init__(self, frame: bytes) -> None:
            self.frame = frame

        def __len__(self) -> int:
            return len(self.frame)

        def as_shm(self):
            return None

        def to_bytes(self) -> bytes:
            return self.frame

    class Sample:
        def __init__(self, frame: bytes) -> None:
            self.key_expr, self.payload = keys.reply("c0"), Payload(frame)

    q = Inbox()
    for reply in (good, bad):
        _decode_event(q, keys, Sample(encode(reply)), 1 << 30, from_client=True)
    ev_good, ev_bad = q.get(1), q.get(1)
    assert (ev_good.finite_checked, ev_good.nonfinite) == (True, None)
    assert (ev_bad.finite_checked, ev_bad.nonfinite) == (True, "global/w")
    assert ev_good.nbytes == len(encode(good)) and not ev_good.shm


def test_the_engine_fails_a_reply_the_transport_found_nonfinite() -> None:
    import dataclasses

    class Checking(MemoryTransport):  # events as the zenoh transport makes them
        def next_event(self, timeout):
            ev = super().next_event(timeout)
            if ev is not None and ev.kind == "message" and isinstance(ev.message, Reply):
                from kcfed.protocol.messages import first_nonfinite

                if ev.message.results:
                    ev = dataclasses.replace(ev, finite_checked=True,
                                             nonfinite=first_nonfinite(ev.message))
            return ev

    class NaNs(Stepper):
        def fit(self, parameters, config):
            new, n, m = super().fit(parameters, config)
            new["w"][7] = np.inf
            return new, n, m

    t = Checking()
    t.add_client("good", _holding(Stepper(1.0), "good"))
    t.add_client("nan", _holding(NaNs(1.0), "nan"))
    eng, out = _run(t, 2, num_rounds=1)
    assert eng.failures == {"nonfinite": 1}
    np.testing.assert_allclose(out["global"]["w"], 1.0)
