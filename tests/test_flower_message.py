"""A Flower ClientApp written with the Message API (``@app.train``/``@app.evaluate``/``@app.query``)
over kcfed (:mod:`kcfed.flower.client`).

The fast tests drive the adapter directly, and kcfed's round engine over the in-memory transport;
the slow one runs a ``kcfed-server`` and one ``kcfed-client --app`` process per node over zenoh
on loopback. The app (``tests/flower_msg_app.py``) is deterministic, so the final global model
is checked against FedAvg computed by hand from its updates.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

flwr = pytest.importorskip("flwr")

import flower_msg_app  # noqa: E402
from flwr.app import (  # noqa: E402
    Array,
    ArrayRecord,
    ConfigRecord,
    Context,
    Message,
    MetricRecord,
    RecordDict,
)
from flwr.clientapp import ClientApp  # noqa: E402

from kcfed.client import handle_task  # noqa: E402
from kcfed.flower.client import build_flower_client  # noqa: E402
from kcfed.flower.convert import FlowerError  # noqa: E402
from kcfed.flower.server import load_flower_strategy  # noqa: E402
from kcfed.server import MemoryTransport, RoundEngine  # noqa: E402
from kcfed.server.strategy import FedAvg  # noqa: E402

ROUNDS = 3
PIDS = [0, 1]
PARAMS = {"0000": np.arange(4, dtype=np.float64), "0001": np.array([0.5])}


def _reply(msg: Message, **records: Any) -> Message:
    return Message(RecordDict(records), reply_to=msg)


def _arrays(**arrays: np.ndarray) -> ArrayRecord:
    return ArrayRecord({k: Array(np.asarray(v)) for k, v in arrays.items()})


def recording_app(seen: list[tuple[str, Message, Context]]) -> ClientApp:
    """A Message-API app that records what it is given and answers as Flower's templates do."""
    app = ClientApp()

    @app.query()
    def query(msg: Message, context: Context) -> Message:
        return _reply(msg, arrays=_arrays(w=np.zeros(4), b=np.zeros(1)))

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        seen.append(("train", msg, context))
        got = msg.content.array_records["arrays"]
        calls = int(str(context.state.config_records.get("calls", {"n": 0})["n"]))
        context.state["calls"] = ConfigRecord({"n": calls + 1})
        return _reply(msg, arrays=_arrays(w=got["w"].numpy() + 1, b=got["b"].numpy() * 2),
                      metrics=MetricRecord({"num-examples": 12, "train_loss": 0.25,
                                            "calls": calls + 1}))

    @app.evaluate()
    def evaluate(msg: Message, context: Context) -> Message:
        seen.append(("evaluate", msg, context))
        return _reply(msg, metrics=MetricRecord({"num-examples": 7, "eval_loss": 0.5,
                                                 "eval_acc": 0.75}))

    return app


def test_a_fit_is_a_train_message_with_arrays_and_config_and_its_reply_comes_back() -> None:
    seen: list[tuple[str, Message, Context]] = []
    client = build_flower_client(recording_app(seen), "c0", None, {"partition-id": 3})
    new, n, metrics = client.fit(PARAMS, {"server_round": 2, "lr": 0.1, "flwr-bytes:k": "AP8="})
    kind, msg, _ = seen[0]
    assert kind == "train" and msg.metadata.message_type == "train"
    assert set(msg.content.keys()) == {"arrays", "config"}
    arrays = msg.content.array_records["arrays"]
    assert list(arrays.keys()) == ["w", "b"]  # the app's own names, in kcfed's order
    np.testing.assert_array_equal(arrays["w"].numpy(), PARAMS["0000"])
    config = dict(msg.content["config"])
    assert config == {"server_round": 2, "server-round": 2, "lr": 0.1, "k": b"\x00\xff"}
    assert list(new) == ["0000", "0001"]  # back under the names they came with
    np.testing.assert_array_equal(new["0000"], PARAMS["0000"] + 1)
    np.testing.assert_array_equal(new["0001"], PARAMS["0001"] * 2)
    assert n == 12
    assert metrics == {"train_loss": 0.25, "calls": 1}


def test_an_evaluate_is_an_evaluate_message_and_its_loss_is_eval_loss() -> None:
    seen: list[tuple[str, Message, Context]] = []
    client = build_flower_client(recording_app(seen), "c0", None, {})
    loss, n, metrics = client.evaluate(PARAMS, {"server_round": 1})
    kind, msg, _ = seen[0]
    assert kind == "evaluate" and msg.metadata.message_type == "evaluate"
    assert msg.content["config"]["server-round"] == 1
    assert (loss, n, metrics) == (0.5, 7, {"eval_acc": 0.75})


