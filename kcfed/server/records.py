"""The records of a run, as the engine emits them and ``metrics.jsonl`` keeps them.

One JSON object per line: a ``start`` record when a server starts (a resumed run's names the run
it resumes, ``resumes``), a ``round`` record per completed round, a ``final`` record after the
strategy's final phase (when it had tasks or new base models) and an ``end`` record when the
server stops. Every record carries the ``run_id`` of the run that wrote it.

:meth:`Record.to_json` gives the JSON object the engine writes (and passes to ``on_record``);
:func:`parse_record` reads one back, whatever kcfed version wrote it: a field the line lacks
takes its default, a key the record does not know is ignored. The report
(:mod:`kcfed.server.report`) and the live dashboard (:mod:`kcfed.server.dashboard`) read runs
through these classes.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Self

import numpy as np

from kcfed.server.strategy.base import ClientRes

__all__ = [
    "EndRecord",
    "FinalRecord",
    "Record",
    "RoundRecord",
    "StartRecord",
    "clean",
    "parse_record",
    "per_client",
]


@dataclass
class Record:
    """What every record has: its ``event`` (the class's), ``time`` and ``run_id``."""

    event: ClassVar[str] = ""
    time: float | None = None
    run_id: str = ""

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this record: ``event``, the fields in order, ``run_id`` last."""
        out: dict[str, Any] = {"event": self.event}
        out.update((f.name, getattr(self, f.name)) for f in fields(self) if f.name != "run_id")
        out["run_id"] = self.run_id
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Self:
        """The record of one JSON object; a missing (or null) dict or list field is empty."""
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data:
                continue
            v = data[f.name]
            if f.default_factory is dict:
                v = dict(v) if isinstance(v, Mapping) else {}
            elif f.default_factory is list:
                v = list(v) if isinstance(v, list | tuple) else []
            kw[f.name] = v
        return cls(**kw)


@dataclass
class StartRecord(Record):
    """A server started (or resumed: ``start_round`` > 1, ``resumes`` the run it follows)."""

    event: ClassVar[str] = "start"
    server_id: str = ""
    strategy: str = ""
    start_round: int = 1
    num_rounds: int | None = None
    resumes: str | None = None
    strategy_args: dict[str, Any] | None = None  # left out of the JSON when None

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        if self.strategy_args is None:
            del out["strategy_args"]
        return out


@dataclass
class RoundRecord(Record):
    """One completed round: the strategy's metrics per phase, each client's, what failed.

    ``failures`` are this round's failed tasks by reason; ``rejections`` the messages rejected
    since the previous round record (those that arrive between rounds count in the next one),
    ``rejections_total`` the run's so far. ``held_replies`` counts the tasks sent with
    ``hold_reply``, ``lane_replies`` the replies that came by lane (same host).
    ``compression`` is the federation's codec and this round's fit replies: ``replies``, their
    deltas' ``bytes`` on the wire, ``dense_bytes`` (the same deltas as float arrays of the
    sent dtypes) and ``ratio`` (dense over wire; ``None`` without a reply); empty (and left
    out of the JSON) in lines that do not have it. ``secagg`` lists the round's secure
    aggregations (:mod:`kcfed.server.secure`): per group its model, members, threshold, status
    (``ok``, ``failed``, ``skipped``), the clients ``summed``, the ``error_bound`` of its mean
    per coordinate, the clients ``refused`` and why; left out when there were none.
    """

    event: ClassVar[str] = "round"
    round: int = 0
    duration_s: float | None = None
    num_clients: int | None = None
    assign: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)
    evaluate: dict[str, Any] = field(default_factory=dict)
    server_evaluate: dict[str, Any] = field(default_factory=dict)
    fit_clients: dict[str, dict[str, Any]] = field(default_factory=dict)
    evaluate_clients: dict[str, dict[str, Any]] = field(default_factory=dict)
    new_base_models: list[str] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)
    held_replies: int = 0
    lane_replies: int = 0
    compression: dict[str, Any] = field(default_factory=dict)
    rejections: dict[str, int] = field(default_factory=dict)
    rejections_total: dict[str, int] = field(default_factory=dict)
    secagg: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        if not self.compression:  # a line that did not have it is written back the same
            del out["compression"]
        if not self.secagg:
            del out["secagg"]
        return out


@dataclass
class FinalRecord(Record):
    """The strategy's final phase (e.g. KAM uploads) and the base models it added."""

    event: ClassVar[str] = "final"
    round: int = 0
    final: dict[str, Any] = field(default_factory=dict)
    new_base_models: list[str] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)


@dataclass
class EndRecord(Record):
    """The server stopped after ``round``; the run's failures and rejections by reason."""

    event: ClassVar[str] = "end"
    round: int = 0
    rejections: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)


_KINDS: dict[str, type[Record]] = {
    k.event: k for k in (StartRecord, RoundRecord, FinalRecord, EndRecord)
}


def parse_record(data: Mapping[str, Any]) -> Record | None:
    """The record of one ``metrics.jsonl`` object, or ``None`` for an unknown ``event``."""
    kind = _KINDS.get(str(data.get("event")))
    return None if kind is None else kind.from_json(data)


def clean(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Metrics as JSON values: numpy scalars as Python ones, NaN and Inf as ``None``."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def per_client(results: Sequence[ClientRes]) -> dict[str, dict[str, Any]]:
    """Each client's metrics by client id (``client/model`` if it had several models)."""
    counts = Counter(r.client_id for r in results)
    out: dict[str, dict[str, Any]] = {}
    for r in results:
        key = r.client_id if counts[r.client_id] == 1 else f"{r.client_id}/{r.model}"
        out[key] = {**clean(r.metrics), "model": r.model, "loss": r.loss,
                    "num_examples": r.num_examples}
    return out
