"""Atomic file writes: a temporary file in the same folder, fsync, rename, fsync the folder.

A reader sees either the old file or the whole new one, never half of it, even if the writer is
killed mid-write. Used for everything that must survive a crash (models, checkpoints, state).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import secrets
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_open", "npz_problem", "read_npz", "write_bytes", "write_json", "write_npz"]


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str], mode: str = "wb", *, durable: bool = True, shared: bool = False
) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    ``durable=False`` skips the fsyncs: still never half a file, but a crash may lose the write
    (for caches, which are checked when read and rebuilt). The file is readable by its owner
    only, unless ``shared=True``: then it gets the permissions a plain ``open()`` gives (0666
    less the umask), for files other users or services read (a data set, an ACL).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _temporary(path, shared)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if durable:
        _fsync_dir(path.parent)


def _temporary(path: Path, shared: bool) -> tuple[int, str]:
    """A new temporary file beside ``path``, open for writing: ``(fd, its path)``."""
    if not shared:
        return tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = str(path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp"))
    return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes(path: str | Path, data: bytes | bytearray) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_json(path: str | Path, obj: Any) -> None:
    with atomic_open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> bytes:
    """Write arrays as an uncompressed ``.npz`` atomically; return the bytes written."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
    data = buf.getvalue()
    write_bytes(path, data)
    return data


def npz_problem(exc: BaseException) -> str:
    """What was wrong with a file ``np.load(..., allow_pickle=False)`` refused, for a user.

    numpy says a file that is neither ``.npy`` nor a zip "contains pickled (object) data" and
    advises loading it with ``allow_pickle``, which kcfed never does: this says what the file is
    not instead, on one line.
    """
    text = str(exc)
    if isinstance(exc, ValueError) and "pickle" in text:
        return "not a NumPy .npz/.npy file of plain arrays (kcfed never loads pickled data)"
    if isinstance(exc, zipfile.BadZipFile):
        return "not a NumPy .npz file (a damaged or foreign zip archive)"
    return " ".join(text.split()) or type(exc).__name__


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read an ``.npz`` without pickle; a file that is not one raises ``ValueError`` with
    :func:`npz_problem`'s one-line reason (``OSError`` for a missing or unreadable file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(npz_problem(exc)) from exc


def json_lines(text: str, source: str | os.PathLike[str]) -> Iterator[dict[str, Any]]:
    """The JSON objects of a JSON-lines log (``metrics.jsonl``, ``history.jsonl``), in order.

    Blank lines are skipped; a line that is not a JSON object (torn by a crash mid-append) is
    skipped with a warning naming ``source`` and the line number.
    """
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        if not isinstance(rec, dict):
            logging.getLogger(__name__).warning("%s: line %d is torn, skipped", source, i)
            continue
        yield rec
