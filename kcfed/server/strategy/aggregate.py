"""Aggregation as pure functions over named arrays; inputs are never mutated.

:func:`weighted_mean` is the plain definition, tested against ``np.average(..., weights=...)``.
:class:`WeightedMeanAccumulator` is the streaming form (one explicit ``(sum, weight_sum)`` pair, as
FedJAX's ``fed_avg.py``): memory O(model size) whatever the number of clients, and the same result
as :func:`weighted_mean` up to float64 rounding. Sums are kept in float64.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

Arrays = dict[str, np.ndarray]

__all__ = ["WeightedMeanAccumulator", "apply_delta", "select", "weighted_mean"]


class WeightedMeanAccumulator:
    """Running ``sum(w_i * x_i)`` and ``sum(w_i)`` over named arrays of one fixed layout."""

    def __init__(self) -> None:
        self._sum: dict[str, np.ndarray] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self.weight_sum = 0.0
        self.count = 0

    def add(self, arrays: Mapping[str, np.ndarray], weight: float) -> None:
        """Add one contribution. Its names and shapes must match the first one's."""
        if not weight > 0:
            raise ValueError(f"weight must be > 0, got {weight}")
        if self.count == 0:
            for name, a in arrays.items():
                self._sum[name] = np.asarray(a, dtype=np.float64) * weight
                self._shapes[name] = a.shape
                self._dtypes[name] = a.dtype
        else:
            if set(arrays) != set(self._sum):
                diff = sorted(set(arrays) ^ set(self._sum))
                raise ValueError(f"names differ from the first contribution: {diff}")
            for name, a in arrays.items():
                if a.shape != self._shapes[name]:
                    raise ValueError(f"{name}: shape {a.shape} differs from {self._shapes[name]}")
                # in place: no temporary of the model's size beyond the float64 product
                self._sum[name] += np.multiply(a, weight, dtype=np.float64)
        self.weight_sum += float(weight)
        self.count += 1

    def mean(self) -> Arrays:
        """The weighted mean, in each array's original dtype."""
        if self.count == 0:
            raise ValueError("no contributions to average")
        return {
            name: (s / self.weight_sum).astype(self._dtypes[name], copy=False)
            for name, s in self._sum.items()
        }


def weighted_mean(items: Iterable[tuple[Mapping[str, np.ndarray], float]]) -> Arrays:
    """``sum(w_i * x_i) / sum(w_i)`` per name over ``(arrays, weight)`` pairs."""
    acc = WeightedMeanAccumulator()
    for arrays, weight in items:
        acc.add(arrays, weight)
    return acc.mean()


def apply_delta(
    params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray], lr: float = 1.0
) -> Arrays:
    """``params + lr * delta`` for the names in ``delta``; other names are passed through."""
    unknown = set(delta) - set(params)
    if unknown:
        raise ValueError(f"delta has names the model lacks: {sorted(unknown)}")
    out = dict(params)
    for name, d in delta.items():
        p = params[name]
        out[name] = (p.astype(np.float64) + lr * d.astype(np.float64)).astype(p.dtype)
    return out


def select(params: Mapping[str, np.ndarray], names: Iterable[str]) -> Arrays:
    """The sub-dict of ``params`` with ``names``, in ``params``' order."""
    wanted = set(names)
    return {k: v for k, v in params.items() if k in wanted}
