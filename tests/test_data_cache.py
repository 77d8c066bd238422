"""kcfed.data.cache: a folder's images kept on disk, and the fleet's background prefetch."""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from kcfed.client.fleet import Prefetch
from kcfed.data.cache import (
    build_dataset,
    cached_dataset,
    dataset_key,
    folder_digest,
    prepare_cache,
)
from kcfed.data.pipeline import Dataset
from kcfed.errors import DataError

ARGS = dict(test_fraction=0.25, train_runs=None, augment=3, seed=5)


def _same(a: Dataset, b: Dataset) -> None:
    for name in ("x_train", "y_train", "x_test", "y_test", "train_run_ids", "test_run_ids"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.stats.equals(b.stats)
    assert a.train_keys == b.train_keys and a.test_keys == b.test_keys


def _a_csv_run(folder: Path) -> Path:
    return sorted((folder / "runs").rglob("*.csv"))[0]


def test_hit_gives_the_built_images_bit_for_bit(folder: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    _, built = build_dataset(folder, **ARGS)
    m1, first, hit1 = cached_dataset(folder, cache, **ARGS)
    m2, second, hit2 = cached_dataset(folder, cache, **ARGS)
    assert (hit1, hit2) == (False, True)
    assert m1 == m2 and m1.task
    _same(built, first)
    _same(built, second)
    assert [p.name for p in cache.iterdir()] == [f"dataset-{dataset_key(folder, **ARGS)}.npz"]


def test_a_changed_file_or_argument_is_a_miss(folder: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    _, before, _ = cached_dataset(folder, cache, **ARGS)
    for other in ({**ARGS, "seed": 6}, {**ARGS, "augment": 4}, {**ARGS, "train_runs": 2},
                  {**ARGS, "test_fraction": 0.5}):
        assert dataset_key(folder, **other) != dataset_key(folder, **ARGS)
        assert cached_dataset(folder, cache, **other)[2] is False
    assert len(list(cache.glob("dataset-*.npz"))) == 1  # an older key's file is replaced
    cached_dataset(folder, cache, **ARGS)
    # one digit of a CSV run, same size and modification time: only the content differs
    run = _a_csv_run(folder)
    stat, text = run.stat(), run.read_text()
    line = text.splitlines()[5]
    cut = line.rindex(",") + 1  # the last channel's value, its first significant digit
    digit = next(i for i in range(cut, len(line)) if line[i] in "123456789")
    changed = line[:digit] + str(int(line[digit]) % 9 + 1) + line[digit + 1:]
    run.write_text(text.replace(line, changed, 1))
    os.utime(run, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert run.stat().st_size == stat.st_size
    _, ds, hit = cached_dataset(folder, cache, **ARGS)
    assert hit is False
    _same(build_dataset(folder, **ARGS)[1], ds)
    assert not all(
        np.array_equal(getattr(ds, n), getattr(before, n)) for n in ("x_train", "x_test")
    )
    # a new run is a miss too
    shutil.copy(sorted((folder / "runs" / "tilt").iterdir())[0], folder / "runs" / "tilt" / "x.npz")
    _, ds, hit = cached_dataset(folder, cache, **ARGS)
    assert hit is False and "tilt/x.npz" in ds.train_keys + ds.test_keys


def test_hidden_files_and_the_state_folder_do_not_count(folder: Path) -> None:
    before = folder_digest(folder)
    (folder / "runs" / "normal" / ".notes.txt").write_text("hidden")
    (folder / "kcfed-client").mkdir()
    (folder / "kcfed-client" / "history.jsonl").write_text("{}\n")
    assert folder_digest(folder) == before


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other-key"])
def test_a_bad_cache_file_is_rebuilt(
    folder: Path, tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture
) -> None:
    cache = tmp_path / "cache"
    _, good, _ = cached_dataset(folder, cache, **ARGS)
    (path,) = cache.glob("dataset-*.npz")
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:1000])
    elif damage == "garbage":
        path.write_bytes(b"not an npz")
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["key"] = np.array("0" * 24)
        np.savez(path, **arrays)
    with caplog.at_level(logging.WARNING, logger="kcfed.data.cache"):
        _, ds, hit = cached_dataset(folder, cache, **ARGS)
    assert hit is False and "unusable dataset cache" in caplog.text
    _same(good, ds)
    assert cached_dataset(folder, cache, **ARGS)[2] is True  # and the rebuilt file is good


def test_malformed_arrays_are_not_trusted(folder: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cached_dataset(folder, cache, **ARGS)
    (path,) = cache.glob("dataset-*.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["y_train"] = arrays["y_train"] + 7  # labels out of range
    np.savez(path, **arrays)
    _, ds, hit = cached_dataset(folder, cache, **ARGS)
    assert hit is False and int(ds.y_train.max()) < 4


def test_no_cache_dir_writes_nothing_and_errors_still_raise(folder: Path, tmp_path: Path) -> None:
    hit = cached_dataset(folder, None, **ARGS)[2]
    assert hit is False and not (folder / "kcfed-client").exists()
    with pytest.raises(DataError, match="does not exist"):
        cached_dataset(tmp_path / "nowhere", tmp_path / "cache", **ARGS)
    shutil.rmtree(folder / "runs" / "normal")
    for f in sorted((folder / "runs").rglob("*.*"))[1:]:
        f.unlink()  # one run left: no test run
    with pytest.raises(DataError, match="at least one training and one test run"):
        cached_dataset(folder, tmp_path / "cache", **ARGS)
    assert not list((tmp_path / "cache").glob("dataset-*"))


def test_an_unwritable_cache_is_logged_and_skipped(
    folder: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    with caplog.at_level(logging.WARNING, logger="kcfed.data.cache"):
        _, ds, hit = cached_dataset(folder, blocker / "cache", **ARGS)
    assert hit is False and "cannot write the dataset cache" in caplog.text
    _same(build_dataset(folder, **ARGS)[1], ds)


def test_prefetch_builds_what_the_client_reads(factory: Path, tmp_path: Path) -> None:
    from kcfed.client.fault import FaultDiagnosisClient

    folders = [Path(shutil.copytree(factory, tmp_path / f"f{i}")) for i in range(3)]
    bad = tmp_path / "missing"
    args = dict(test_fraction=0.25, train_runs=3, augment=2, seed=1)
    with Prefetch([bad, *folders], lambda f: prepare_cache(f, **args)) as pre:  # type: ignore[arg-type]
        assert pre.pid is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(
            list((f / "kcfed-client" / "cache").glob("dataset-*.npz")) for f in folders
        ):
            time.sleep(0.05)
        pid = pre.pid
    assert pre.pid is None
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)  # stopped and reaped
    for f in folders:
        assert prepare_cache(f, **args) is True  # type: ignore[arg-type]
        client = FaultDiagnosisClient(f, **args)  # type: ignore[arg-type]
        _same(build_dataset(f, **args)[1], client.dataset)  # type: ignore[arg-type]


def test_prefetch_is_stopped_when_the_block_ends(factory: Path, tmp_path: Path) -> None:
    started = tmp_path / "started"

    def slow(folder: Path) -> None:
        started.touch()
        time.sleep(60)

    t0 = time.monotonic()
    with Prefetch([factory], slow) as pre:
        deadline = time.monotonic() + 30
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert started.exists()
        pid = pre.pid
    assert time.monotonic() - t0 < 30
    assert pid is not None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    with Prefetch([], slow) as none:  # nothing to do: no process
        assert none.pid is None
