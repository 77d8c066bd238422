"""Robust aggregation against valid but harmful updates, and the engine's reply bookkeeping."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from kcfed.client import NumPyClient, handle_task
from kcfed.protocol import Task, encode
from kcfed.server import FedAvg, MemoryTransport, RoundEngine
from kcfed.server.strategy.aggregate import (
    clip_by_norm,
    coordinate_median,
    l2_norm,
    trimmed_mean,
    within_norm_ratio,
)
from kcfed.server.strategy.base import ClientRes


def _items(n: int = 7, seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=5)}
        for _ in range(n)
    ]


# -- pure functions against numpy oracles ------------------------------------------------------
def test_coordinate_median_matches_numpy() -> None:
    for n in (1, 2, 7, 8):
        items = _items(n, seed=n)
        out = coordinate_median(items)
        for name in ("w", "b"):
            oracle = np.median(np.stack([i[name].astype(np.float64) for i in items]), axis=0)
            np.testing.assert_allclose(out[name], oracle.astype(items[0][name].dtype))
            assert out[name].dtype == items[0][name].dtype


def test_trimmed_mean_matches_numpy_and_is_the_mean_without_trimming() -> None:
    items = _items(10, seed=3)
    out = trimmed_mean(items, 0.2)  # drops 2 at each end per coordinate
    for name in ("w", "b"):
        stack = np.sort(np.stack([i[name].astype(np.float64) for i in items]), axis=0)
        np.testing.assert_allclose(out[name], stack[2:8].mean(axis=0), rtol=1e-6)
    plain = trimmed_mean(items, 0.0)
    np.testing.assert_allclose(plain["b"], np.mean([i["b"] for i in items], axis=0))
    with pytest.raises(ValueError, match="trim_fraction"):
        trimmed_mean(items, 0.5)


def test_inputs_are_not_mutated_and_layouts_are_checked() -> None:
    items = _items(4)
    copies = [{k: v.copy() for k, v in i.items()} for i in items]
    coordinate_median(items)
    trimmed_mean(items, 0.25)
    clip_by_norm(items[0], 0.1)
    for a, b in zip(items, copies, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(ValueError, match="names differ"):
        coordinate_median([{"w": np.zeros(2)}, {"v": np.zeros(2)}])
    with pytest.raises(ValueError, match="shapes differ"):
        coordinate_median([{"w": np.zeros(2)}, {"w": np.zeros(3)}])
    with pytest.raises(ValueError, match="no contributions"):
        coordinate_median([])


def test_norms_clipping_and_the_median_norm_rule() -> None:
    d = {"a": np.array([3.0, 0.0]), "b": np.array([[4.0]], np.float32)}
    assert l2_norm(d) == pytest.approx(5.0)
    clipped = clip_by_norm(d, 1.0)
    assert l2_norm(clipped) == pytest.approx(1.0)
    np.testing.assert_allclose(clipped["a"], [0.6, 0.0])
    assert clipped["b"].dtype == np.float32
    assert clip_by_norm(d, 10.0)["a"] is d["a"]  # under the bound: untouched
    assert within_norm_ratio([1.0, 1.1, 0.9, 50.0], 3.0) == [True, True, True, False]
    assert within_norm_ratio([], 3.0) == []


# -- one harmful client out of eight cannot wreck the model ------------------------------------
HONEST = 7


def _round_results(attack: float, seed: int = 1) -> tuple[list[ClientRes], np.ndarray]:
    """Seven honest deltas near (1, ..., 1) and one scaled by ``attack``; the honest mean."""
    rng = np.random.default_rng(seed)
    honest = [np.ones(50, np.float32) + rng.normal(0, 0.05, 50).astype(np.float32)
              for _ in range(HONEST)]
    evil = honest[0] * np.float32(attack)
    res = [ClientRes(f"c{i}", "fit", "global", 10, arrays={"w": d}, arrays_kind="delta")
           for i, d in enumerate([*honest, evil])]
    return res, np.mean(honest, axis=0)


def _aggregate(strategy: FedAvg, results: list[ClientRes]) -> np.ndarray:
    strategy.set_initial_parameters({"w": np.zeros(50, np.float32)})
    strategy.configure_fit(1, [r.client_id for r in results])
    if strategy.streaming:
        for r in results:
            strategy.accumulate_fit(1, r)
    strategy.aggregate_fit(1, results, [])
    return strategy.parameters["w"]


ROBUST = {
    "median": dict(aggregator="median"),
    "trimmed_mean": dict(aggregator="trimmed_mean", trim_fraction=0.125),
    "max_norm_ratio": dict(max_norm_ratio=3.0),
}


@pytest.mark.parametrize("attack", [1000.0, -10.0], ids=["scaled_x1000", "sign_flipped_x10"])
def test_plain_mean_is_wrecked_by_one_client_in_eight(attack: float) -> None:
    results, honest_mean = _round_results(attack)
    w = _aggregate(FedAvg(), results)
    assert np.linalg.norm(w - honest_mean) > np.linalg.norm(honest_mean)  # off by > 100 %


@pytest.mark.parametrize("attack", [1000.0, -10.0], ids=["scaled_x1000", "sign_flipped_x10"])
@pytest.mark.parametrize("rule", sorted(ROBUST))
def test_robust_rules_stay_near_the_honest_mean(rule: str, attack: float) -> None:
    results, honest_mean = _round_results(attack)
    strategy = FedAvg(**ROBUST[rule])
    assert strategy.streaming is False  # these need every delta of the round
    w = _aggregate(strategy, results)
    assert np.linalg.norm(w - honest_mean) < 0.05 * np.linalg.norm(honest_mean), rule


@pytest.mark.parametrize("attack", [1000.0, -10.0], ids=["scaled_x1000", "sign_flipped_x10"])
def test_clipping_bounds_one_clients_influence(attack: float) -> None:
    results, honest_mean = _round_results(attack)
    bound = 1.2 * max(l2_norm(r.arrays) for r in results[:HONEST])
    strategy = FedAvg(clip_norm=bound)
    assert strategy.streaming is True  # clipping to an absolute bound streams
    w = _aggregate(strategy, results)
    # the attacker moves the weighted mean by at most (bound + |honest delta|) / 8
    assert np.linalg.norm(w - honest_mean) <= 2 * bound / 8
    assert np.linalg.norm(w - honest_mean) < 0.35 * np.linalg.norm(honest_mean)


def test_robust_options_are_checked() -> None:
    with pytest.raises(ValueError, match="aggregator"):
        FedAvg(aggregator="mode")
    with pytest.raises(ValueError, match="trim_fraction"):
        FedAvg(aggregator="trimmed_mean", trim_fraction=0.6)
    with pytest.raises(ValueError, match="clip_norm"):
        FedAvg(clip_norm=0)
    with pytest.raises(ValueError, match="max_norm_ratio"):
        FedAvg(max_norm_ratio=0.5)


# -- the engine over the memory transport ------------------------------------------------------
class Step(NumPyClient):
    def __init__(self, step: float) -> None:
        self.step = step

    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32)}

    def fit(self, parameters, config):
        return {"w": parameters["w"] + self.step}, 10, {}

    def evaluate(self, parameters, config):
        return 0.0, 10, {}


def _engine(t: MemoryTransport, strategy: FedAvg, rounds: int = 2) -> RoundEngine:
    strategy.set_initial_parameters({"w": np.zeros(4, np.float32)})
    return RoundEngine(strategy, t, num_rounds=rounds, min_clients=len(t.handlers),
                       round_timeout=0.3, join_timeout=0.5)


def test_engine_reads_streaming_from_the_instance_and_the_median_resists_a_scaled_client() -> None:
    t = MemoryTransport()
    for i in range(7):
        t.add_client(f"h{i}", lambda task, i=i: handle_task(Step(1.0), task, f"h{i}"))
    t.add_client("evil", lambda task: handle_task(Step(1000.0), task, "evil"))
    models = _engine(t, FedAvg(aggregator="median", evaluate_every=0)).run()
    np.testing.assert_allclose(models["global"]["w"], 2.0)


def test_a_late_reply_to_a_failed_task_is_stale_and_a_second_answer_a_duplicate() -> None:
    t = MemoryTransport()
    held: dict[str, Task] = {}

    def slow(task: Task):
        held["task"] = task  # never answers in time: the task times out
        return None

    def twice(task: Task):
        reply = handle_task(Step(1.0), task, "b")
        t.inject("b", encode(reply))
        return reply  # delivered a second time

    t.add_client("a", slow)
    t.add_client("b", twice)
    eng = _engine(t, FedAvg(evaluate_every=0), rounds=1)
    models = eng.run()
    t.inject("a", encode(handle_task(Step(1000.0), held["task"], "a")))  # after the deadline
    eng.pump(0.05)
    np.testing.assert_allclose(models["global"]["w"], 1.0)
    assert eng.failures == {"timeout": 1}
    assert eng.rejections == {"duplicate": 1, "stale": 1}


def test_rejection_warnings_are_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    t = MemoryTransport()
    t.add_client("a", lambda task: handle_task(Step(1.0), task, "a"))
    eng = _engine(t, FedAvg(evaluate_every=0), rounds=1)
    with caplog.at_level(logging.WARNING, logger="kcfed.server.engine"):
        for _ in range(5000):
            t.inject("a", b"garbage")
        eng.pump(0.5)
    assert eng.rejections["not_msgpack"] == 5000
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) < 30, len(warnings)
