"""From runs to CNN images: split, resample (augment), normalise, reshape to 36 × 36.

The KCFed paper, section 4.1.3 ("Data processing and augmentation"), and section 4.1.1 (the
36 × 36 input of the CNN of Table 1):

1. Runs are split into train and test **per state, before augmenting**, so no draw of a run is
   in both sets (:func:`split_runs`; an explicit ``train/`` + ``test/`` folder split is used as is).
2. Each run ("period") is cut into :data:`NUM_SEGMENTS` = 12 equal parts; from each part 108
   sample indices are drawn at random (sorted; without replacement when the part has at least
   108 samples, with replacement otherwise) and joined in order: a ``(1296, 12)`` sequence
   (:func:`resample_run`). Repeating the draw gives the augmented copies (the paper's answer to
   the few-shot problem).
3. Each channel is normalised with the mean and std of the **training runs only**
   (:func:`compute_stats`: over all raw samples of the training runs; std floored at
   ``1e-3 · max(1, |mean|)`` so near-constant channels stay finite and their noise is not blown up).
4. The 1296 steps are averaged in blocks of 12 (108 points per channel) and channel ``c`` fills
   rows ``3c .. 3c+2`` of the 36 × 36 image, 36 points per row, time left to right
   (:func:`to_image`): 12 horizontal bands, one per channel, of whichever channel set the
   folder holds (``kcfed.data.format.CHANNEL_SETS``: the joint or the task set).

All randomness is derived from ``(seed, stream, run key)`` (``stream`` is ``"train"`` or
``"test"``; the key is ``[split/]state/file name``), so a run's images do not depend on the
order of the runs or on which other runs are present. numpy only; no torch here.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kcfed.data.format import CHANNEL_SETS, STATES, Run
from kcfed.errors import DataError

__all__ = [
    "IMAGE_SIZE",
    "NUM_SEGMENTS",
    "POINTS_PER_SEGMENT",
    "SEQ_LEN",
    "STD_FLOOR",
    "ChannelStats",
    "Dataset",
    "compute_stats",
    "images_from_data",
    "images_from_runs",
    "make_dataset",
    "pool_datasets",
    "resample_indices",
    "resample_run",
    "split_runs",
    "to_image",
]

logger = logging.getLogger(__name__)

IMAGE_SIZE = 36
SEQ_LEN = IMAGE_SIZE * IMAGE_SIZE  # 1296
NUM_SEGMENTS = 12
POINTS_PER_SEGMENT = SEQ_LEN // NUM_SEGMENTS  # 108
#: channels per sample: 12 in every channel set (joint or task)
NUM_CHANNELS = len(CHANNEL_SETS["joint"])
ROWS_PER_CHANNEL = IMAGE_SIZE // NUM_CHANNELS  # 3 image rows per channel
POINTS_PER_CHANNEL = ROWS_PER_CHANNEL * IMAGE_SIZE  # 108 image pixels per channel
BLOCK = SEQ_LEN // POINTS_PER_CHANNEL  # 12 time steps averaged into one pixel
STD_FLOOR = 1e-3
"""std of a channel is floored at ``STD_FLOOR * max(1, |mean|)``."""


def _key_int(text: str) -> int:
    """A stable 64-bit integer of a string (Python's ``hash`` is salted per process)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "big")


def _rng(seed: int, *parts: str) -> np.random.Generator:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    return np.random.default_rng([int(seed), *(_key_int(p) for p in parts)])


def _sorted_runs(runs: Sequence[Run]) -> list[Run]:
    return sorted(runs, key=lambda r: (r.label, r.key))


# ----------------------------------------------------------------------------------- split


def split_runs(
    runs: Sequence[Run],
    *,
    test_fraction: float = 0.25,
    train_runs: int | None = None,
    seed: int = 0,
) -> tuple[list[Run], list[Run]]:
    """Split runs into (train, test) per state, before any augmentation.

    - Folder without a split: per state, the runs (sorted by key) are permuted by a generator
      seeded with ``(seed, state)``; the first ``round(n · test_fraction)`` are test runs, at least
      one when the state has ≥ 2 runs and never all of them (a state with a single run puts it in
      train). The rest are train runs, capped at ``train_runs`` per state if given (the paper's
      ``Period = 25/15/5`` experiments): the test runs do not depend on ``train_runs``.
    - Folder with an explicit split (every run has ``split``): used as is; ``train_runs`` still
      caps the train runs per state (a seeded choice).

    Both lists are ordered by (label, key). The result depends only on the set of runs and the
    arguments, never on the input order.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    if train_runs is not None and (isinstance(train_runs, bool) or train_runs < 1):
        raise ValueError(f"train_runs must be >= 1 or None, got {train_runs!r}")
    splits = {r.split for r in runs}
    explicit = splits != {None}
    if explicit and None in splits:
        raise DataError("some runs have an explicit train/test split and some do not")
    train: list[Run] = []
    test: list[Run] = []
    for state in STATES:
        group = _sorted_runs([r for r in runs if r.state == state])
        if explicit:
            state_train = [r for r in group if r.split == "train"]
            state_test = [r for r in group if r.split == "test"]
        else:
            n = len(group)
            order = _rng(seed, "split", state).permutation(n)
            n_test = min(max(math.floor(n * test_fraction + 0.5), 1), n - 1) if n >= 2 else 0
            state_test = [group[i] for i in order[:n_test]]
            state_train = [group[i] for i in order[n_test:]]
            if n == 1:
                logger.warning("state %r has a single run: it goes to train, none to test", state)
        if train_runs is not None and len(state_train) > train_runs:
            keep = _rng(seed, "cap", state).permutation(len(state_train))[:train_runs]
            state_train = [state_train[i] for i in sorted(keep)]
        train += _sorted_runs(state_train)
        test += _sorted_runs(state_test)
    return train, test


# ----------------------------------------------------------------------------------- resample


def resample_indices(num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """Draw :data:`SEQ_LEN` sorted sample indices: 108 from each of 12 equal parts, in order.

    Within a part of ``L`` samples the draw is without replacement if ``L >= 108``, else with
    replacement. Returns int64 ``(1296,)``, non-decreasing.
    """
    if num_samples < NUM_SEGMENTS:
        raise ValueError(f"a run needs at least {NUM_SEGMENTS} samples, got {num_samples}")
    edges = (np.arange(NUM_SEGMENTS + 1, dtype=np.int64) * num_samples) // NUM_SEGMENTS
    out = np.empty(SEQ_LEN, dtype=np.int64)
    for i in range(NUM_SEGMENTS):
        start, length = int(edges[i]), int(edges[i + 1] - edges[i])
        if length >= POINTS_PER_SEGMENT:
            idx = rng.choice(length, POINTS_PER_SEGMENT, replace=False)
        else:
            idx = rng.integers(0, length, POINTS_PER_SEGMENT)
        out[i * POINTS_PER_SEGMENT : (i + 1) * POINTS_PER_SEGMENT] = np.sort(idx) + start
    return out


def resample_run(data: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One augmented copy of a run: ``(T, 12)`` → ``(1296, 12)`` (see :func:`resample_indices`)."""
    arr = np.asarray(data)
    if arr.ndim != 2 or arr.shape[1] != NUM_CHANNELS:
        raise ValueError(f"data must have shape (T, {NUM_CHANNELS}), got {arr.shape}")
    return arr[resample_indices(arr.shape[0], rng)]


# ----------------------------------------------------------------------------------- normalise


@dataclass(frozen=True, eq=False)
class ChannelStats:
    """Per-channel mean and std (float32 ``(12,)``) used to normalise every image."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        for name in ("mean", "std"):
            arr = np.array(getattr(self, name), dtype=np.float32)
            if arr.shape != (NUM_CHANNELS,) or not np.isfinite(arr).all():
                raise ValueError(f"ChannelStats.{name} must be finite with shape (12,)")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if (self.std <= 0).any():
            raise ValueError("ChannelStats.std must be > 0")

    def normalise(self, data: np.ndarray) -> np.ndarray:
        """``(data - mean) / std`` per channel (last axis), float32."""
        return ((np.asarray(data, dtype=np.float32) - self.mean) / self.std).astype(np.float32)

    def equals(self, other: ChannelStats) -> bool:
        """Bit-for-bit equality."""
        return bool(np.array_equal(self.mean, other.mean) and np.array_equal(self.std, other.std))


def compute_stats(train_runs: Sequence[Run]) -> ChannelStats:
    """Mean and std per channel over all raw samples of the **training** runs.

    Raw samples (not the resampled copies), so the stats do not depend on the augmentation
    count or seed; each sample weighs the same. std is floored at ``1e-3 · max(1, |mean|)``.
    Computed in float64 over the runs sorted by key: independent of their order.
    """
    if not train_runs:
        raise ValueError("compute_stats needs at least one training run")
    allx = np.concatenate([r.data for r in _sorted_runs(train_runs)]).astype(np.float64)
    mean = allx.mean(axis=0)
    std = allx.std(axis=0)
    std = np.maximum(std, STD_FLOOR * np.maximum(1.0, np.abs(mean)))
    return ChannelStats(mean=mean.astype(np.float32), std=std.astype(np.float32))


# ----------------------------------------------------------------------------------- image


def to_image(seq_norm: np.ndarray) -> np.ndarray:
    """``(..., 1296, 12)`` normalised sequence(s) → ``(..., 36, 36)`` float32 image(s).

    Steps are averaged in blocks of 12 (108 points per channel); channel ``c`` fills rows
    ``3c .. 3c+2``, 36 points per row, time running left to right then down.
    """
    arr = np.asarray(seq_norm, dtype=np.float32)
    if arr.shape[-2:] != (SEQ_LEN, NUM_CHANNELS):
        raise ValueError(f"expected shape (..., {SEQ_LEN}, {NUM_CHANNELS}), got {arr.shape}")
    lead = arr.shape[:-2]
    points = arr.reshape(*lead, POINTS_PER_CHANNEL, BLOCK, NUM_CHANNELS).mean(axis=-2)
    bands = np.swapaxes(points, -1, -2)  # (..., 12 channels, 108 points)
    return np.ascontiguousarray(bands.reshape(*lead, IMAGE_SIZE, IMAGE_SIZE), dtype=np.float32)


def images_from_data(
    data: np.ndarray, stats: ChannelStats, *, draws: int, rng: np.random.Generator
) -> np.ndarray:
    """``draws`` augmented images of one ``(T, 12)`` recording: ``(draws, 1, 36, 36)`` float32."""
    if isinstance(draws, bool) or draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws!r}")
    arr = np.asarray(data, dtype=np.float32)
    idx = np.stack([resample_indices(arr.shape[0], rng) for _ in range(draws)])
    return to_image(stats.normalise(arr[idx]))[:, None]


def images_from_runs(
    runs: Sequence[Run],
    stats: ChannelStats,
    *,
    draws: int,
    seed: int,
    stream: str = "train",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images of many runs: ``(x (N,1,36,36) float32, y (N,) int64, run_ids (N,) int64)``.

    ``run_ids[i]`` is the index in ``runs`` of the run image ``i`` came from. Each run's draws use
    a generator seeded with ``(seed, stream, run.key)``: the same run gives the same images
    whatever the order of ``runs``. Use ``stream="test"`` for test runs (make_dataset does) and
    any other name (e.g. ``"diagnose"``) for new recordings.
    """
    if not runs:
        empty = np.zeros((0, 1, IMAGE_SIZE, IMAGE_SIZE), np.float32)
        return empty, np.zeros(0, np.int64), np.zeros(0, np.int64)
    xs = [images_from_data(r.data, stats, draws=draws, rng=_rng(seed, stream, r.key)) for r in runs]
    y = np.repeat(np.array([r.label for r in runs], dtype=np.int64), draws)
    ids = np.repeat(np.arange(len(runs), dtype=np.int64), draws)
    return np.concatenate(xs), y, ids


@dataclass(frozen=True, eq=False)
class Dataset:
    """CNN-ready images of a split: ``x_*`` ``(N, 1, 36, 36)`` float32, ``y_*`` int64 labels.

    ``*_run_ids[i]`` is the index in ``*_keys`` (and in the run list given to
    :func:`make_dataset`) of the run image ``i`` came from, for per-run accuracy.
    """

    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray
    stats: ChannelStats
    train_run_ids: np.ndarray
    test_run_ids: np.ndarray
    train_keys: tuple[str, ...]
    test_keys: tuple[str, ...]

    @property
    def num_classes(self) -> int:
        return len(STATES)


def pool_datasets(datasets: Sequence[Dataset], names: Sequence[str]) -> Dataset:
    """One dataset of several factories' images, each normalised by its own statistics (the
    way a client normalises a received base model's input: with its own data's), run keys
    ``<name>/<key>``; the statistics kept are the first's."""
    if len(datasets) != len(names) or not datasets:
        raise ValueError("pool_datasets needs one name per dataset, and at least one")

    def ids(part: str) -> np.ndarray:
        out, offset = [], 0
        for ds in datasets:
            out.append(getattr(ds, f"{part}_run_ids") + offset)
            offset += len(getattr(ds, f"{part}_keys"))
        return np.concatenate(out)

    def keys(part: str) -> tuple[str, ...]:
        return tuple(f"{n}/{k}" for n, ds in zip(names, datasets, strict=True)
                     for k in getattr(ds, f"{part}_keys"))

    return Dataset(
        x_train=np.concatenate([ds.x_train for ds in datasets]),
        y_train=np.concatenate([ds.y_train for ds in datasets]),
        x_test=np.concatenate([ds.x_test for ds in datasets]),
        y_test=np.concatenate([ds.y_test for ds in datasets]),
        stats=datasets[0].stats,
        train_run_ids=ids("train"),
        test_run_ids=ids("test"),
        train_keys=keys("train"),
        test_keys=keys("test"),
    )


def make_dataset(
    train_runs: Sequence[Run],
    test_runs: Sequence[Run],
    *,
    augment: int = 10,
    test_augment: int | None = None,
    seed: int = 0,
    stats: ChannelStats | None = None,
) -> Dataset:
    """Build the train/test images: ``augment`` draws per train run, ``test_augment`` (default
    ``augment``) per test run, normalised with ``stats`` (default: :func:`compute_stats` of the
    train runs). Deterministic under ``seed``; a run's images do not depend on run order."""
    if stats is None:
        stats = compute_stats(train_runs)
    t_aug = augment if test_augment is None else test_augment
    x_tr, y_tr, id_tr = images_from_runs(train_runs, stats, draws=augment, seed=seed)
    x_te, y_te, id_te = images_from_runs(test_runs, stats, draws=t_aug, seed=seed, stream="test")
    return Dataset(
        x_train=x_tr,
        y_train=y_tr,
        x_test=x_te,
        y_test=y_te,
        stats=stats,
        train_run_ids=id_tr,
        test_run_ids=id_te,
        train_keys=tuple(r.key for r in train_runs),
        test_keys=tuple(r.key for r in test_runs),
    )