def test_arrays_not_named_by_position_reach_the_app_as_they_are() -> None:
    seen: list[tuple[str, Message, Context]] = []
    client = build_flower_client(recording_app(seen), "c0", None, {})
    new, _, _ = client.fit({"w": np.ones(4), "b": np.ones(1)}, {})
    assert list(seen[0][1].content.array_records["arrays"].keys()) == ["w", "b"]
    np.testing.assert_array_equal(new["w"], np.full(4, 2.0))


def test_the_initial_model_is_the_apps_query_reply_by_position() -> None:
    client = build_flower_client(recording_app([]), "c0", None, {})
    got = client.get_parameters({})
    assert list(got) == ["0000", "0001"]
    assert [a.shape for a in got.values()] == [(4,), (1,)]


def test_the_context_is_flowers_with_node_config_and_state_kept_across_calls(tmp_path) -> None:
    seen: list[tuple[str, Message, Context]] = []
    client = build_flower_client(recording_app(seen), "c0", tmp_path, {"partition-id": 1})
    _, _, first = client.fit(PARAMS, {"server_round": 1})
    _, _, second = client.fit(PARAMS, {"server_round": 2})
    assert (first["calls"], second["calls"]) == (1, 2)
    context = seen[1][2]
    assert isinstance(context, flwr.common.Context)
    assert context is seen[0][2]
    assert context.node_config == {"partition-id": 1, "data-path": str(tmp_path)}
    assert context.state["calls"]["n"] == 2


def _bad_app(train_content: Any = None, evaluate_content: Any = None) -> ClientApp:
    app = ClientApp()

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        return _reply(msg, **train_content(msg))

    @app.evaluate()
    def evaluate(msg: Message, context: Context) -> Message:
        return _reply(msg, **evaluate_content(msg))

    return app


GOOD_METRICS = MetricRecord({"num-examples": 5})


@pytest.mark.parametrize(("content", "message"), [
    (lambda m: {"metrics": GOOD_METRICS}, r'replied without "arrays" \(an ArrayRecord\); its'
                                          r" content holds 'metrics' \(MetricRecord\)"),
    (lambda m: {"arrays": _arrays(x=np.zeros(4), y=np.zeros(1)), "metrics": GOOD_METRICS},
     r"\"arrays\" named \['x', 'y'\], it was given \['0000', '0001'\]"),
    (lambda m: {"arrays": _arrays(**{"0000": np.zeros(3), "0001": np.zeros(1)}),
                "metrics": GOOD_METRICS},
     r"array '0000' of shape \(3,\), it was given \(4,\)"),
    (lambda m: {"arrays": m.content["arrays"], "metrics": MetricRecord({"loss": 1.0})},
     r'"metrics" without "num-examples" .* it has \[\'loss\'\]'),
    (lambda m: {"arrays": m.content["arrays"]},
     r'replied without "metrics" \(an MetricRecord\)'),
    (lambda m: {"arrays": m.content["arrays"], "metrics": MetricRecord({"num-examples": 0})},
     r'"num-examples" 0; it is a whole number > 0'),
])
def test_a_train_reply_with_the_wrong_content_is_one_line_naming_it(content, message) -> None:
    client = build_flower_client(_bad_app(train_content=content), "c0", None, {})
    with pytest.raises(FlowerError, match=message) as err:
        client.fit(PARAMS, {})
    assert "\n" not in str(err.value)
    assert str(err.value).startswith("ClientApp (train)")


@pytest.mark.parametrize(("content", "message"), [
    (lambda m: {"metrics": MetricRecord({"eval_loss": 1.0})}, r'without "num-examples"'),
    (lambda m: {"metrics": MetricRecord({"num-examples": 3, "accuracy": 0.5})},
     r"without a loss \(one of eval_loss, loss, .*\); it has \['accuracy'\]"),
])
def test_an_evaluate_reply_with_the_wrong_content_is_one_line_naming_it(content, message):
    client = build_flower_client(_bad_app(evaluate_content=content), "c0", None, {})
    with pytest.raises(FlowerError, match=message) as err:
        client.evaluate(PARAMS, {})
    assert "\n" not in str(err.value)


def test_reply_arrays_in_another_order_come_back_by_name() -> None:
    def content(m: Message) -> dict[str, Any]:
        return {"arrays": _arrays(**{"0001": np.full(1, 9.0), "0000": np.full(4, 8.0)}),
                "metrics": GOOD_METRICS}

    new, n, _ = build_flower_client(_bad_app(train_content=content), "c0", None, {}).fit(
        PARAMS, {})
    assert list(new) == ["0000", "0001"] and n == 5
    np.testing.assert_array_equal(new["0000"], np.full(4, 8.0))
    np.testing.assert_array_equal(new["0001"], np.full(1, 9.0))


