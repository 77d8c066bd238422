"""The server's state folder: checkpoints, the latest global model(s), the metrics log.

::

    server-state/
      state.json                 what was completed: round, strategy, its state, checkpoint + sha256
      checkpoints/round_0007.npz the global model(s) after round 7 (keys "<model>/<array>")
      global_model.npz           the latest global model(s) (the final one after the last round)
      metrics.jsonl              one JSON object per round (and one per run start and end), each
                                 with the ``run_id`` of the server run that wrote it
      kcfed-server.lock          held (``flock``) by the server using the folder; holds its PID

One server at a time uses a folder: :meth:`ServerState.lock` takes the lock or raises
:class:`~kcfed.errors.StateError` naming the holder's PID. :meth:`ServerState.reset` starts a
folder afresh, removing only the files above that the server writes (never a base-model registry
or files it does not know). :meth:`ServerState.check_resume` refuses to continue a folder with
another strategy, other strategy arguments, or fewer rounds than it completed.

Every file is written atomically (:mod:`kcfed.atomic`). ``state.json`` is written last in a
round, so it always names a complete checkpoint whose checksum it carries; a restarted server
resumes from it (:meth:`ServerState.load`), and a checkpoint that does not match its checksum is
refused rather than read.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import atomic_open, read_npz, write_json, write_npz
from kcfed.buffers import Arrays
from kcfed.errors import StateError
from kcfed.server.strategy import strategy_target

log = logging.getLogger(__name__)

STATE_FORMAT = "kcfed-server-state"
STATE_VERSION = 1
LOCK_NAME = "kcfed-server.lock"
WRITTEN = ("state.json", "checkpoints", "global_model.npz", "metrics.jsonl")
"""What :meth:`ServerState.reset` removes: every file and folder the server writes itself."""

__all__ = ["Resume", "ServerState", "flatten_models", "normal_args", "unflatten_models"]


def flatten_models(models: Mapping[str, Mapping[str, np.ndarray]]) -> Arrays:
    """``{"global": {"w": a}}`` → ``{"global/w": a}`` (model names may not contain ``/``)."""
    out: Arrays = {}
    for model, arrays in models.items():
        if "/" in model:
            raise ValueError(f"model name {model!r} may not contain '/'")
        for name, a in arrays.items():
            out[f"{model}/{name}"] = a
    return out


def unflatten_models(flat: Mapping[str, np.ndarray]) -> dict[str, Arrays]:
    out: dict[str, Arrays] = {}
    for key, a in flat.items():
        model, sep, name = key.partition("/")
        if not sep:
            raise StateError(f"checkpoint entry {key!r} is not <model>/<array>")
        out.setdefault(model, {})[name] = a
    return out


@dataclass(frozen=True)
class Resume:
    """What a restarted server continues from."""

    completed_round: int
    strategy_state: dict[str, Any]
    models: dict[str, Arrays]
    meta: dict[str, Any]


class ServerState:
    """Reads and writes one state folder."""

    def __init__(self, root: str | Path, *, keep_checkpoints: int = 0) -> None:
        self.root = Path(root)
        self.keep_checkpoints = int(keep_checkpoints)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "checkpoints").mkdir(exist_ok=True)
        self._lock_fd: int | None = None

    # -- one server per folder -------------------------------------------------------------
    @property
    def lock_file(self) -> Path:
        return self.root / LOCK_NAME

    def lock(self) -> None:
        """Take the folder's lock for this process (kept until :meth:`unlock` or exit);
        :class:`~kcfed.errors.StateError` naming the holder's PID if another process has it."""
        if self._lock_fd is not None:
            return
        try:
            fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StateError(f"cannot create the lock file {self.lock_file}: {exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise StateError(
                f"state folder {self.root} is in use by another kcfed-server (pid {holder});"
                " stop it first or give another --state"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd

    def unlock(self) -> None:
        """Release the lock (the lock file stays; a later server reuses it)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            os.close(fd)  # closing the descriptor releases the flock

    def reset(self) -> list[str]:
        """Start the folder afresh: remove what the server wrote (:data:`WRITTEN`) and nothing
        else; returns the names removed."""
        removed = []
        for name in WRITTEN:
            path = self.root / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            elif path.exists() or path.is_symlink():
                path.unlink()
            else:
                continue
            removed.append(name)
        (self.root / "checkpoints").mkdir(exist_ok=True)
        return removed

    def check_resume(self, strategy: str, strategy_args: Mapping[str, Any] | None,
                     num_rounds: int) -> None:
        """Refuse (:class:`~kcfed.errors.StateError`, one line) to resume this folder with
        another strategy or other strategy arguments than it records, or with ``num_rounds``
        below its completed rounds. A fresh folder, or one that records no arguments, passes.
        ``strategy`` is compared as a ``module:Class`` target (a built-in name is its class)."""
        meta = self.read_meta()
        if meta is None:
            return
        done = int(meta.get("completed_round", 0))
        how = "use a new --state folder, or --reset to start this one afresh"
        recorded = meta.get("strategy")
        if isinstance(recorded, str) and recorded and (
            strategy_target(recorded) != strategy_target(strategy)
        ):
            raise StateError(
                f"state folder {self.root} holds {done} rounds of strategy {recorded!r}, this run"
                f" asks for {strategy!r}: resume with --strategy {recorded}, or {how}"
            )
        if "strategy_args" in meta and strategy_args is not None:
            old, new = meta["strategy_args"] or {}, normal_args(strategy_args)
            if old != new:
                diff = "; ".join(
                    f"{k}: {_shown(old, k)} in the state, {_shown(new, k)} now"
                    for k in sorted(set(old) | set(new)) if old.get(k, _NO) != new.get(k, _NO)
                )
                raise StateError(
                    f"state folder {self.root} was run with other strategy arguments ({diff}):"
                    f" resume with the same --strategy-arg/--share/--fit-config values, or {how}"
                )
        if num_rounds < done:
            raise StateError(
                f"state folder {self.root} completed {done} rounds, --rounds asks for"
                f" {num_rounds}: give --rounds {done} or more, or {how}"
            )

    @property
    def state_file(self) -> Path:
        return self.root / "state.json"

    @property
    def metrics_file(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def model_file(self) -> Path:
        return self.root / "global_model.npz"

    def checkpoint_file(self, server_round: int) -> Path:
        return self.root / "checkpoints" / f"round_{server_round:04d}.npz"

    # -- reading ---------------------------------------------------------------------------
    def read_meta(self) -> dict[str, Any] | None:
        """The parsed ``state.json``, or ``None`` for a fresh folder."""
        if not self.state_file.exists():
            return None
        try:
            meta = json.loads(self.state_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StateError(f"{self.state_file}: unreadable ({exc})") from exc
        if meta.get("format") != STATE_FORMAT or meta.get("version") != STATE_VERSION:
            raise StateError(
                f"{self.state_file}: not a kcfed server state of version {STATE_VERSION}"
            )
        return meta

    def load(self) -> Resume | None:
        """The last completed round to resume from, or ``None`` if nothing was completed."""
        meta = self.read_meta()
        if meta is None or int(meta.get("completed_round", 0)) <= 0:
            return None
        path = self.root / meta["checkpoint"]
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise StateError(f"checkpoint {path} named in state.json is missing: {exc}") from exc
        digest = hashlib.sha256(data).hexdigest()
        if digest != meta.get("checkpoint_sha256"):
            raise StateError(f"checkpoint {path} does not match its sha256 in state.json")
        models = unflatten_models(read_npz(path))
        return Resume(
            completed_round=int(meta["completed_round"]),
            strategy_state=dict(meta.get("strategy_state", {})),
            models=models,
            meta=meta,
        )

    # -- writing ---------------------------------------------------------------------------
    def save_round(
        self,
        server_round: int,
        models: Mapping[str, Mapping[str, np.ndarray]],
        strategy_state: Mapping[str, Any],
        meta: Mapping[str, Any],
    ) -> str:
        """Checkpoint a completed round; returns the checkpoint's sha256."""
        flat = flatten_models(models)
        ckpt = self.checkpoint_file(server_round)
        data = write_npz(ckpt, flat)
        digest = hashlib.sha256(data).hexdigest()
        write_npz(self.model_file, flat)
        state = {
            **meta,
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "completed_round": server_round,
            "checkpoint": str(ckpt.relative_to(self.root)),
            "checkpoint_sha256": digest,
            "strategy_state": dict(strategy_state),
            "updated": time.time(),
        }
        write_json(self.state_file, state)
        self._prune(server_round)
        return digest

    def mark_final_done(self) -> None:
        """Record that the strategy's final phase ran (a restart then has nothing to do)."""
        meta = self.read_meta()
        if meta is None:
            meta = {"format": STATE_FORMAT, "version": STATE_VERSION, "completed_round": 0}
        meta["final_done"] = True
        write_json(self.state_file, meta)

    def _prune(self, server_round: int) -> None:
        if self.keep_checkpoints <= 0:
            return
        for r in range(1, server_round - self.keep_checkpoints + 1):
            p = self.checkpoint_file(r)
            if p.exists():
                p.unlink()

    def append_metrics(self, record: Mapping[str, Any]) -> None:
        """Append one JSON line to the metrics log (flushed and fsynced)."""
        line = json.dumps(record, sort_keys=True, default=_json_default)
        with open(self.metrics_file, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self.metrics_file.exists():
            return []
        out = []
        for line in self.metrics_file.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                log.warning("skipping a torn line in %s", self.metrics_file)
        return out

    def truncate_metrics(self, completed_round: int) -> None:
        """Drop round records past ``completed_round`` (a round that was never checkpointed)."""
        records = self.read_metrics()
        kept = [
            r for r in records if r.get("event") != "round" or r.get("round", 0) <= completed_round
        ]
        if len(kept) == len(records):
            return
        with atomic_open(self.metrics_file, "w") as f:
            for r in kept:
                f.write(json.dumps(r, sort_keys=True) + "\n")


_NO = object()


def _shown(args: Mapping[str, Any], key: str) -> str:
    return json.dumps(args[key], sort_keys=True) if key in args else "not given"


def normal_args(args: Mapping[str, Any]) -> dict[str, Any]:
    """Strategy arguments as ``state.json`` records them (JSON values: compared on resume)."""
    return dict(json.loads(json.dumps(dict(args), sort_keys=True, default=_json_default)))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)
