"""Aggregation as pure functions over named arrays; inputs are never mutated.

Pure: nothing here holds a thread, a lock, a budget or a buffer of the wire, and every result is
a new dict. The server's fast path, the same bits block by block on several threads, is
:mod:`kcfed.server.strategy.fused`.

:func:`weighted_mean` is the plain definition, tested against ``np.average(..., weights=...)``.
:class:`WeightedMeanAccumulator` is the streaming form (one explicit ``(sum, weight_sum)`` pair, as
FedJAX's ``fed_avg.py``): memory O(model size) whatever the number of clients. Sums are kept in
float64. :func:`apply_delta` is the server's step ``params + lr * delta``.

Robust aggregation, against valid but harmful updates (a client that scales or flips its delta):

- :func:`coordinate_median` — the coordinate-wise median (Yin et al., "Byzantine-Robust
  Distributed Learning: Towards Optimal Statistical Rates", ICML 2018; Flower's ``FedMedian``);
- :func:`trimmed_mean` — per coordinate, drop the ``floor(beta * n)`` largest and smallest values
  and average the rest (the same paper; Flower's ``FedTrimmedAvg``);
- :func:`clip_by_norm` — scale a delta down to an L2 bound (norm clipping: each client's
  influence on a mean is bounded by ``bound / n``);
- :func:`within_norm_ratio` — which deltas have an L2 norm at most ``ratio`` times the median norm
  of the round (the others are rejected).

Median, trimmed mean and the median-norm rule need every delta of the round at once, so they are
**not streaming**: the server holds O(clients x model) for them. Clipping to an absolute bound
works one delta at a time and streams. Median and trimmed mean are unweighted, as in Flower:
weighting by ``num_examples`` would let one client claim a huge weight.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from kcfed.buffers import Arrays

__all__ = [
    "WeightedMeanAccumulator",
    "apply_delta",
    "clip_by_norm",
    "coordinate_median",
    "l2_norm",
    "select",
    "trimmed_mean",
    "weighted_mean",
    "within_norm_ratio",
]


class WeightedMeanAccumulator:
    """Running ``sum(w_i * x_i)`` and ``sum(w_i)`` over named arrays of one fixed layout.

    The sums are float64: ``((w_1 x_1 + w_2 x_2) + w_3 x_3) + ...``, element by element; the
    mean is ``sum * (1 / weight_sum)`` cast to each array's dtype.
    """

    def __init__(self) -> None:
        self.sums: dict[str, np.ndarray] = {}
        self.dtypes: dict[str, np.dtype] = {}
        self.weight_sum = 0.0
        self.count = 0

    def add(self, arrays: Mapping[str, np.ndarray], weight: float) -> None:
        """Add one contribution. Its names and shapes must match the first one's."""
        if not weight > 0:
            raise ValueError(f"weight must be > 0, got {weight}")
        w = float(weight)
        if self.count == 0:
            self.dtypes = {name: np.asarray(a).dtype for name, a in arrays.items()}
            self.sums = {name: np.asarray(a, dtype=np.float64) * w for name, a in arrays.items()}
        else:
            if set(arrays) != set(self.sums):
                diff = sorted(set(arrays) ^ set(self.sums))
                raise ValueError(f"names differ from the first contribution: {diff}")
            for name, a in arrays.items():
                if np.shape(a) != self.sums[name].shape:
                    raise ValueError(
                        f"{name}: shape {np.shape(a)} differs from {self.sums[name].shape}")
            for name, a in arrays.items():
                self.sums[name] += np.multiply(a, w, dtype=np.float64)
        self.weight_sum += w
        self.count += 1

    def mean(self) -> Arrays:
        """The weighted mean, in each array's original dtype."""
        if self.count == 0:
            raise ValueError("no contributions to average")
        return {name: (s * (1.0 / self.weight_sum)).astype(self.dtypes[name], copy=False)
                for name, s in self.sums.items()}


def weighted_mean(items: Iterable[tuple[Mapping[str, np.ndarray], float]]) -> Arrays:
    """``sum(w_i * x_i) / sum(w_i)`` per name over ``(arrays, weight)`` pairs."""
    acc = WeightedMeanAccumulator()
    for arrays, weight in items:
        acc.add(arrays, weight)
    return acc.mean()


