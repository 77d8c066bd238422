"""Base models from one folder or pooled from several cells' folders (``train-base --data``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kcfed.client.fault import FaultDiagnosisClient, train_base
from kcfed.data import write_synthetic_factory
from kcfed.data.pipeline import pool_datasets
from kcfed.errors import DataError
from kcfed.nn import load_model


@pytest.fixture(scope="module")
def cells(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("cells")
    return [write_synthetic_factory(root / f"cell{i}", runs_per_state=4, seed=i, task="P2",
                                    difficulty=0.5 + i) for i in range(2)]


def _client(folder: Path, tmp: Path) -> FaultDiagnosisClient:
    return FaultDiagnosisClient(folder, state_dir=tmp / folder.name, augment=2, cache=False)


def test_pooled_dataset_keeps_each_folders_own_normalisation(cells: list[Path],
                                                             tmp_path: Path) -> None:
    a, b = (_client(c, tmp_path).dataset for c in cells)
    assert not np.allclose(a.stats.mean, b.stats.mean)  # the cells differ
    pooled = pool_datasets([a, b], ["cell0", "cell1"])
    np.testing.assert_array_equal(pooled.x_train, np.concatenate([a.x_train, b.x_train]))
    np.testing.assert_array_equal(pooled.y_test, np.concatenate([a.y_test, b.y_test]))
    assert pooled.stats is a.stats
    assert pooled.train_keys == (tuple(f"cell0/{k}" for k in a.train_keys)
                                 + tuple(f"cell1/{k}" for k in b.train_keys))
    # run ids index the pooled keys: every image points at a run of its own folder
    n0 = len(a.train_keys)
    assert pooled.train_run_ids[len(a.y_train):].min() == n0
    assert [pooled.train_keys[i] for i in pooled.train_run_ids[:len(a.y_train)]] == [
        f"cell0/{a.train_keys[i]}" for i in a.train_run_ids]
    with pytest.raises(ValueError, match="one name per dataset"):
        pool_datasets([a, b], ["cell0"])


def test_train_base_pools_several_folders(cells: list[Path], tmp_path: Path) -> None:
    meta = train_base(cells, tmp_path / "P2.npz", epochs=1, augment=2)
    assert meta["source"] == [str(c) for c in cells]
    assert meta["task"] == "P2"
    arrays, stats, saved = load_model(tmp_path / "P2.npz")
    assert saved["source"] == meta["source"] and arrays
    first = _client(cells[0], tmp_path).dataset.stats
    np.testing.assert_array_equal(stats.mean, first.mean)  # the first folder's statistics
    one = train_base(cells[0], tmp_path / "one.npz", epochs=1, augment=2)
    assert one["source"] == str(cells[0])


def test_train_base_refuses_folders_of_another_task(cells: list[Path], tmp_path: Path) -> None:
    other = write_synthetic_factory(tmp_path / "gear", runs_per_state=4, task="G2")
    with pytest.raises(DataError, match="one task's recordings"):
        train_base([cells[0], other], tmp_path / "x.npz", epochs=1, augment=2)
    assert not (tmp_path / "x.npz").exists()


def test_train_base_cli_takes_data_twice(cells: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "m.npz"
    res = subprocess.run(
        [sys.executable, "-m", "kcfed.client.cli", "train-base", "--data", str(cells[0]),
         "--data", str(cells[1]), "--out", str(out), "--epochs", "1", "--augment", "2"],
        capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "base model of task P2 written to" in res.stdout
    assert load_model(out)[2]["source"] == [str(c) for c in cells]
