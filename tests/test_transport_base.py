"""The transport base classes: abstract methods enforced, defaults that the engine and the
client loop run with, and the in-memory transport on the engine's prepare-once/send-many path."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import zenoh

from kcfed.client import ClientLoop, NumPyClient, handle_task
from kcfed.protocol import Keys, decode
from kcfed.protocol.chunks import Reassembler, split
from kcfed.protocol.inbox import Inbox
from kcfed.protocol.messages import Hello, InstanceClaims, Reply, Status, Task, Welcome
from kcfed.protocol.transport import ClientTransport, Event, ServerTransport
from kcfed.protocol.zenoh_transport import ZenohServerTransport, _Lanes
from kcfed.server import FedAvg, MemoryTransport, RoundEngine

SERVER_ABSTRACT = {"next_event", "send", "publish_status", "close"}
CLIENT_ABSTRACT = {"next_event", "send_hello", "send_reply", "close"}


class Adder(NumPyClient):
    def __init__(self, step: float) -> None:
        self.step = step

    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32)}

    def fit(self, parameters, config):
        return {k: v + self.step for k, v in parameters.items()}, 10, {}

    def evaluate(self, parameters, config):
        return 0.0, 10, {}


@pytest.mark.parametrize(("base", "abstract"), [(ServerTransport, SERVER_ABSTRACT),
                                                (ClientTransport, CLIENT_ABSTRACT)])
def test_a_transport_must_implement_the_abstract_methods(base: type, abstract: set[str]) -> None:
    assert base.__abstractmethods__ == frozenset(abstract)
    with pytest.raises(TypeError):
        base()
    for missing in sorted(abstract):
        body = {m: (lambda self, *a: None) for m in abstract - {missing}}
        partial = type(f"Without_{missing}", (base,), body)
        with pytest.raises(TypeError, match=missing):
            partial()
    type("Complete", (base,), {m: (lambda self, *a: None) for m in abstract})()


class Bare(ServerTransport):
    """Only the abstract methods: clients are handlers called as their task is sent."""

    def __init__(self, clients: dict[str, Any]) -> None:
        self.clients = clients
        self.events: deque[Event] = deque()
        self.frames: list[tuple[str, Any]] = []  # (client id, the frame object sent)
        self.statuses: list[str] = []
        for cid in clients:
            self.events.append(Event("joined", cid))
            self.events.append(Event("message", cid, message=Hello(client_id=cid)))

    def next_event(self, timeout: float) -> Event | None:
        if self.events:
            return self.events.popleft()
        time.sleep(min(timeout, 0.01))
        return None

    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        self.frames.append((client_id, frame))
        msg = decode(bytes(frame))
        if isinstance(msg, Task):
            reply = handle_task(self.clients[client_id], msg, client_id)
            self.events.append(Event("message", client_id, message=reply))

    def publish_status(self, frame: bytes | bytearray) -> None:
        self.statuses.append(decode(bytes(frame)).state)

    def close(self) -> None:
        self.clients.clear()


def test_the_engine_runs_over_a_transport_with_only_the_abstract_methods() -> None:
    t = Bare({"a": Adder(1.0), "b": Adder(3.0), "c": Adder(5.0)})
    eng = RoundEngine(FedAvg(evaluate_every=0), t, num_rounds=2, min_clients=3,
                      round_timeout=10, join_timeout=10)
    models = eng.run()
    np.testing.assert_allclose(models["global"]["w"], 2 * 3.0)
    welcomes = [(cid, decode(bytes(f))) for cid, f in t.frames
                if decode(bytes(f)).kind == "welcome"]
    assert sorted(c for c, _ in welcomes) == ["a", "b", "c"]
    assert {w.lane for _, w in welcomes} == {""}  # lane_for's default: no lane
    tasks = [(cid, f) for cid, f in t.frames if decode(bytes(f)).kind == "task"]
    assert len(tasks) == 1 + 2 * 3  # get_parameters of one client, then a fit to each, twice
    fits = [f for _, f in tasks if decode(bytes(f)).op == "fit"]
    # prepare_message's default encoded each round's task once; send_many's sent it to each
    assert len({id(f) for f in fits}) == 2
    assert all(isinstance(f, bytes) for f in fits)
    assert t.statuses[-1] == "finished"


class Recording(MemoryTransport):
    """The in-memory transport, noting the engine's calls to the optional methods."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[str, Any]] = []

    def prepare_message(self, msg: Any) -> Any:
        self.calls.append(("prepare_message", msg.op))
        return super().prepare_message(msg)

    def send_many(self, client_ids: Sequence[str], payload: Any) -> None:
        self.calls.append(("send_many", sorted(client_ids)))
        super().send_many(client_ids, payload)

    def end_exchange(self) -> None:
        self.calls.append(("end_exchange", None))


