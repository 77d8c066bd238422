"""Two processes with one client id: the second is refused (``duplicate_id``), the first carries on;
a restarted client and a restarted server are not refused."""

from __future__ import annotations

import logging
import signal
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import read_metrics

from kcfed.client import NumPyClient, handle_task
from kcfed.client.runtime import ClientLoop, RefusedError
from kcfed.launch import Federation
from kcfed.protocol import decode, encode
from kcfed.protocol.messages import (
    DUPLICATE_ID,
    ErrorMsg,
    Hello,
    InstanceClaims,
    Status,
    Task,
    Welcome,
)
from kcfed.protocol.transport import ClientTransport, Event
from kcfed.server import FedAvg, MemoryTransport, RoundEngine

I1, I2, I3 = "1111aaaa1111aaaa", "2222bbbb2222bbbb", "3333cccc3333cccc"


class Adder(NumPyClient):
    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32)}

    def fit(self, parameters, config):
        return {k: v + 1.0 for k, v in parameters.items()}, 10, {}

    def evaluate(self, parameters, config):
        return 0.5, 10, {}


class Spy(MemoryTransport):
    """Keeps every message the server sent, decoded."""

    def __init__(self) -> None:
        super().__init__()
        self.messages: list[tuple[str, Any]] = []

    def send(self, client_id: str, frame: bytes | bytearray) -> None:
        self.messages.append((client_id, decode(bytes(frame))))
        super().send(client_id, frame)

    def of(self, kind: type) -> list[Any]:
        return [m for _, m in self.messages if isinstance(m, kind)]


def _engine(t: MemoryTransport, **kw: Any) -> RoundEngine:
    kw.setdefault("num_rounds", 2)
    return RoundEngine(FedAvg(evaluate_every=0), t, min_clients=1, round_timeout=2,
                       join_timeout=2, **kw)


def test_claims_keep_the_first_instance_while_the_id_is_connected() -> None:
    c = InstanceClaims()
    c.joined("a")
    assert c.claim("a", I1) and c.claim("a", I1)  # its repeated hellos
    assert not c.claim("a", I2)  # another process while a is connected
    assert c.claim("a", "")  # no instance: never refused
    assert c.owner["a"] == I1
    c.left("a")
    assert c.claim("a", I2)  # a restart: the old token went away
    c.joined("a")
    assert not c.claim("a", I1)
    c2 = InstanceClaims()  # not connected yet (token not seen): the latest hello holds it
    assert c2.claim("b", I1) and c2.claim("b", I2) and c2.owner["b"] == I2


def test_the_engine_refuses_a_second_instance_once_and_keeps_the_first(
        caplog: pytest.LogCaptureFixture) -> None:
    t = Spy()
    t.add_client("a", lambda task: handle_task(Adder(), task, "a"), instance=I1)
    for _ in range(3):  # the refused process repeats its hello until it hears the refusal
        t.inject("a", encode(Hello(client_id="a", instance=I2)))
    eng = _engine(t)
    with caplog.at_level(logging.WARNING, logger="kcfed.server.engine"):
        models = eng.run()
    np.testing.assert_allclose(models["global"]["w"], 2.0)  # a's two fits
    assert eng.fits_ok == 2 and eng.failures == {}
    errors = t.of(ErrorMsg)
    assert len(errors) == 3
    assert {(e.client_id, e.code, e.instance) for e in errors} == {("a", DUPLICATE_ID, I2)}
    assert "another process" in errors[0].message
    assert [w.instance for w in t.of(Welcome)] == [I1]  # no welcome for the second
    assert eng.rejections[DUPLICATE_ID] == 1
    warned = [r for r in caplog.records if DUPLICATE_ID in r.getMessage()]
    assert len(warned) == 1 and "id a" in warned[0].getMessage()


def test_a_restarted_client_and_a_reconnecting_one_are_welcomed() -> None:
    t = Spy()
    t.add_client("a", lambda task: handle_task(Adder(), task, "a"), instance=I1)
    eng = _engine(t)
    eng.pump(0.05)
    t.inject("a", encode(Hello(client_id="a", instance=I1)))  # the same process, again
    t.remove_client("a")  # it exits: its token goes away
    t.add_client("a", lambda task: handle_task(Adder(), task, "a"), instance=I3)  # restarted
    eng.pump(0.05)
    assert [w.instance for w in t.of(Welcome)] == [I1, I1, I3]
    assert t.of(ErrorMsg) == [] and eng.ready == ["a"]
    # a restarted server knows no instance: the client that reconnects is welcomed
    t2 = Spy()
    t2.add_client("a", lambda task: handle_task(Adder(), task, "a"), instance=I3)
    eng2 = _engine(t2, num_rounds=1)
    eng2.run()
    assert [w.instance for w in t2.of(Welcome)] == [I3] and t2.of(ErrorMsg) == []
    assert eng2.fits_ok == 1


