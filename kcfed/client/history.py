"""A client's own history: its accuracy per round and the confusion matrix of its kept model.

Everything comes from the client's own folder: ``<data>/kcfed-client/history.jsonl`` (one line
per fit and evaluate, :mod:`kcfed.client.fault`) and the kept best model (A_max), tested on the
client's test runs, split and augmented exactly as the client does (same ``seed``,
``test_fraction``, ``train_runs`` and ``augment``, whose defaults are the client's), and
normalised with the statistics saved with the model. With the client's settings, the confusion
matrix's accuracy is the kept model's recorded test accuracy.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import json_lines
from kcfed.data import CLIENT_DIR_NAME, STATES, load_factory, make_dataset, split_runs
from kcfed.errors import DataError

__all__ = ["ClientHistory", "RoundRow", "client_history", "plot_history", "read_history"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RoundRow:
    """One fit of the client: the received model's, the fine-tuned model's and the best test
    accuracy so far (A_max), and whether it became the kept model."""

    round: int | None
    received: float | None
    test: float | None
    best: float | None
    improved: bool
    train_loss: float | None = None


@dataclass
class ClientHistory:
    """What :func:`client_history` found."""

    data_dir: Path
    rounds: list[RoundRow]
    evaluations: int
    model_meta: dict[str, Any] = field(default_factory=dict)
    confusion: np.ndarray | None = None  # (4, 4): rows true state, columns predicted
    accuracy: float | None = None  # of the kept model on the test images
    test_runs: int = 0
    fingerprint_matches: bool | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "data_dir": str(self.data_dir),
            "rounds": [r.__dict__ for r in self.rounds],
            "evaluations": self.evaluations,
            "kept_model": self.model_meta,
            "states": list(STATES),
            "confusion": None if self.confusion is None else self.confusion.tolist(),
            "accuracy": self.accuracy,
            "test_runs": self.test_runs,
            "fingerprint_matches": self.fingerprint_matches,
        }


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def read_history(path: str | os.PathLike[str]) -> tuple[list[RoundRow], int]:
    """The fit rows of a ``history.jsonl`` (in file order) and the number of evaluations."""
    p = Path(path)
    rows: list[RoundRow] = []
    evaluations = 0
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataError(f"{p}: cannot read the client history: {exc}") from exc
    for rec in json_lines(text, p):
        if rec.get("op") == "evaluate":
            evaluations += 1
        elif rec.get("op") == "fit":
            rnd = rec.get("round")
            rows.append(RoundRow(
                round=rnd if isinstance(rnd, int) else None,
                received=_num(rec.get("received_test_accuracy")),
                test=_num(rec.get("test_accuracy")),
                best=_num(rec.get("best_test_accuracy")),
                improved=bool(rec.get("improved")),
                train_loss=_num(rec.get("train_loss")),
            ))
    return rows, evaluations


def client_history(
    data_dir: str | os.PathLike[str],
    *,
    state_dir: str | os.PathLike[str] | None = None,
    test_fraction: float | None = None,
    train_runs: int | None = None,
    augment: int | None = None,
    seed: int | None = None,
) -> ClientHistory:
    """Read a client's history and test its kept model on its test runs (see the module doc).

    The split settings default to those the kept model was trained with (stored in its metadata
    since kcfed 0.1; older models: the client's defaults, 0.25, all, 10, 0); a value given here
    wins.
    """
    from kcfed.client.diagnose import load_diagnosis_model
    from kcfed.client.fault import BEST_MODEL_NAME, HISTORY_NAME
    from kcfed.nn import predict_proba

    root = Path(data_dir)
    sdir = Path(state_dir) if state_dir is not None else root / CLIENT_DIR_NAME
    hist = sdir / HISTORY_NAME
    model_file = sdir / BEST_MODEL_NAME
    if not hist.exists() and not model_file.exists():
        raise DataError(f"{sdir}: no history.jsonl and no kept model: has this client trained?")
    rows, evaluations = read_history(hist) if hist.exists() else ([], 0)
    out = ClientHistory(root, rows, evaluations)
    if not model_file.exists():
        return out
    model, stats, meta = load_diagnosis_model(model_file)
    out.model_meta = meta
    split = meta.get("split")
    kept = split if isinstance(split, dict) else {}
    if test_fraction is None:
        test_fraction = float(kept.get("test_fraction", 0.25))
    if train_runs is None and kept.get("train_runs") is not None:
        train_runs = int(kept["train_runs"])
    augment = int(kept.get("augment", 10)) if augment is None else augment
    seed = int(kept.get("seed", 0)) if seed is None else seed
    factory = load_factory(root)
    train, test = split_runs(factory.runs, test_fraction=test_fraction, train_runs=train_runs,
                             seed=seed)
    if not test:
        return out
    ds = make_dataset(train, test, augment=augment, seed=seed, stats=stats)
    from kcfed.client.fault import FaultDiagnosisClient

    # the same fingerprint the client computes: were these the images A_max was measured on?
    probe = object.__new__(FaultDiagnosisClient)
    probe.dataset, probe.seed = ds, seed
    out.fingerprint_matches = meta.get("fingerprint") == probe._fingerprint(augment)
    pred = predict_proba(model, ds.x_test).argmax(axis=1)
    cm = np.zeros((len(STATES), len(STATES)), dtype=np.int64)
    np.add.at(cm, (ds.y_test, pred), 1)
    out.confusion = cm
    out.accuracy = float(np.trace(cm) / cm.sum())
    out.test_runs = len(test)
    return out


def plot_history(h: ClientHistory, out: str | os.PathLike[str]) -> Path:
    """Accuracy per round (left) and the kept model's confusion matrix (right), as a PNG."""
    from kcfed._plot import pyplot

    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    xs = [r.round if r.round is not None else i + 1 for i, r in enumerate(h.rounds)]
    for attr, label, style in (("received", "received model", ":"),
                               ("test", "after local training", "-"),
                               ("best", "best so far (A_max)", "--")):
        ys = [getattr(r, attr) for r in h.rounds]
        if any(y is not None for y in ys):
            ax1.plot(xs, [np.nan if y is None else y for y in ys], style, marker="o", ms=3,
                     label=label)
    ax1.set(xlabel="round", ylabel="test accuracy", ylim=(0, 1.02),
            title=f"{h.data_dir.name}: accuracy per round")
    ax1.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax1.grid(alpha=0.3)
    if h.rounds:
        ax1.legend(loc="lower right", fontsize=8)
    if h.confusion is not None:
        cm = h.confusion
        ax2.imshow(cm, cmap="Blues")
        for i in range(cm.shape[0]):
            for j in range(cm.shape[1]):
                ax2.text(j, i, str(cm[i, j]), ha="center", va="center",
                         color="white" if cm[i, j] > cm.max() / 2 else "black")
        ax2.set_xticks(range(len(STATES)), STATES, rotation=30)
        ax2.set_yticks(range(len(STATES)), STATES)
        ax2.set(xlabel="predicted", ylabel="true",
                title=f"kept model, {h.test_runs} test runs (acc {h.accuracy:.3f})")
    else:
        ax2.set_axis_off()
        ax2.text(0.5, 0.5, "no kept model yet", ha="center", va="center")
    fig.tight_layout()
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p
