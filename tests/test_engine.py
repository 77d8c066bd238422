"""The round engine over the in-memory transport: failures are data, waits are bounded."""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from kcfed.client import NumPyClient, handle_task
from kcfed.errors import StateError
from kcfed.protocol import Hello, ModelResult, Reply, Task, decode, encode
from kcfed.server import FedAvg, MemoryTransport, NotEnoughClientsError, RoundEngine, ServerState
from kcfed.server.checks import KEEP_EXCHANGES, Pending, Tasks, check_reply
from kcfed.server.membership import Membership


class Adder(NumPyClient):
    """Moves every parameter by ``step``; reports ``n`` examples."""

    def __init__(self, step: float, n: int = 10) -> None:
        self.step, self.n = step, n

    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32), "b": np.zeros(2, np.float32)}

    def fit(self, parameters, config):
        return {k: v + self.step for k, v in parameters.items()}, self.n, {"acc": self.step}

    def evaluate(self, parameters, config):
        return float(parameters["w"].mean()), self.n, {"accuracy": 0.5}


class Broken(Adder):
    def fit(self, parameters, config):
        raise RuntimeError("disk full")


def wrong_shape(task: Task) -> Reply:
    """A peer that bypasses the client runtime and sends arrays of the wrong shape."""
    r = handle_task(Adder(1.0), task, "shape")
    res = r.results["global"]
    bad = {k: np.zeros(v.size + 1, v.dtype) for k, v in res.arrays.items()}
    return r.model_copy(update={"results": {"global": res.model_copy(update={"arrays": bad})}})


def _handler(client, cid):
    return lambda task: handle_task(client, task, cid)


def _engine(transport, **kw) -> RoundEngine:
    kw.setdefault("num_rounds", 2)
    kw.setdefault("min_clients", 1)
    kw.setdefault("round_timeout", 0.3)
    kw.setdefault("join_timeout", 0.5)
    return RoundEngine(kw.pop("strategy", FedAvg(evaluate_every=0)), transport, **kw)


def test_fedavg_rounds_over_memory_transport(tmp_path: Path) -> None:
    t = MemoryTransport()
    t.add_client("a", _handler(Adder(1.0, n=10), "a"))
    t.add_client("b", _handler(Adder(4.0, n=30), "b"))
    records: list[dict] = []
    eng = _engine(t, num_rounds=3, min_clients=2, state=ServerState(tmp_path),
                  strategy=FedAvg(evaluate_every=1), on_record=records.append)
    models = eng.run()
    # each round moves w by the weighted mean step (1*10 + 4*30) / 40 = 3.25
    np.testing.assert_allclose(models["global"]["w"], 3 * 3.25)
    rounds = [r for r in records if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3]
    assert rounds[0]["fit"]["acc"] == pytest.approx(3.25)
    assert set(rounds[0]["fit_clients"]) == {"a", "b"}
    assert rounds[-1]["evaluate"]["loss"] == pytest.approx(9.75, rel=1e-6)
    # the state folder: a checkpoint per round, the final model, the metrics log
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "round_0001.npz", "round_0002.npz", "round_0003.npz"]
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["completed_round"] == 3
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["event"] for x in lines] == ["start", "round", "round", "round", "end"]
    assert "finished" in t.statuses


def test_failing_timing_out_and_wrong_shape_clients_are_failures_not_crashes() -> None:
    t = MemoryTransport()
    t.add_client("good", _handler(Adder(2.0), "good"))
    t.add_client("broken", _handler(Broken(1.0), "broken"))
    t.add_client("silent", lambda task: None)
    t.add_client("shape", wrong_shape)
    eng = _engine(t, num_rounds=2, min_clients=4,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32),
                                                      "b": np.zeros(2, np.float32)},
                                  evaluate_every=0))
    records: list[dict] = []
    eng.on_record = records.append
    t0 = time.monotonic()
    models = eng.run()
    elapsed = time.monotonic() - t0
    # only the good client moved the model: 2 rounds x 2.0
    np.testing.assert_allclose(models["global"]["w"], 4.0)
    r1 = next(r for r in records if r.get("round") == 1 and r["event"] == "round")
    assert r1["failures"] == {"client_error": 1, "timeout": 1, "shape": 1}
    assert r1["fit"]["num_results"] == 1 and r1["fit"]["num_failures"] == 3
    assert eng.failures == {"client_error": 2, "timeout": 2, "shape": 2}
    assert elapsed < 5  # each round closed at its 0.3 s deadline


