"""The whole path of a robot's recording: simulate -> ROS 2 bag -> ``kcfed-data import`` -> train.

The same simulated runs are written twice, as kcfed's factory folder (NPZ) and as a robot would
record them (one bag of ``/joint_states`` at 250 Hz with shuffled joint names, and a labels file);
the bag is imported with the real command. Each imported run must be its original (resampled
twice, so equal within interpolation error), and a CNN trained on the imported runs must score
what one trained on the NPZ runs scores, within noise.
"""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _train_accuracy(train: list, test: list) -> float:
    import torch

    from kcfed.data import make_dataset
    from kcfed.nn import FaultCNN, evaluate, train_epochs

    data = make_dataset(train, test, augment=6, seed=0)
    torch.manual_seed(0)
    model = FaultCNN()
    train_epochs(model, data.x_train, data.y_train, epochs=15, lr=1e-3, batch_size=32, seed=0)
    return evaluate(model, data.x_test, data.y_test)[1]


def test_simulate_bag_import_train_matches_the_npz_path(tmp_path: Path) -> None:
    from kcfed.data import Run, load_factory
    from kcfed.sim import SimParams
    from kcfed.sim.generate import plan_factories, simulate_runs, write_factory, write_factory_bag

    (plan,) = plan_factories("P1", runs=12, copies=1, train_runs=5, test_runs=3, test_pool=4,
                             seed=0)
    store = simulate_runs(["P1"], 12, SimParams(), 0, workers=1, cache=tmp_path / "cache")
    npz = write_factory(tmp_path / "npz", plan, store, params=SimParams(), seed=0)
    raw = write_factory_bag(tmp_path / "raw", plan, store, seed=0, rate_hz=250.0)
    out = subprocess.run(
        [sys.executable, "-m", "kcfed.data.cli", "import", str(raw / "bag"),
         "--labels", str(raw / "labels.csv"), "--out", str(tmp_path / "imported")],
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    imported = load_factory(tmp_path / "imported")
    original = load_factory(npz)
    assert len(imported.runs) == len(original.runs) == 4 * (5 + 3)

    with (raw / "labels.csv").open() as f:  # the split each span was recorded for
        split_of = {(round(float(r["start"]), 3), r["label"]): r["split"]
                    for r in csv.DictReader(f)}
    entries = {e["run"]: e for e in imported.manifest.meta["imports"]}
    by_split: dict[str, list[Run]] = {"train": [], "test": []}
    matched: set[str] = set()
    for run in imported.runs:
        entry = entries[f"{run.state}/{run.path.name}"]
        split = split_of[(round(float(entry["start"]), 3), run.state)]
        by_split[split].append(run)
        # its original: same split and state, the closest recording
        pool = [r for r in original.runs if r.split == split and r.state == run.state]
        diffs = []
        for r in pool:
            n = min(r.num_samples, run.num_samples)
            diffs.append(float(np.abs(r.data[:n] - run.data[:n]).mean()))
        best = pool[int(np.argmin(diffs))]
        assert abs(best.num_samples - run.num_samples) <= 1
        # resampled 120 -> 250 -> 120 Hz linearly: off by interpolation error only (largest at
        # contact spikes and torque noise), a small share of the signal's range and far less
        # than the difference to any other run of its state
        span = float(np.ptp(best.data, axis=0).max())
        assert min(diffs) < 0.03 * span, (run.key, min(diffs), span)
        assert min(diffs) < 0.5 * sorted(diffs)[1], (run.key, sorted(diffs))
        matched.add(best.key)
    assert len(matched) == len(original.runs)  # each original imported exactly once

    npz_acc = _train_accuracy([r for r in original.runs if r.split == "train"],
                              [r for r in original.runs if r.split == "test"])
    bag_acc = _train_accuracy(by_split["train"], by_split["test"])
    print(f"test accuracy: NPZ path {npz_acc:.3f}, bag path {bag_acc:.3f}")
    assert abs(npz_acc - bag_acc) <= 0.25, (npz_acc, bag_acc)
    assert min(npz_acc, bag_acc) > 0.4  # 4 states: chance is 0.25
