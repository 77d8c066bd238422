"""The fused kernel's block-wise loops give the same bits as the plain numpy expressions."""

from __future__ import annotations

import numpy as np
import pytest

from kcfed.server.strategy import aggregate, fused
from kcfed.server.strategy.fused import BlockPool, KeptBudget, apply_delta
from kcfed.server.strategy.fused import FusedMeanAccumulator as WeightedMeanAccumulator

B = fused._BLOCK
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
    return {k: (s * (1.0 / total)).astype(items[0][0][k].dtype, copy=False)
            for k, s in sums.items()}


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


def _received(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays as the codec decodes them: read-only views of one ``bytes`` frame."""
    frame = b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())
    out, off = {}, 0
    for k, a in arrays.items():
        out[k] = np.frombuffer(frame, a.dtype, a.size, off).reshape(a.shape)
        off += a.nbytes
    return out


@pytest.mark.parametrize("window", [1, 2, 4])
@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 9])
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_kept_contributions_give_the_same_bits(window: int, count: int, dtype: type) -> None:
    rng = np.random.default_rng(100 + count)
    items = [(_received(_arrays(rng, dtype)), float(w))
             for w in rng.integers(1, 500, size=count)]
    params = {k: (rng.standard_normal(a.shape) * 5).astype(np.float32)
              for k, a in items[0][0].items()}
    acc = WeightedMeanAccumulator(window=window)
    for arrays, w in items:
        acc.add(arrays, w)
        assert len(acc._pending) <= window - 1  # never more than window - 1 kept
    if window > 1 and count < window:
        assert not acc._sum  # nothing folded: no model-sized sums at all
    want = _reference_mean(items)
    for _ in range(2):  # mean and apply_mean leave it usable, and agree
        got = acc.mean()
        for k in want:
            assert np.array_equal(_bits(got[k]), _bits(want[k])), k
        new = acc.apply_mean(params, 1.0)
        ref = apply_delta(params, want, 1.0)
        for k in ref:
            assert np.array_equal(_bits(new[k]), _bits(ref[k])), k


def test_mutable_inputs_are_folded_in_at_once() -> None:
    rng = np.random.default_rng(5)
    a, b = (rng.standard_normal(B + 3).astype(np.float32) for _ in range(2))
    want = _reference_mean([({"x": a}, 2.0), ({"x": b}, 3.0)])
    x = a.copy()
    acc = WeightedMeanAccumulator()
    acc.add({"x": x}, 2.0)
    assert not acc._pending  # a writable array may change after add: not kept
    x[:] = np.nan
    acc.add({"x": b}, 3.0)
    ro = b.copy()
    ro.flags.writeable = False  # read-only, but not a bytes object's: it can be made writable
    acc2 = WeightedMeanAccumulator()
    acc2.add({"x": ro[:]}, 1.0)
    assert not acc2._pending
    assert np.array_equal(acc.mean()["x"], want["x"])


@pytest.mark.parametrize("lr", [1.0, 0.5])
def test_the_loops_give_the_same_bits_on_any_number_of_threads(lr: float) -> None:
    rng = np.random.default_rng(9)
    shapes = {"big": (fused._PAR_MIN + 12345,), "m": (700, 513), "s": ()}
    items = [({k: (rng.standard_normal(s) * 4).astype(np.float32) for k, s in shapes.items()},
              float(w)) for w in (7, 1, 30, 2, 11)]
    params = {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
    outs = []
    for threads in (1, 2, 3):
        pool = BlockPool(threads)
        for keep in (False, True):
            acc = WeightedMeanAccumulator(pool)
            for arrays, w in items:
                acc.add(_received(arrays) if keep else arrays, w)
            outs.append((acc.mean(), acc.apply_mean(params, lr)))
        pool.close()
    want = _reference_mean(items)
    ref = apply_delta(params, want, lr)
    for mean, new in outs:
        for k in want:
            assert np.array_equal(_bits(mean[k]), _bits(want[k])), k
            assert np.array_equal(_bits(new[k]), _bits(ref[k])), k


def test_plain_update_matches_float64_at_extreme_exponents() -> None:
    """With lr 1, apply_mean adds in float32; it must round as the float64 update does."""
    rng = np.random.default_rng(13)
    n = 4 * B
    exps = rng.integers(-149, 100, size=n)  # subnormals to near overflow
    p = (rng.choice([-1.0, 1.0], n) * rng.random(n) * 2.0 ** exps).astype(np.float32)
    d = (rng.choice([-1.0, 1.0], n) * rng.random(n)
         * 2.0 ** np.minimum(exps + rng.integers(-30, 30, size=n), 125)).astype(np.float32)
    acc = WeightedMeanAccumulator()
    acc.add({"w": d}, 3.0)
    got = acc.apply_mean({"w": p}, 1.0)["w"]
    want = apply_delta({"w": p}, acc.mean(), 1.0)["w"]
    assert np.array_equal(_bits(got), _bits(want))


def test_all_accumulators_together_keep_at_most_window_minus_one_contributions() -> None:
    rng = np.random.default_rng(21)
    one = {"w": rng.standard_normal(1000).astype(np.float32)}
    items = [_received(one) for _ in range(6)]
    budget = KeptBudget()
    accs = [WeightedMeanAccumulator(budget=budget) for _ in range(3)]  # one per cluster, say
    for k, arrays in enumerate(items):
        accs[k % 3].add(arrays, 1.0)
        kept = sum(len(a._pending) for a in accs)
        assert kept <= fused.WINDOW - 1  # the shared bound, not 3 x (WINDOW - 1)
        assert budget.kept_bytes == kept * one["w"].nbytes
    assert accs[0]._sum  # its second contribution was over the bound: both folded
    for a in accs:  # every result is still the plain mean
        assert np.array_equal(a.mean()["w"], _reference_mean([(one, 1.0), (one, 1.0)])["w"])
    assert budget.kept_bytes == 0  # a finished round counts nothing


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_the_kernel_gives_the_bits_of_the_pure_maths(dtype: type) -> None:
    rng = np.random.default_rng(17)
    items = [(_arrays(rng, dtype), float(w)) for w in (4, 1, 90)]
    params = {k: (rng.standard_normal(a.shape) * 5).astype(np.float32)
              for k, a in items[0][0].items()}
    pure = aggregate.WeightedMeanAccumulator()
    acc = WeightedMeanAccumulator()
    for arrays, w in items:
        pure.add(arrays, w)
        acc.add(_received(arrays), w)
    want_mean = pure.mean()
    want_new = aggregate.apply_delta(params, want_mean, 0.3)
    got_mean, got_new = acc.mean(), acc.apply_mean(params, 0.3)
    for k in want_mean:
        assert np.array_equal(_bits(got_mean[k]), _bits(want_mean[k])), k
        assert np.array_equal(_bits(got_new[k]), _bits(want_new[k])), k
