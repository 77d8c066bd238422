"""A kept model on disk: named arrays + the normalisation stats + JSON metadata, in one ``.npz``.

Layout (``numpy.savez``; read with ``allow_pickle=False``, never pickle)::

    header        0-d unicode array: JSON {"format": "kcfed-model", "version": 1,
                                            "names": [...], "meta": {...}}
    param/<name>  one array per model parameter (``conv1.weight`` …), in ``names`` order
    stats/mean    float32 (12,)   the ChannelStats the model was trained with
    stats/std     float32 (12,)

Writes are atomic (temporary file, fsync, rename), so a crash leaves the old file or the new one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import atomic_open
from kcfed.data import ChannelStats
from kcfed.data.format import npz_problem
from kcfed.errors import DataError

__all__ = ["MODEL_FORMAT", "MODEL_VERSION", "load_model", "save_model"]

MODEL_FORMAT = "kcfed-model"
MODEL_VERSION = 1


def save_model(
    path: str | os.PathLike[str],
    model_arrays: Mapping[str, np.ndarray],
    stats: ChannelStats,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model_arrays`` (e.g. :func:`kcfed.nn.get_arrays`), ``stats`` and ``meta`` (JSON
    values) atomically to ``path``; return the path."""
    names = list(model_arrays)
    header = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "names": names,
        "meta": dict(meta or {}),
    }
    arrays: dict[str, np.ndarray] = {"header": np.array(json.dumps(header, allow_nan=False))}
    for name in names:
        arr = np.asarray(model_arrays[name])
        if arr.dtype.kind not in "fiub":
            raise ValueError(f"array {name!r} has dtype {arr.dtype}; only numeric arrays are saved")
        arrays[f"param/{name}"] = arr
    arrays["stats/mean"] = stats.mean
    arrays["stats/std"] = stats.std
    with atomic_open(path, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    return Path(path)


def load_model(
    path: str | os.PathLike[str],
) -> tuple[dict[str, np.ndarray], ChannelStats, dict[str, Any]]:
    """Read a file written by :func:`save_model`: ``(arrays, stats, meta)``.

    Raises :class:`~kcfed.errors.DataError` naming the file if it is unreadable or not a kcfed
    model file, or of a newer version.
    """
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as npz:
            files = {k: npz[k] for k in npz.files}
    except Exception as exc:  # OS, zip and format errors: an unreadable file
        raise DataError(f"{p}: cannot read model file: {npz_problem(exc)}") from exc
    try:
        header = json.loads(str(files["header"][()]))
        if header.get("format") != MODEL_FORMAT:
            raise ValueError(f"format is {header.get('format')!r}, not {MODEL_FORMAT!r}")
        if not isinstance(header.get("version"), int) or header["version"] > MODEL_VERSION:
            raise ValueError(f"version {header.get('version')!r} is not readable by this kcfed")
        arrays = {name: files[f"param/{name}"] for name in header["names"]}
        stats = ChannelStats(mean=files["stats/mean"], std=files["stats/std"])
        meta = header["meta"]
        if not isinstance(meta, dict):
            raise ValueError("meta is not a JSON object")
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise DataError(f"{p}: not a valid kcfed model file: {exc}") from exc
    return arrays, stats, meta
