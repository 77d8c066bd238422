"""kcfed.nn: the Table 1 CNN, parameters by name, training, checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import kcfed.nn as knn
from kcfed.data import ChannelStats
from kcfed.errors import DataError
from kcfed.nn import (
    FaultCNN,
    evaluate,
    get_arrays,
    load_model,
    predict_proba,
    save_model,
    set_arrays,
    train_epochs,
)

torch.set_num_threads(1)

NAMES = [
    f"{layer}.{kind}"
    for layer in ("conv1", "conv2", "conv3", "fc1", "fc2", "fc3")
    for kind in ("weight", "bias")
]


def _model(seed: int = 0) -> FaultCNN:
    torch.manual_seed(seed)
    return FaultCNN()


def _separable(n: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Four classes, each a bright band in a different quarter of the image, plus noise."""
    rng = np.random.default_rng(seed)
    y = np.arange(n) % 4
    x = rng.normal(0, 0.3, size=(n, 1, 36, 36)).astype(np.float32)
    for i, c in enumerate(y):
        x[i, 0, 9 * c : 9 * c + 9] += 1.0
    return x, y.astype(np.int64)


def test_public_api() -> None:
    assert set(knn.__all__) <= set(dir(knn))


def test_param_count_names_and_output_shape() -> None:
    m = _model()
    assert sum(p.numel() for p in m.parameters()) == 633_924
    assert list(m.state_dict()) == NAMES
    out = m(torch.zeros(5, 1, 36, 36))
    assert out.shape == (5, 4)
    assert FaultCNN(num_classes=3)(torch.zeros(2, 1, 36, 36)).shape == (2, 3)
    with pytest.raises(ValueError, match="expected input"):
        m(torch.zeros(2, 1, 32, 32))
    probs = predict_proba(m, np.zeros((3, 1, 36, 36), np.float32))
    assert probs.shape == (3, 4) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-5)


def test_get_set_round_trip_and_partial() -> None:
    a, b = _model(0), _model(1)
    arrays = get_arrays(a)
    assert list(arrays) == NAMES and all(v.dtype == np.float32 for v in arrays.values())
    arrays["fc3.bias"][:] = 99.0  # a copy: the model is untouched
    assert not torch.all(a.fc3.bias == 99.0)
    before = get_arrays(b)
    conv = {k: v for k, v in get_arrays(a).items() if k.startswith("conv")}
    for v in conv.values():
        v.setflags(write=False)  # like arrays decoded from the wire
    set_arrays(b, conv)
    after = get_arrays(b)
    for k in NAMES:
        expected = conv[k] if k.startswith("conv") else before[k]
        np.testing.assert_array_equal(after[k], expected)
    set_arrays(b, get_arrays(a))
    for k, v in get_arrays(a).items():
        np.testing.assert_array_equal(get_arrays(b)[k], v)


def test_set_arrays_refuses_bad_input_all_or_nothing() -> None:
    m = _model()
    before = get_arrays(m)
    good = {"conv1.bias": np.ones(32, np.float32)}
    cases = [
        ({"conv9.weight": np.zeros(1, np.float32)}, "unknown parameter 'conv9.weight'"),
        ({"fc3.bias": np.zeros(5, np.float32)}, r"'fc3.bias': shape \(5,\)"),
        ({"fc3.bias": np.zeros(4, np.float64)}, "'fc3.bias': dtype float64"),
        ({"fc3.bias": np.full(4, np.nan, np.float32)}, "'fc3.bias' has NaN"),
    ]
    for bad, match in cases:
        with pytest.raises(ValueError, match=match):
            set_arrays(m, {**good, **bad})
    for k, v in get_arrays(m).items():
        np.testing.assert_array_equal(v, before[k])


def test_training_learns_and_is_deterministic() -> None:
    x, y = _separable()
    m = _model()
    _, acc0 = evaluate(m, x, y)
    res = train_epochs(m, x, y, epochs=4, lr=1e-3, batch_size=16, seed=0)
    assert set(res) >= {"loss", "accuracy"} and res["steps"] == 16
    _, acc1 = evaluate(m, x, y)
    xt, yt = _separable(seed=1)
    assert acc1 > max(acc0, 0.9) and evaluate(m, xt, yt)[1] > 0.9
    # the same seed gives the same weights, bit for bit; another seed does not
    m2 = _model()
    train_epochs(m2, x, y, epochs=4, lr=1e-3, batch_size=16, seed=0)
    m3 = _model()
    train_epochs(m3, x, y, epochs=4, lr=1e-3, batch_size=16, seed=1)
    w, w2, w3 = get_arrays(m), get_arrays(m2), get_arrays(m3)
    assert all(np.array_equal(w[k], w2[k]) for k in NAMES)
    assert not np.array_equal(w["fc3.weight"], w3["fc3.weight"])


def test_training_leaves_global_rng_alone() -> None:
    x, y = _separable(16)
    m = FaultCNN(dropout=0.5)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    train_epochs(m, x, y, epochs=1, lr=1e-3, batch_size=8, seed=0)
    assert torch.equal(torch.rand(3), expected)


def test_save_load_bit_for_bit(tmp_path: Path) -> None:
    m = _model()
    arrays = get_arrays(m)
    stats = ChannelStats(mean=np.arange(12, dtype=np.float32), std=np.full(12, 0.5, np.float32))
    meta = {"round": 3, "accuracy": 0.875, "task": "P1", "nested": {"a": [1, 2]}}
    p = save_model(tmp_path / "best_model.npz", arrays, stats, meta)
    assert [f.name for f in tmp_path.iterdir()] == ["best_model.npz"]
    arrays2, stats2, meta2 = load_model(p)
    assert list(arrays2) == NAMES and meta2 == meta and stats2.equals(stats)
    for k in NAMES:
        assert arrays2[k].dtype == arrays[k].dtype
        np.testing.assert_array_equal(arrays2[k], arrays[k])
    with np.load(p, allow_pickle=False) as npz:  # loads without pickle
        assert "header" in npz.files


def test_load_model_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"junk")
    with pytest.raises(DataError, match=r"bad\.npz: cannot read model file"):
        load_model(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(DataError, match=r"other\.npz: not a valid kcfed model file"):
        load_model(other)


def test_evaluation_batches_do_not_change_the_result() -> None:
    # EVAL_BATCH (64) images per forward pass instead of everything at once: the same accuracy
    # and, up to float rounding, the same loss and probabilities, with a ragged last batch.
    x, y = _separable(n=200, seed=3)
    m = _model(2)
    train_epochs(m, x[:64], y[:64], epochs=1, lr=1e-3, batch_size=16, seed=0)
    assert knn.training.EVAL_BATCH == 64 and len(x) % 64
    loss, acc = evaluate(m, x, y)
    loss_all, acc_all = evaluate(m, x, y, batch_size=len(x))
    assert acc == acc_all and loss == pytest.approx(loss_all, rel=1e-6)
    p, p_all = predict_proba(m, x), predict_proba(m, x, batch_size=len(x))
    np.testing.assert_allclose(p, p_all, rtol=1e-5, atol=1e-7)
    assert (p.argmax(1) == p_all.argmax(1)).all()
