"""The Similarity-based Clustering Mechanism (SCM) of KCFed, as pure functions.

KCFed paper, section 5.1 and Algorithm 2. Every client i tests every base model j on its local
data and reports only the accuracy ``Acc[i][j]``. Then

- Eq. 1: ``Cluster_i = argmax_j Acc_ij`` and ``ACC_i = max_j Acc_ij``;
- Eq. 2: per cluster j, ``Threshold_j = Mean_j - 2 * Std_j`` over the ``ACC_i`` of its members;
- ``Tag_i = 1`` (similar: its deltas move the cluster's model) when ``ACC_i`` clears the
  threshold, ``Tag_i = 0`` (a new task: it receives the model but does not move it, and KAM turns
  its fine-tuned model into a new base model) otherwise.

Conventions (the paper leaves them open):

- **Std** is the population standard deviation (``ddof=0``, numpy's default).
- **Argmax ties** go to the base model that comes first in registry order (the oldest one).
- **Threshold ties**: ``Tag_i = 1`` when ``ACC_i >= Threshold_j``. With the paper's strict ``>``
  every member of a cluster whose accuracies are all equal (``Std = 0``, e.g. a cluster of one)
  would be flagged as new; with ``>=`` they are all similar, and the two differ nowhere else.

Why other rules exist (``threshold_rule``): with population std, one client's z-score in a
cluster of n is at most ``(n-1)/sqrt(n)``, which is below 2 for n <= 5, so the paper's rule can
never flag anyone in a cluster of five or fewer; and k identical newcomers among n members sit at
``z = sqrt((1-p)/p)`` with ``p = k/n``, so they are flagged only while ``p < 1/5``. Rules here:

- ``paper``: ``Mean - z*Std`` (z = 2), the default.
- ``loo``: leave-one-out: client i against the mean and std of the *other* members (std floored
  at ``min_std``); catches a lone newcomer in a small cluster.
- ``mad``: ``Median - z * 1.4826 * MAD`` (MAD floored at ``min_std / 1.4826``): robust to a group
  of newcomers up to half the cluster.
- ``floor``: ``Tag = ACC >= accuracy_floor``: an absolute bar that any number of newcomers fail.

``accuracy_floor`` can also be combined with any rule (a client must pass both). ``min_std``
(default 0.05) reflects that an accuracy measured on a few dozen images is noisy by a few
points: without it, ``loo`` and ``mad`` would flag clients that differ from identical peers by
one image.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

RULES = ("paper", "loo", "mad", "floor")

__all__ = ["RULES", "SCMResult", "assign_clusters", "scm", "tag_clients"]


@dataclass(frozen=True)
class SCMResult:
    """Clusters, tags and the statistics behind them."""

    cluster: dict[str, str]  # client -> base model name
    best: dict[str, float]  # client -> ACC_i
    tag: dict[str, int]  # client -> 1 similar, 0 new task
    threshold: dict[str, float]  # client -> the threshold it was held to
    mean: dict[str, float]  # cluster -> mean ACC
    std: dict[str, float]  # cluster -> population std of ACC


def assign_clusters(
    acc: Mapping[str, Mapping[str, float]], base_order: Sequence[str]
) -> tuple[dict[str, str], dict[str, float]]:
    """Eq. 1: each client's cluster (argmax, ties to the earliest base model) and ACC_i."""
    cluster: dict[str, str] = {}
    best: dict[str, float] = {}
    for cid in sorted(acc):
        row = acc[cid]
        known = [b for b in base_order if b in row]
        if not known:
            raise ValueError(f"client {cid} reported no accuracy for any base model")
        top = max(known, key=lambda b: (row[b], -base_order.index(b)))
        cluster[cid] = top
        best[cid] = float(row[top])
    return cluster, best


def _thresholds(
    values: dict[str, float], rule: str, z: float, min_std: float, floor: float | None
) -> dict[str, float]:
    ids = sorted(values)
    x = np.array([values[i] for i in ids], dtype=np.float64)
    if rule == "paper":
        thr = float(x.mean() - z * x.std())
        return dict.fromkeys(ids, thr)
    if rule == "loo":
        out = {}
        for k, cid in enumerate(ids):
            others = np.delete(x, k)
            if others.size == 0:
                out[cid] = -np.inf
                continue
            out[cid] = float(others.mean() - z * max(others.std(), min_std))
        return out
    if rule == "mad":
        med = float(np.median(x))
        mad = float(np.median(np.abs(x - med)))
        scale = max(1.4826 * mad, min_std)
        return dict.fromkeys(ids, med - z * scale)
    if rule == "floor":
        if floor is None:
            raise ValueError("threshold_rule='floor' needs accuracy_floor")
        return dict.fromkeys(ids, float(floor))
    raise ValueError(f"threshold_rule must be one of {RULES}, got {rule!r}")


def tag_clients(
    best: Mapping[str, float],
    cluster: Mapping[str, str],
    *,
    rule: str = "paper",
    z: float = 2.0,
    min_std: float = 0.05,
    accuracy_floor: float | None = None,
) -> tuple[dict[str, int], dict[str, float], dict[str, float], dict[str, float]]:
    """Eq. 2 and Algorithm 2 lines 12-23: tags, per-client thresholds, cluster means and stds."""
    if rule not in RULES:
        raise ValueError(f"threshold_rule must be one of {RULES}, got {rule!r}")
    tag: dict[str, int] = {}
    threshold: dict[str, float] = {}
    mean: dict[str, float] = {}
    std: dict[str, float] = {}
    for j in sorted(set(cluster.values())):
        members = {c: float(best[c]) for c in cluster if cluster[c] == j}
        x = np.array(list(members.values()))
        mean[j], std[j] = float(x.mean()), float(x.std())
        thr = _thresholds(members, rule, z, min_std, accuracy_floor)
        for cid, acc_i in members.items():
            t = thr[cid]
            if accuracy_floor is not None:
                t = max(t, float(accuracy_floor))
            threshold[cid] = t
            # ">=": see the module docstring (ties, zero-variance clusters)
            tag[cid] = int(acc_i >= t - 1e-12)
    return tag, threshold, mean, std


def scm(
    acc: Mapping[str, Mapping[str, float]],
    base_order: Sequence[str],
    *,
    rule: str = "paper",
    z: float = 2.0,
    min_std: float = 0.05,
    accuracy_floor: float | None = None,
) -> SCMResult:
    """Algorithm 2 from an accuracy table ``acc[client][base_model]``."""
    cluster, best = assign_clusters(acc, base_order)
    tag, threshold, mean, std = tag_clients(
        best, cluster, rule=rule, z=z, min_std=min_std, accuracy_floor=accuracy_floor
    )
    return SCMResult(cluster, best, tag, threshold, mean, std)
