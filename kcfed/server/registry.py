"""The base-model registry: KCFed's prior and accumulated knowledge, kept on the server.

::

    base-models/
      registry.json    {"format": "kcfed-base-models", "version": 1, "models": [entry, ...]}
      P2.npz           one file per base model (its arrays, never pickled)

An entry records where the model came from: ``origin`` is ``"prior"`` (added by an operator,
e.g. trained by a reference factory with ``kcfed-client train-base``) or ``"kam"`` (a Tag=0
client's fine-tuned model taken by the knowledge accumulation mechanism), with ``task``,
``client_id``, ``server_round``, ``accuracy``, ``created`` (UTC ISO time), ``sha256`` and a
``note`` where known. Each model file is written atomically before ``registry.json`` names it,
and a file that does not match its recorded sha256 is refused, so a crash can never leave a
half-written model that is read as a good one.

The registry lives in the server's state folder by default (``<state>/base-models``); give the
same ``--registry`` folder to the next federation and it clusters with the enlarged registry.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import read_npz, write_json, write_npz
from kcfed.buffers import Arrays
from kcfed.errors import StateError

FORMAT = "kcfed-base-models"
VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")

__all__ = ["BaseModelRegistry", "read_model_file"]


def read_model_file(path: str | Path) -> tuple[Arrays, dict[str, Any]]:
    """The arrays (and metadata) of a model file: a client's kept model or ``train-base``
    output (``kcfed-model`` npz: a JSON ``header`` and ``param/<name>`` arrays), or any plain
    ``.npz`` of named arrays. Never unpickles."""
    try:
        raw = read_npz(path)
    except (OSError, ValueError) as exc:
        raise StateError(f"cannot read model file {path}: {exc}") from exc
    if "header" in raw:
        try:
            header = json.loads(str(raw["header"]))
        except json.JSONDecodeError as exc:
            raise StateError(f"{path}: bad model header ({exc})") from exc
        arrays = {k[len("param/"):]: v for k, v in raw.items() if k.startswith("param/")}
        meta = dict(header.get("meta", {}))
    else:
        arrays, meta = raw, {}
    if not arrays:
        raise StateError(f"{path} holds no model arrays")
    return arrays, meta


def _check_name(name: str) -> str:
    if not _NAME_RE.match(name):
        raise StateError(
            f"base model name {name!r}: use 1-64 of A-Z a-z 0-9 _ . - starting alphanumeric"
        )
    return name


class BaseModelRegistry:
    """Named base models in one folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @property
    def index_file(self) -> Path:
        return self.root / "registry.json"

    def entries(self) -> dict[str, dict[str, Any]]:
        """Every entry by name, in the order they were added."""
        if not self.index_file.exists():
            return {}
        try:
            index = json.loads(self.index_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StateError(f"{self.index_file}: unreadable ({exc})") from exc
        if index.get("format") != FORMAT or index.get("version") != VERSION:
            raise StateError(f"{self.index_file}: not a kcfed base-model registry v{VERSION}")
        # a list, so that the order models were added in (the argmax tie rule) is kept
        return {e["name"]: {k: v for k, v in e.items() if k != "name"}
                for e in index.get("models", [])}

    def _write_index(self, models: Mapping[str, dict[str, Any]]) -> None:
        listed = [{"name": name, **entry} for name, entry in models.items()]
        write_json(self.index_file, {"format": FORMAT, "version": VERSION, "models": listed})

    def unique_name(self, name: str) -> str:
        """``name``, or ``name-2``, ``name-3``… if it is taken."""
        taken = self.entries()
        if name not in taken:
            return name
        i = 2
        while f"{name}-{i}" in taken:
            i += 1
        return f"{name}-{i}"

    def add(self, name: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> str:
        """Store a base model (under a unique variant of ``name``); returns the name used."""
        if not arrays:
            raise StateError("a base model needs at least one array")
        name = self.unique_name(_check_name(name))
        self.root.mkdir(parents=True, exist_ok=True)
        data = write_npz(self.root / f"{name}.npz", {k: np.asarray(v) for k, v in arrays.items()})
        entry = {
            "origin": "prior",
            **{k: v for k, v in meta.items() if v is not None},
            "file": f"{name}.npz",
            "sha256": hashlib.sha256(data).hexdigest(),
            "num_parameters": int(sum(np.asarray(v).size for v in arrays.values())),
            "created": meta.get("created") or dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        }
        models = self.entries()
        models[name] = entry
        self._write_index(models)
        return name

    def remove(self, name: str) -> None:
        models = self.entries()
        if name not in models:
            raise StateError(f"no base model named {name!r} in {self.root}")
        entry = models.pop(name)
        self._write_index(models)
        (self.root / entry["file"]).unlink(missing_ok=True)

    def get(self, name: str) -> Arrays:
        entry = self.entries().get(name)
        if entry is None:
            raise StateError(f"no base model named {name!r} in {self.root}")
        path = self.root / entry["file"]
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise StateError(f"base model file {path} is missing: {exc}") from exc
        if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            raise StateError(f"base model file {path} does not match its sha256")
        return read_npz(path)

    def load(self) -> tuple[dict[str, Arrays], dict[str, dict[str, Any]]]:
        """Every base model and its entry, in registry order."""
        entries = self.entries()
        return {name: self.get(name) for name in entries}, entries
