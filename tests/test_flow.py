"""Flow control on its own: tasks out at once, the byte budget of replies, held answers.

Pure bookkeeping, no network: :class:`kcfed.server.flow.FlowControl` decides, the test plays the
engine (it settles tasks and announces held answers). The same rules over the in-memory
transport, with real clients holding their answers: ``tests/test_held_replies.py``.
"""

from __future__ import annotations

import pytest

from kcfed.server.flow import INFLIGHT_MIN_BYTES, INFLIGHT_MODELS, FlowControl, Turn

MB = 1 << 20


def _begin(flow: FlowControl, clients: list[str], size: int, task_id: str = "t") -> None:
    flow.begin([(task_id, clients, size)])


def _sent(turns: list[Turn]) -> list[tuple[str, bool]]:
    return [(t.client_id, t.hold) for t in turns if t.connected]


CLIENTS = ["c0", "c1", "c2", "c3", "c4"]


def test_the_budget_holds_the_replies_past_it() -> None:
    flow = FlowControl(max_inflight_bytes=int(2.5 * MB))
    _begin(flow, CLIENTS, MB)
    assert flow.budget == int(2.5 * MB)
    assert _sent(flow.turns(set(CLIENTS))) == [
        ("c0", False), ("c1", False), ("c2", True), ("c3", True), ("c4", True)]
    assert flow.inflight == 2 * MB and flow.holds == 3 and not flow.waiting


def test_without_a_budget_every_reply_may_come() -> None:
    flow = FlowControl(max_inflight_bytes=None)
    _begin(flow, CLIENTS, 10**12)
    assert not any(hold for _, hold in _sent(flow.turns(set(CLIENTS))))
    assert flow.holds == 0


def test_the_auto_budget_is_some_models_or_a_minimum() -> None:
    flow = FlowControl()  # "auto"
    flow.begin([("small", ["a"], MB), ("large", ["b"], 100 * MB), ("eval", ["c"], 0)])
    assert flow.budget == INFLIGHT_MODELS * 100 * MB  # the largest task's reply counts
    many = [f"c{i}" for i in range(50)]
    _begin(flow, many, MB)  # small models: the minimum, and nothing held
    assert flow.budget == INFLIGHT_MIN_BYTES > 50 * MB
    assert not any(t.hold for t in flow.turns(set(many)))
    big = INFLIGHT_MIN_BYTES  # four of them fit the auto budget, the fifth waits
    _begin(flow, CLIENTS, big)
    assert [h for _, h in _sent(flow.turns(set(CLIENTS)))] == [False] * 4 + [True]


def test_one_reply_always_may_come_however_large() -> None:
    flow = FlowControl(max_inflight_bytes=1)
    _begin(flow, ["a", "b"], 10 * MB)
    assert _sent(flow.turns({"a", "b"})) == [("a", False), ("b", True)]
    flow.held(("t", "b"))
    assert flow.pulls() == []  # a's reply is in flight
    flow.settled(("t", "a"))
    assert flow.pulls() == [("t", "b")] and flow.inflight == 10 * MB


def test_replies_without_arrays_are_never_held() -> None:
    flow = FlowControl(max_inflight_bytes=1)
    _begin(flow, CLIENTS, 0)  # an evaluate: its replies count 0 bytes
    assert not any(hold for _, hold in _sent(flow.turns(set(CLIENTS))))


def test_held_answers_are_pulled_in_the_order_announced_as_room_comes() -> None:
    flow = FlowControl(max_inflight_bytes=2 * MB)
    _begin(flow, CLIENTS, MB)
    flow.turns(set(CLIENTS))  # c0, c1 out; c2, c3, c4 told to hold
    for cid in ("c4", "c2", "c3"):  # the order their held replies come in
        flow.held(("t", cid))
    assert flow.is_held(("t", "c2")) and not flow.is_held(("t", "c0"))
    assert flow.pulls() == []
    flow.settled(("t", "c0"))
    assert flow.pulls() == [("t", "c4")]
    flow.settled(("t", "c1"))
    flow.settled(("t", "c4"))
    assert flow.pulls() == [("t", "c2"), ("t", "c3")]
    assert flow.inflight == 2 * MB and flow.pulls() == []