def test_the_memory_transport_takes_the_engine_path_of_the_zenoh_one() -> None:
    t = Recording()
    for cid, step in (("a", 1.0), ("b", 3.0)):
        t.add_client(cid, lambda task, c=cid, s=step: handle_task(Adder(s), task, c))
    eng = RoundEngine(FedAvg(evaluate_every=0), t, num_rounds=1, min_clients=2,
                      round_timeout=10, join_timeout=10)
    np.testing.assert_allclose(eng.run()["global"]["w"], 2.0)
    fit = t.calls[t.calls.index(("prepare_message", "fit")):]
    assert fit == [("prepare_message", "fit"), ("send_many", ["a", "b"]),
                   ("end_exchange", None)]
    assert sorted(t.sent[-2:]) == [("a", "task"), ("b", "task")]  # send_many's default: send


class Feed(ClientTransport):
    """Only the abstract methods: what the server would send, in order."""

    def __init__(self, messages: list[tuple[str, Any]]) -> None:
        self.events = deque(Event("message", message=m, key=k) for k, m in messages)
        self.hellos: list[Hello] = []
        self.replies: list[Reply] = []

    def next_event(self, timeout: float) -> Event | None:
        return self.events.popleft() if self.events else None

    def send_hello(self, frame: bytes | bytearray) -> None:
        self.hellos.append(decode(bytes(frame)))

    def send_reply(self, frame: bytes | bytearray | memoryview) -> None:
        self.replies.append(decode(bytes(frame)))

    def close(self) -> None:
        self.events.clear()


def _fit(n: int) -> Task:
    return Task(task_id=f"t{n}", server_round=n, op="fit", timeout_s=60,
                models={"global": {"w": np.zeros(4, np.float32)}})


def _finished() -> Status:
    return Status(server_id="s", state="finished", server_round=1, num_rounds=1, num_clients=1)


def test_the_client_loop_runs_over_a_transport_with_only_the_abstract_methods() -> None:
    feed = Feed([])
    loop = ClientLoop(Adder(2.0), feed, "a", join_timeout=5, hello_interval=0.01)
    feed.events.extend(Event("message", message=m, key=k) for k, m in [
        ("task/a", Welcome(client_id="a", server_id="s", server_round=0, instance=loop.instance)),
        ("task/a", _fit(1)),
        ("task/a", _finished()),  # is_status_key's default: any key is the status key
    ])
    assert loop.run() == 1
    assert feed.hellos and {(h.lane, h.lane_token) for h in feed.hellos} == {("", "")}
    [reply] = feed.replies  # reply_buffer's default: built in memory of its own
    assert reply.status == "ok"
    np.testing.assert_allclose(reply.results["global"].arrays["w"], 2.0)


class Keyed(Feed):
    def is_status_key(self, key: str) -> bool:
        return key == "status"


def test_the_client_loop_asks_the_transport_which_key_is_the_status_key() -> None:
    feed = Keyed([])
    loop = ClientLoop(Adder(2.0), feed, "a", join_timeout=5, hello_interval=0.01)
    feed.events.extend(Event("message", message=m, key=k) for k, m in [
        ("task/a", Welcome(client_id="a", server_id="s", server_round=0, instance=loop.instance)),
        ("task/a", _finished()),  # forged: only the server publishes on the status key
        ("task/a", _fit(1)),
        ("status", _finished()),
    ])
    assert loop.run() == 1
    assert loop.rejections == {"wrong_key": 1}


def _alive(keys: Keys, cid: str, kind: zenoh.SampleKind) -> Any:
    return SimpleNamespace(key_expr=keys.alive(cid), kind=kind)


def test_the_zenoh_server_forgets_a_departed_clients_lane_with_its_claim() -> None:
    keys = Keys("f")
    t = object.__new__(ZenohServerTransport)  # its bookkeeping only, no zenoh session
    t.keys, t.inbox, t._claims = keys, Inbox(), InstanceClaims()
    t.lane, t._lanes = SimpleNamespace(id="kcfed-lane-1-0123456789abcdef"), _Lanes(copy=True)
    t.chunks, t.routes = Reassembler(1 << 20), {"c1": "ab" * 16}
    t._on_alive(_alive(keys, "c1", zenoh.SampleKind.PUT))
    t.chunks.feed(keys.reply("c1"), split(b"x" * 5000, 1000)[0])  # a reply on its way
    assert t._claims.claim("c1", "1111aaaa1111aaaa")
    t._lanes.expected["c1"] = "kcfed-lane-2-0123456789abcdef"  # as its hello's probe set it
    t._lanes.expected["c2"] = "kcfed-lane-3-0123456789abcdef"
    assert t.lane_for("c1") == t.lane.id
    assert not t._claims.claim("c1", "2222bbbb2222bbbb")  # c1 is connected from another process
    t._on_alive(_alive(keys, "c1", zenoh.SampleKind.DELETE))
    assert t.lane_for("c1") == "" and t.lane_for("c2") == t.lane.id
    assert t.chunks.pending() == 0  # and the part of its reply that came, and its route
    assert t.routes == {}
    assert t._claims.claim("c1", "2222bbbb2222bbbb")
    assert [(e.kind, e.client_id) for e in iter(lambda: t.inbox.get(0), None)] == [
        ("joined", "c1"), ("left", "c1")]
