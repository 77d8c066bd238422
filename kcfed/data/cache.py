"""A factory folder's CNN images, built once and kept on disk beside the client's state.

Building the train/test images of a folder (:func:`build_dataset`: load and validate every run,
split, resample 10 draws of 12 segments each, normalise) takes about 0.12 s of CPU for the
52 runs of a simulated factory, and grows with the folder; 70 % of it is numpy's seeded draws,
whose exact stream the pipeline's reproducibility depends on. A client that restarts (after a
crash, for the next federation, or 16 of them forked at once by a fleet) gets the same images
from :func:`cached_dataset` in a few milliseconds instead.

The cache is keyed by everything the images depend on: the bytes of the manifest and of every
file under ``runs/``, ``train/`` and ``test/`` (path, size and content, hashed with BLAKE2b;
never by modification time), the split and augmentation arguments, :data:`CACHE_VERSION` (raised
whenever the pipeline's output changes) and numpy's version (its generators' streams are only
promised within a version). A changed file, argument or version is a miss, and the images are
rebuilt. One file per folder and key (``dataset-<key>.npz``); an older key's file is removed
when a new one is written. Files are written atomically (temporary file, rename); a cache file
that cannot be read or does not match its key is logged and rebuilt, never trusted. It lives in
the client's state folder (``<data>/kcfed-client/`` by default), so it is as local as the data:
nothing of it goes on the wire.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import atomic_open
from kcfed.data.format import (
    CLIENT_DIR_NAME,
    MANIFEST_NAME,
    STATES,
    FactoryData,
    Manifest,
    load_factory,
    read_manifest,
)
from kcfed.data.pipeline import ChannelStats, Dataset, make_dataset, split_runs
from kcfed.errors import DataError

__all__ = [
    "CACHE_DIR_NAME",
    "CACHE_VERSION",
    "build_dataset",
    "cached_dataset",
    "dataset_key",
    "folder_digest",
    "prepare_cache",
]

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Raised whenever :func:`build_dataset` would give other images for the same inputs."""

CACHE_DIR_NAME = "cache"
"""The cache's folder inside a client's state folder."""

_DATA_DIRS = ("runs", "train", "test")
_PREFIX = "dataset-"


def folder_digest(root: str | os.PathLike[str]) -> str:
    """A BLAKE2b digest of the manifest and of every visible file under ``runs/``, ``train/`` and
    ``test/``: relative path, size and bytes, in sorted order (hex, 32 characters)."""
    base = Path(root)
    h = hashlib.blake2b(digest_size=16)
    files = [base / MANIFEST_NAME] if (base / MANIFEST_NAME).is_file() else []
    for sub in _DATA_DIRS:
        top = base / sub
        if not top.is_dir():
            continue
        for dirpath, dirnames, filenames in os.walk(top):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            files += [Path(dirpath) / f for f in sorted(filenames) if not f.startswith(".")]
    for path in files:
        data = path.read_bytes()
        name = path.relative_to(base).as_posix().encode("utf-8")
        h.update(len(name).to_bytes(8, "big") + name + len(data).to_bytes(8, "big"))
        h.update(data)
    return h.hexdigest()


def dataset_key(
    root: str | os.PathLike[str],
    *,
    test_fraction: float,
    train_runs: int | None,
    augment: int,
    seed: int,
) -> str:
    """The cache key of a folder's images under these arguments (hex, 24 characters)."""
    blob = json.dumps(
        {
            "cache": CACHE_VERSION,
            "numpy": np.__version__,
            "folder": folder_digest(root),
            "test_fraction": float(test_fraction),
            "train_runs": train_runs,
            "augment": int(augment),
            "seed": int(seed),
        },
        sort_keys=True,
    )
    return hashlib.blake2b(blob.encode(), digest_size=12).hexdigest()


def build_dataset(
    root: str | os.PathLike[str],
    *,
    test_fraction: float = 0.25,
    train_runs: int | None = None,
    augment: int = 10,
    seed: int = 0,
) -> tuple[FactoryData, Dataset]:
    """Load and validate the folder, split it, and build the images (no cache).

    Raises :class:`DataError` if the folder is bad or the split leaves no training or no test
    run; logs a warning for a state with no training run.
    """
    factory = load_factory(root)
    train, test = split_runs(
        factory.runs, test_fraction=test_fraction, train_runs=train_runs, seed=seed
    )
    if not train or not test:
        raise DataError(
            f"{root}: need at least one training and one test run "
            f"(got {len(train)} and {len(test)}); add runs or use train/ and test/ folders"
        )
    absent = [st for st in STATES if not any(r.state == st for r in train)]
    if absent:
        logger.warning("%s: no training runs of state(s) %s", root, absent)
    return factory, make_dataset(train, test, augment=augment, seed=seed)


def _to_arrays(ds: Dataset, key: str) -> dict[str, np.ndarray]:
    return {
        "key": np.array(key),
        "x_train": ds.x_train,
        "y_train": ds.y_train,
        "x_test": ds.x_test,
        "y_test": ds.y_test,
        "mean": ds.stats.mean,
        "std": ds.stats.std,
        "train_run_ids": ds.train_run_ids,
        "test_run_ids": ds.test_run_ids,
        "keys": np.array(json.dumps({"train": ds.train_keys, "test": ds.test_keys})),
    }


