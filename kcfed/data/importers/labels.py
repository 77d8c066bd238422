"""``labels.csv``: which stretch of which recording is which assembly state.

Columns ``source,start,end,label`` (a header row, any order, case ignored): ``source`` the
recording's file (or bag folder) name, ``start``/``end`` seconds from that recording's first
sample, ``label`` one of :data:`~kcfed.data.format.STATES`. Each row becomes one run. Spans of
one source may touch but not overlap.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
from pathlib import Path

from kcfed.data.format import STATES
from kcfed.data.importers.core import Span
from kcfed.errors import DataError

__all__ = ["LABEL_COLUMNS", "read_labels", "spans_for"]

LABEL_COLUMNS = ("source", "start", "end", "label")


def _seconds(text: str, what: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataError(f"{where}: {what} {text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value < 0:
        raise DataError(f"{where}: {what} {text!r} must be a number of seconds >= 0")
    return value


def read_labels(path: str | os.PathLike[str]) -> dict[str, list[Span]]:
    """Read and check ``labels.csv``: source name → its spans, in time order.

    Errors name the file and row: a missing column, a value that is not a number, start not
    before end, an unknown label, two spans of one source that overlap.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read labels: {exc}") from exc
    rows = list(csv.reader(text.splitlines()))
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    if not numbered:
        raise DataError(f"{p}: labels file is empty; it needs a header {','.join(LABEL_COLUMNS)}")
    header = [c.strip().lower() for c in numbered[0][1]]
    missing = [c for c in LABEL_COLUMNS if c not in header]
    if missing:
        raise DataError(
            f"{p}: header {','.join(header)} lacks column(s) {', '.join(missing)}; "
            f"expected {','.join(LABEL_COLUMNS)}"
        )
    col = {c: header.index(c) for c in LABEL_COLUMNS}
    out: dict[str, list[Span]] = {}
    for line, row in numbered[1:]:
        where = f"{p} row {line}"
        if len(row) < len(header):
            raise DataError(f"{where}: {len(row)} values, the header has {len(header)} columns")
        source = Path(row[col["source"]].strip()).name
        if not source:
            raise DataError(f"{where}: empty source")
        start = _seconds(row[col["start"]].strip(), "start", where)
        end = _seconds(row[col["end"]].strip(), "end", where)
        if start >= end:
            raise DataError(f"{where}: start {start:g} s is not before end {end:g} s")
        label = row[col["label"]].strip()
        if label.lower() in STATES:
            label = label.lower()
        out.setdefault(source, []).append(Span(start, end, label, where))
    for source, spans in out.items():
        spans.sort(key=lambda s: (s.start, s.end))
        for a, b in itertools.pairwise(spans):
            if b.start < a.end:
                raise DataError(
                    f"{b.where}: span {b.start:g}–{b.end:g} s of {source} overlaps "
                    f"{a.where.removeprefix(f'{p} ')} ({a.start:g}–{a.end:g} s)"
                )
    return out


def spans_for(labels: dict[str, list[Span]], source: Path, labels_path: Path) -> list[Span]:
    """The spans of one recording (matched by its file or folder name); none is an error."""
    spans = labels.get(source.name)
    if not spans:
        raise DataError(
            f"{labels_path}: no row for source {source.name} (the source column holds the "
            "recording's file or bag folder name)"
        )
    return spans
