"""Clustering probes evaluate on the training split; the test split is not read before training.

The probes (ClusteredFedAvg's IFCA assignment, KCFed's SCM) choose clusters before any training,
so they must not see test data. Unit tests check what each strategy asks for; a federation of
real fault-diagnosis clients, whose datasets record every read of their arrays, checks what the
clients read and when (in-memory transport, no network).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import kcfed.client.fault as fault
from kcfed.client.fault import FaultDiagnosisClient
from kcfed.client.runtime import handle_task
from kcfed.data import write_synthetic_factory
from kcfed.errors import StrategyError
from kcfed.protocol import Reply, Task
from kcfed.server import MemoryTransport, RoundEngine
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.strategy import ClusteredFedAvg, KCFed, check_strategy_args
from kcfed.server.strategy.clustered import random_like

torch.set_num_threads(1)

SPLITS = ("train", "test", "all")
W = {"w": np.zeros(2, np.float32)}


# -- what the strategies ask for ------------------------------------------------------------


def _ifca(**kw: Any) -> ClusteredFedAvg:
    return ClusteredFedAvg(initial_models={"a": W, "b": W}, **kw)


def _kcfed(**kw: Any) -> KCFed:
    return KCFed(base_models={"P2": W, "G2": W}, **kw)


@pytest.mark.parametrize(("make", "purpose"), [(_ifca, "assign"), (_kcfed, "scm")])
def test_probes_ask_for_the_training_split_by_default(make: Callable[..., Any],
                                                      purpose: str) -> None:
    (probe,) = make().configure_assign(1, ["x", "y"])
    assert probe.op == "evaluate" and probe.client_ids == ("x", "y")
    assert probe.config == {"server_round": 1, "split": "train", "purpose": purpose}


@pytest.mark.parametrize("split", SPLITS)
def test_the_probe_split_is_chosen_by_a_strategy_argument(split: str) -> None:
    (ifca,) = _ifca(probe_split=split).configure_assign(3, ["x"])
    (scm,) = _kcfed(scm_split=split).configure_assign(3, ["x"])
    assert ifca.config["split"] == split and scm.config["split"] == split
    assert _kcfed(scm_split=split).scm_split == split


def test_a_newcomers_scm_probe_names_the_split_too() -> None:
    s = _kcfed()
    s.assignment = {"x": "P2"}  # x was clustered in an earlier round
    (probe,) = s.configure_assign(2, ["x", "late"])
    assert probe.client_ids == ("late",) and probe.config["split"] == "train"


def test_evaluation_rounds_leave_the_split_to_the_client() -> None:
    s = ClusteredFedAvg(initial_models={"a": W}, assignment={"x": "a"})
    (ev,) = s.configure_evaluate(1, ["x"])
    assert "split" not in ev.config and "purpose" not in ev.config


def test_a_bad_probe_split_is_refused_naming_the_argument() -> None:
    with pytest.raises(ValueError, match=r"^probe_split must be one of train, test, all, got 'x'"):
        _ifca(probe_split="x")
    with pytest.raises(ValueError, match=r"^scm_split must be one of train, test, all, got 'x'"):
        _kcfed(scm_split="x")
    # the server CLI checks strategy arguments against the constructor's annotations first
    for cls, arg in ((ClusteredFedAvg, "probe_split"), (KCFed, "scm_split")):
        assert check_strategy_args(cls, {arg: "all"}) == {arg: "all"}
        with pytest.raises(StrategyError, match=f"argument {arg} must be one of 'train'"):
            check_strategy_args(cls, {arg: "validation"}, "s")


# -- what the clients read ------------------------------------------------------------------

_SPLIT_OF = {"x_train": "train", "y_train": "train", "x_test": "test", "y_test": "test"}


class _RecordedDataset:
    """A client's dataset whose array reads are appended to ``log`` as ``("read", split)``."""

    def __init__(self, dataset: Any, log: list[tuple[Any, ...]]) -> None:
        self._dataset = dataset
        self._log = log

    def __getattr__(self, name: str) -> Any:
        if name in _SPLIT_OF:
            self._log.append(("read", _SPLIT_OF[name]))
        return getattr(self._dataset, name)


@pytest.fixture
def log(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Any, ...]]:
    """The shared event log; every local training step of a client is in it as ``("train",)``."""
    events: list[tuple[Any, ...]] = []
    train = fault.train_epochs

    def recorded(*args: Any, **kwargs: Any) -> None:
        events.append(("train",))
        train(*args, **kwargs)

    monkeypatch.setattr(fault, "train_epochs", recorded)
    return events


