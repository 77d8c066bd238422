"""Aggregation and FedAvg as pure logic, against an ``np.average`` oracle."""

from __future__ import annotations

import numpy as np
import pytest

from kcfed.errors import StrategyError
from kcfed.server.strategy import (
    ClientRes,
    FedAvg,
    Strategy,
    WeightedMeanAccumulator,
    apply_delta,
    load_strategy,
    weighted_mean,
    weighted_metrics,
)
from kcfed.server.strategy.fedavg import parse_share, shared_names

CNN_NAMES = [f"{layer}.{p}" for layer in ("conv1", "conv2", "conv3", "fc1", "fc2", "fc3")
             for p in ("weight", "bias")]


def _model(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {n: rng.standard_normal((3, 4) if n.endswith("weight") else 4).astype(np.float32)
            for n in CNN_NAMES}


@pytest.mark.parametrize("seed", range(5))
def test_weighted_mean_equals_np_average(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 12))
    items = [(_model(rng), float(rng.integers(1, 500))) for _ in range(k)]
    got = weighted_mean(items)
    weights = [w for _, w in items]
    for name in CNN_NAMES:
        want = np.average(np.stack([a[name] for a, _ in items]), axis=0, weights=weights)
        np.testing.assert_allclose(got[name], want, rtol=1e-6, atol=1e-6)
        assert got[name].dtype == np.float32


def test_accumulator_does_not_mutate_inputs_and_checks_layout() -> None:
    rng = np.random.default_rng(0)
    a, b = _model(rng), _model(rng)
    a_copy = {k: v.copy() for k, v in a.items()}
    acc = WeightedMeanAccumulator()
    acc.add(a, 2)
    acc.add(b, 1)
    for k in a:
        assert np.array_equal(a[k], a_copy[k])
    with pytest.raises(ValueError):
        acc.add({"other": np.zeros(3, np.float32)}, 1)
    with pytest.raises(ValueError):
        acc.add({**b, "conv1.weight": np.zeros((9, 9), np.float32)}, 1)
    with pytest.raises(ValueError):
        acc.add(b, 0)
    with pytest.raises(ValueError):
        WeightedMeanAccumulator().mean()


def test_apply_delta_scales_and_passes_other_names_through() -> None:
    p = {"a": np.ones(3, np.float32), "b": np.full(2, 5.0, np.float32)}
    out = apply_delta(p, {"a": np.full(3, 2.0, np.float32)}, lr=0.5)
    np.testing.assert_array_equal(out["a"], [2.0, 2.0, 2.0])
    assert out["b"] is p["b"]
    np.testing.assert_array_equal(p["a"], [1, 1, 1])
    with pytest.raises(ValueError):
        apply_delta(p, {"zzz": np.zeros(1)})


def test_share_aliases_match_the_papers_ablation() -> None:
    assert shared_names(CNN_NAMES, parse_share("all")) == CNN_NAMES
    conv = [n for n in CNN_NAMES if n.startswith("conv")]
    assert shared_names(CNN_NAMES, parse_share("conv")) == conv
    assert shared_names(CNN_NAMES, parse_share("full0")) == conv
    assert shared_names(CNN_NAMES, parse_share("full1")) == [*conv, "fc1.weight", "fc1.bias"]
    assert shared_names(CNN_NAMES, parse_share("full2")) == [
        *conv, "fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"]
    assert shared_names(CNN_NAMES, parse_share("fc3")) == ["fc3.weight", "fc3.bias"]
    with pytest.raises(ValueError):
        parse_share(" , ")


def _fit_round(strategy: FedAvg, deltas: list[tuple[dict[str, np.ndarray], int]],
               clients: list[str]) -> None:
    tasks = strategy.configure_fit(1, clients)
    assert len(tasks) == 1
    for (delta, n), cid in zip(deltas, clients, strict=True):
        strategy.accumulate_fit(1, ClientRes(cid, "fit", "global", n, {}, None, delta, "delta"))
    strategy.aggregate_fit(1, [], [])


