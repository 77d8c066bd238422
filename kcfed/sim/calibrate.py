"""Calibrate the simulator's difficulty against the paper's CNN and pipeline.

Two measurements, both on simulated runs (30 per task and state by default):

1. **Few-shot baseline** (paper section 6.1, Table 2): per task and split, each state's runs are
   shuffled once; the last ``test_runs`` are the test runs and the first 5 / 15 / 25 the training
   runs ("Period = 5/15/25"), so every size is tested on the same held-out runs. The CNN
   (:class:`kcfed.nn.FaultCNN`) is trained with :func:`kcfed.nn.train_epochs` on
   :func:`kcfed.data.make_dataset` images and scored with :func:`kcfed.nn.evaluate`.
2. **Cross-task matrix** (what SCM, paper section 5.1, relies on): a model trained on one task's
   25 runs per state is tested on the held-out runs of every other task.

Normalisation on another task's data: a base model is evaluated with the **target's own
statistics** (per-channel mean/std of the target factory's training split), because that is what
a kcfed client does with a received base model: it knows only its own data. The matrix reports
that; the source's statistics would make families even more distinct (joint positions differ by
station) but no client has them.

Stations: with ``stations="distinct"`` every task is simulated at its own station, the one its
first factory folder gets (:func:`~kcfed.sim.params.station_for` of ``(seed, task, 0)``), so the
cross-task matrix measures base models carried to another cell; ``"same"`` puts every task at
the reference cell.

Reference cells: with ``reference_cells`` N > 1 a cross-matrix source model is trained on
``ceil(cross_size / N)`` runs per state from each of N other cells (the stations of the task's
copies 1..N, run indices after the target's), each cell's images normalised by its own
statistics, and tested on the targets' held-out runs at their own cells, as a base model pooled
from several reference cells (``kcfed-client train-base --data A --data B``) meets a client
in yet another cell. The diagonal then measures a task carried to a cell it was not trained in.

Channels: ``channels="task"`` measures the same with the task channel set (the tool's pose in
the fixture frame and the estimated wrench at it) instead of the joint set.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.sim.generate import RunStore, cache_root, simulate_runs
from kcfed.sim.params import CHANNEL_SETS, STATION_MODES, SimParams, check_wrench, station_for
from kcfed.sim.tasks import STATES, get_task

__all__ = ["CalibrationConfig", "format_report", "run_calibration"]


@dataclass(frozen=True)
class CalibrationConfig:
    """What to measure; the defaults take a few minutes on 2 cores."""

    tasks: tuple[str, ...] = ("P1", "G1", "R1")
    sizes: tuple[int, ...] = (5, 15, 25)
    splits: int = 2
    runs: int = 30
    test_runs: int = 5
    epochs: int = 20
    #: at least this many optimiser steps (small training sets get more epochs), so a 5-run
    #: model is trained to convergence like a 25-run one ("until it hardly changes").
    min_steps: int = 300
    augment: int = 10
    lr: float = 1e-3
    batch_size: int = 32
    cross: bool = True
    #: tasks of the cross matrix (trained on each, tested on each).
    cross_tasks: tuple[str, ...] = ("P1", "P2", "G1", "G2", "R1")
    cross_size: int = 25
    seed: int = 0
    #: ``same`` or ``distinct`` (see the module docstring).
    stations: str = "same"
    #: the channel set the runs record: ``joint`` or ``task`` (see the module docstring).
    channels: str = "joint"
    #: how the task channels' wrench is obtained: ``estimate`` or ``wrist``.
    wrench: str = "estimate"
    #: cells a cross-matrix source model is trained in (see the module docstring).
    reference_cells: int = 1

    def __post_init__(self) -> None:
        check_wrench(self.wrench, self.channels)
        if self.channels not in CHANNEL_SETS:
            raise ValueError(f"channels must be one of {', '.join(CHANNEL_SETS)}, "
                             f"got {self.channels!r}")
        if self.stations not in STATION_MODES:
            raise ValueError(f"stations must be one of {', '.join(STATION_MODES)}, "
                             f"got {self.stations!r}")
        if self.reference_cells < 1:
            raise ValueError(f"reference_cells must be >= 1, got {self.reference_cells}")
        if max(self.sizes) + self.test_runs > self.runs:
            raise ValueError(f"sizes up to {max(self.sizes)} plus {self.test_runs} test runs "
                             f"need runs >= {max(self.sizes) + self.test_runs}, got {self.runs}")


def _runs_of(store: RunStore, task: str, state: str, ids: Sequence[int]) -> list[Any]:
    from kcfed.data import Run

    return [Run(data=store[(task, state)][i], label=STATES.index(state), state=state,
                path=Path(f"run_{i:03d}.npz")) for i in ids]


def _split(config: CalibrationConfig, task: str, split: int,
           n_train: int) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Per state: (train ids, test ids); the test ids do not depend on ``n_train``."""
    train, test = {}, {}
    for s in STATES:
        rng = np.random.default_rng([config.seed, zlib.crc32(task.encode()), STATES.index(s),
                                     split, 11])
        order = [int(i) for i in rng.permutation(config.runs)]
        test[s] = sorted(order[-config.test_runs:])
        train[s] = sorted(order[:n_train])
    return train, test


