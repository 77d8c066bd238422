"""kcfed.data: the factory folder format (docs/DATA_FORMAT.md) and the image pipeline."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import kcfed.data as kd
from kcfed.data import (
    CHANNELS,
    MIN_SAMPLES,
    STATES,
    compute_stats,
    load_factory,
    load_run,
    make_dataset,
    resample_indices,
    resample_run,
    split_runs,
    to_image,
    write_manifest,
    write_run_csv,
    write_run_npz,
    write_synthetic_factory,
)
from kcfed.errors import DataError


def _data(n: int = 200, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 12)).astype(np.float32)


def _factory(root: Path, runs_per_state: int = 4, n: int = 150) -> Path:
    for s in STATES:
        for i in range(runs_per_state):
            write_run_npz(
                root / "runs" / s / f"run_{i:03d}.npz", _data(n, seed=10 * STATES.index(s) + i)
            )
    return root


def _csv(path: Path, header: list[str], rows: np.ndarray | list[list[str]]) -> Path:
    lines = [",".join(header)] + [",".join(str(v) for v in r) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_public_api() -> None:
    assert set(kd.__all__) <= set(dir(kd))
    assert kd.STATES == ("normal", "tilt", "repeated", "missing")
    assert kd.STATE_NAMES["tilt"] == "workpiece tilt"
    assert kd.CHANNELS[:2] == ("q1", "q2") and kd.CHANNELS[-1] == "tau6" and len(CHANNELS) == 12
    assert (kd.FORMAT_VERSION, kd.MIN_SAMPLES, kd.IMAGE_SIZE, kd.SEQ_LEN, kd.NUM_SEGMENTS) == (
        2,
        120,
        36,
        1296,
        12,
    )
    assert issubclass(DataError, ValueError)


# ----------------------------------------------------------------------------------- round trips


def test_npz_round_trip(tmp_path: Path) -> None:
    data = _data()
    p = write_run_npz(tmp_path / "a" / "r.npz", data, t=np.arange(200) / 120.0)
    run = load_run(p, "tilt")
    assert run.data.dtype == np.float32 and run.data.shape == (200, 12)
    np.testing.assert_array_equal(run.data, data)
    assert (run.label, run.state, run.path, run.split) == (1, "tilt", p, None)
    assert not run.data.flags.writeable
    assert list(tmp_path.joinpath("a").iterdir()) == [p]  # no temp file left behind


def test_csv_round_trip_bit_exact(tmp_path: Path) -> None:
    data = _data() * np.float32(1e3)
    p = write_run_csv(tmp_path / "r.csv", data, t=np.arange(200) / 120.0)
    assert p.read_text().splitlines()[0] == "t," + ",".join(CHANNELS)
    np.testing.assert_array_equal(load_run(p, "normal").data, data)


def test_csv_any_column_order_semicolon_and_no_t(tmp_path: Path) -> None:
    data = _data()
    order = list(reversed(CHANNELS))
    cols = [CHANNELS.index(c) for c in order]
    p = tmp_path / "r.csv"
    lines = [";".join(order)] + [";".join(repr(float(v)) for v in row[cols]) for row in data]
    p.write_text("\n".join(lines))
    np.testing.assert_array_equal(load_run(p, "normal").data, data)


def test_load_factory_both_layouts(tmp_path: Path) -> None:
    root = _factory(tmp_path / "f")
    write_manifest(root, task="P3", meta={"robot": "ur5"})
    fd = load_factory(root)
    assert len(fd.runs) == 16 and not fd.has_split
    assert fd.manifest.task == "P3" and fd.manifest.meta == {"robot": "ur5"}
    assert {s: len(v) for s, v in fd.by_state().items()} == dict.fromkeys(STATES, 4)
    # explicit split, no manifest: defaults, task = folder name
    root2 = tmp_path / "g"
    for split in ("train", "test"):
        for s in STATES:
            write_run_npz(root2 / split / s / "r.npz", _data())
    fd2 = load_factory(root2)
    assert fd2.has_split and fd2.manifest.task == "g"
    assert sorted({r.split for r in fd2.runs}) == ["test", "train"]


def test_client_dir_and_hidden_files_ignored(tmp_path: Path) -> None:
    root = _factory(tmp_path, 2)
    (root / "kcfed-client").mkdir()
    (root / "kcfed-client" / "history.jsonl").write_text("{}\n")
    (root / "runs" / "normal" / ".r.npz.tmp").write_text("partial")
    assert len(load_factory(root).runs) == 8


# ----------------------------------------------------------------------------------- errors


def _raises(match: str, path: Path | str) -> Any:
    """Expect a DataError whose message names ``path`` and then matches ``match``."""
    return pytest.raises(DataError, match=rf"(?s){re.escape(str(path))}.*{match}")


def test_folder_errors(tmp_path: Path) -> None:
    with _raises("does not exist", tmp_path / "nope"):
        load_factory(tmp_path / "nope")
    f = tmp_path / "file"
    f.write_text("x")
    with _raises("not a directory", f):
        load_factory(f)
    empty = tmp_path / "empty"
    empty.mkdir()
    with _raises("no runs/ folder", empty):
        load_factory(empty)
    (empty / "runs" / "normal").mkdir(parents=True)
    with _raises("no runs found", empty):
        load_factory(empty)
    stray = tmp_path / "stray"
    (stray / "normal").mkdir(parents=True)
    with _raises("into runs/", stray):
        load_factory(stray)
    both = _factory(tmp_path / "both", 1)
    (both / "train").mkdir()
    with _raises("use one layout", both):
        load_factory(both)
    half = tmp_path / "half"
    write_run_npz(half / "train" / "normal" / "r.npz", _data())
    with _raises("both train/ and test/", half):
        load_factory(half)


def test_unknown_label_folder_and_loose_file(tmp_path: Path) -> None:
    root = _factory(tmp_path / "a", 1)
    write_run_npz(root / "runs" / "broken" / "r.npz", _data())
    with _raises("unknown label folder", root / "runs" / "broken"):
        load_factory(root)
    root = _factory(tmp_path / "b", 1)
    write_run_npz(root / "runs" / "loose.npz", _data())
    with _raises("inside a state folder", root / "runs" / "loose.npz"):
        load_factory(root)
    with pytest.raises(DataError, match="unknown label 'oops'"):
        load_run(root / "runs" / "normal" / "run_000.npz", "oops")


@pytest.mark.parametrize(
    ("manifest", "match"),
    [
        ("{not json", "cannot read manifest"),
        ("[1, 2]", "JSON object"),
        ('{"format": "other", "version": 1}', "'format' must be"),
        ('{"format": "kcfed-factory", "version": 3}', "newer than this kcfed reads"),
        ('{"format": "kcfed-factory", "version": "1"}', "'version' must be"),
        ('{"format": "kcfed-factory", "version": 1, "sample_rate": 5}', "unknown key"),
        ('{"format": "kcfed-factory", "version": 1, "sample_rate_hz": -1}', "positive"),
        ('{"format": "kcfed-factory", "version": 1, "channels": ["q1"]}', "'channels' must"),
        ('{"format": "kcfed-factory", "version": 1, "states": ["fine"]}', "'states' must"),
        ('{"format": "kcfed-factory", "version": 1, "meta": 3}', "'meta' must"),
    ],
)
def test_bad_manifest(tmp_path: Path, manifest: str, match: str) -> None:
    root = _factory(tmp_path, 1)
    (root / "kcfed-data.json").write_text(manifest)
    with _raises(match, root / "kcfed-data.json"):
        load_factory(root)


def test_state_not_in_manifest(tmp_path: Path) -> None:
    root = _factory(tmp_path, 1)
    write_manifest(root, task="x", states=["normal", "tilt", "repeated"])
    with _raises("not in the manifest's states", root / "runs" / "missing"):
        load_factory(root)


def test_npz_errors(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.npz"
    bad.write_bytes(b"not a zip")
    with _raises("cannot read NPZ", bad):
        load_run(bad, "normal")
    nodata = tmp_path / "nodata.npz"
    np.savez(nodata, x=_data())
    with _raises("no array 'data'", nodata):
        load_run(nodata, "normal")
    cases = {
        "ndim.npz": (np.zeros((200, 12, 1)), "must be 2-D"),
        "chan.npz": (np.zeros((200, 11)), "must have 12 channels"),
        "short.npz": (np.zeros((MIN_SAMPLES - 1, 12)), "too short"),
        "str.npz": (np.array([["a"] * 12] * 200), "float array"),
        "big.npz": (np.full((200, 12), 1e300), "non-finite"),
        "t.npz": (np.zeros((200, 12)), "t must be"),
    }
    for name, (arr, match) in cases.items():
        p = tmp_path / name
        extra = {"t": np.zeros(3)} if name == "t.npz" else {}
        np.savez(p, data=arr, **extra)
        with _raises(match, p):
            load_run(p, "normal")
    nan = _data()
    nan[5, 7] = np.nan
    p = tmp_path / "nan.npz"
    np.savez(p, data=nan)
    with _raises("first at sample 5, channel tau2", p):
        load_run(p, "normal")
    obj = tmp_path / "obj.npz"
    np.savez(obj, data=np.array([None] * 12, dtype=object))
    with _raises("cannot read NPZ", obj):  # would need pickle: refused
        load_run(obj, "normal")
    with _raises("unknown run file type", tmp_path / "x.txt"):
        (tmp_path / "x.txt").write_text("1")
        load_run(tmp_path / "x.txt", "normal")


def test_csv_errors(tmp_path: Path) -> None:
    d = _data()
    cases: list[tuple[str, list[str], object, str]] = [
        ("noheader.csv", [str(v) for v in d[0]], d[1:], "no header row"),
        ("missing.csv", list(CHANNELS[:-1]), d[:, :-1], r"missing channel column\(s\) \['tau6'\]"),
        ("unknown.csv", [*CHANNELS, "force"], np.c_[d, d[:, 0]], "unknown column"),
        ("dup.csv", [*CHANNELS, "q1"], np.c_[d, d[:, 0]], "duplicate column 'q1'"),
        ("short.csv", list(CHANNELS), d[: MIN_SAMPLES - 1], "too short"),
        ("inf.csv", list(CHANNELS), np.where(np.arange(12) == 3, np.inf, d), "non-finite"),
    ]
    for name, header, rows, match in cases:
        p = _csv(tmp_path / name, header, rows)  # type: ignore[arg-type]
        with _raises(match, p):
            load_run(p, "normal")
    rows = [[str(v) for v in r] for r in d]
    rows[10][4] = "1,5"
    p = tmp_path / "comma.csv"
    p.write_text("\n".join([";".join(CHANNELS)] + [";".join(r) for r in rows]))
    with _raises(r"row 12, column 'q5': not a number: '1,5'", p):
        load_run(p, "normal")
    rows = [[str(v) for v in r] for r in d]
    rows[3] = rows[3][:5]
    p = _csv(tmp_path / "ragged.csv", list(CHANNELS), rows)
    with _raises("row 5 has 5 values", p):
        load_run(p, "normal")
    empty = tmp_path / "empty.csv"
    empty.write_text("\n\n")
    with _raises("empty", empty):
        load_run(empty, "normal")
    latin = tmp_path / "latin.csv"
    latin.write_bytes(b"\xff\xfe\x00garbage")
    with _raises("cannot read CSV", latin):
        load_run(latin, "normal")


def test_bad_run_in_folder_names_the_file(tmp_path: Path) -> None:
    root = _factory(tmp_path, 2)
    p = root / "runs" / "repeated" / "run_001.npz"
    np.savez(p, data=np.zeros((50, 12)))
    with _raises("too short", p):
        load_factory(root)


def test_writers_refuse_invalid_data(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="too short"):
        write_run_npz(tmp_path / "r.npz", np.zeros((10, 12)))
    with pytest.raises(DataError, match="non-finite"):
        write_run_csv(tmp_path / "r.csv", np.full((200, 12), np.nan))
    assert list(tmp_path.iterdir()) == []


def test_explicit_split_without_train_runs_warns(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    for s in STATES:
        write_run_npz(tmp_path / "test" / s / "r.npz", _data())
        if s != "missing":
            write_run_npz(tmp_path / "train" / s / "r.npz", _data())
    with caplog.at_level(logging.WARNING, logger="kcfed.data"):
        load_factory(tmp_path)
    assert "'missing' has 1 test run(s) but no training run" in caplog.text


# ----------------------------------------------------------------------------------- split


def _runs(tmp_path: Path, per_state: int = 8) -> list[kd.Run]:
    return list(load_factory(_factory(tmp_path, per_state)).runs)


def test_split_stratified_deterministic_leak_free(tmp_path: Path) -> None:
    runs = _runs(tmp_path)
    train, test = split_runs(runs, test_fraction=0.25, seed=3)
    assert {r.key for r in train}.isdisjoint({r.key for r in test})
    assert len(train) + len(test) == len(runs)
    for s in STATES:
        assert sum(r.state == s for r in test) == 2 and sum(r.state == s for r in train) == 6
    again = split_runs(list(reversed(runs)), test_fraction=0.25, seed=3)
    assert [r.key for r in again[0]] == [r.key for r in train]
    assert [r.key for r in again[1]] == [r.key for r in test]
    other = split_runs(runs, test_fraction=0.25, seed=4)
    assert [r.key for r in other[1]] != [r.key for r in test]


def test_split_small_states_and_train_cap(tmp_path: Path) -> None:
    runs = _runs(tmp_path, 2)
    train, test = split_runs(runs, test_fraction=0.01)
    assert len(test) == 4 and len(train) == 4  # never an empty test split with >= 2 runs
    train, test = split_runs(runs, test_fraction=0.99)
    assert len(train) == 4  # never all runs in test
    one = [r for r in runs if r.key.endswith("run_000.npz")]
    train, test = split_runs(one)
    assert len(train) == 4 and test == []
    runs = _runs(tmp_path / "b", 8)
    full_train, full_test = split_runs(runs, seed=1)
    cap_train, cap_test = split_runs(runs, seed=1, train_runs=3)
    assert [r.key for r in cap_test] == [r.key for r in full_test]  # test set is fixed
    assert {r.key for r in cap_train} <= {r.key for r in full_train}
    assert all(sum(r.state == s for r in cap_train) == 3 for s in STATES)
    with pytest.raises(ValueError):
        split_runs(runs, test_fraction=0.0)
    with pytest.raises(ValueError):
        split_runs(runs, train_runs=0)


def test_explicit_split_honoured(tmp_path: Path) -> None:
    for split, n in (("train", 3), ("test", 2)):
        for s in STATES:
            for i in range(n):
                write_run_npz(tmp_path / split / s / f"{split}{i}.npz", _data(seed=i))
    runs = load_factory(tmp_path).runs
    train, test = split_runs(runs, test_fraction=0.5, seed=9)
    assert all(r.split == "train" for r in train) and len(train) == 12
    assert all(r.split == "test" for r in test) and len(test) == 8
    train, test = split_runs(runs, train_runs=1)
    assert len(train) == 4 and len(test) == 8


# ----------------------------------------------------------------------------------- pipeline


@pytest.mark.parametrize("n", [MIN_SAMPLES, 1296, 5000])
def test_resample_indices_ordered_per_part(n: int) -> None:
    idx = resample_indices(n, np.random.default_rng(0))
    assert idx.shape == (1296,) and idx.dtype == np.int64
    assert (np.diff(idx) >= 0).all() and idx.min() >= 0 and idx.max() < n
    edges = (np.arange(13) * n) // 12
    for i in range(12):
        part = idx[i * 108 : (i + 1) * 108]
        assert edges[i] <= part.min() and part.max() < edges[i + 1]
        if edges[i + 1] - edges[i] >= 108:
            assert len(np.unique(part)) == 108  # without replacement


def test_resample_run_draws_differ() -> None:
    data = _data(600)
    rng = np.random.default_rng(1)
    a, b = resample_run(data, rng), resample_run(data, rng)
    assert a.shape == (1296, 12) and not np.array_equal(a, b)
    ds = make_dataset(_fake_runs(), _fake_runs()[:2], augment=3)
    assert not np.array_equal(ds.x_train[0], ds.x_train[1])


def _fake_runs() -> list[kd.Run]:
    return [
        kd.Run(data=_data(300, seed=i), label=i % 4, state=STATES[i % 4], path=Path(f"r{i}.npz"))
        for i in range(8)
    ]


def test_stats_from_train_only_and_floor() -> None:
    runs = _fake_runs()
    train, test = runs[:6], runs[6:]
    ds1 = make_dataset(train, test, augment=2)
    changed = [
        kd.Run(data=r.data * 100 + 5, label=r.label, state=r.state, path=r.path) for r in test
    ]
    ds2 = make_dataset(train, changed, augment=2)
    assert ds1.stats.equals(ds2.stats)
    np.testing.assert_array_equal(ds1.x_train, ds2.x_train)
    allx = np.concatenate([r.data for r in train]).astype(np.float64)
    np.testing.assert_allclose(ds1.stats.mean, allx.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ds1.stats.std, allx.std(0), rtol=1e-6)
    const = _data(300)
    const[:, 2] = 7.0
    const[:, 5] = 0.0
    st = compute_stats([kd.Run(data=const, label=0, state="normal", path=Path("c.npz"))])
    assert st.std[2] == pytest.approx(7e-3) and st.std[5] == pytest.approx(1e-3)
    assert np.isfinite(st.normalise(const)).all()


def test_to_image_layout() -> None:
    for c in range(12):
        seq = np.zeros((1296, 12), np.float32)
        seq[:, c] = 3.5
        img = to_image(seq)
        assert img.shape == (36, 36) and img.dtype == np.float32
        assert (img[3 * c : 3 * c + 3] == 3.5).all()
        assert (np.delete(img, range(3 * c, 3 * c + 3), axis=0) == 0).all()
    seq = np.zeros((1296, 12), np.float32)
    seq[:, 4] = np.arange(1296)
    img = to_image(seq)
    block_means = np.arange(1296).reshape(108, 12).mean(1)
    np.testing.assert_allclose(img[12:15].ravel(), block_means)  # time left to right, then down
    assert to_image(np.zeros((5, 1296, 12))).shape == (5, 36, 36)


def test_make_dataset_deterministic_and_order_independent() -> None:
    runs = _fake_runs()
    train, test = runs[:6], runs[6:]
    a = make_dataset(train, test, augment=3, test_augment=2, seed=5)
    assert a.x_train.shape == (18, 1, 36, 36) and a.x_train.dtype == np.float32
    assert a.y_train.dtype == np.int64 and a.x_test.shape == (4, 1, 36, 36)
    np.testing.assert_array_equal(a.train_run_ids, np.repeat(np.arange(6), 3))
    np.testing.assert_array_equal(a.y_test, [2, 2, 3, 3])
    b = make_dataset(train, test, augment=3, test_augment=2, seed=5)
    np.testing.assert_array_equal(a.x_train, b.x_train)
    np.testing.assert_array_equal(a.x_test, b.x_test)
    c = make_dataset(list(reversed(train)), test, augment=3, test_augment=2, seed=5)
    assert a.stats.equals(c.stats)
    for i, key in enumerate(a.train_keys):
        j = c.train_keys.index(key)
        np.testing.assert_array_equal(
            a.x_train[a.train_run_ids == i], c.x_train[c.train_run_ids == j]
        )
    d = make_dataset(train, test, augment=3, test_augment=2, seed=6)
    assert not np.array_equal(a.x_train, d.x_train)
    # a run's images do not depend on which other runs are present
    e = make_dataset(train[:2], test, augment=3, seed=5, stats=a.stats)
    np.testing.assert_array_equal(e.x_train, a.x_train[:6])


def test_synthetic_factory_loads(tmp_path: Path) -> None:
    root = write_synthetic_factory(tmp_path, runs_per_state=3, num_samples=200)
    fd = load_factory(root)
    assert len(fd.runs) == 12 and fd.manifest.source == "kcfed.data.synthetic"
    assert {r.path.suffix for r in fd.runs} == {".npz", ".csv"}
    json.loads((root / "kcfed-data.json").read_text())


def test_atomic_writes_are_private_unless_shared(tmp_path: Path) -> None:
    import os
    import stat

    from kcfed.atomic import atomic_open

    shared, private = tmp_path / "new" / "runs.npz", tmp_path / "state.json"
    old = os.umask(0o022)
    try:
        with atomic_open(shared, "w", durable=False, shared=True) as f:
            f.write("one")
        with atomic_open(private, "w") as f:
            f.write("{}")
        with pytest.raises(RuntimeError), atomic_open(shared, "w", shared=True) as f:
            f.write("half")
            raise RuntimeError("killed mid-write")
    finally:
        os.umask(old)
    assert stat.S_IMODE(shared.stat().st_mode) == 0o644  # as a plain open() under umask 022
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert shared.read_text() == "one"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["new", "runs.npz", "state.json"]