@pytest.mark.parametrize("seed", range(3))
def test_fedavg_is_the_weighted_mean_of_client_models(seed: int) -> None:
    rng = np.random.default_rng(seed)
    start = _model(rng)
    clients = [f"c{i}" for i in range(5)]
    new_models = [_model(rng) for _ in clients]
    ns = [int(rng.integers(1, 100)) for _ in clients]
    deltas = [({k: m[k] - start[k] for k in m}, n) for m, n in zip(new_models, ns, strict=True)]
    s = FedAvg(initial_parameters=start)
    _fit_round(s, deltas, clients)
    for k in start:
        want = np.average(np.stack([m[k] for m in new_models]), axis=0, weights=ns)
        np.testing.assert_allclose(s.parameters[k], want, rtol=1e-5, atol=1e-5)


def test_fedavg_partial_sharing_leaves_unshared_layers_untouched() -> None:
    rng = np.random.default_rng(3)
    start = _model(rng)
    s = FedAvg(initial_parameters=start, share="full1", server_lr=0.5)
    tasks = s.configure_fit(1, ["a", "b"])
    sent = tasks[0].models["global"]
    assert set(sent) == {n for n in CNN_NAMES if n.startswith(("conv", "fc1."))}
    deltas = [({k: np.ones_like(v) * (i + 1) for k, v in sent.items()}, 10) for i in range(2)]
    for (d, n), cid in zip(deltas, ["a", "b"], strict=True):
        s.accumulate_fit(1, ClientRes(cid, "fit", "global", n, {}, None, d, "delta"))
    s.aggregate_fit(1, [], [])
    for k in CNN_NAMES:
        if k in sent:
            np.testing.assert_allclose(s.parameters[k], start[k] + 0.5 * 1.5, rtol=1e-6)
        else:
            assert np.array_equal(s.parameters[k], start[k]), k


def test_fedavg_with_no_results_keeps_its_model() -> None:
    start = _model(np.random.default_rng(0))
    s = FedAvg(initial_parameters=start)
    s.configure_fit(1, ["a"])
    m = s.aggregate_fit(1, [], [])
    assert m["num_results"] == 0
    for k in start:
        assert np.array_equal(s.parameters[k], start[k])


def test_fedavg_samples_deterministically_and_evaluates_on_schedule() -> None:
    s = FedAvg(initial_parameters={"w": np.zeros(2, np.float32)}, fraction_fit=0.5,
               min_fit_clients=2, evaluate_every=2, seed=7)
    clients = [f"c{i}" for i in range(10)]
    a = s.configure_fit(3, clients)[0].client_ids
    b = s.configure_fit(3, list(reversed(clients)))[0].client_ids
    assert a == b and len(a) == 5
    assert s.configure_evaluate(1, clients) == []
    assert len(s.configure_evaluate(2, clients)[0].client_ids) == 10


@pytest.mark.parametrize(
    "kwargs",
    [{"server_lr": 0}, {"fraction_fit": 0}, {"fraction_fit": 1.5}, {"min_fit_clients": 0},
     {"evaluate_every": -1}],
)
def test_fedavg_checks_its_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        FedAvg(**kwargs)


def test_weighted_metrics_ignores_non_numbers() -> None:
    rs = [ClientRes("a", "fit", "global", 1, {"acc": 1.0, "name": "x", "flag": True}, 2.0),
          ClientRes("b", "fit", "global", 3, {"acc": 0.0}, None)]
    m = weighted_metrics(rs)
    assert m == {"acc": 0.25, "loss": 2.0}


class _Custom(Strategy):
    def __init__(self, *, alpha: float = 1.0) -> None:
        self.alpha = alpha


def test_load_strategy_builtins_and_module_class() -> None:
    assert isinstance(load_strategy("fedavg", {"server_lr": 0.5}), FedAvg)
    assert isinstance(load_strategy("FedAvg"), FedAvg)
    s = load_strategy(f"{__name__}:_Custom", {"alpha": 2.0})
    assert isinstance(s, _Custom) and s.alpha == 2.0
    for bad, args in [("nope", None), ("nonexistent.module:X", None), (f"{__name__}:Missing", None),
                      ("fedavg", {"unknown_arg": 1}), ("fedavg", {"server_lr": -1})]:
        with pytest.raises(StrategyError):
            load_strategy(bad, args)