def test_without_a_query_the_initial_model_is_asked_for_in_one_line() -> None:
    client = build_flower_client(_bad_app(), "c0", None, {})
    with pytest.raises(FlowerError, match=r"no @app\.query\(\): kcfed's server takes the initial"):
        client.get_parameters({})


def _handler(client: Any, cid: str) -> Any:
    return lambda task: handle_task(client, task, cid)


def _engine(target: Any, strategy: Any, rounds: int = ROUNDS) -> tuple[RoundEngine, list]:
    records: list[dict] = []
    t = MemoryTransport()
    for pid in PIDS:
        cid = f"c{pid}"
        client = build_flower_client(target, cid, None, {"partition-id": pid})
        t.add_client(cid, _handler(client, cid))
    engine = RoundEngine(strategy, t, num_rounds=rounds, min_clients=len(PIDS),
                         round_timeout=10, join_timeout=10, on_record=records.append)
    return engine, records


def test_an_exception_in_the_apps_train_is_a_failed_fit_with_its_message(caplog) -> None:
    app = ClientApp()

    @app.query()
    def query(msg: Message, context: Context) -> Message:
        return _reply(msg, arrays=_arrays(w=np.zeros(2)))

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        raise RuntimeError("the sensor folder is empty")

    engine, _ = _engine(app, FedAvg(), rounds=1)
    engine.run()
    reason = engine.no_fit_reason()
    assert reason is not None and "RuntimeError: the sensor folder is empty" in reason


def test_a_wrong_reply_reaches_the_server_as_its_one_line() -> None:
    app = _bad_app(train_content=lambda m: {"metrics": GOOD_METRICS})

    @app.query()
    def query(msg: Message, context: Context) -> Message:
        return _reply(msg, arrays=_arrays(w=np.zeros(2)))

    engine, _ = _engine(app, FedAvg(), rounds=1)
    engine.run()
    reason = engine.no_fit_reason()
    assert reason is not None and 'ClientApp (train) replied without "arrays"' in reason


def _global(models: dict[str, Any]) -> list[np.ndarray]:
    arrays = models["global"]
    return [arrays[k] for k in sorted(arrays)]


def _want() -> list[np.ndarray]:
    ref = flower_msg_app.fedavg_reference(ROUNDS, PIDS)
    return [ref["linear.weight"], ref["linear.bias"]]


def assert_same(got: list[np.ndarray], want: list[np.ndarray]) -> None:
    assert [a.shape for a in got] == [a.shape for a in want]
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert np.abs(want[0]).max() > 0.1  # the model moved from its zeros


@pytest.mark.parametrize("spec", ["fedavg", "flwr:FedAvg"])
def test_the_engine_runs_a_message_api_app_to_fedavg_by_hand(spec: str) -> None:
    strategy = FedAvg() if spec == "fedavg" else load_flower_strategy(spec, {})
    engine, records = _engine(flower_msg_app.app, strategy)
    assert_same(_global(engine.run()), _want())
    fits = [r for r in records if r.get("event") == "round"]
    assert len(fits) == ROUNDS


def test_the_hand_computed_reference_depends_on_the_state_kept() -> None:
    """The reference differs from one where no node's round count is kept (lr never decays)."""
    w, b = np.zeros(flower_msg_app.DIM), np.zeros(1)
    for _ in range(ROUNDS):
        outs = [flower_msg_app.local_train(w, b, pid, 0) for pid in PIDS]
        total = sum(o[2] for o in outs)
        w = np.sum([o[2] * o[0] for o in outs], axis=0) / total
    assert np.abs(w - _want()[0]).max() > 1e-3


# ---------------------------------------------------------- over zenoh, one process per node

@pytest.mark.slow
@pytest.mark.parametrize("spec", ["fedavg", "flwr:FedAvg"])
def test_over_zenoh_message_api_clients_end_at_fedavg_by_hand(fed, spec: str) -> None:
    state = fed.workdir / "state"
    fed.start_server(strategy=spec, rounds=ROUNDS, min_clients=len(PIDS), state=state,
                     round_timeout=60, join_timeout=60)
    for pid in PIDS:
        fed.start_client(f"c{pid}", app="flower_msg_app:app",
                         extra=["--app-arg", f"partition-id={pid}"])
    fed.wait_server(timeout=180)
    assert all(code == 0 for code in fed.wait_clients(timeout=60).values())
    with np.load(state / "global_model.npz") as z:
        got = [z[k] for k in sorted(z.files) if k.startswith("global/")]
    assert_same(got, _want())
    for pid in PIDS:
        assert "Traceback" not in fed.procs[f"c{pid}"].output()