def test_client_that_leaves_mid_round_is_a_disconnect_failure() -> None:
    t = MemoryTransport()
    t.add_client("a", _handler(Adder(1.0), "a"))

    def leave(task: Task):
        t.remove_client("b")
        return None

    t.add_client("b", leave)
    eng = _engine(t, num_rounds=1, min_clients=2, round_timeout=30,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32)},
                                  evaluate_every=0))
    t0 = time.monotonic()
    eng.run()
    assert time.monotonic() - t0 < 5  # did not wait for the 30 s deadline
    assert eng.failures["disconnected"] == 1


def test_bad_messages_are_rejected_and_counted_by_reason() -> None:
    t = MemoryTransport()
    state = {}

    def handler(task: Task):
        good = handle_task(Adder(1.0), task, "a")
        state.setdefault("task", task)
        t.inject("a", b"garbage")                                        # not msgpack
        t.inject("a", encode(good.model_copy(update={"client_id": "b"})))  # claims another id
        t.inject("a", encode(good.model_copy(update={"task_id": "nope"})))  # unknown task
        t.inject("a", encode(good.model_copy(update={"server_round": 99})))  # wrong round
        t.inject("a", encode(good), key=t.keys.hello("a"))               # reply on hello key
        t.inject("a", encode(Hello(client_id="a")), key=t.keys.reply("a"))  # hello on reply key
        t.inject("a", encode(good))                                       # the real one
        t.inject("a", encode(good))                                       # duplicate
        return None

    t.add_client("a", handler)
    eng = _engine(t, num_rounds=1, min_clients=1,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32)},
                                  evaluate_every=0))
    models = eng.run()
    eng.pump(0.05)  # what arrived after the round closed
    np.testing.assert_allclose(models["global"]["w"], 1.0)
    assert eng.rejections == {"not_msgpack": 1, "client_mismatch": 1, "unknown_task": 1,
                              "wrong_round": 1, "wrong_key": 2, "duplicate": 1}
    # a reply to a finished task from a client that was never given it is stale
    t.add_client("z", lambda task: None)
    t.inject("z", encode(handle_task(Adder(1.0), state["task"], "z")))
    eng.pump(0.05)
    assert eng.rejections["stale"] == 1


def test_nonfinite_and_non_positive_examples_are_rejected() -> None:
    t = MemoryTransport()

    def nan_client(task: Task) -> Reply:
        r = handle_task(Adder(1.0), task, "nan")
        res = r.results["global"]
        bad = {k: np.full_like(v, np.nan) for k, v in res.arrays.items()}
        return r.model_copy(update={"results": {"global": res.model_copy(update={"arrays": bad})}})

    def zero_client(task: Task) -> Reply:
        r = handle_task(Adder(1.0), task, "zero")
        res = r.results["global"]
        return r.model_copy(update={"results": {"global": res.model_copy(
            update={"num_examples": 0})}})

    t.add_client("nan", nan_client)
    t.add_client("zero", zero_client)
    eng = _engine(t, num_rounds=1, min_clients=2,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32)},
                                  evaluate_every=0))
    models = eng.run()
    assert eng.failures == {"nonfinite": 1, "num_examples": 1}
    np.testing.assert_array_equal(models["global"]["w"], 0.0)


