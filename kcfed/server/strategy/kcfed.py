"""KCFed: Knowledge-based Clustering Federated Learning.

Xiao, Wang, Lin, Hao, Chen, Xie, "Knowledge-based Clustering Federated Learning for fault
diagnosis in robotic assembly" — sections 4.2 and 5, Algorithms 1 and 2, Eq. 1 and 2.

1. **SCM** (Algorithm 2, :mod:`kcfed.server.strategy.scm`): every client evaluates every base
   model on its local training data (``scm_split="train"``, the default, so clustering reads no
   test data; ``test`` or ``all`` on request) and returns only the accuracies;
   ``Cluster_i = argmax_j Acc_ij``
   (Eq. 1), per cluster ``Threshold_j = Mean_j - 2 Std_j`` (Eq. 2), ``Tag_i = ACC_i >= Threshold``.
   Clients that join a running federation are clustered in the round they join, and the Tags of
   their cluster's members are recomputed with them in it (so the Tags never depend on the order
   in which clients joined; only the deltas of later rounds are affected by a change).
2. **Training** (Algorithm 1): each cluster's global model starts from its base model
   (``init="base"``; or ``"scratch"``); every round its clients receive it, fine-tune, test and keep
   their best model (A_max, done by the client); the server averages the deltas of the Tag=1
   clients only (weighted by ``num_examples``) — Tag=0 clients receive the model but do not move
   it. A cluster stops when none of its clients has improved its best test accuracy
   (``best_test_accuracy``, else ``test_accuracy``, by more than ``min_delta``) for ``patience``
   consecutive rounds, or at the round limit.
3. **KAM** (section 5.2): after training, each Tag=0 client's best fine-tuned model is uploaded
   (``get_parameters`` with ``{"model": "best"}``) and becomes a new base model, named
   ``kam-<client>``, persisted by the server's registry; the next federation (and clients that join
   it later) are clustered with the enlarged registry.

Cluster models are named after their base models, so the cluster of base model ``P2`` is the
model ``P2`` in checkpoints and in the metrics log (``P2/test_accuracy`` is its Tag=1 clients'
mean test accuracy, the paper's Fig. 5 curve).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kcfed.errors import StrategyError
from kcfed.server.strategy.base import Arrays, ClientRes, Failure, Metrics, Scalar, TaskIns
from kcfed.server.strategy.clustered import (
    ClusteredFedAvg,
    ProbeSplit,
    check_probe_split,
    random_like,
)
from kcfed.server.strategy.scm import RULES, assign_clusters, scm, tag_clients
from kcfed.server.strategy.serveropt import ServerOptName

log = logging.getLogger(__name__)

__all__ = ["KCFed"]


class KCFed(ClusteredFedAvg):
    """The KCFed strategy (SCM clustering, Tag-filtered FedAvg per cluster, KAM).

    Args:
        base_models: name → arrays; normally given by the server's registry
            (:meth:`set_base_models`), in registry order (the argmax tie rule).
        threshold_rule: ``paper`` (Mean − z·Std, the default), ``loo``, ``mad`` or ``floor``
            (see :mod:`kcfed.server.strategy.scm`); ``z`` its multiplier (2 in the paper).
        accuracy_floor: also require ``ACC_i >= accuracy_floor`` for Tag=1 (None: off).
        min_std: the std floor of the ``loo`` and ``mad`` rules.
        init: ``base`` (each cluster starts from its base model, as the paper) or ``scratch``.
        patience, min_delta: the per-cluster stopping rule.
        kam: upload Tag=0 clients' best models as new base models after training.
        scm_split: the client data the SCM probe tests base models on: ``train`` (the
            default), ``test`` or ``all`` (both).
        server_lr, server_opt, server_momentum, eta, beta_1, beta_2, tau, proximal_mu, share,
            evaluate_every, local_epochs, lr, batch_size, fit_config, seed: as in
            :class:`~kcfed.server.strategy.fedavg.FedAvg` (:attr:`settings`, a
            :class:`~kcfed.server.strategy.fedavg.FitSettings`); the server optimiser is kept
            per cluster, over its Tag=1 clients' mean delta.
    """

    name = "kcfed"

    def __init__(
        self,
        *,
        base_models: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        threshold_rule: str = "paper",
        z: float = 2.0,
        accuracy_floor: float | None = None,
        min_std: float = 0.05,
        init: str = "base",
        patience: int = 5,
        min_delta: float = 0.0,
        kam: bool = True,
        scm_split: ProbeSplit = "train",
        server_lr: float = 1.0,
        share: str | Sequence[str] = "all",
        evaluate_every: int = 0,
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
        super().__init__(
            num_clusters=1, ifca=False, probe_split=check_probe_split("scm_split", scm_split),
            server_lr=server_lr, share=share,
            evaluate_every=evaluate_every, local_epochs=local_epochs, lr=lr,
            batch_size=batch_size, fit_config=fit_config, seed=seed, server_opt=server_opt,
            server_momentum=server_momentum, eta=eta, beta_1=beta_1, beta_2=beta_2, tau=tau,
            proximal_mu=proximal_mu,
        )  # fmt: skip
        if threshold_rule not in RULES:
            raise ValueError(f"threshold_rule must be one of {RULES}, got {threshold_rule!r}")
        if threshold_rule == "floor" and accuracy_floor is None:
            raise ValueError("threshold_rule='floor' needs accuracy_floor")
        if init not in ("base", "scratch"):
            raise ValueError(f"init must be 'base' or 'scratch', got {init!r}")
        if patience < 1:
            raise ValueError(f"patience must be >= 1, got {patience}")
        self.threshold_rule = threshold_rule
        self.z = float(z)
        self.accuracy_floor = None if accuracy_floor is None else float(accuracy_floor)
        self.min_std = float(min_std)
        self.init = init
        self.patience = int(patience)
        self.min_delta = float(min_delta)
        self.kam = bool(kam)
        self.scm_split = self.probe_split
        self.clusters = []
        self.models = {}
        self.base: dict[str, Arrays] = {}
        self.base_meta: dict[str, dict[str, Any]] = {}
        if base_models:
            self.set_base_models(base_models, {})
        self.tags: dict[str, int] = {}
        self.acc: dict[str, dict[str, float]] = {}  # client -> base model -> accuracy
        self.best: dict[str, float] = {}  # client -> ACC_i
        self.client_best: dict[str, float] = {}  # client -> best fine-tuned test accuracy
        self.stale: dict[str, int] = {}
        self.stopped: dict[str, int] = {}  # cluster -> round it stopped after
        self.kam_done = False
        self._new_base: dict[str, tuple[Arrays, dict[str, Any]]] = {}

    # -- knowledge ---------------------------------------------------------------------------
    def set_base_models(
        self, models: Mapping[str, Mapping[str, np.ndarray]], meta: Mapping[str, Mapping[str, Any]]
    ) -> None:
        for name, arrays in models.items():
            self.base[name] = {k: np.array(v) for k, v in arrays.items()}
            self.base_meta[name] = dict(meta.get(name, {}))

    def pop_base_models(self) -> dict[str, tuple[Arrays, dict[str, Any]]]:
        new, self._new_base = self._new_base, {}
        return new

    def contributes(self, client_id: str) -> bool:
        return self.tags.get(client_id) == 1

    def active_clusters(self) -> list[str]:
        return [c for c in self.clusters if c in self.models and c not in self.stopped]

    def _open_cluster(self, name: str) -> None:
        if name in self.models:
            return
        template = self.base[name]
        if self.init == "base":
            self.models[name] = {k: np.array(v) for k, v in template.items()}
        else:
            k = list(self.base).index(name)
            self.models[name] = random_like(template, np.random.default_rng([self.seed, k]))
        self.clusters.append(name)
        self.stale[name] = 0

    # -- Strategy API ----------------------------------------------------------------------
    def initialize_parameters(self) -> dict[str, Arrays] | None:
        if not self.base:
            raise StrategyError(
                "KCFed needs at least one base model: add one with"
                " 'kcfed-server base add NAME MODEL.npz --state DIR' (train it with"
                " 'kcfed-client train-base')"
            )
        return dict(self.base)

    def global_models(self) -> dict[str, Arrays]:
        # Before SCM there are no cluster models yet; the base models stand in for them.
        return dict(self.models) if self.models else dict(self.base)

    def configure_assign(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        new = sorted(c for c in clients if c not in self.assignment)
        if not new:
            return []
        return [TaskIns("evaluate", tuple(new), dict(self.base),
                        self.probe_config(server_round, "scm"))]

    def aggregate_assign(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        order = list(self.base)
        table: dict[str, dict[str, float]] = {}
        for r in results:
            acc = r.metrics.get("accuracy")
            if isinstance(acc, int | float) and not isinstance(acc, bool):
                table.setdefault(r.client_id, {})[r.model] = float(acc)
        table = {c: row for c, row in table.items() if set(row) == set(order)}
        if not table:
            return {}
        first = not self.assignment
        if first:
            res = scm(table, order, rule=self.threshold_rule, z=self.z, min_std=self.min_std,
                      accuracy_floor=self.accuracy_floor)
            cluster, best, tags, thr = res.cluster, res.best, res.tag, res.threshold
        else:  # newcomers: clustered now; every member's Tag is recomputed with them in it
            cluster, best = assign_clusters(table, order)
            all_best = {**self.best, **best}
            all_cluster = {**self.assignment, **cluster}
            all_tags, all_thr, _, _ = tag_clients(
                all_best, all_cluster, rule=self.threshold_rule, z=self.z,
                min_std=self.min_std, accuracy_floor=self.accuracy_floor,
            )
            tags = {c: all_tags[c] for c in cluster}
            thr = {c: all_thr[c] for c in cluster}
        metrics: Metrics = {}
        if not first:
            # The statistics changed, so the earlier members' Tags may too (a cluster of one
            # cannot flag anyone; with a second member it can): the tags always reflect the
            # cluster as it is now. Only the deltas of later rounds are affected.
            for cid in self.assignment:
                if all_tags[cid] != self.tags.get(cid):
                    log.info("SCM: %s Tag %s -> %d (cluster %s now has newcomers)",
                             cid, self.tags.get(cid), all_tags[cid], self.assignment[cid])
                    self.tags[cid] = all_tags[cid]
                    metrics[f"scm/{cid}/tag"] = all_tags[cid]
                    metrics[f"scm/{cid}/threshold"] = all_thr[cid]
        for cid in sorted(cluster):
            self.acc[cid] = table[cid]
            self.assignment[cid] = cluster[cid]
            self.best[cid] = best[cid]
            self.tags[cid] = tags[cid]
            self._open_cluster(cluster[cid])
            metrics[f"scm/{cid}/cluster"] = cluster[cid]
            metrics[f"scm/{cid}/tag"] = tags[cid]
            metrics[f"scm/{cid}/threshold"] = thr[cid]
            for b, v in table[cid].items():
                metrics[f"scm/{cid}/acc/{b}"] = v
            log.info("SCM: %s -> cluster %s (ACC %.4f, threshold %.4f, Tag %d)",
                     cid, cluster[cid], best[cid], thr[cid], tags[cid])
        for c in set(cluster.values()):
            if c in self.stopped:  # a newcomer reopens its cluster
                del self.stopped[c]
                self.stale[c] = 0
        return metrics

    def aggregate_fit(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        metrics = super().aggregate_fit(server_round, results, failures)
        improved: dict[str, bool] = {}
        for r in results:
            value = r.metrics.get("best_test_accuracy", r.metrics.get("test_accuracy"))
            if not isinstance(value, int | float) or isinstance(value, bool):
                continue
            prev = self.client_best.get(r.client_id)
            better = prev is None or value > prev + self.min_delta
            if better:
                self.client_best[r.client_id] = float(value)
            improved[r.model] = improved.get(r.model, False) or better
            metrics[f"tag/{r.client_id}"] = self.tags.get(r.client_id, -1)
        for c in self.active_clusters():
            if c not in improved:
                continue
            self.stale[c] = 0 if improved[c] else self.stale.get(c, 0) + 1
            if self.stale[c] >= self.patience:
                self.stopped[c] = server_round
                log.info("cluster %s stops after round %d: no client improved for %d rounds",
                         c, server_round, self.patience)
            metrics[f"{c}/stale_rounds"] = self.stale[c]
        metrics["active_clusters"] = len(self.active_clusters())
        return metrics

    def should_stop(self, server_round: int) -> bool:
        return bool(self.models) and not self.active_clusters()

    def configure_final(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        if not self.kam or self.kam_done:
            return []
        new_task = sorted(c for c in clients if self.tags.get(c) == 0)
        if not new_task:
            self.kam_done = True
            return []
        return [TaskIns("get_parameters", tuple(new_task), {},
                        {"model": "best", "purpose": "kam", "server_round": server_round})]

    def aggregate_final(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        metrics: Metrics = {}
        for r in results:
            if not r.arrays:
                continue
            name = f"kam-{r.client_id}"
            meta = {
                "origin": "kam",
                "client_id": r.client_id,
                "server_round": server_round,
                "cluster": self.assignment.get(r.client_id),
                "accuracy": self.client_best.get(r.client_id),
                "scm_accuracy": self.best.get(r.client_id),
            }
            self._new_base[name] = ({k: np.array(v) for k, v in r.arrays.items()}, meta)
            metrics[f"kam/{r.client_id}"] = name
        metrics["kam/new_base_models"] = len(self._new_base)
        self.kam_done = True
        return metrics

    def state_dict(self) -> dict[str, Any]:
        return {
            "assignment": dict(self.assignment),
            "clusters": list(self.clusters),
            "tags": dict(self.tags),
            "acc": self.acc,
            "best": dict(self.best),
            "client_best": dict(self.client_best),
            "stale": dict(self.stale),
            "stopped": dict(self.stopped),
            "kam_done": self.kam_done,
            **self.opts_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        self.load_opts_state(state)
        self.assignment = dict(state.get("assignment", {}))
        self.clusters = list(state.get("clusters", []))
        self.tags = {k: int(v) for k, v in state.get("tags", {}).items()}
        self.acc = {k: dict(v) for k, v in state.get("acc", {}).items()}
        self.best = dict(state.get("best", {}))
        self.client_best = dict(state.get("client_best", {}))
        self.stale = dict(state.get("stale", {}))
        self.stopped = dict(state.get("stopped", {}))
        self.kam_done = bool(state.get("kam_done", False))
        self.models = {
            k: {n: np.array(a) for n, a in v.items()} for k, v in models.items()
            if k in self.clusters
        }
