"""The block-wise aggregation loops give the same bits as the plain numpy expressions."""

from __future__ import annotations

import numpy as np
import pytest

from kcfed.server.strategy import aggregate
from kcfed.server.strategy.aggregate import WeightedMeanAccumulator, apply_delta

B = aggregate._BLOCK
SIZES = [0, 1, B - 1, B, B + 1, 3 * B + 7]


def _arrays(rng: np.random.Generator, dtype: type) -> dict[str, np.ndarray]:
    out = {f"a{n}": (rng.standard_normal(n) * 10).astype(dtype) for n in SIZES}
    out["m"] = (rng.standard_normal((300, 257)) * 3).astype(dtype)  # 2-d, several blocks
    out["s"] = np.asarray(rng.standard_normal(), dtype=dtype)  # 0-d
    return out


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).reshape(-1).view(np.uint8)


def _reference_mean(items: list[tuple[dict[str, np.ndarray], float]]) -> dict[str, np.ndarray]:
    sums: dict[str, np.ndarray] = {}
    total = 0.0
    for arrays, w in items:
        for k, a in arrays.items():
            if k in sums:
                sums[k] += np.multiply(a, w, dtype=np.float64)
            else:
                sums[k] = np.asarray(a, dtype=np.float64) * w
        total += w
    return {k: (s / total).astype(items[0][0][k].dtype, copy=False) for k, s in sums.items()}


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_accumulator_is_bit_identical_to_the_plain_expression(dtype: type) -> None:
    rng = np.random.default_rng(7)
    items = [(_arrays(rng, dtype), float(w)) for w in (3, 1, 250, 17.5)]
    acc = WeightedMeanAccumulator()
    for arrays, w in items:
        acc.add(arrays, w)
    got, want = acc.mean(), _reference_mean(items)
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape
        assert np.array_equal(_bits(got[k]), _bits(want[k])), k


def test_accumulator_reads_non_contiguous_and_read_only_inputs() -> None:
    rng = np.random.default_rng(1)
    base = rng.standard_normal((400, 300)).astype(np.float32)
    view = base[:, ::3]  # not contiguous
    ro = base.copy()
    ro.flags.writeable = False
    acc = WeightedMeanAccumulator()
    acc.add({"x": view, "y": ro}, 2.0)
    acc.add({"x": view * 2, "y": ro}, 1.0)
    want = _reference_mean([({"x": view, "y": ro}, 2.0), ({"x": view * 2, "y": ro}, 1.0)])
    got = acc.mean()
    assert np.array_equal(got["x"], want["x"]) and np.array_equal(got["y"], want["y"])
    assert np.array_equal(view, base[:, ::3])  # inputs untouched


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16, np.int64])
@pytest.mark.parametrize("lr", [1.0, 0.3, -2.0])
def test_apply_delta_is_bit_identical_to_the_plain_expression(dtype: type, lr: float) -> None:
    rng = np.random.default_rng(3)
    params = _arrays(rng, dtype)
    params["keep"] = np.arange(5, dtype=dtype)
    delta = {k: v for k, v in _arrays(rng, np.float32).items()}
    got = apply_delta(params, delta, lr)
    for k, p in params.items():
        if k in delta:
            want = (p.astype(np.float64) + lr * delta[k].astype(np.float64)).astype(p.dtype)
            assert got[k].dtype == p.dtype
            assert np.array_equal(_bits(got[k]), _bits(want)), k
        else:
            assert got[k] is p


def test_apply_delta_rejects_a_shape_mismatch() -> None:
    with pytest.raises(ValueError, match="shape"):
        apply_delta({"w": np.zeros((2, 3), np.float32)}, {"w": np.zeros(6, np.float32)})


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
@pytest.mark.parametrize("lr", [1.0, 0.3])
def test_apply_mean_is_apply_delta_of_the_mean_bit_for_bit(dtype: type, lr: float) -> None:
    rng = np.random.default_rng(11)
    items = [(_arrays(rng, dtype), float(w)) for w in (2, 9, 0.5)]
    params = {k: (rng.standard_normal(a.shape) * 5).astype(np.float32)
              for k, a in items[0][0].items()}
    params["m"] = params["m"].astype(dtype)[:, :]  # one parameter of the deltas' dtype
    params["frozen"] = np.arange(5, dtype=np.int64)  # not in the deltas: passed through
    acc = WeightedMeanAccumulator()
    for arrays, w in items:
        acc.add(arrays, w)
    want = apply_delta(params, acc.mean(), lr)
    got = acc.apply_mean(params, lr)
    assert list(got) == list(want)
    assert got["frozen"] is params["frozen"]
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape
        assert np.array_equal(_bits(got[k]), _bits(want[k])), k


def test_apply_mean_with_integer_deltas_and_non_contiguous_params() -> None:
    acc = WeightedMeanAccumulator()
    acc.add({"i": np.arange(B + 5, dtype=np.int32)}, 3.0)
    acc.add({"i": np.arange(B + 5, dtype=np.int32)[::-1].copy()}, 1.0)
    params = {"i": np.linspace(0, 1, 2 * (B + 5), dtype=np.float32)[::2]}
    want = apply_delta(params, acc.mean(), 0.5)["i"]
    assert np.array_equal(_bits(acc.apply_mean(params, 0.5)["i"]), _bits(want))


def test_apply_mean_refuses_what_apply_delta_refuses() -> None:
    with pytest.raises(ValueError, match="no contributions"):
        WeightedMeanAccumulator().apply_mean({"w": np.zeros(3)})
    acc = WeightedMeanAccumulator()
    acc.add({"w": np.zeros(3, np.float32)}, 1.0)
    with pytest.raises(ValueError, match="lacks"):
        acc.apply_mean({"v": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        acc.apply_mean({"w": np.zeros(4, np.float32)})