def _clients(tmp_path: Path, log: list[tuple[Any, ...]]) -> dict[str, FaultDiagnosisClient]:
    out = {}
    for k, cid in enumerate(("site-a", "site-b")):
        folder = write_synthetic_factory(tmp_path / cid, runs_per_state=4, seed=k)
        c = FaultDiagnosisClient(folder, augment=2, seed=k, cache=False)
        c.dataset = _RecordedDataset(c.dataset, log)  # type: ignore[assignment]
        out[cid] = c
    return out


def _federate(strategy: Any, clients: dict[str, FaultDiagnosisClient],
              log: list[tuple[Any, ...]], rounds: int,
              registry: BaseModelRegistry | None = None) -> list[Reply]:
    t = MemoryTransport()
    replies: list[Reply] = []
    for cid, client in clients.items():
        def handler(task: Task, cid: str = cid, client: FaultDiagnosisClient = client) -> Reply:
            log.append(("task", task.op, task.config.get("purpose")))
            reply = handle_task(client, task, cid)
            replies.append(reply)
            return reply
        t.add_client(cid, handler)
    RoundEngine(strategy, t, num_rounds=rounds, min_clients=len(clients), round_timeout=120,
                join_timeout=10, registry=registry).run()
    return replies


def _reads_by_task(log: list[tuple[Any, ...]]) -> list[tuple[tuple[Any, ...], set[str]]]:
    """Each task in the log with the splits read while it ran."""
    out: list[tuple[tuple[Any, ...], set[str]]] = []
    for event in log:
        if event[0] == "task":
            out.append((event, set()))
        elif event[0] == "read" and out:
            out[-1][1].add(event[1])
    return out


def _check(log: list[tuple[Any, ...]], purpose: str, replies: list[Reply]) -> None:
    tasks = _reads_by_task(log)
    probes = [reads for (_, op, p), reads in tasks if op == "evaluate" and p == purpose]
    assert probes and all(reads == {"train"} for reads in probes), tasks
    # every evaluation in these runs is a probe, and each reports the split it used
    splits = [r.metrics.get("split") for rep in replies if rep.op == "evaluate"
              for r in rep.results.values()]
    assert splits and set(splits) == {"train"}
    # nothing reads the test split before the first local training step has run
    assert ("read", "test") in log, "the clients never read their test split"
    assert log.index(("train",)) < log.index(("read", "test")), log


def test_ifca_probes_read_only_training_data(tmp_path: Path, log: list) -> None:
    clients = _clients(tmp_path, log)
    strategy = ClusteredFedAvg(num_clusters=2, evaluate_every=0, local_epochs=1, seed=3)
    replies = _federate(strategy, clients, log, rounds=2)
    _check(log, "assign", replies)
    assert sum(1 for e in log if e[1:] == ("evaluate", "assign")) == 4  # 2 rounds x 2 clients
    assert set(strategy.assignment) == set(clients)


def test_kcfed_scm_probe_reads_only_training_data(tmp_path: Path, log: list) -> None:
    clients = _clients(tmp_path, log)
    template = next(iter(clients.values())).get_parameters({})
    reg = BaseModelRegistry(tmp_path / "registry")
    for k, name in enumerate(("P2", "G2")):
        reg.add(name, random_like(template, np.random.default_rng(k)), {"origin": "prior"})
    strategy = KCFed(kam=False, patience=5, local_epochs=1)
    replies = _federate(strategy, clients, log, rounds=1, registry=reg)
    _check(log, "scm", replies)
    assert set(strategy.assignment) == set(clients)
    assert {cid: sorted(row) for cid, row in strategy.acc.items()} == {
        cid: ["G2", "P2"] for cid in clients}


def test_evaluate_reads_the_split_it_is_asked_for(tmp_path: Path, log: list) -> None:
    c = _clients(tmp_path, log)["site-a"]
    p = c.get_parameters({})
    expected = {None: ["test"], "test": ["test"], "train": ["train"], "all": ["test", "train"]}
    for split, splits in expected.items():
        del log[:]
        config: dict[str, Any] = {"purpose": "scm"} if split is None else {"split": split}
        _, n, metrics = c.evaluate(p, config)
        assert sorted({e[1] for e in log}) == splits and metrics["split"] == (split or "test")
        ds = c.dataset
        assert n == sum(len(getattr(ds, f"y_{s}")) for s in splits)
    with pytest.raises(ValueError, match="config 'split' must be test, train or all"):
        c.evaluate(p, {"split": "validation"})