def apply_delta(
    params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray], lr: float = 1.0
) -> Arrays:
    """``params + lr * delta`` for the names in ``delta``; other names are passed through.

    Computed in float64 and cast back to each parameter's dtype.
    """
    unknown = set(delta) - set(params)
    if unknown:
        raise ValueError(f"delta has names the model lacks: {sorted(unknown)}")
    out = dict(params)
    for name, d in delta.items():
        p = params[name]
        if np.shape(d) != p.shape:
            raise ValueError(f"{name}: delta shape {np.shape(d)} differs from {p.shape}")
        out[name] = (p.astype(np.float64) + lr * np.asarray(d).astype(np.float64)).astype(p.dtype)
    return out


def select(params: Mapping[str, np.ndarray], names: Iterable[str]) -> Arrays:
    """The sub-dict of ``params`` with ``names``, in ``params``' order."""
    wanted = set(names)
    return {k: v for k, v in params.items() if k in wanted}


def l2_norm(arrays: Mapping[str, np.ndarray]) -> float:
    """The L2 norm of all of ``arrays`` taken as one vector (in float64)."""
    total = 0.0
    for a in arrays.values():
        flat = np.asarray(a, dtype=np.float64).reshape(-1)
        total += float(np.dot(flat, flat))
    return math.sqrt(total)


def clip_by_norm(arrays: Mapping[str, np.ndarray], max_norm: float) -> Arrays:
    """``arrays`` scaled by ``min(1, max_norm / ||arrays||)``: the L2 norm is at most ``max_norm``.

    Returns a new dict; arrays under the bound are passed through uncopied.
    """
    if not max_norm > 0:
        raise ValueError(f"max_norm must be > 0, got {max_norm}")
    norm = l2_norm(arrays)
    if norm <= max_norm:
        return dict(arrays)
    scale = max_norm / norm
    return {
        k: (np.asarray(a, dtype=np.float64) * scale).astype(a.dtype, copy=False)
        for k, a in arrays.items()
    }


def within_norm_ratio(norms: Sequence[float], max_ratio: float) -> list[bool]:
    """For each norm, whether it is at most ``max_ratio`` times the median of ``norms``."""
    if not max_ratio > 0:
        raise ValueError(f"max_ratio must be > 0, got {max_ratio}")
    if not norms:
        return []
    bound = max_ratio * float(np.median(np.asarray(norms, dtype=np.float64)))
    return [float(n) <= bound for n in norms]


def _stacked(items: Sequence[Mapping[str, np.ndarray]]) -> Iterable[tuple[str, np.ndarray]]:
    if not items:
        raise ValueError("no contributions to aggregate")
    names = set(items[0])
    for i, arrays in enumerate(items[1:], start=1):
        if set(arrays) != names:
            raise ValueError(f"contribution {i}: names differ: {sorted(set(arrays) ^ names)}")
    for name in items[0]:
        shapes = {np.shape(arrays[name]) for arrays in items}
        if len(shapes) != 1:
            raise ValueError(f"{name}: shapes differ: {sorted(shapes)}")
        yield name, np.stack([np.asarray(a[name], dtype=np.float64) for a in items])


def coordinate_median(items: Sequence[Mapping[str, np.ndarray]]) -> Arrays:
    """The coordinate-wise median of named arrays (unweighted), in each array's dtype."""
    return {
        name: np.median(stack, axis=0).astype(items[0][name].dtype, copy=False)
        for name, stack in _stacked(items)
    }


def trimmed_mean(items: Sequence[Mapping[str, np.ndarray]], trim_fraction: float) -> Arrays:
    """Coordinate-wise mean after dropping the ``floor(trim_fraction * n)`` largest and smallest.

    ``trim_fraction`` is in ``[0, 0.5)``; 0 is the plain unweighted mean.
    """
    if not 0 <= trim_fraction < 0.5:
        raise ValueError(f"trim_fraction must be in [0, 0.5), got {trim_fraction}")
    n = len(items)
    k = math.floor(trim_fraction * n)
    out: Arrays = {}
    for name, stack in _stacked(items):
        kept = np.sort(stack, axis=0)[k : n - k]
        out[name] = kept.mean(axis=0).astype(items[0][name].dtype, copy=False)
    return out
