"""Writing imported runs into a factory folder, with their provenance, and checking a folder.

:func:`write_runs` puts each run in ``runs/<state>/`` as NPZ (``data`` and ``t``) and keeps in
the manifest's ``meta.imports`` where it came from: the source's name and SHA-256, the span,
the label and how it was read (importer, topic, joints, units). The run's identity is
``(source SHA-256, start, end)``:

- the same source and span again is a no-op (``unchanged``);
- the same source and span with another label or other import settings replaces the run;
- a changed source (other bytes) is another source: its spans are new runs.

A folder is written only when it is new, empty, or was written by ``kcfed-data import`` and
holds no run it did not write (``meta.imports`` lists every file under ``runs/``). The manifest
is written before the runs and again after them, so an interrupted import leaves a folder that
the next import still recognises as its own and completes.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcfed import __version__
from kcfed.data.format import (
    CLIENT_DIR_NAME,
    MANIFEST_NAME,
    STATES,
    load_factory,
    read_manifest,
    write_manifest,
    write_run_npz,
)
from kcfed.data.importers.core import FORMAT_RATE_HZ, ImportedRun
from kcfed.data.importers.table import read_table
from kcfed.errors import DataError

__all__ = [
    "IMPORTER",
    "CheckReport",
    "ImportResult",
    "check_folder",
    "run_file_name",
    "source_digest",
    "write_runs",
]

IMPORTER = "kcfed-data"
"""The manifest's ``source`` of a folder written by :func:`write_runs` starts with this."""
_RATE_TOLERANCE = 0.05


def source_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 (hex) of a file's bytes; of a folder (a bag): of every visible file's relative
    path and bytes, in sorted order."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        for f in sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")):
            h.update(f.relative_to(p).as_posix().encode() + b"\0")
            h.update(f.read_bytes())
    else:
        h.update(p.read_bytes())
    return h.hexdigest()


def run_file_name(run: ImportedRun) -> str:
    """``<source stem>_<sha[:8]>_<start ms>-<end ms>ms.npz``."""
    stem = run.source.name if run.source.is_dir() else run.source.stem
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", stem) or "run"
    return f"{stem}_{run.source_hash[:8]}_{round(run.start * 1000)}-{round(run.end * 1000)}ms.npz"


def _entry(run: ImportedRun) -> dict[str, Any]:
    return {
        "run": f"{run.state}/{run_file_name(run)}",
        "label": run.state,
        "source": run.source.name,
        "sha256": run.source_hash,
        "start": run.start,
        "end": run.end,
        "samples": int(run.data.shape[0]),
        "settings": run.info,
    }


def _key(entry: dict[str, Any]) -> tuple[str, float, float]:
    return (str(entry["sha256"]), float(entry["start"]), float(entry["end"]))


def _visible_files(top: Path) -> list[str]:
    if not top.is_dir():
        return []
    return sorted(
        f.relative_to(top).as_posix() for f in top.rglob("*")
        if f.is_file() and not any(part.startswith(".") for part in f.relative_to(top).parts)
    )


def _imports(meta: dict[str, Any], where: Path) -> list[dict[str, Any]]:
    imports = meta.get("imports", [])
    if not isinstance(imports, list) or not all(
        isinstance(e, dict) and isinstance(e.get("run"), str) and "sha256" in e for e in imports
    ):
        raise DataError(f"{where}: meta.imports is not a list of imported runs")
    return imports


