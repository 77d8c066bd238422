"""The Strategy API, in the spirit of Flower's ``Strategy``.

A strategy decides *what* happens each round; the round engine (:mod:`kcfed.server.engine`)
decides *how* it reaches the clients. A strategy is pure: it sees client ids, metrics and named
arrays, never a zenoh session, a socket or a file path, and it never sends anything itself — its
``configure_*`` hooks return :class:`TaskIns` values that the engine encodes and sends.

The engine calls, in order::

    set_base_models(models, meta)               # only if the server has a base-model registry
    initialize_parameters()                     # or: ask one client, then set_initial_parameters()
    for server_round in 1..num_rounds:
        configure_assign(server_round, clients) -> [TaskIns]      # may be [] (clustering probes)
        aggregate_assign(server_round, results, failures) -> metrics
        configure_fit(server_round, clients)    -> [TaskIns]
        accumulate_fit(server_round, res)       # each reply as it arrives, if streaming = True
        accumulate_group(server_round, res)     # secure aggregation: one weighted mean per group
        aggregate_fit(server_round, results, failures) -> metrics
        configure_evaluate(server_round, clients) -> [TaskIns]    # may be []
        aggregate_evaluate(server_round, results, failures) -> metrics
        evaluate(server_round)                  -> metrics | None (server-side evaluation)
        should_stop(server_round)               -> bool
    configure_final(server_round, clients)      -> [TaskIns]      # once, after the last round
    aggregate_final(server_round, results, failures) -> metrics
    pop_base_models()                           # after every phase: new base models to persist
    state_dict() / load_state_dict(...)         # checkpoints and resume
    close()                                     # at the end (by the server, if it built it)

Failures arrive as data (:class:`Failure`: a timeout, a disconnect, a rejected reply, an error the
client reported), never as exceptions. A user's own strategy subclasses :class:`Strategy` and is
run with ``kcfed-server --strategy package.module:ClassName --strategy-arg key=value``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from kcfed.buffers import Arrays

Scalar = bool | int | float | str
Metrics = dict[str, Scalar]
Op = Literal["fit", "evaluate", "get_parameters"]

__all__ = [
    "Arrays",
    "ClientRes",
    "Failure",
    "Metrics",
    "Op",
    "Scalar",
    "Strategy",
    "TaskIns",
    "weighted_metrics",
]


@dataclass(frozen=True)
class TaskIns:
    """One instruction for a group of clients: the engine encodes it once and sends it to each.

    ``models`` maps a model name to its arrays (possibly only some layers: partial sharing).
    """

    op: Op
    client_ids: tuple[str, ...]
    models: Mapping[str, Arrays] = field(default_factory=dict)
    config: Mapping[str, Scalar] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.op not in ("fit", "evaluate", "get_parameters"):
            raise ValueError(f"op must be fit, evaluate or get_parameters, got {self.op!r}")
        object.__setattr__(self, "client_ids", tuple(self.client_ids))


@dataclass(frozen=True)
class ClientRes:
    """A validated result of one client for one model of a task.

    ``arrays`` is the client's delta for ``fit`` (new minus received, same names as sent), its
    parameters for ``get_parameters``, and empty for ``evaluate``. For a streaming strategy the
    engine passes ``aggregate_fit`` the results with ``arrays`` already consumed (empty).
    """

    client_id: str
    op: Op
    model: str
    num_examples: int
    metrics: Metrics = field(default_factory=dict)
    loss: float | None = None
    arrays: Arrays = field(default_factory=dict)
    arrays_kind: str = "none"


@dataclass(frozen=True)
class Failure:
    """A client that did not deliver a usable result, and why (``reason`` is a stable code)."""

    client_id: str
    op: Op
    reason: str
    detail: str = ""


def weighted_metrics(results: Sequence[ClientRes], *, prefix: str = "") -> Metrics:
    """Mean of every numeric metric (and the loss), weighted by ``num_examples``."""
    sums: dict[str, float] = {}
    weights: dict[str, float] = {}
    for r in results:
        items: list[tuple[str, Any]] = list(r.metrics.items())
        if r.loss is not None:
            items.append(("loss", r.loss))
        for k, v in items:
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            sums[k] = sums.get(k, 0.0) + float(v) * r.num_examples
            weights[k] = weights.get(k, 0.0) + r.num_examples
    return {f"{prefix}{k}": sums[k] / weights[k] for k in sorted(sums) if weights[k] > 0}


class Strategy:
    """Base class of strategies. Override what you need; the defaults do nothing."""

    name: str = "custom"
    streaming: bool = False
    """If True the engine calls :meth:`accumulate_fit` for each reply as it arrives and keeps no
    arrays itself, so server memory stays O(model size) however many clients answer."""

    def initialize_parameters(self) -> dict[str, Arrays] | None:
        """The starting models by name, or ``None`` to take one client's (``get_parameters``)."""
        return None

    def set_initial_parameters(self, parameters: Arrays) -> None:
        """Receive the parameters of one client when :meth:`initialize_parameters` gave None."""

    def set_base_models(
        self, models: Mapping[str, Arrays], meta: Mapping[str, Mapping[str, Any]]
    ) -> None:
        """Receive the server's base-model registry (KCFed's prior knowledge) before round 1."""

    def configure_assign(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        """Probes sent before this round's fit (e.g. clustering: evaluate candidate models)."""
        return []

    def aggregate_assign(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        """Use the probes' results (e.g. assign clients to clusters); return metrics to log."""
        return {}

    def configure_fit(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        """What to send this round to which of the ``clients`` that are connected now."""
        return []

    def accumulate_fit(self, server_round: int, res: ClientRes) -> None:
        """Consume one fit result as it arrives (only called when ``streaming`` is True)."""

    def contributes(self, client_id: str) -> bool:
        """Whether this client's delta moves its model this round (all, by default). Under
        secure aggregation (:mod:`kcfed.server.secure`) the clients of a fit task that
        contribute are one aggregation group; the others send metrics and no delta."""
        return True

    def accumulate_group(self, server_round: int, res: ClientRes) -> None:
        """Consume a secure aggregation's result (only with ``streaming``): ``res.arrays`` is
        the ``num_examples``-weighted mean of the group's surviving deltas for ``res.model``
        and ``res.num_examples`` their examples' sum, so folding it in as one weighted result
        gives the weighted mean the strategy computes from single deltas. By default it goes to
        :meth:`accumulate_fit`."""
        self.accumulate_fit(server_round, res)

    def aggregate_fit(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        """Update the global model(s) from this round's results; return metrics to log."""
        return {}

    def configure_evaluate(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        """Federated evaluation tasks for this round (none by default)."""
        return []

    def aggregate_evaluate(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        """Aggregate evaluation results; by default the ``num_examples``-weighted means."""
        return weighted_metrics(results)

    def evaluate(self, server_round: int) -> Metrics | None:
        """Server-side evaluation of the global model(s) (kcfed's server holds no data)."""
        return None

    def should_stop(self, server_round: int) -> bool:
        """Stop before the round limit (e.g. every cluster has converged)."""
        return False

    def configure_final(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        """Tasks after the last round (e.g. KCFed's knowledge accumulation uploads)."""
        return []

    def aggregate_final(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        """Use the final tasks' results."""
        return {}

    def pop_base_models(self) -> dict[str, tuple[Arrays, dict[str, Any]]]:
        """New base models (name → arrays, metadata) to persist in the registry, once each."""
        return {}

    def global_models(self) -> dict[str, Arrays]:
        """The current global model(s) by name, saved in checkpoints and at the end."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """JSON-serialisable state to resume from (the models come from global_models())."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        """Restore from :meth:`state_dict` and the saved :meth:`global_models`."""

    def close(self) -> None:
        """Release what the strategy holds (the built-ins: their aggregation threads); the
        server calls it when a run ends on a strategy it built."""
