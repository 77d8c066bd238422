"""The factory data folder, format version 2 (``docs/DATA_FORMAT.md``): reading, checking, writing.

A folder holds one factory's labelled recordings (runs) of one robot doing one assembly task,
either all in ``runs/<state>/`` (the client splits them by seed) or already split in
``train/<state>/`` and ``test/<state>/``. A run is a ``(T, 12)`` array of one of the
:data:`CHANNEL_SETS`, named by the manifest's ``channels``: ``joint``, the joint positions and
torques (the KCFed paper, section 4.1.2; the only set of format version 1), or ``task``, the tool
centre point's pose in the fixture frame and the estimated external wrench at it. Stored as NPZ
or CSV.

Everything is validated on load; every problem raises :class:`~kcfed.errors.DataError` with the
file (or folder) and the problem in its message. Writers are atomic (:mod:`kcfed.atomic`:
temporary file in the same folder, fsync, ``os.replace``) and check what they write with the
loader's rules, so a written file always loads.

This module imports numpy only (no torch, no network).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import atomic_open, npz_problem
from kcfed.errors import DataError

__all__ = [
    "CHANNELS",
    "CHANNEL_SETS",
    "CLIENT_DIR_NAME",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "JOINT_CHANNELS",
    "MANIFEST_NAME",
    "MIN_SAMPLES",
    "STATES",
    "STATE_NAMES",
    "TASK_CHANNELS",
    "FactoryData",
    "Manifest",
    "Run",
    "load_factory",
    "load_run",
    "npz_problem",
    "read_manifest",
    "read_run",
    "write_manifest",
    "write_run_csv",
    "write_run_npz",
]

logger = logging.getLogger(__name__)

STATES: tuple[str, ...] = ("normal", "tilt", "repeated", "missing")
"""The four assembly states (class labels, in label order)."""
STATE_NAMES: dict[str, str] = {
    "normal": "normal assembly",
    "tilt": "workpiece tilt",
    "repeated": "repeated assembly",
    "missing": "workpiece missing",
}
"""Human names of :data:`STATES`."""
JOINT_CHANNELS: tuple[str, ...] = tuple(f"q{i}" for i in range(1, 7)) + tuple(
    f"tau{i}" for i in range(1, 7)
)
"""The joint set, in column order: joint positions (rad), then joint torques (N·m)."""
CHANNELS = JOINT_CHANNELS
"""The default channel set (the paper's): :data:`JOINT_CHANNELS`."""
TASK_CHANNELS: tuple[str, ...] = ("x", "y", "z", "rx", "ry", "rz", "fx", "fy", "fz", "mx", "my",
                                  "mz")
"""The task set, in column order: the tool centre point's position (m) and rotation vector (rad)
in the fixture frame, then the estimated external force (N) and moment (N·m) at it, in the tool
frame."""
CHANNEL_SETS: dict[str, tuple[str, ...]] = {"joint": JOINT_CHANNELS, "task": TASK_CHANNELS}
"""The channel sets a factory folder may hold, by name."""
FORMAT_NAME = "kcfed-factory"
FORMAT_VERSION = 2
"""The newest version this module reads; it writes 1 for the joint set (so that a kcfed that
reads only version 1 still reads those folders) and 2 for the task set."""
MIN_SAMPLES = 120
"""A run needs at least this many samples (1 s at 120 Hz)."""
MANIFEST_NAME = "kcfed-data.json"
CLIENT_DIR_NAME = "kcfed-client"
"""The folder inside a data folder where the client keeps its state (never read as data)."""

RUN_SUFFIXES = (".npz", ".csv")
_SPLITS = ("train", "test")
_TIME_COLUMN = "t"
_MANIFEST_KEYS = frozenset(
    {"format", "version", "task", "sample_rate_hz", "channels", "states", "source", "meta"}
)


@dataclass(frozen=True)
class Manifest:
    """The parsed ``kcfed-data.json`` (defaults are used for a folder without one)."""

    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION
    task: str = ""
    sample_rate_hz: float = 120.0
    channels: tuple[str, ...] = JOINT_CHANNELS
    states: tuple[str, ...] = STATES
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The manifest as the JSON object written to ``kcfed-data.json``."""
        return {
            "format": self.format,
            "version": self.version,
            "task": self.task,
            "sample_rate_hz": self.sample_rate_hz,
            "channels": list(self.channels),
            "states": list(self.states),
            "source": self.source,
            "meta": self.meta,
        }


@dataclass(frozen=True, eq=False)
class Run:
    """One recorded assembly: ``data`` is ``(T, 12)`` float32 (read-only), columns its folder
    manifest's ``channels`` (:data:`CHANNELS` by default).

    ``label`` is the index of ``state`` in :data:`STATES`; ``split`` is ``"train"``/``"test"``
    when the folder has an explicit split, else ``None``.
    """

    data: np.ndarray
    label: int
    state: str
    path: Path
    split: str | None = None

    @property
    def key(self) -> str:
        """A stable name of the run inside its folder: ``[<split>/]<state>/<file name>``."""
        head = f"{self.split}/" if self.split else ""
        return f"{head}{self.state}/{self.path.name}"

    @property
    def num_samples(self) -> int:
        return int(self.data.shape[0])


@dataclass(frozen=True, eq=False)
class FactoryData:
    """A loaded and validated factory data folder."""

    root: Path
    manifest: Manifest
    runs: tuple[Run, ...]

    @property
    def has_split(self) -> bool:
        """True when the folder holds an explicit ``train/`` + ``test/`` split."""
        return any(r.split is not None for r in self.runs)

    def by_state(self) -> dict[str, tuple[Run, ...]]:
        """Runs grouped by state, every state of :data:`STATES` present (maybe empty)."""
        return {s: tuple(r for r in self.runs if r.state == s) for s in STATES}


# ----------------------------------------------------------------------------------- checks


def _check_array(data: Any, where: str, channels: Sequence[str] = CHANNELS) -> np.ndarray:
    """Check a run's ``(T, 12)`` array; return it as a read-only float32 array."""
    arr = np.asarray(data)
    if arr.dtype.kind not in "fiu":
        raise DataError(f"{where}: data must be a float array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise DataError(
            f"{where}: data must be 2-D (samples, {len(channels)} channels), got shape {arr.shape}"
        )
    if arr.shape[1] != len(channels):
        raise DataError(
            f"{where}: data must have {len(channels)} channels ({', '.join(channels)}), "
            f"got {arr.shape[1]} columns"
        )
    if arr.shape[0] < MIN_SAMPLES:
        raise DataError(
            f"{where}: run too short: {arr.shape[0]} samples, at least {MIN_SAMPLES} needed"
        )
    with np.errstate(over="ignore", invalid="ignore"):  # too-large values become inf: refused
        out = np.array(arr, dtype=np.float32)  # a copy we own
    bad = ~np.isfinite(out)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise DataError(
            f"{where}: {int(bad.sum())} non-finite value(s) (NaN/Inf, or too large for float32);"
            f" first at sample {row}, channel {channels[col]}"
        )
    out.setflags(write=False)
    return out


def _check_time(t: Any, num_samples: int, where: str) -> np.ndarray:
    arr = np.asarray(t)
    if arr.dtype.kind not in "fiu" or arr.shape != (num_samples,):
        raise DataError(
            f"{where}: t must be a numeric array of shape ({num_samples},), "
            f"got dtype {arr.dtype} shape {arr.shape}"
        )
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise DataError(f"{where}: t has NaN/Inf values")
    return arr


# ----------------------------------------------------------------------------------- reading


def _read_npz(path: Path, channels: Sequence[str]) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as npz:
            if "data" not in npz.files:
                raise DataError(
                    f"{path}: NPZ has no array 'data' (arrays found: {sorted(npz.files) or 'none'})"
                )
            data = npz["data"]
            t = npz["t"] if "t" in npz.files else None
    except DataError:
        raise
    except Exception as exc:  # zipfile/pickle/OS errors: an unreadable file
        raise DataError(f"{path}: cannot read NPZ file: {npz_problem(exc)}") from exc
    out = _check_array(data, str(path), channels)
    if t is not None:
        _check_time(t, out.shape[0], str(path))
    return out


def _sniff_delimiter(header_line: str) -> str:
    for delim in (",", ";", "\t"):
        if delim in header_line:
            return delim
    return ","


def _read_csv(path: Path, channels: Sequence[str]) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read CSV file: {exc}") from exc
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None:
        raise DataError(f"{path}: CSV file is empty")
    delim = _sniff_delimiter(lines[first])
    rows = [r for r in csv.reader(lines[first:], delimiter=delim) if any(c.strip() for c in r)]
    header = [c.strip().lower() for c in rows[0]]
    if all(_is_number(c) for c in header):
        raise DataError(
            f"{path}: no header row; the first line must name the channels "
            f"({','.join(channels)}, optionally t)"
        )
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise DataError(f"{path}: duplicate column {name!r} in the header")
        seen.add(name)
    unknown = [n for n in header if n not in channels and n != _TIME_COLUMN]
    if unknown:
        raise DataError(
            f"{path}: unknown column(s) {unknown} in the header; "
            f"expected {', '.join(channels)} (any order) and optionally t"
        )
    missing = [c for c in channels if c not in seen]
    if missing:
        raise DataError(f"{path}: missing channel column(s) {missing} in the header")
    body = rows[1:]
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise DataError(
                f"{path}: row {i + 2} has {len(row)} values, the header has {len(header)} columns"
            )
    try:
        values = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    except ValueError:
        for i, row in enumerate(body):
            for j, cell in enumerate(row):
                if not _is_number(cell):
                    raise DataError(
                        f"{path}: row {i + 2}, column {header[j]!r}: not a number: {cell!r}"
                        " (use '.' as the decimal point)"
                    ) from None
        raise  # pragma: no cover - numpy refused something float() accepts
    cols = [header.index(c) for c in channels]
    out = _check_array(values[:, cols], str(path), channels)
    if _TIME_COLUMN in seen:
        _check_time(values[:, header.index(_TIME_COLUMN)], out.shape[0], str(path))
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_run(path: str | os.PathLike[str], channels: Sequence[str] = CHANNELS) -> np.ndarray:
    """Read and validate one run file (``.npz`` or ``.csv``); return ``(T, 12)`` float32.

    A CSV's columns are reordered to ``channels`` (one of :data:`CHANNEL_SETS`, the folder
    manifest's). Raises :class:`DataError` naming the file.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: run file does not exist or is not a file")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        return _read_npz(p, channels)
    if suffix == ".csv":
        return _read_csv(p, channels)
    raise DataError(f"{p}: unknown run file type {suffix!r}; use .npz or .csv")


def load_run(path: str | os.PathLike[str], label_state: str, *, split: str | None = None,
             channels: Sequence[str] = CHANNELS) -> Run:
    """Read one run file of ``channels`` and label it with ``label_state`` (one of
    :data:`STATES`)."""
    p = Path(path)
    if label_state not in STATES:
        raise DataError(
            f"{p}: unknown label {label_state!r}; "
            f"the state folder must be one of {', '.join(STATES)}"
        )
    if split is not None and split not in _SPLITS:
        raise DataError(f"{p}: unknown split {split!r}; expected train or test")
    return Run(
        data=read_run(p, channels), label=STATES.index(label_state), state=label_state, path=p,
        split=split,
    )


def read_manifest(folder: str | os.PathLike[str]) -> Manifest:
    """Read and check ``<folder>/kcfed-data.json``; defaults if absent (task = folder name)."""
    root = Path(folder)
    path = root / MANIFEST_NAME
    if not path.exists():
        logger.debug("%s: no manifest, using defaults", root)
        return Manifest(task=root.name)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot read manifest: {exc}") from exc
    return _parse_manifest(raw, path, root)


def _parse_manifest(raw: Any, path: Path, root: Path) -> Manifest:
    def bad(msg: str) -> DataError:
        return DataError(f"{path}: bad manifest: {msg}")

    if not isinstance(raw, dict):
        raise bad(f"must be a JSON object, got {type(raw).__name__}")
    if raw.get("format") != FORMAT_NAME:
        raise bad(f"'format' must be {FORMAT_NAME!r}, got {raw.get('format')!r}")
    version = raw.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise bad(f"'version' must be an integer >= 1, got {version!r}")
    if version > FORMAT_VERSION:
        raise bad(
            f"format version {version} is newer than this kcfed reads ({FORMAT_VERSION}); "
            "upgrade kcfed"
        )
    unknown = sorted(set(raw) - _MANIFEST_KEYS)
    if unknown:
        raise bad(f"unknown key(s) {unknown}; allowed: {sorted(_MANIFEST_KEYS)}")
    task = raw.get("task", root.name)
    source = raw.get("source", "")
    if not isinstance(task, str) or not isinstance(source, str):
        raise bad("'task' and 'source' must be strings")
    rate = raw.get("sample_rate_hz", 120.0)
    if (
        isinstance(rate, bool)
        or not isinstance(rate, int | float)
        or not (math.isfinite(rate) and rate > 0)
    ):
        raise bad(f"'sample_rate_hz' must be a positive number, got {rate!r}")
    channels = raw.get("channels", list(JOINT_CHANNELS))
    if version == 1 and channels != list(JOINT_CHANNELS):
        raise bad(f"'channels' must be {list(JOINT_CHANNELS)} in format version 1, "
                  f"got {channels!r}")
    if channels not in [list(c) for c in CHANNEL_SETS.values()]:
        raise bad("'channels' must be one of the channel sets ("
                  + "; ".join(f"{k}: {','.join(v)}" for k, v in CHANNEL_SETS.items())
                  + f"), got {channels!r}")
    states = raw.get("states", list(STATES))
    if (
        not isinstance(states, list)
        or not states
        or len(set(map(str, states))) != len(states)
        or any(s not in STATES for s in states)
    ):
        raise bad(f"'states' must be a non-empty list of distinct states from {list(STATES)}")
    meta = raw.get("meta", {})
    if not isinstance(meta, dict):
        raise bad("'meta' must be a JSON object")
    return Manifest(
        format=FORMAT_NAME,
        version=version,
        task=task,
        sample_rate_hz=float(rate),
        channels=tuple(channels),
        states=tuple(states),
        source=source,
        meta=meta,
    )


def _visible(p: Path) -> bool:
    return not p.name.startswith(".")


def _load_split_dir(folder: Path, split: str | None, manifest: Manifest) -> list[Run]:
    runs: list[Run] = []
    for entry in sorted(folder.iterdir()):
        if not _visible(entry):
            continue
        if not entry.is_dir():
            raise DataError(
                f"{entry}: a run file must be inside a state folder "
                f"({folder}/<state>/, state one of {', '.join(STATES)})"
            )
        if entry.name not in STATES:
            raise DataError(
                f"{entry}: unknown label folder {entry.name!r}; expected one of {', '.join(STATES)}"
            )
        if entry.name not in manifest.states:
            raise DataError(
                f"{entry}: state {entry.name!r} is not in the manifest's states "
                f"{list(manifest.states)}"
            )
        for f in sorted(entry.iterdir()):
            if not _visible(f):
                continue
            if f.is_dir() or f.suffix.lower() not in RUN_SUFFIXES:
                logger.warning("%s: not a run file (.npz or .csv), skipped", f)
                continue
            runs.append(load_run(f, entry.name, split=split, channels=manifest.channels))
    return runs


def load_factory(path: str | os.PathLike[str]) -> FactoryData:
    """Load and validate a factory data folder (``docs/DATA_FORMAT.md``).

    Raises :class:`DataError` naming the file or folder for any problem: missing folder, bad or
    too-new manifest, unknown label folder, unreadable or invalid run, no runs at all, or both
    layouts at once. With an explicit split, a state that has test runs but no training runs is
    logged as a warning (the federation may still teach it to the model), not refused.
    """
    root = Path(path)
    if not root.exists():
        raise DataError(f"{root}: data folder does not exist")
    if not root.is_dir():
        raise DataError(f"{root}: data folder is not a directory")
    manifest = read_manifest(root)
    runs_dir, train_dir, test_dir = root / "runs", root / "train", root / "test"
    has_runs, has_train, has_test = runs_dir.is_dir(), train_dir.is_dir(), test_dir.is_dir()
    if has_runs and (has_train or has_test):
        raise DataError(f"{root}: has both runs/ and train/ or test/; use one layout")
    if has_train != has_test:
        raise DataError(f"{root}: an explicit split needs both train/ and test/ folders")
    if has_runs:
        runs = _load_split_dir(runs_dir, None, manifest)
    elif has_train:
        runs = _load_split_dir(train_dir, "train", manifest)
        runs += _load_split_dir(test_dir, "test", manifest)
    else:
        stray = [p.name for p in root.iterdir() if p.is_dir() and p.name in STATES]
        hint = f" (move the state folders {stray} into runs/)" if stray else ""
        raise DataError(f"{root}: no runs/ folder and no train/ + test/ folders{hint}")
    if not runs:
        raise DataError(f"{root}: no runs found (no .npz or .csv files in the state folders)")
    if has_train:
        for state in STATES:
            n_train = sum(r.state == state and r.split == "train" for r in runs)
            n_test = sum(r.state == state and r.split == "test" for r in runs)
            if n_test and not n_train:
                logger.warning(
                    "%s: state %r has %d test run(s) but no training run", root, state, n_test
                )
    logger.debug("%s: loaded %d runs", root, len(runs))
    return FactoryData(root=root, manifest=manifest, runs=tuple(runs))


# ----------------------------------------------------------------------------------- writing


def write_run_npz(
    path: str | os.PathLike[str], data: np.ndarray, t: np.ndarray | None = None,
    channels: Sequence[str] = CHANNELS,
) -> Path:
    """Write one run as NPZ (``data`` float32 ``(T, 12)``, optional ``t`` float64), atomically.

    ``data`` is checked like the loader does (shape, finite, at least :data:`MIN_SAMPLES`).
    """
    p = Path(path)
    arr = _check_array(data, str(p), channels)
    arrays = {"data": arr}
    if t is not None:
        arrays["t"] = _check_time(t, arr.shape[0], str(p))
    with atomic_open(p, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    return p


def write_run_csv(
    path: str | os.PathLike[str], data: np.ndarray, t: np.ndarray | None = None,
    channels: Sequence[str] = CHANNELS,
) -> Path:
    """Write one run as CSV (header ``[t,]`` and ``channels``, ``q1,…,tau6`` by default;
    ``%.9g`` so float32 round-trips exactly)."""
    p = Path(path)
    arr = _check_array(data, str(p), channels).astype(np.float64)
    header = list(channels)
    if t is not None:
        arr = np.column_stack([_check_time(t, arr.shape[0], str(p)), arr])
        header = [_TIME_COLUMN, *header]
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt="%.9g", delimiter=",", header=",".join(header), comments="")
    with atomic_open(p, "w") as f:
        f.write(buf.getvalue())
    return p


def write_manifest(
    folder: str | os.PathLike[str],
    *,
    task: str,
    sample_rate_hz: float = 120.0,
    source: str = "",
    meta: Mapping[str, Any] | None = None,
    states: Sequence[str] = STATES,
    channels: Sequence[str] = CHANNELS,
) -> Path:
    """Write ``<folder>/kcfed-data.json`` atomically; return its path. ``meta`` must be JSON.

    ``channels`` is one of :data:`CHANNEL_SETS`; the manifest says version 1 for the joint set,
    2 for another."""
    root = Path(folder)
    raw = Manifest(
        version=1 if tuple(channels) == JOINT_CHANNELS else FORMAT_VERSION,
        channels=tuple(channels),
        task=task,
        sample_rate_hz=float(sample_rate_hz),
        states=tuple(states),
        source=source,
        meta=dict(meta or {}),
    ).to_json()
    path = root / MANIFEST_NAME
    _parse_manifest(raw, path, root)  # refuse to write what the loader would refuse
    payload = json.dumps(raw, indent=1, allow_nan=False) + "\n"
    with atomic_open(path, "w") as f:
        f.write(payload)
    return path