def _owned_entries(root: Path) -> tuple[list[dict[str, Any]], dict[str, Any], str | None]:
    """The import entries of a folder this importer may write to (and its meta and task)."""
    if not root.exists():
        return [], {}, None
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    if not any(not p.name.startswith(".") for p in root.iterdir()):
        return [], {}, None
    refuse = f"{root}: not a folder kcfed-data import wrote"
    if not (root / MANIFEST_NAME).is_file():
        raise DataError(f"{refuse} (it has files and no {MANIFEST_NAME}); import into a new "
                        "or empty folder")
    manifest = read_manifest(root)
    if not manifest.source.startswith(IMPORTER):
        raise DataError(f"{refuse} (its manifest says source {manifest.source!r}); import into "
                        "a new or empty folder")
    if (root / "train").exists() or (root / "test").exists():
        raise DataError(f"{refuse}: it has train/ or test/ folders; import into a new folder")
    entries = _imports(manifest.meta, root / MANIFEST_NAME)
    listed = {e["run"] for e in entries}
    foreign = [f for f in _visible_files(root / "runs") if f not in listed]
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        raise DataError(f"{root}: holds runs kcfed-data did not write (runs/{foreign[0]}{more});"
                        " not writing into it; import into a new folder")
    # an entry without its file is what an interrupted import left: as if never written
    present = [e for e in entries if (root / "runs" / e["run"]).is_file()]
    return present, dict(manifest.meta), manifest.task


@dataclass
class ImportResult:
    """What :func:`write_runs` did, by run (``<state>/<file>`` under ``runs/``)."""

    folder: Path
    written: list[str] = field(default_factory=list)
    replaced: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (f"{self.folder}: {len(self.written)} run(s) written, {len(self.replaced)} "
                f"replaced, {len(self.unchanged)} unchanged")


def write_runs(
    folder: str | os.PathLike[str], runs: Sequence[ImportedRun], *, task: str | None = None
) -> ImportResult:
    """Write runs into ``folder/runs/<state>/`` with their provenance in the manifest.

    Idempotent: a run already there (same source bytes and span, same label and settings) is
    left alone. Refuses (DataError, nothing written) a folder that holds runs it did not write.
    """
    root = Path(folder)
    entries, meta, old_task = _owned_entries(root)
    by_key: dict[tuple[str, float, float], list[dict[str, Any]]] = {}
    for e in entries:
        by_key.setdefault(_key(e), []).append(e)
    result = ImportResult(folder=root)
    new_entries: list[dict[str, Any]] = []
    to_write: list[tuple[ImportedRun, str]] = []
    superseded: list[dict[str, Any]] = []
    paths: dict[str, ImportedRun] = {}
    for run in runs:
        entry = _entry(run)
        if entry["run"] in paths:
            raise DataError(
                f"{run.source}: two spans give the same run file {entry['run']} "
                f"({paths[entry['run']].start:g} s and {run.start:g} s)"
            )
        paths[entry["run"]] = run
        olds = by_key.pop(_key(entry), [])
        same = next((e for e in olds if e == entry), None)
        if same is not None:
            result.unchanged.append(entry["run"])
        else:
            (result.replaced if olds else result.written).append(entry["run"])
            to_write.append((run, entry["run"]))
        superseded += [e for e in olds if e is not same]
        new_entries.append(entry)
    kept = [e for group in by_key.values() for e in group]
    final = sorted(kept + new_entries, key=lambda e: e["run"])
    if not to_write and not superseded and sorted(entries, key=lambda e: e["run"]) == final:
        return result
    # kept, sorted: the folder's runs stay listed whatever happens below
    meta_out = {**meta, "imports": final}
    name = task or old_task or root.resolve().name
    source = f"{IMPORTER} {__version__}"
    interim = sorted(final + [e for e in superseded if e["run"] not in paths],
                     key=lambda e: e["run"])
    write_manifest(root, task=name, sample_rate_hz=FORMAT_RATE_HZ, source=source,
                   meta={**meta, "imports": interim})
    for run, rel in to_write:
        write_run_npz(root / "runs" / rel, run.data, run.t)
    for e in superseded:
        if e["run"] not in paths:
            (root / "runs" / e["run"]).unlink(missing_ok=True)
    write_manifest(root, task=name, sample_rate_hz=FORMAT_RATE_HZ, source=source, meta=meta_out)
    return result