class Feed(ClientTransport):
    """A client transport fed by hand: what the server would send, in order."""

    def __init__(self, messages: list[Any]) -> None:
        self.events = deque(Event("message", message=m, key="task") for m in messages)
        self.hellos: list[Hello] = []
        self.replies: list[bytes] = []

    def next_event(self, timeout: float) -> Event | None:
        return self.events.popleft() if self.events else None

    def send_hello(self, frame: bytes | bytearray) -> None:
        self.hellos.append(decode(bytes(frame)))

    def send_reply(self, frame: bytes | bytearray | memoryview) -> None:
        self.replies.append(bytes(frame))

    def close(self) -> None:
        pass


class Counting(Adder):
    def __init__(self) -> None:
        self.fits = 0

    def fit(self, parameters, config):
        self.fits += 1
        return super().fit(parameters, config)


def _task(n: int) -> Task:
    return Task(task_id=f"t{n}", server_round=n, op="fit", timeout_s=60,
                models={"global": {"w": np.zeros(4, np.float32)}})


def test_a_client_ignores_the_other_process_messages_and_stops_on_its_own_refusal() -> None:
    client = Counting()
    feed = Feed([])
    loop = ClientLoop(client, feed, "a", join_timeout=5, hello_interval=0.01)
    other = "9999eeee9999eeee"
    feed.events.extend(Event("message", message=m, key="task") for m in [
        Welcome(client_id="a", server_id="s", server_round=0, instance=other),  # not ours
        _task(1),  # sent to the other process: we were never welcomed
        ErrorMsg(client_id="a", code=DUPLICATE_ID, instance=other),  # the other one's
        ErrorMsg(client_id="a", code=DUPLICATE_ID, instance=loop.instance, message="taken"),
    ])
    with pytest.raises(RefusedError) as info:
        loop.run()
    assert info.value.code == DUPLICATE_ID
    assert str(info.value) == "the server refused client 'a' (duplicate_id): taken"
    assert client.fits == 0 and feed.replies == [] and not loop.welcomed
    assert loop.rejections["not_welcomed"] == 1
    assert feed.hellos and {h.instance for h in feed.hellos} == {loop.instance}
    assert len(loop.instance) == 16


def test_a_welcomed_client_runs_tasks_and_is_not_stopped_by_another_refusal() -> None:
    client = Counting()
    feed = Feed([])
    loop = ClientLoop(client, feed, "a", join_timeout=5, hello_interval=0.01)
    feed.events.extend(Event("message", message=m, key="task") for m in [
        Welcome(client_id="a", server_id="s", server_round=0, instance=loop.instance),
        _task(1),
        ErrorMsg(client_id="a", code=DUPLICATE_ID, instance="9999eeee9999eeee"),
        _task(2),
        Status(server_id="s", state="finished", server_round=2, num_rounds=2, num_clients=1),
    ])
    assert loop.run() == 2
    assert client.fits == 2 and len(feed.replies) == 2


GATED_APP = '''
import os
import time

import numpy as np

from kcfed.client import NumPyClient


class Gated(NumPyClient):
    """Its first fit waits (bounded) until the test creates the gate file."""

    def __init__(self, gate: str, size: int) -> None:
        self.gate, self.size = gate, int(size)

    def get_parameters(self, config):
        return {"w": np.zeros(self.size, np.float32)}

    def fit(self, parameters, config):
        open(self.gate + ".entered", "w").close()
        deadline = time.monotonic() + 120
        while not os.path.exists(self.gate) and time.monotonic() < deadline:
            time.sleep(0.05)
        return {"w": parameters["w"] + 1}, 10, {"train_loss": 0.5}

    def evaluate(self, parameters, config):
        return 0.5, 10, {"accuracy": 0.9}


def make(gate: str, size: int = 2_000_000) -> Gated:
    return Gated(gate, size)
'''


