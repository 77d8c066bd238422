"""ClusteredFedAvg: one global model per cluster, FedAvg inside each.

The assignment of clients to clusters is either given (a client → cluster map) or found every
round as in IFCA (Ghosh et al., "An Efficient Framework for Clustered Federated Learning",
NeurIPS 2020, Algorithm 2): each client evaluates every cluster model on its data and joins the
one with the lowest loss (ties: the first cluster). Inside a cluster, FedAvg (McMahan et al.
2017): the members' deltas weighted by ``num_examples``, applied with ``server_lr`` or fed to
the server optimiser (``server_opt``, :mod:`~kcfed.server.strategy.serveropt`), one per
cluster: each cluster model has its own moments, checkpointed with the strategy's state.

As FedJAX's ``hyp_cluster`` does, the two steps are separate and testable alone: the assignment
(:meth:`ClusteredFedAvg.aggregate_assign` over evaluation results) and the per-cluster mean
(one streaming :class:`~kcfed.server.strategy.fused.FusedMeanAccumulator` per cluster, sharing
the strategy's threads and, within a round, one kept-bytes budget). An empty cluster keeps its
model.
Cluster models start from given models or at random (``init="random"``): the first from one
client's ``get_parameters``, the others re-drawn from it with PyTorch's default uniform
initialisation (bound ``1/sqrt(fan_in)``), seeded by ``(seed, cluster index)``.

The assignment probe is a decision made before training, so it is measured on the clients'
**training** data, as IFCA does (its loss is the empirical loss on each client's training
samples): the probe's config says ``split="train"`` (``probe_split`` chooses ``test`` or
``all`` instead) and ``purpose="assign"``. Ordinary evaluation rounds send no ``split``, so a
client evaluates on its own default (kcfed's fault client: its test split).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any, Literal, cast, get_args

import numpy as np

from kcfed.errors import StrategyError
from kcfed.server.strategy.aggregate import select
from kcfed.server.strategy.base import (
    Arrays,
    ClientRes,
    Failure,
    Metrics,
    Scalar,
    Strategy,
    TaskIns,
    weighted_metrics,
)
from kcfed.server.strategy.fedavg import FitSettings, SettingsAttributes, shared_names
from kcfed.server.strategy.fused import BlockPool, FusedMeanAccumulator, KeptBudget
from kcfed.server.strategy.serveropt import ServerOpt, ServerOptName

log = logging.getLogger(__name__)

__all__ = ["PROBE_SPLITS", "ClusteredFedAvg", "ProbeSplit", "check_probe_split", "random_like"]

ProbeSplit = Literal["train", "test", "all"]
PROBE_SPLITS: tuple[str, ...] = get_args(ProbeSplit)


def check_probe_split(argument: str, value: object) -> ProbeSplit:
    """``value`` if it names a client data split (``train``, ``test``, ``all``), else a
    ``ValueError`` naming ``argument``."""
    if not isinstance(value, str) or value not in PROBE_SPLITS:
        raise ValueError(f"{argument} must be one of {', '.join(PROBE_SPLITS)}, got {value!r}")
    return cast(ProbeSplit, value)


def random_like(template: Mapping[str, np.ndarray], rng: np.random.Generator) -> Arrays:
    """A freshly initialised model of the same layout (PyTorch's default uniform bounds).

    Weights (ndim >= 2) get U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with fan_in the product of all
    but the first dimension; a 1-d array following a weight (its bias) uses that weight's fan_in;
    other arrays (buffers, counters) are copied.
    """
    out: Arrays = {}
    fan_in = 1
    for name, a in template.items():
        if a.dtype.kind != "f":
            out[name] = np.array(a)
            continue
        if a.ndim >= 2:
            fan_in = int(np.prod(a.shape[1:]))
        bound = 1.0 / np.sqrt(max(fan_in, 1))
        out[name] = rng.uniform(-bound, bound, size=a.shape).astype(a.dtype)
    return out


class ClusteredFedAvg(SettingsAttributes, Strategy):
    """FedAvg inside each of several clusters.

    Args:
        num_clusters: how many clusters (ignored when ``initial_models`` names them).
        assignment: a fixed client → cluster map (cluster names or indices); without it the
            clusters are found IFCA-style every round.
        ifca: force IFCA re-assignment on or off (default: on when no assignment is given).
        initial_models: the starting model of each cluster, by cluster name.
        init: ``random`` (from one client's parameters, re-drawn per cluster) when no
            initial models are given, or ``registry``: one cluster per model of the server's
            base-model registry, starting from it.
        probe_split: the client data the IFCA assignment probe is evaluated on: ``train``
            (the default, as IFCA), ``test`` or ``all`` (both).
        server_lr, server_opt, server_momentum, eta, beta_1, beta_2, tau, proximal_mu, share,
            evaluate_every, local_epochs, lr, batch_size, fit_config, seed: as in
            :class:`~kcfed.server.strategy.fedavg.FedAvg` (:attr:`settings`, a
            :class:`~kcfed.server.strategy.fedavg.FitSettings`); the server optimiser is kept
            per cluster (:attr:`opts`).
    """

    name = "clustered"
    streaming = True

    def __init__(
        self,
        *,
        num_clusters: int = 2,
        assignment: Mapping[str, str | int] | None = None,
        ifca: bool | None = None,
        initial_models: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        init: str = "random",
        probe_split: ProbeSplit = "train",
        server_lr: float = 1.0,
        share: str | Sequence[str] = "all",
        evaluate_every: int = 1,
        local_epochs: int | None = None,
        lr: float | None = None,
        batch_size: int | None = None,
        fit_config: Mapping[str, Scalar] | None = None,
        seed: int = 0,
        server_opt: ServerOptName = "sgd",
        server_momentum: float | None = None,
        eta: float | None = None,
        beta_1: float | None = None,
        beta_2: float | None = None,
        tau: float | None = None,
        proximal_mu: float | None = None,
    ) -> None:
        if num_clusters < 1:
            raise ValueError(f"num_clusters must be > 0, got {num_clusters}")
        self.settings = FitSettings.of(
            server_lr=server_lr, share=share, evaluate_every=evaluate_every,
            local_epochs=local_epochs, lr=lr, batch_size=batch_size, fit_config=fit_config,
            seed=seed, server_opt=server_opt, server_momentum=server_momentum, eta=eta,
            beta_1=beta_1, beta_2=beta_2, tau=tau, proximal_mu=proximal_mu,
        )
        if init not in ("random", "registry"):
            raise ValueError(f"init must be 'random' or 'registry', got {init!r}")
        self.init = init
        self.probe_split = check_probe_split("probe_split", probe_split)
        if initial_models:
            self.clusters = list(initial_models)
        else:
            self.clusters = [f"c{i}" for i in range(num_clusters)]
        self.models: dict[str, Arrays] = {
            k: {n: np.array(a) for n, a in v.items()} for k, v in (initial_models or {}).items()
        }
        self.assignment: dict[str, str] = {}
        for cid, c in (assignment or {}).items():
            name = self.clusters[c] if isinstance(c, int) else str(c)
            if name not in self.clusters:
                raise ValueError(f"assignment of {cid!r}: unknown cluster {c!r}")
            self.assignment[cid] = name
        self.ifca = (not assignment) if ifca is None else bool(ifca)
        self._pool = BlockPool()  # the aggregation's threads, started on first use
        self._acc: dict[str, FusedMeanAccumulator] = {}
        self._warned: set[str] = set()
        self.opts: dict[str, ServerOpt] = {}  # cluster -> its server optimiser

    def close(self) -> None:
        """Stop the aggregation's threads."""
        self._pool.close()

    # -- helpers ---------------------------------------------------------------------------
    def _shared(self, cluster: str) -> Arrays:
        m = self.models[cluster]
        return select(m, shared_names(list(m), self.share))

    def members(self, cluster: str, clients: Sequence[str] | None = None) -> list[str]:
        pool = self.assignment if clients is None else [c for c in clients if c in self.assignment]
        return sorted(c for c in pool if self.assignment[c] == cluster)

    def contributes(self, client_id: str) -> bool:
        """Whether this client's deltas move its cluster's model (all members, here)."""
        return client_id in self.assignment

    def active_clusters(self) -> list[str]:
        """Clusters that still train."""
        return [c for c in self.clusters if c in self.models]

    def cluster_opt(self, cluster: str) -> ServerOpt:
        """The server optimiser of ``cluster`` (made, with zero moments, on first use)."""
        if cluster not in self.opts:
            self.opts[cluster] = self.settings.new_opt()
        return self.opts[cluster]

    def opts_state(self) -> dict[str, Any]:
        """``{"server_opt": {cluster: its optimiser's state}}``, or ``{}`` if none has any."""
        states = {c: s for c, o in self.opts.items() if (s := o.state_dict())}
        return {"server_opt": states} if states else {}

    def load_opts_state(self, state: Mapping[str, Any]) -> None:
        """Restore the per-cluster optimisers of a :meth:`opts_state` in ``state``."""
        self.opts = {}
        for c, s in state.get("server_opt", {}).items():
            self.cluster_opt(c).load_state_dict(s)

    def probe_config(self, server_round: int, purpose: str) -> dict[str, Scalar]:
        """The config of a decision probe: an evaluate whose results choose clusters."""
        return {"server_round": server_round, "split": self.probe_split, "purpose": purpose}

    # -- Strategy API ----------------------------------------------------------------------
    def set_base_models(
        self, models: Mapping[str, Mapping[str, np.ndarray]], meta: Mapping[str, Mapping[str, Any]]
    ) -> None:
        if self.init == "registry" and not self.models:
            self.clusters = list(models)
            self.models = {k: {n: np.array(a) for n, a in v.items()} for k, v in models.items()}

    def initialize_parameters(self) -> dict[str, Arrays] | None:
        if self.init == "registry" and not self.models:
            raise StrategyError("init='registry' but the base-model registry is empty")
        return dict(self.models) if self.models else None

    def set_initial_parameters(self, parameters: Arrays) -> None:
        for k, name in enumerate(self.clusters):
            if k == 0:
                self.models[name] = {n: np.array(a) for n, a in parameters.items()}
            else:
                self.models[name] = random_like(parameters, np.random.default_rng([self.seed, k]))

    def configure_assign(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        if not self.ifca or not clients:
            return []
        models = {c: self._shared(c) for c in self.active_clusters()}
        return [TaskIns("evaluate", tuple(sorted(clients)), models,
                        self.probe_config(server_round, "assign"))]

    def aggregate_assign(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        losses: dict[str, dict[str, float]] = {}
        for r in results:
            if r.loss is not None:
                losses.setdefault(r.client_id, {})[r.model] = float(r.loss)
        order = self.active_clusters()
        metrics: Metrics = {}
        for cid, row in losses.items():
            known = [c for c in order if c in row]
            if known:
                self.assignment[cid] = min(known, key=lambda c: (row[c], order.index(c)))
                metrics[f"cluster/{cid}"] = self.assignment[cid]
        for c in order:
            metrics[f"{c}/num_clients"] = len(self.members(c))
        return metrics

    def configure_fit(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        tasks = []
        self._acc = {}
        budget = KeptBudget()  # the round's clusters share one: WINDOW - 1 kept in all
        cfg = {**self.fit_config, "server_round": server_round}
        for cid in clients:
            if cid not in self.assignment and cid not in self._warned:
                self._warned.add(cid)
                log.warning("client %s has no cluster and gets no task", cid)
        for c in self.active_clusters():
            members = self.members(c, clients)
            if members:
                self._acc[c] = FusedMeanAccumulator(self._pool, budget)
                tasks.append(TaskIns("fit", tuple(members), {c: self._shared(c)}, dict(cfg)))
        return tasks

    def accumulate_fit(self, server_round: int, res: ClientRes) -> None:
        acc = self._acc.get(res.model)
        if acc is not None and self.contributes(res.client_id):
            acc.add(res.arrays, res.num_examples)

    def accumulate_group(self, server_round: int, res: ClientRes) -> None:
        acc = self._acc.get(res.model)  # the group holds only clients that contribute
        if acc is not None:
            acc.add(res.arrays, res.num_examples)

    def aggregate_fit(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        metrics: Metrics = dict(weighted_metrics(results))
        metrics["num_results"] = len(results)
        metrics["num_failures"] = len(failures)
        for c, acc in self._acc.items():
            mine = [r for r in results if r.model == c]
            used = [r for r in mine if self.contributes(r.client_id)]
            for k, v in weighted_metrics(used).items():
                metrics[f"{c}/{k}"] = v
            metrics[f"{c}/num_results"] = len(mine)
            metrics[f"{c}/num_contributing"] = acc.count
            if acc.count:  # an empty cluster keeps its model (and its optimiser's state)
                self.models[c] = self.cluster_opt(c).apply_mean(self.models[c], acc)
        self._acc = {}
        return metrics

    def configure_evaluate(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        if not self.settings.evaluates(server_round):
            return []
        cfg = {"server_round": server_round}
        return [
            TaskIns("evaluate", tuple(m), {c: self._shared(c)}, dict(cfg))
            for c in self.active_clusters()
            if (m := self.members(c, clients))
        ]

    def aggregate_evaluate(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        metrics: Metrics = dict(weighted_metrics(results))
        for c in self.active_clusters():
            for k, v in weighted_metrics([r for r in results if r.model == c]).items():
                metrics[f"{c}/{k}"] = v
        return metrics

    def global_models(self) -> dict[str, Arrays]:
        return dict(self.models)

    def state_dict(self) -> dict[str, Any]:
        return {"assignment": dict(self.assignment), "clusters": list(self.clusters),
                **self.opts_state()}

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        self.load_opts_state(state)
        self.assignment = dict(state.get("assignment", {}))
        self.clusters = list(state.get("clusters", self.clusters))
        self.models = {k: {n: np.array(a) for n, a in v.items()} for k, v in models.items()}