def test_a_held_answer_takes_none_of_the_budget_until_pulled() -> None:
    """A client told to go that holds anyway frees its share for the others."""
    flow = FlowControl(max_inflight_bytes=2 * MB)
    _begin(flow, CLIENTS, MB)
    flow.turns(set(CLIENTS))
    flow.held(("t", "c2"))
    flow.held(("t", "c0"))  # held although it could have answered
    assert flow.inflight == MB
    assert flow.pulls() == [("t", "c2")] and flow.inflight == 2 * MB


def test_a_held_client_that_fails_is_not_pulled() -> None:
    flow = FlowControl(max_inflight_bytes=MB)
    _begin(flow, ["a", "b", "c"], MB)
    flow.turns({"a", "b", "c"})
    flow.held(("t", "b"))
    flow.held(("t", "c"))
    flow.settled(("t", "b"))  # b left (or its task failed) before its answer was pulled
    flow.settled(("t", "a"))
    assert flow.pulls() == [("t", "c")] and flow.inflight == MB


def test_clients_on_the_servers_host_are_out_of_the_budget() -> None:
    flow = FlowControl(max_inflight_bytes=1)
    flow.set_local("c1", True)
    flow.set_local("c2", True)
    flow.set_local("c2", False)  # its last large reply came over the network
    _begin(flow, ["c0", "c1", "c2"], MB)
    assert _sent(flow.turns({"c0", "c1", "c2"})) == [("c0", False), ("c1", False), ("c2", True)]
    assert flow.inflight == MB  # c1's reply takes none of it
    flow.client_left("c1")
    _begin(flow, ["c1", "c0"], MB)
    assert _sent(flow.turns({"c0", "c1"})) == [("c1", False), ("c0", True)]


def test_max_parallel_lets_the_next_task_go_when_one_is_settled() -> None:
    flow = FlowControl(max_parallel=2, max_inflight_bytes=None)
    flow.begin([("t", ["a", "b", "gone"], 0), ("u", ["a", "c"], 0)])
    assert _sent(flow.turns({"a", "b", "c"})) == [("a", False), ("b", False)]
    assert flow.turns({"a", "b", "c"}) == [] and flow.waiting
    flow.settled(("t", "b"))
    turns = flow.turns({"a", "b", "c"})  # "gone" left before its turn: skipped, not out
    assert turns == [Turn(0, "gone", False, connected=False), Turn(1, "a", False)]
    assert flow.fully_sent() == [0] and flow.fully_sent() == []  # group t: every client had it
    flow.settled(("t", "a"))
    assert flow.turns({"a", "b", "c"}) == [Turn(1, "c", False)]
    assert flow.fully_sent() == [1] and not flow.waiting


def test_the_clients_whose_turn_never_came_are_handed_back() -> None:
    flow = FlowControl(max_parallel=1)
    flow.begin([("t", ["a", "b", "c"], MB)])
    flow.turns({"a", "b", "c"})
    assert flow.unsent() == [(0, "b"), (0, "c")] and not flow.waiting
    flow.end()
    assert flow.inflight == 0 and flow.pulls() == [] and flow.turns({"a"}) == []


def test_each_exchange_starts_afresh_and_holds_count_over_the_run() -> None:
    flow = FlowControl(max_inflight_bytes=MB)
    for _ in range(2):
        _begin(flow, ["a", "b"], MB)
        flow.turns({"a", "b"})
        flow.held(("t", "b"))
        flow.end()
        assert flow.inflight == 0 and not flow.is_held(("t", "b"))
    assert flow.holds == 2


@pytest.mark.parametrize(("kw", "match"), [
    ({"max_parallel": 0}, "max_parallel"),
    ({"max_inflight_bytes": 0}, "max_inflight_bytes"),
    ({"max_inflight_bytes": True}, "max_inflight_bytes"),
    ({"max_inflight_bytes": "big"}, "max_inflight_bytes"),
])
def test_bad_settings_are_refused(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FlowControl(**kw)