def test_not_enough_clients_is_a_clear_bounded_error() -> None:
    t = MemoryTransport()
    t.add_client("a", _handler(Adder(1.0), "a"))
    eng = _engine(t, num_rounds=1, min_clients=3, join_timeout=0.3)
    t0 = time.monotonic()
    with pytest.raises(NotEnoughClientsError, match="only 1 of the 3 clients"):
        eng.run()
    assert time.monotonic() - t0 < 3


def test_initial_parameters_come_from_a_client_when_the_strategy_has_none() -> None:
    t = MemoryTransport()
    t.add_client("a", _handler(Adder(1.0), "a"))
    models = _engine(t, num_rounds=1).run()
    assert set(models["global"]) == {"w", "b"}
    np.testing.assert_allclose(models["global"]["b"], 1.0)


def test_resume_from_state_folder(tmp_path: Path) -> None:
    def run(rounds: int) -> dict:
        t = MemoryTransport()
        t.add_client("a", _handler(Adder(1.0), "a"))
        return _engine(t, num_rounds=rounds, state=ServerState(tmp_path)).run()

    run(2)
    models = run(5)  # resumes after round 2 and runs 3 more
    np.testing.assert_allclose(models["global"]["w"], 5.0)
    rounds = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds if r["event"] == "round"] == [1, 2, 3, 4, 5]


def test_corrupt_checkpoint_is_refused(tmp_path: Path) -> None:
    t = MemoryTransport()
    t.add_client("a", _handler(Adder(1.0), "a"))
    _engine(t, num_rounds=1, state=ServerState(tmp_path)).run()
    ckpt = tmp_path / "checkpoints" / "round_0001.npz"
    ckpt.write_bytes(ckpt.read_bytes()[:-10])
    with pytest.raises(StateError, match="sha256"):
        ServerState(tmp_path).load()


class _Counting(MemoryTransport):
    """Counts tasks out (sent, reply not yet taken by the engine) and their peak."""

    def __init__(self) -> None:
        super().__init__()
        self.out = 0
        self.peak = 0

    def send(self, client_id, frame):
        if decode(bytes(frame)).kind == "task":
            self.out += 1
            self.peak = max(self.peak, self.out)
        super().send(client_id, frame)

    def next_event(self, timeout):
        ev = super().next_event(timeout)
        if ev is not None and ev.kind == "message" and ev.message.kind == "reply":
            self.out -= 1
        return ev


@pytest.mark.parametrize("limit", [None, 1, 2, 5])
def test_max_parallel_caps_tasks_out_and_gives_the_same_model(limit) -> None:
    t = _Counting()
    for i in range(5):
        t.add_client(f"c{i}", _handler(Adder(float(i), n=10 + i), f"c{i}"))
    eng = _engine(t, num_rounds=2, min_clients=5, round_timeout=5, max_parallel=limit)
    models = eng.run()
    assert t.peak == (limit or 5)
    step = sum(i * (10 + i) for i in range(5)) / sum(10 + i for i in range(5))
    np.testing.assert_allclose(models["global"]["w"], 2 * step, rtol=1e-6)
    assert sum(eng.failures.values()) == 0


def test_max_parallel_counts_clients_whose_turn_never_came() -> None:
    t = MemoryTransport()
    t.add_client("a", lambda task: None)  # never replies: holds the only slot
    t.add_client("b", _handler(Adder(1.0), "b"))
    init = {"w": np.zeros(4, np.float32), "b": np.zeros(2, np.float32)}
    eng = _engine(t, num_rounds=1, min_clients=2, round_timeout=0.3, max_parallel=1,
                  strategy=FedAvg(initial_parameters=init, evaluate_every=0))
    eng.run()
    assert eng.failures["timeout"] == 2  # a timed out, b was never sent its task
    assert [c for c, kind in t.sent if kind == "task"] == ["a"]
    with pytest.raises(ValueError, match="max_parallel"):
        _engine(MemoryTransport(), max_parallel=0)