def _from_file(path: Path, key: str) -> Dataset:
    """The dataset in a cache file; ``ValueError`` (or an I/O error) if it is not a good one."""
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    if str(a["key"]) != key:
        raise ValueError("its key does not match")
    keys = json.loads(str(a["keys"]))
    ds = Dataset(
        x_train=a["x_train"],
        y_train=a["y_train"],
        x_test=a["x_test"],
        y_test=a["y_test"],
        stats=ChannelStats(mean=a["mean"], std=a["std"]),
        train_run_ids=a["train_run_ids"],
        test_run_ids=a["test_run_ids"],
        train_keys=tuple(keys["train"]),
        test_keys=tuple(keys["test"]),
    )
    for split, runs in (("train", ds.train_keys), ("test", ds.test_keys)):
        x, y, ids = (getattr(ds, n) for n in (f"x_{split}", f"y_{split}", f"{split}_run_ids"))
        n = len(y)
        ok = (
            x.dtype == np.float32 and x.shape[1:] == (1, 36, 36) and len(x) == n
            and y.dtype == np.int64 and ids.dtype == np.int64 and ids.shape == (n,)
            and bool(((y >= 0) & (y < len(STATES))).all())
            and bool(((ids >= 0) & (ids < len(runs))).all())
            and all(isinstance(k, str) for k in runs)
        )  # fmt: skip
        if not ok:
            raise ValueError(f"its {split} arrays are malformed")
    return ds


def _cache_file(
    root: str | os.PathLike[str], cache_dir: str | os.PathLike[str], params: dict[str, Any]
) -> tuple[str, Path]:
    """The key of the folder's images under ``params`` and the cache file that would hold them."""
    try:
        key = dataset_key(root, **params)
    except OSError as exc:
        raise DataError(f"{root}: cannot read the data folder: {exc}") from exc
    return key, Path(cache_dir) / f"{_PREFIX}{key}.npz"


def cached_dataset(
    root: str | os.PathLike[str],
    cache_dir: str | os.PathLike[str] | None,
    *,
    test_fraction: float = 0.25,
    train_runs: int | None = None,
    augment: int = 10,
    seed: int = 0,
) -> tuple[Manifest, Dataset, bool]:
    """The folder's images: ``(manifest, dataset, hit)``, from ``cache_dir`` when it holds them.

    Bit for bit what :func:`build_dataset` gives (tested). ``cache_dir=None`` always builds.
    A miss builds the images and writes them to the cache; failing to write is logged, not
    raised (the client can run without a cache). Raises :class:`DataError` as
    :func:`build_dataset` does, and for an unreadable manifest even on a hit.
    """
    params: dict[str, Any] = dict(
        test_fraction=test_fraction, train_runs=train_runs, augment=augment, seed=seed
    )
    if cache_dir is None:
        factory, ds = build_dataset(root, **params)
        return factory.manifest, ds, False
    manifest = read_manifest(root)  # checks the folder exists and its manifest is good
    key, path = _cache_file(root, cache_dir, params)
    folder = path.parent
    if path.is_file():
        try:
            return manifest, _from_file(path, key), True
        except Exception as exc:  # any bad cache file is rebuilt
            logger.warning("%s: unusable dataset cache (%s); rebuilding it", path, exc)
    factory, ds = build_dataset(root, **params)
    try:
        with atomic_open(path, "wb", durable=False) as f:  # a torn file is rebuilt when read
            np.savez(f, **_to_arrays(ds, key))  # type: ignore[arg-type]
        for old in folder.glob(f"{_PREFIX}*.npz"):
            if old != path:
                old.unlink(missing_ok=True)
    except OSError as exc:
        logger.warning("%s: cannot write the dataset cache (%s); going on without it", path, exc)
    return factory.manifest, ds, False


def prepare_cache(
    data_dir: str | os.PathLike[str],
    *,
    state_dir: str | os.PathLike[str] | None = None,
    test_fraction: float = 0.25,
    train_runs: int | None = None,
    augment: int = 10,
    seed: int = 0,
) -> bool:
    """Build ``data_dir``'s images into the cache the default client with these arguments reads
    (``<state_dir>/cache/``, ``state_dir`` defaulting to ``<data_dir>/kcfed-client``), as
    :class:`~kcfed.client.fault.FaultDiagnosisClient` would; torch is not needed. Returns
    whether a cache file for them was there already (it is not read here: the client checks it
    when it loads it, and rebuilds a bad one). A fleet runs this in a background process while
    it warms up (:class:`kcfed.client.fleet.Prefetch`)."""
    sdir = Path(state_dir) if state_dir is not None else Path(data_dir) / CLIENT_DIR_NAME
    params: dict[str, Any] = dict(
        test_fraction=test_fraction, train_runs=train_runs, augment=augment, seed=seed
    )
    if _cache_file(data_dir, sdir / CACHE_DIR_NAME, params)[1].is_file():
        return True  # not read here: the client checks it when it loads it (and rebuilds it)
    cached_dataset(data_dir, sdir / CACHE_DIR_NAME, **params)
    return False
