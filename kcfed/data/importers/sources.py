"""From recordings and a labels file to a factory folder: pick the reader, read, cut, write.

:func:`import_recordings` reads and checks every source and every span first, and writes only
when all of them are good, so a bad row leaves the folder as it was.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from kcfed.data.importers.columns import read_column_map, read_columns
from kcfed.data.importers.core import DEFAULT_MAX_GAP_S, ImportedRun, Recording, cut_runs
from kcfed.data.importers.folder import ImportResult, source_digest, write_runs
from kcfed.data.importers.labels import read_labels, spans_for
from kcfed.data.importers.ur_rtde import is_rtde_log, read_ur_rtde
from kcfed.errors import DataError

__all__ = ["FORMATS", "ImportOptions", "detect_format", "import_recordings", "read_source"]

logger = logging.getLogger(__name__)

FORMATS = ("auto", "rosbag", "ur-rtde", "columns")


@dataclass(frozen=True)
class ImportOptions:
    """How to read the sources (the ``kcfed-data import`` flags)."""

    fmt: str = "auto"
    column_map: Path | None = None
    joints: tuple[str, ...] | None = None
    topic: str = "/joint_states"
    torque_constant: tuple[float, ...] | None = None
    effort_unit: str = "auto"
    max_gap: float = DEFAULT_MAX_GAP_S


def detect_format(path: Path, options: ImportOptions) -> str:
    """The reader for ``path``: ``options.fmt``, or, for ``auto``, a bag folder or ``.mcap``/
    ``.db3`` file → rosbag, a text file with an RTDE header → ur-rtde, with ``--map`` → columns."""
    from kcfed.data.importers.rosbag import is_bag

    if options.fmt != "auto":
        if options.fmt not in FORMATS:
            raise DataError(f"--format {options.fmt!r}: use one of {', '.join(FORMATS)}")
        return options.fmt
    if is_bag(path):
        return "rosbag"
    if path.is_dir():
        raise DataError(f"{path}: a folder without metadata.yaml is not a ROS 2 bag")
    if options.column_map is not None:
        return "columns"
    if is_rtde_log(path):
        return "ur-rtde"
    raise DataError(
        f"{path}: cannot tell its format (not a bag, no RTDE header); give --format or, for a "
        "CSV export, a column map with --map columns.toml"
    )


def read_source(path: str | os.PathLike[str], options: ImportOptions) -> Recording:
    """Read one recording with the reader :func:`detect_format` picks."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"{p}: no such file or folder")
    fmt = detect_format(p, options)
    if fmt != "rosbag" and options.effort_unit != "auto":
        raise DataError(f"{p}: --effort-unit is for bags (read as {fmt}: "
                        + ("the column map gives each channel's unit)" if fmt == "columns"
                           else "an RTDE log's columns say their unit)"))
    if fmt == "columns":
        if options.column_map is None:
            raise DataError(f"{p}: --format columns needs a column map: --map columns.toml")
        if options.joints is not None:
            raise DataError("--joints is for bags and RTDE logs; a column map names the columns")
        return read_columns(p, read_column_map(options.column_map))
    if options.column_map is not None:
        raise DataError(f"{p}: --map is for --format columns, this is read as {fmt}")
    if fmt == "ur-rtde":
        return read_ur_rtde(p, joints=options.joints)
    from kcfed.data.importers.rosbag import read_rosbag

    return read_rosbag(p, topic=options.topic, joints=options.joints, effort=options.effort_unit)


def import_recordings(
    sources: Sequence[str | os.PathLike[str]],
    labels: str | os.PathLike[str],
    out: str | os.PathLike[str],
    options: ImportOptions | None = None,
    *,
    task: str | None = None,
) -> ImportResult:
    """Import ``sources`` with the spans of ``labels`` into the folder ``out``."""
    opts = options or ImportOptions()
    paths = [Path(s) for s in sources]
    if not paths:
        raise DataError("no recordings to import")
    names: dict[str, Path] = {}
    for p in paths:
        if p.name in names:
            raise DataError(f"{p} and {names[p.name]} have the same name; labels.csv tells "
                            "sources apart by name")
        names[p.name] = p
    labels_path = Path(labels)
    table = read_labels(labels_path)
    for name in sorted(set(table) - set(names)):
        logger.info("%s: rows for %s skipped (not among the recordings given)", labels_path, name)
    runs: list[ImportedRun] = []
    for p in paths:
        spans = spans_for(table, p, labels_path)
        rec = read_source(p, opts)
        runs += cut_runs(rec, spans, source_hash=source_digest(p),
                         torque_constant=opts.torque_constant, max_gap=opts.max_gap)
    return write_runs(out, runs, task=task)
