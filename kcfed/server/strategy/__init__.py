"""Strategies: the Strategy API, aggregation functions, and the built-ins.

``load_strategy("fedavg", {"server_lr": "0.5"})`` builds a built-in by name;
``load_strategy("mypkg.mymod:MyStrategy", {...})`` imports a user's own class (or factory
function) with keyword arguments (the CLI parses ``--strategy-arg key=value`` values as JSON
where they can be: ``3``, ``0.5``, ``true``, ``[1, 2]``).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from kcfed.errors import StrategyError
from kcfed.server.strategy.aggregate import WeightedMeanAccumulator, apply_delta, weighted_mean
from kcfed.server.strategy.base import ClientRes, Failure, Strategy, TaskIns, weighted_metrics
from kcfed.server.strategy.clustered import ClusteredFedAvg
from kcfed.server.strategy.fedavg import FedAvg
from kcfed.server.strategy.kcfed import KCFed

BUILTINS: dict[str, str] = {
    "fedavg": "kcfed.server.strategy.fedavg:FedAvg",
    "clustered": "kcfed.server.strategy.clustered:ClusteredFedAvg",
    "kcfed": "kcfed.server.strategy.kcfed:KCFed",
}
"""Built-in strategy names for ``--strategy``."""

__all__ = [
    "BUILTINS",
    "ClientRes",
    "ClusteredFedAvg",
    "Failure",
    "FedAvg",
    "KCFed",
    "Strategy",
    "TaskIns",
    "WeightedMeanAccumulator",
    "apply_delta",
    "load_strategy",
    "weighted_mean",
    "weighted_metrics",
]


def _import(spec: str) -> Callable[..., Any]:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise StrategyError(f"strategy {spec!r}: use a built-in name or package.module:ClassName")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise StrategyError(f"cannot import module {module_name!r} for strategy: {exc}") from exc
    try:
        obj = getattr(module, attr)
    except AttributeError as exc:
        raise StrategyError(f"module {module_name!r} has no {attr!r}") from exc
    if not callable(obj):
        raise StrategyError(f"{spec} is not a class or function")
    return obj


def load_strategy(spec: str | Strategy, args: Mapping[str, Any] | None = None) -> Strategy:
    """Build a strategy from a built-in name or ``module:Class`` and keyword arguments."""
    if isinstance(spec, Strategy):
        if args:
            raise StrategyError("strategy arguments given with a strategy instance")
        return spec
    kwargs = dict(args or {})
    target = BUILTINS.get(spec.lower(), spec) if ":" not in spec else spec
    if ":" not in target:
        known = ", ".join(sorted(BUILTINS))
        raise StrategyError(f"unknown strategy {spec!r}: built-ins are {known}, or module:Class")
    factory = _import(target)
    try:
        sig = inspect.signature(factory)
        sig.bind(**kwargs)
    except TypeError as exc:
        raise StrategyError(f"bad arguments for strategy {spec!r}: {exc}") from exc
    except ValueError:
        pass  # no signature available (builtins): let the call decide
    try:
        strategy = factory(**kwargs)
    except (TypeError, ValueError) as exc:
        raise StrategyError(f"cannot build strategy {spec!r}: {exc}") from exc
    if not isinstance(strategy, Strategy):
        for hook in ("configure_fit", "aggregate_fit"):
            if not callable(getattr(strategy, hook, None)):
                raise StrategyError(f"{spec} built a {type(strategy).__name__} without {hook}()")
    return strategy