def _dataset(config: CalibrationConfig, store: RunStore, task: str, split: int,
             n_train: int, stats: Any = None) -> Any:
    from kcfed.data import make_dataset

    train_ids, test_ids = _split(config, task, split, n_train)
    train = [r for s in STATES for r in _runs_of(store, task, s, train_ids[s])]
    test = [r for s in STATES for r in _runs_of(store, task, s, test_ids[s])]
    return make_dataset(train, test, augment=config.augment, seed=config.seed + split,
                        stats=stats)


def _train(config: CalibrationConfig, data: Any, seed: int) -> tuple[Any, float]:
    """A fresh CNN trained on ``data``; returns it and its last-epoch training accuracy."""
    import torch

    from kcfed.nn import FaultCNN, train_epochs

    torch.manual_seed(seed)
    model = FaultCNN()
    steps_per_epoch = math.ceil(len(data.x_train) / config.batch_size)
    epochs = max(config.epochs, math.ceil(config.min_steps / steps_per_epoch))
    stats = train_epochs(model, data.x_train, data.y_train, epochs=epochs, lr=config.lr,
                         batch_size=config.batch_size, seed=seed)
    return model, float(stats["accuracy"])


def run_calibration(
    config: CalibrationConfig,
    params: SimParams,
    *,
    cache: str | os.PathLike[str] | None = None,
    workers: int = 1,
    out: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Simulate (cached under ``cache``), train and test; return (and write to ``out``) a report.

    The report holds ``baseline[task][size]`` = list of test accuracies (one per split),
    ``baseline_mean[size]``, ``confusion[task][size]`` (4 × 4 counts, rows = true state) and, if
    asked, ``cross[source][target]`` accuracies.
    """
    import torch

    from kcfed.nn import evaluate, predict_proba

    torch.set_num_threads(1)
    tasks = list(dict.fromkeys([*config.tasks, *(config.cross_tasks if config.cross else ())]))
    for t in tasks:
        get_task(t)
    root = (cache_root(cache, params, config.seed, config.channels) if cache is not None
            else None)
    at = {t: station_for(config.stations, config.seed, t, 0, config.wrench) for t in tasks}
    store = simulate_runs(tasks, config.runs, params, config.seed, workers=workers, cache=root,
                          stations=at, channels=config.channels)

    total = len(config.tasks) * len(config.sizes) * config.splits + (
        len(config.cross_tasks) if config.cross else 0)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    baseline: dict[str, dict[str, list[float]]] = {}
    confusion: dict[str, dict[str, list[list[int]]]] = {}
    train_acc: dict[str, dict[str, list[float]]] = {}
    for task in config.tasks:
        baseline[task], confusion[task], train_acc[task] = {}, {}, {}
        for size in config.sizes:
            accs, fits = [], []
            counts = np.zeros((len(STATES), len(STATES)), dtype=np.int64)
            for split in range(config.splits):
                data = _dataset(config, store, task, split, size)
                model, fit = _train(config, data, seed=config.seed * 1000 + split)
                fits.append(round(fit, 4))
                accs.append(round(evaluate(model, data.x_test, data.y_test)[1], 4))
                pred = predict_proba(model, data.x_test).argmax(1)
                np.add.at(counts, (data.y_test, pred), 1)
                tick()
            baseline[task][str(size)] = accs
            train_acc[task][str(size)] = fits
            confusion[task][str(size)] = counts.tolist()
    report: dict[str, Any] = {
        "config": asdict(config),
        "sim_params": params.to_dict(),
        "stations": {t: at[t].to_dict() for t in tasks},
        "baseline": baseline,
        "train_accuracy": train_acc,
        "confusion": confusion,
        "confusion_axes": "rows: true state, columns: predicted, in STATES order; test images "
                          "summed over splits",
        "baseline_mean": {
            str(size): round(float(np.mean([baseline[t][str(size)] for t in config.tasks])), 4)
            for size in config.sizes
        },
    }
    if config.cross:
        targets = {t: _dataset(config, store, t, 0, config.cross_size) for t in config.cross_tasks}
        sources = dict(targets)
        if config.reference_cells > 1:
            sources, cells_at = _reference_sources(config, params, root, workers)
            report["reference_stations"] = {
                t: [st.to_dict() for st in cells_at[t]] for t in config.cross_tasks}
        cross: dict[str, dict[str, float]] = {}
        for src in config.cross_tasks:
            model, _ = _train(config, sources[src], seed=config.seed * 1000 + 99)
            # Each target is scored with its own train-split statistics (see module docstring).
            cross[src] = {dst: round(evaluate(model, d.x_test, d.y_test)[1], 4)
                          for dst, d in targets.items()}
            tick()
        report["cross"] = cross
        report["cross_summary"] = _cross_summary(cross)
        report["cross_normalisation"] = "target's own training-split statistics"
    if out is not None:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1) + "\n")
    return report


def _reference_sources(config: CalibrationConfig, params: SimParams, cache: Path | None,
                       workers: int) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """Per cross task: the pooled training set of its ``reference_cells`` cells, and their
    stations (see the module docstring)."""
    from kcfed.data import Run, make_dataset
    from kcfed.data.pipeline import pool_datasets
    from kcfed.sim.generate import simulate_keys

    n = config.reference_cells
    per = -(-config.cross_size // n)
    cells_at = {t: [station_for(config.stations, config.seed, t, k, config.wrench)
                    for k in range(1, n + 1)] for t in config.cross_tasks}
    ids = {k: range(config.runs + k * per, config.runs + (k + 1) * per) for k in range(n)}
    keys = [(t, cells_at[t][k], s, r) for t in config.cross_tasks for k in range(n)
            for s in STATES for r in ids[k]]
    done = simulate_keys(keys, params, config.seed, workers=workers, cache=cache,
                         channels=config.channels)
    sources = {}
    for t in config.cross_tasks:
        parts = []
        for k in range(n):
            runs = [Run(data=done[(t, cells_at[t][k], s, r)], label=STATES.index(s), state=s,
                        path=Path(f"run_{r:03d}.npz")) for s in STATES for r in ids[k]]
            parts.append(make_dataset(runs, runs[:1], augment=config.augment, seed=config.seed))
        sources[t] = pool_datasets(parts, [f"cell{k + 1}" for k in range(n)])
    return sources, cells_at


def _cross_summary(cross: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per source task: mean accuracy on itself, on its family's other variants, per family."""
    out: dict[str, dict[str, float]] = {}
    for src, row in cross.items():
        fam = get_task(src).family
        groups: dict[str, list[float]] = {"self": [row[src]]}
        for dst, acc in row.items():
            if dst == src:
                continue
            g = "family" if get_task(dst).family == fam else get_task(dst).family
            groups.setdefault(g, []).append(acc)
        out[src] = {g: round(float(np.mean(v)), 4) for g, v in groups.items()}
    return out


def format_report(report: dict[str, Any]) -> str:
    """The report as plain-text tables."""
    lines = []
    sizes = list(report["baseline_mean"])
    lines.append("test accuracy (mean over splits) by train runs per state")
    lines.append("task   " + "".join(f"{'n=' + s:>10}" for s in sizes))
    for task, row in report["baseline"].items():
        lines.append(f"{task:<7}" + "".join(f"{np.mean(row[s]):>10.3f}" for s in sizes))
    lines.append("mean   " + "".join(f"{report['baseline_mean'][s]:>10.3f}" for s in sizes))
    if "cross" in report:
        cross = report["cross"]
        names = list(cross)
        lines.append("")
        lines.append("cross-task accuracy: rows = trained on, columns = tested on "
                     "(target's own normalisation)")
        cells = report.get("config", {}).get("reference_cells", 1)
        if cells > 1:
            lines.append(f"each row's model trained in {cells} other cells of its task, pooled")
        lines.append("       " + "".join(f"{n:>7}" for n in names))
        for src in names:
            lines.append(f"{src:<7}" + "".join(f"{cross[src][d]:>7.3f}" for d in names))
        lines.append("")
        lines.append("per source: mean accuracy on itself / its family's other variants / "
                     "each other family")
        for src, groups in report.get("cross_summary", {}).items():
            lines.append(f"{src:<7}" + "  ".join(f"{g}={a:.3f}" for g, a in groups.items()))
    return "\n".join(lines)
