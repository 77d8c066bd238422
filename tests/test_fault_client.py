"""kcfed.client.fault: the default fault-diagnosis client on a small synthetic factory folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from kcfed.client.api import check_evaluate_return, check_fit_return
from kcfed.client.fault import FaultDiagnosisClient, make_client
from kcfed.data import STATES, write_run_npz
from kcfed.errors import DataError
from kcfed.nn import load_model

torch.set_num_threads(1)


def _client(folder: Path, **kw: object) -> FaultDiagnosisClient:
    return make_client(str(folder), augment=4, **kw)  # type: ignore[arg-type]


def _zeros(params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.zeros_like(v) for k, v in params.items()}


def test_fit_improves_and_returns_valid(folder: Path) -> None:
    c = _client(folder)
    assert torch.get_num_threads() == 1
    assert c.best_accuracy is None and not c.best_model_path.exists()
    params = c.get_parameters({})
    assert len(params) == 12 and all(v.dtype == np.float32 for v in params.values())
    first = None
    for r in range(1, 4):
        ret = c.fit(params, {"server_round": r, "local_epochs": 2})
        params, n, metrics = check_fit_return(ret)
        assert n == len(c.dataset.y_train) == 16 * 4
        assert set(params) == set(c.get_parameters({}))
        first = metrics["received_test_accuracy"] if first is None else first
    assert metrics["test_accuracy"] >= 0.75 > first  # type: ignore[operator]
    assert metrics["best_test_accuracy"] == c.best_accuracy >= metrics["test_accuracy"]  # type: ignore[operator]
    assert set(metrics) >= {
        "received_test_accuracy", "train_accuracy", "train_loss", "test_accuracy", "test_loss",
        "best_test_accuracy", "improved",
    }  # fmt: skip


def test_best_model_written_only_on_improvement(folder: Path) -> None:
    c = _client(folder)
    params, _, m1 = c.fit(c.get_parameters({}), {"server_round": 1, "local_epochs": 3})
    assert m1["improved"] is True and c.best_model_path.exists()
    saved = c.best_model_path.read_bytes()
    arrays, stats, meta = load_model(c.best_model_path)
    assert meta["round"] == 1 and meta["accuracy"] == m1["test_accuracy"] == c.best_accuracy
    assert meta["task"] == "synthetic" and "timestamp" in meta
    assert stats.equals(c.dataset.stats) and set(arrays) == set(params)
    # a useless model, barely trained: test accuracy drops, the kept model stays as it was
    _, _, m2 = c.fit(_zeros(params), {"server_round": 2, "lr": 1e-9})
    assert m2["improved"] is False and m2["test_accuracy"] < m1["test_accuracy"]  # type: ignore[operator]
    assert m2["best_test_accuracy"] == m1["test_accuracy"]
    assert c.best_model_path.read_bytes() == saved
    lines = [json.loads(x) for x in c.history_path.read_text().splitlines()]
    assert [(x["op"], x["round"], x["improved"]) for x in lines] == [
        ("fit", 1, True),
        ("fit", 2, False),
    ]


def test_restart_keeps_best_accuracy(folder: Path) -> None:
    c = _client(folder)
    c.fit(c.get_parameters({}), {"server_round": 1, "local_epochs": 2})
    again = _client(folder)
    assert again.best_accuracy == c.best_accuracy
    for k, v in c.get_parameters({}).items():
        np.testing.assert_array_equal(again.get_parameters({})[k], v)
    # another split: the kept accuracy is not comparable, a new A_max starts
    assert _client(folder, seed=1).best_accuracy is None


def test_partial_parameters(folder: Path) -> None:
    c = _client(folder)
    local = c.get_parameters({})
    conv = {k: v for k, v in _client(folder, seed=7).get_parameters({}).items() if "conv" in k}
    for v in conv.values():
        v.setflags(write=False)  # as decoded from the wire
    ret, n, _ = check_fit_return(c.fit(conv, {}))
    assert set(ret) == set(conv) and n > 0
    assert all(ret[k].dtype == np.float32 and ret[k].shape == conv[k].shape for k in ret)
    # the local fc layers were kept (then trained), not replaced: evaluate(conv only) uses them
    _, _, with_fc = c.evaluate({k: v for k, v in c.get_parameters({}).items() if "conv" in k}, {})
    assert with_fc["accuracy"] == c.evaluate({}, {})[2]["accuracy"]
    assert not np.array_equal(local["conv1.weight"], ret["conv1.weight"])
    with pytest.raises(ValueError, match=r"unknown parameter 'head\.weight'"):
        c.fit({"head.weight": np.zeros(3, np.float32)}, {})


def test_evaluate_does_not_change_local_state(folder: Path) -> None:
    c = _client(folder)
    before = c.get_parameters({})
    loss, n, metrics = check_evaluate_return(c.evaluate(_zeros(before), {"server_round": 4}))
    assert n == len(c.dataset.y_test) == 8 * 4 and metrics["num_test_runs"] == 8
    assert metrics["accuracy"] == pytest.approx(0.25)  # a constant model: one class of four
    after = c.get_parameters({})
    assert all(np.array_equal(before[k], after[k]) for k in before)
    own_loss, _, _ = c.evaluate(before, {})
    assert own_loss != loss and c.best_accuracy is None


def test_config_checked(folder: Path) -> None:
    c = _client(folder)
    p = c.get_parameters({})
    for bad in ({"lr": "fast"}, {"local_epochs": 0}, {"batch_size": 2.5}, {"lr": True}):
        with pytest.raises(ValueError, match="config"):
            c.fit(p, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr"):
        _client(folder, lr=-1.0)
    _, _, m = c.fit(p, {"local_epochs": 2, "batch_size": 64, "lr": 5e-4})
    assert m["local_epochs"] == 2


def test_custom_state_dir_and_bad_folders(folder: Path, tmp_path: Path) -> None:
    c = _client(folder, state_dir=tmp_path / "state")
    c.evaluate({}, {})
    assert (tmp_path / "state" / "history.jsonl").exists()
    assert not (folder / "kcfed-client").exists()
    with pytest.raises(DataError, match="does not exist"):
        _client(tmp_path / "nowhere")
    single = tmp_path / "single"
    rng = np.random.default_rng(0)
    for s in STATES:
        write_run_npz(single / "runs" / s / "r.npz", rng.normal(size=(200, 12)))
    with pytest.raises(DataError, match="at least one training and one test run"):
        _client(single)