def test_round_records_account_for_every_rejection() -> None:
    """A rejection handled between rounds (while the engine waits for clients) is counted in the
    next round's record, so the records' counts add up to the total."""
    import threading

    t = MemoryTransport()
    calls: list[int] = []
    held: dict[str, Reply] = {}

    def a(task: Task):
        reply = handle_task(Adder(1.0), task, "a")
        if task.server_round == 1:
            held["a"] = reply  # delivered by b's handler, after b has left
            return None
        return reply

    def b(task: Task):
        calls.append(task.server_round)
        reply = handle_task(Adder(1.0), task, "b")
        if len(calls) == 1:  # round 1: b replies and leaves, then a's reply, then junk
            t.inject("b", encode(reply))
            t.remove_client("b")
            t.inject("a", encode(held["a"]))
            t.inject("a", b"junk")  # handled while the engine waits for b to come back
            threading.Timer(0.3, lambda: t.add_client("b", b)).start()
            return None
        return reply

    t.add_client("a", a)
    t.add_client("b", b)
    records: list[dict] = []
    eng = _engine(t, num_rounds=2, min_clients=2, join_timeout=5, on_record=records.append,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32)},
                                  evaluate_every=0))
    eng.run()
    rounds = [r for r in records if r["event"] == "round"]
    assert [r["rejections"] for r in rounds] == [{}, {"not_msgpack": 1}]
    per_round = Counter()
    for r in rounds:
        per_round.update(r["rejections"])
    assert per_round == Counter(rounds[-1]["rejections_total"]) == Counter(eng.rejections)


def test_per_task_bookkeeping_stays_bounded_over_many_rounds() -> None:
    t = MemoryTransport()
    tasks: list[Task] = []

    def keep(task: Task) -> Reply:
        tasks.append(task)
        return handle_task(Adder(1.0), task, "a")

    t.add_client("a", keep)
    t.add_client("b", _handler(Adder(1.0), "b"))
    rounds = KEEP_EXCHANGES * 3
    eng = _engine(t, num_rounds=rounds, min_clients=2,
                  strategy=FedAvg(initial_parameters={"w": np.zeros(4, np.float32)},
                                  evaluate_every=0))
    eng.run()
    assert len(eng.tasks._done) <= 2 * KEEP_EXCHANGES  # not 2 x rounds
    t.inject("a", encode(handle_task(Adder(1.0), tasks[-1], "a")))  # recent: a duplicate
    t.inject("a", encode(handle_task(Adder(1.0), tasks[0], "a")))  # long ago: stale
    eng.pump(0.1)
    assert eng.rejections["duplicate"] == 1 and eng.rejections["stale"] == 1


# -- check_reply and the task bookkeeping, without an engine ------------------------------------

W = np.zeros(4, np.float32)
SENT = {"global": {"w": ((4,), W.dtype.str)}}


def _pending(op: str = "fit") -> Pending:
    return Pending("t1", "a", op, 1, SENT if op != "get_parameters" else {})


def _reply(op: str = "fit", **result) -> Reply:
    if op == "fit":
        result = {"num_examples": 5, "arrays_kind": "delta", "arrays": {"w": W}, **result}
    elif op == "evaluate":
        result = {"num_examples": 5, "loss": 0.5, **result}
    else:
        result = {"num_examples": 0, "arrays_kind": "parameters", "arrays": {"w": W}, **result}
    models = result.pop("models", ["global"])
    return Reply(task_id="t1", server_round=1, client_id="a", op=op,
                 results={m: ModelResult(**result) for m in models})