def _wait_for(path: Path, proc: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.alive(), proc.output()
        assert time.monotonic() < deadline, f"{path.name} not seen within {timeout} s"
        time.sleep(0.05)


def _client_args(fed: Federation, cid: str, gate: Path) -> list[str]:
    return ["-m", "kcfed.client.cli", "--id", cid, "--connect", fed.endpoint,
            "--federation", fed.federation, "--join-timeout", "60",
            "--app", "gated_app:make", "--app-arg", f"gate={gate}"]


@pytest.mark.slow
def test_two_real_clients_with_one_id(fed: Federation, tmp_path: Path) -> None:
    """8 MB models, so the first client's replies go by its same-host lane: the second
    process's hello (offering its own lane) must not move it."""
    (fed.workdir / "gated_app.py").write_text(GATED_APP)
    gate = tmp_path / "gate"
    state = tmp_path / "state"
    fed.start_server(rounds=2, min_clients=1, state=state, round_timeout=120, join_timeout=60)
    first = fed.spawn("first", _client_args(fed, "dup", gate))
    _wait_for(Path(f"{gate}.entered"), first, 90)  # welcomed, inside its round-1 fit
    second = fed.spawn("second", _client_args(fed, "dup", gate))
    rc = second.wait(90)
    out = second.output()
    assert rc == 1, out
    errors = [x for x in out.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and DUPLICATE_ID in errors[0] and "'dup'" in errors[0], out
    assert "Traceback" not in out
    gate.write_text("")  # the first client's fit may finish now
    fed.wait_server(timeout=120)
    assert first.wait(60) == 0, first.output()
    assert "error" not in first.output().lower()
    server_log = fed.server.output() if fed.server else ""
    refusals = [x for x in server_log.splitlines() if "refused a second client with id dup" in x]
    assert len(refusals) == 1, server_log
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2]
    assert all(set(r["fit_clients"]) == {"dup"} and r["failures"] == {} for r in rounds)
    assert rounds[0]["lane_replies"] == 1  # its reply came by its own lane
    assert rounds[0]["rejections"].get(DUPLICATE_ID) == 1


@pytest.mark.slow
def test_a_client_restarted_after_a_kill_is_welcomed(fed: Federation, tmp_path: Path) -> None:
    (fed.workdir / "gated_app.py").write_text(GATED_APP)
    gate = tmp_path / "gate"
    state = tmp_path / "state"
    fed.start_server(rounds=2, min_clients=1, state=state, round_timeout=120, join_timeout=60)
    first = fed.spawn("first", [*_client_args(fed, "c", gate), "--app-arg", "size=1000"])
    _wait_for(Path(f"{gate}.entered"), first, 90)
    first.signal(signal.SIGKILL)  # its token goes away with its session
    first.wait(30)
    gate.write_text("")
    again = fed.spawn("again", [*_client_args(fed, "c", gate), "--app-arg", "size=1000"])
    fed.wait_server(timeout=120)
    assert again.wait(60) == 0, again.output()
    server_log = fed.server.output() if fed.server else ""
    assert DUPLICATE_ID not in server_log, server_log
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert rounds[0]["failures"] == {"disconnected": 1}
    assert set(rounds[-1]["fit_clients"]) == {"c"}


class Timed(Feed):
    """A feed whose events come after a pause each, ``(seconds, message)``, on a clock of its
    own (``now``: the client loop's ``time.monotonic`` in the test below)."""

    def __init__(self, timed: list[tuple[float, Any]]) -> None:
        super().__init__([])
        self.timed = deque(timed)
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def next_event(self, timeout: float) -> Event | None:
        if not self.timed:
            return None
        pause, msg = self.timed.popleft()
        self.now += pause
        return Event("message", message=msg, key="status")


def _waiting(server: str = "s") -> Status:
    return Status(server_id=server, state="waiting", server_round=3, num_rounds=5, num_clients=1)


def test_a_welcomed_client_says_hello_again_when_its_server_waits_for_clients(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """If the server lost this client (its token went and came back unseen here), the server
    waits for clients while this one waits for tasks; a hello on the server's ``waiting`` makes
    it ready again. At most one a hello interval, and only for the server that welcomed it."""
    import types

    from kcfed.client import runtime

    client = Counting()
    feed = Timed([(0.0, None), (1.5, _waiting()), (0.0, _waiting()), (1.5, _waiting("other")),
                  (1.5, _waiting()), (0.0, _task(4)),
                  (0.0, Status(server_id="s", state="finished", server_round=5, num_rounds=5,
                               num_clients=1))])
    monkeypatch.setattr(runtime, "time", types.SimpleNamespace(monotonic=feed.monotonic))
    loop = ClientLoop(client, feed, "a", join_timeout=5, hello_interval=1.0)
    feed.timed[0] = (0.0, Welcome(client_id="a", server_id="s", server_round=3,
                                  instance=loop.instance))
    assert loop.run() == 1
    assert len(feed.hellos) == 3, feed.hellos  # the first, then one per waiting of its server
    assert {h.instance for h in feed.hellos} == {loop.instance}
    assert client.fits == 1