# ----------------------------------------------------------------------------------- check


@dataclass
class CheckReport:
    """What a client would load from a folder: ``lines`` to print, ``problems`` (any makes
    ``kcfed-data check`` exit 1) and ``notes`` (worth knowing, not wrong)."""

    root: Path
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _run_rate(path: Path) -> float | None:
    """The rate of a run's ``t`` (1 / median interval), or None if it has none."""
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                t = np.asarray(npz["t"]) if "t" in npz.files else None
        else:
            table = read_table(path)
            names = [h.lower() for h in table.header]
            t = table.values[:, names.index("t")] if "t" in names else None
    except (OSError, ValueError, DataError):
        return None
    if t is None or len(t) < 2:
        return None
    dt = float(np.median(np.diff(t)))
    return 1.0 / dt if dt > 0 else None


def check_folder(folder: str | os.PathLike[str]) -> CheckReport:
    """Load a folder as a client would and report counts per label, rates, lengths, problems."""
    root = Path(folder)
    report = CheckReport(root=root)
    try:
        data = load_factory(root)
    except DataError as exc:
        report.problems.append(str(exc))
        return report
    m = data.manifest
    layout = "train/ + test/ (explicit split)" if data.has_split else "runs/ (the client splits)"
    report.lines.append(f"{root}: {len(data.runs)} runs in {layout}; task {m.task!r}, "
                        f"{m.sample_rate_hz:g} Hz, source {m.source or '-'}")
    if abs(m.sample_rate_hz - FORMAT_RATE_HZ) > _RATE_TOLERANCE * FORMAT_RATE_HZ:
        report.problems.append(
            f"{root / MANIFEST_NAME}: sample_rate_hz {m.sample_rate_hz:g}, the pipeline expects "
            f"about {FORMAT_RATE_HZ:g} Hz (a run's images would stretch time differently)")
    report.lines.append(f"{'state':<10}{'runs':>6}  {'samples min/median/max':>24}  "
                        f"{'seconds min/median/max':>24}")
    by_state = data.by_state()
    for state in STATES:
        group = by_state[state]
        if not group:
            report.lines.append(f"{state:<10}{0:>6}")
            if state in m.states:
                report.notes.append(f"no {state} runs")
            continue
        n = np.array([r.num_samples for r in group])
        secs = n / m.sample_rate_hz
        report.lines.append(
            f"{state:<10}{len(group):>6}  "
            f"{f'{n.min()}/{int(np.median(n))}/{n.max()}':>24}  "
            f"{f'{secs.min():.1f}/{np.median(secs):.1f}/{secs.max():.1f}':>24}")
        if len(group) == 1 and not data.has_split:
            report.notes.append(f"{state} has a single run: it goes to train, none to test")
    for run in data.runs:
        rate = _run_rate(run.path)
        if rate is not None and abs(rate - m.sample_rate_hz) > _RATE_TOLERANCE * m.sample_rate_hz:
            report.problems.append(f"{run.path}: its t is sampled at {rate:.1f} Hz, the manifest "
                                   f"says {m.sample_rate_hz:g} Hz")
    if m.source.startswith(IMPORTER):
        try:
            entries = _imports(m.meta, root / MANIFEST_NAME)
        except DataError as exc:
            report.problems.append(str(exc))
            entries = []
        listed = {e["run"] for e in entries}
        for e in entries:
            if not (root / "runs" / e["run"]).is_file():
                report.problems.append(f"{root / MANIFEST_NAME}: lists runs/{e['run']} "
                                       "(imported), which is missing")
        for f in _visible_files(root / "runs"):
            if f not in listed and not f.startswith(f"{CLIENT_DIR_NAME}/"):
                report.notes.append(f"runs/{f} was not written by kcfed-data import")
        sources = sorted({str(e.get("source")) for e in entries})
        if sources:
            report.lines.append(f"imported from {len(sources)} source(s): {', '.join(sources)}")
    return report