@pytest.mark.parametrize(("op", "reply", "reason"), [
    ("fit", _reply("evaluate"), "wrong_op"),
    ("fit", _reply(models=["global", "other"]), "models"),
    ("evaluate", _reply("evaluate", models=[]), "models"),
    ("get_parameters", _reply("get_parameters", models=[]), "models"),
    ("get_parameters", _reply("get_parameters", arrays={}), "models"),
    ("fit", _reply(num_examples=0), "num_examples"),
    ("evaluate", _reply("evaluate", num_examples=0), "num_examples"),
    ("evaluate", _reply("evaluate", loss=None), "nonfinite"),
    ("evaluate", _reply("evaluate", loss=float("inf")), "nonfinite"),
    ("fit", _reply(arrays_kind="parameters"), "arrays_kind"),
    ("fit", _reply(arrays={"w": W, "b": W}), "names"),
    ("fit", _reply(arrays={"v": W}), "names"),
    ("fit", _reply(arrays={"w": np.zeros(5, np.float32)}), "shape"),
    ("fit", _reply(arrays={"w": np.zeros(4, np.float64)}), "dtype"),
    ("fit", _reply(arrays={"w": np.array([0, np.nan, 0, 0], np.float32)}), "nonfinite"),
    ("get_parameters", _reply("get_parameters", arrays={"w": np.full(4, np.inf, np.float32)}),
     "nonfinite"),
])
def test_check_reply_names_each_problem(op: str, reply: Reply, reason: str) -> None:
    problem = check_reply(reply, _pending(op))
    assert problem is not None and problem[0] == reason, problem
    assert problem[1]  # a detail for the log


@pytest.mark.parametrize("op", ["fit", "evaluate", "get_parameters"])
def test_check_reply_accepts_a_good_reply(op: str) -> None:
    assert check_reply(_reply(op), _pending(op)) is None


def test_check_reply_trusts_the_transports_finite_check() -> None:
    nan = _reply(arrays={"w": np.full(4, np.nan, np.float32)})
    # checked on decode and found clean: the arrays are not scanned again
    assert check_reply(nan, _pending(), checked=True) is None
    assert check_reply(_reply(), _pending(), checked=True, nonfinite="global/w") == (
        "nonfinite", "global/w has NaN or Inf values")
    # the other checks still run
    assert check_reply(_reply(num_examples=0), _pending(), checked=True)[0] == "num_examples"


def test_task_bookkeeping_names_untied_replies_and_forgets_old_exchanges() -> None:
    tasks = Tasks()
    for tid in ("t0", "t1"):
        tasks.pending[(tid, "a")] = Pending(tid, "a", "fit", 1, {})
    assert tasks.answered(("t0", "a")).task_id == "t0"
    assert tasks.failed(("t1", "a")).task_id == "t1" and not tasks.pending
    assert tasks.untied(("t0", "a")) == "duplicate"  # a second answer
    assert tasks.untied(("t1", "a")) == "stale"  # its task had failed
    assert tasks.untied(("t9", "a")) == "unknown_task"
    tasks.close(["t0", "t1"])
    assert tasks.untied(("t1", "b")) == "stale"  # a closed task, never given to b
    for i in range(KEEP_EXCHANGES):
        tasks.close([f"later{i}"])
    assert tasks.untied(("t0", "a")) == "stale"  # outcomes forgotten, the task id still closed
    assert not tasks._done and not tasks._failed


def test_membership_ready_is_alive_and_greeted_by_one_process() -> None:
    m = Membership()
    assert m.hello("a", "i1") is True and m.ready == []  # said hello, no token yet
    assert m.joined("a") is True and m.ready == ["a"]  # the token makes it ready: welcome it
    assert m.joined("a") is False and m.hello("a", "i1") is False  # repeated: nothing new
    assert m.joined("b") is False and m.ready == ["a"]  # a token without a hello
    assert m.hello("a", "i2") is None  # another process while a is connected: refused
    assert m.first_refusal("a", "i2") and not m.first_refusal("a", "i2")
    m.left("a")
    assert m.ready == [] and "a" not in m.greeted
    assert m.first_refusal("a", "i2")  # forgotten with the id's token
    assert m.hello("a", "i2") is True  # a restart: any process may claim the id
