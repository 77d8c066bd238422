"""A deterministic Flower ClientApp written with Flower's Message API (``@app.train``,
``@app.evaluate``, ``@app.query``), as a Flower 1.42 user writes it; loaded by ``--app``.

Linear regression by a few local gradient steps; the learning rate decays with the number of
rounds this node has trained, counted in ``context.state`` (so a run depends on the state being
kept across rounds). The partition is ``context.node_config["partition-id"]``.
"""

from __future__ import annotations

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

DIM = 4
STEPS = 3


def partition(pid: int) -> tuple[np.ndarray, np.ndarray]:
    """Partition ``pid``'s data (``x``, ``y``); partitions differ in size and in bias."""
    rng = np.random.default_rng(200 + pid)
    x = rng.normal(size=(15 + 6 * pid, DIM))
    y = x @ (np.arange(DIM, dtype=np.float64) / DIM) + 0.1 * rng.normal(size=len(x)) + 0.4 * pid
    return x, y


def local_train(w: np.ndarray, b: np.ndarray, pid: int, done: int
                ) -> tuple[np.ndarray, np.ndarray, int, float]:
    """``STEPS`` gradient steps at ``0.1 / (1 + done)``: new ``w``, ``b``, examples, loss."""
    x, y = partition(pid)
    lr = 0.1 / (1 + done)
    for _ in range(STEPS):
        err = x @ w + b[0] - y
        w = w - lr * (x.T @ err / len(y))
        b = b - lr * np.array([err.mean()])
    return w, b, len(y), float(np.mean(err ** 2))


def initial_model() -> dict[str, np.ndarray]:
    return {"linear.weight": np.zeros(DIM), "linear.bias": np.zeros(1)}


app = ClientApp()


def _done(context: Context) -> int:
    progress = context.state.config_records.get("progress")
    return int(str(progress["rounds"])) if progress is not None else 0


@app.query()
def query(msg: Message, context: Context) -> Message:
    arrays = ArrayRecord({k: Array(v) for k, v in initial_model().items()})
    return Message(RecordDict({"arrays": arrays}), reply_to=msg)


@app.train()
def train(msg: Message, context: Context) -> Message:
    arrays = msg.content.array_records["arrays"]
    w, b = arrays["linear.weight"].numpy(), arrays["linear.bias"].numpy()
    pid = int(str(context.node_config["partition-id"]))
    done = _done(context)
    w, b, n, loss = local_train(w, b, pid, done)
    context.state["progress"] = ConfigRecord({"rounds": done + 1})
    server_round = int(str(msg.content.config_records["config"]["server-round"]))
    metrics = MetricRecord({"train_loss": loss, "num-examples": n, "server-round": server_round,
                            "rounds-trained": done + 1})
    content = RecordDict({"arrays": ArrayRecord({"linear.weight": Array(w),
                                                     "linear.bias": Array(b)}),
                          "metrics": metrics})
    return Message(content, reply_to=msg)


@app.evaluate()
def evaluate(msg: Message, context: Context) -> Message:
    arrays = msg.content.array_records["arrays"]
    w, b = arrays["linear.weight"].numpy(), arrays["linear.bias"].numpy()
    x, y = partition(int(str(context.node_config["partition-id"])))
    mse = float(np.mean((x @ w + b[0] - y) ** 2))
    metrics = MetricRecord({"eval_loss": mse, "eval_acc": 1.0 / (1.0 + mse),
                            "num-examples": len(y)})
    return Message(RecordDict({"metrics": metrics}), reply_to=msg)


def fedavg_reference(rounds: int, pids: list[int]) -> dict[str, np.ndarray]:
    """The global model after ``rounds`` of FedAvg over partitions ``pids``, by hand: each round
    the example-weighted mean of every node's ``local_train`` from the same global model."""
    w, b = np.zeros(DIM), np.zeros(1)
    for r in range(rounds):
        outs = [local_train(w, b, pid, r) for pid in pids]
        total = sum(n for _, _, n, _ in outs)
        w = np.sum([n * wi for wi, _, n, _ in outs], axis=0) / total
        b = np.sum([n * bi for _, bi, n, _ in outs], axis=0) / total
    return {"linear.weight": w, "linear.bias": b}
