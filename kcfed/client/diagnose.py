"""Use a kept model: the predicted assembly state of new recordings, offline.

:func:`diagnose` reads a model file written by :func:`kcfed.nn.save_model` (a client's kept best
model ``<data>/kcfed-client/best_model.npz`` or ``kcfed-client train-base`` output), which
carries the per-channel normalisation statistics the model was trained with, and for each
recording (``.npz`` or ``.csv`` in the format of ``docs/DATA_FORMAT.md``, checked by
:func:`kcfed.data.read_run`):

1. draws ``draws`` augmented windows exactly as in training (the KCFed paper, section 4.1.3:
   12 equal parts, 108 sorted random samples from each, joined: ``(1296, 12)``), from a
   generator seeded with ``(seed, "diagnose", sha256 of the recording's values)``, so the same
   recording always gets the same answer;
2. normalises them with **the model's own** statistics (not the new recording's), makes the
   36 × 36 images and runs the CNN;
3. averages the softmax probabilities over the draws; the state with the highest mean
   probability is the prediction, and that mean is its probability.

Averaging over draws is the test-time counterpart of the training augmentation: one draw sees
1296 of the run's samples, several see almost all of it, and the answer no longer depends on
which samples one draw happened to pick (16 draws by default).

A folder argument is searched for ``.npz``/``.csv`` files (the client's own ``kcfed-client/``
folder is skipped); a recording that sits in a folder named after a state (a factory folder's
``runs/<state>/``) gets that state as ``expected``, so a labelled folder can be scored.

Nothing here touches the network.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from kcfed.data import (
    CLIENT_DIR_NAME,
    STATE_NAMES,
    STATES,
    ChannelStats,
    images_from_data,
    read_run,
)
from kcfed.errors import DataError

__all__ = [
    "DEFAULT_DRAWS",
    "Diagnosis",
    "diagnose",
    "expand_paths",
    "load_diagnosis_model",
    "recording_rng",
]

DEFAULT_DRAWS = 16
RUN_SUFFIXES = (".npz", ".csv")


@dataclass(frozen=True)
class Diagnosis:
    """The diagnosis of one recording.

    ``state`` is one of :data:`kcfed.data.STATES` (``None`` when the recording could not be read:
    then ``error`` says why, in one line); ``probability`` is its mean probability over
    ``draws``; ``probabilities`` gives every state's. ``expected`` is the state named by the
    recording's folder, when it sits in one.
    """

    path: str
    state: str | None
    probability: float | None
    probabilities: dict[str, float] = field(default_factory=dict)
    draws: int = 0
    num_samples: int = 0
    expected: str | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def state_name(self) -> str:
        """The human name (``"workpiece tilt"``), or ``""``."""
        return STATE_NAMES.get(self.state or "", "")

    @property
    def correct(self) -> bool | None:
        """Whether ``state == expected``; ``None`` without a label or a prediction."""
        if self.expected is None or self.state is None:
            return None
        return self.state == self.expected

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "state_name": self.state_name}

    def json_line(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True)


def recording_rng(data: np.ndarray, seed: int) -> np.random.Generator:
    """The draws' generator for one recording: seeded by ``seed`` and the recording's values."""
    digest = hashlib.sha256(np.ascontiguousarray(data, dtype=np.float32).tobytes()).digest()
    return np.random.default_rng([int(seed), 0x6469_6167, int.from_bytes(digest[:8], "big")])


def load_diagnosis_model(model_path: str | os.PathLike[str]) -> tuple[Any, ChannelStats, dict]:
    """``(FaultCNN in eval mode, its ChannelStats, metadata)`` from a kept-model file.

    Raises :class:`DataError` with a one-line reason for a file that is not a kcfed model with
    normalisation statistics, or whose arrays do not fit the CNN.
    """
    from kcfed.nn import FaultCNN, load_model, set_arrays

    p = Path(model_path)
    if not p.is_file():
        raise DataError(f"{p}: model file does not exist")
    arrays, stats, meta = load_model(p)
    model = FaultCNN()
    try:
        set_arrays(model, {k: np.asarray(v, dtype=np.float32) for k, v in arrays.items()})
    except ValueError as exc:
        raise DataError(f"{p}: the model does not fit the fault-diagnosis CNN: {exc}") from exc
    missing = sorted(set(model.state_dict()) - set(arrays))
    if missing:
        raise DataError(f"{p}: the model lacks arrays {missing[:4]}")
    model.eval()
    return model, stats, meta


def _expected_state(path: Path) -> str | None:
    return path.parent.name if path.parent.name in STATES else None


def expand_paths(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Files as given; folders searched (sorted, recursively) for ``.npz``/``.csv`` recordings,
    skipping hidden entries and the client's ``kcfed-client/`` state folder."""
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = [
                f
                for f in sorted(p.rglob("*"))
                if f.is_file()
                and f.suffix.lower() in RUN_SUFFIXES
                and not any(
                    part.startswith(".") or part == CLIENT_DIR_NAME
                    for part in f.relative_to(p).parts
                )
            ]
            if not found:
                raise DataError(f"{p}: no .npz or .csv recordings in this folder")
            out += found
        else:
            out.append(p)
    return out


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def diagnose(
    model_path: str | os.PathLike[str],
    paths: Sequence[str | os.PathLike[str]],
    *,
    draws: int = DEFAULT_DRAWS,
    seed: int = 0,
    errors: Literal["raise", "report"] = "raise",
) -> list[Diagnosis]:
    """Diagnose recordings (files or folders) with the model in ``model_path``.

    Returns one :class:`Diagnosis` per recording, in order. With ``errors="raise"`` (default) a
    recording that cannot be read (wrong format, too short, wrong channels, NaN…) raises
    :class:`~kcfed.errors.DataError`; with ``errors="report"`` it gets a ``Diagnosis`` whose
    ``error`` is the one-line reason, and the others are still diagnosed.
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an int >= 1, got {draws!r}")
    if errors not in ("raise", "report"):
        raise ValueError(f"errors must be 'raise' or 'report', got {errors!r}")
    import torch

    from kcfed.nn import predict_proba

    model, stats, _meta = load_diagnosis_model(model_path)
    files = expand_paths(paths)
    results: list[Diagnosis] = []
    for f in files:
        expected = _expected_state(f)
        try:
            data = read_run(f)
        except DataError as exc:
            if errors == "raise":
                raise
            results.append(Diagnosis(str(f), None, None, expected=expected, error=_one_line(exc)))
            continue
        x = images_from_data(data, stats, draws=draws, rng=recording_rng(data, seed))
        with torch.no_grad():
            probs = predict_proba(model, x).astype(np.float64).mean(axis=0)
        best = int(np.argmax(probs))
        results.append(
            Diagnosis(
                path=str(f),
                state=STATES[best],
                probability=float(probs[best]),
                probabilities={s: float(v) for s, v in zip(STATES, probs, strict=True)},
                draws=draws,
                num_samples=int(data.shape[0]),
                expected=expected,
            )
        )
    return results
