"""A delimited text table with a header row and numbers below it (RTDE logs, vendor CSVs)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kcfed.errors import DataError

__all__ = ["Table", "read_table"]

_DELIMITERS = {",": ",", ";": ";", "\t": "\t", " ": " ", "tab": "\t", "space": " "}


@dataclass(frozen=True, eq=False)
class Table:
    """``header`` (stripped names), ``values`` ``(N, C)`` float64, ``lines`` the file's line
    number (1-based) of each row."""

    path: Path
    header: tuple[str, ...]
    values: np.ndarray
    lines: np.ndarray

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.header.index(name)]

    def require(self, names: list[str], what: str) -> None:
        missing = [n for n in names if n not in self.header]
        if missing:
            raise DataError(
                f"{self.path}: no column(s) {', '.join(missing)} for {what}; columns found: "
                f"{', '.join(self.header)}"
            )


def _sniff(header_line: str) -> str:
    for delim in (",", ";", "\t"):
        if delim in header_line:
            return delim
    return " "


def read_table(path: Path, delimiter: str | None = None) -> Table:
    """Read a table; ``delimiter`` ``None`` takes ``,``, ``;`` or a tab if the header has one,
    else whitespace. Errors name the file, the line and the column."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read: {exc}") from exc
    lines = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip()]
    if not lines:
        raise DataError(f"{path}: file is empty")
    if delimiter is not None and delimiter not in _DELIMITERS:
        raise DataError(f"delimiter {delimiter!r}: use ',', ';', 'tab' or 'space'")
    delim = _DELIMITERS[delimiter] if delimiter is not None else _sniff(lines[0][1])
    if delim == " ":
        rows = [line.split() for _, line in lines]
    else:
        reader = csv.reader([ln for _, ln in lines], delimiter=delim)
        rows = [[c.strip() for c in r] for r in reader]
    header = tuple(rows[0])
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise DataError(f"{path}: column {name!r} appears twice in the header")
        seen.add(name)
    body = rows[1:]
    numbers = np.asarray([n for n, _ in lines[1:]], np.int64)
    if not body:
        raise DataError(f"{path}: a header and no rows")
    for (line, _), row in zip(lines[1:], body, strict=True):
        if len(row) != len(header):
            raise DataError(
                f"{path}: line {line} has {len(row)} values, the header has {len(header)} columns"
            )
    try:
        values = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    except ValueError:
        for (line, _), row in zip(lines[1:], body, strict=True):
            for name, cell in zip(header, row, strict=True):
                try:
                    float(cell)
                except ValueError:
                    raise DataError(
                        f"{path}: line {line}, column {name}: not a number: {cell!r}"
                    ) from None
        raise  # pragma: no cover - numpy refused what float() takes
    return Table(path=path, header=header, values=values, lines=numbers)
