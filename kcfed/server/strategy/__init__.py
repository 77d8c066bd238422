"""Strategies: the Strategy API, aggregation functions, and the built-ins.

``load_strategy("fedavg", {"server_lr": "0.5"})`` builds a built-in by name;
``load_strategy("mypkg.mymod:MyStrategy", {...})`` imports a user's own class (or factory
function) with keyword arguments (the CLI parses ``--strategy-arg key=value`` values as JSON
where they can be: ``3``, ``0.5``, ``true``, ``[1, 2]``). ``mypkg`` is looked for in the current
directory first, then on the Python path (as uvicorn and Flower do).

The arguments are checked against the constructor's signature before it is called: an unknown
name, or a value its annotation does not accept (``server_lr="abc"`` for a ``float``; an int is
accepted for a float), is a one-line :class:`~kcfed.errors.StrategyError`. A number given for an
argument annotated ``str`` only is passed as its text.
"""

from __future__ import annotations

import collections.abc
import importlib
import inspect
import json
import os
import sys
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, Literal

from kcfed.errors import StrategyError
from kcfed.server.strategy.aggregate import WeightedMeanAccumulator, apply_delta, weighted_mean
from kcfed.server.strategy.base import ClientRes, Failure, Strategy, TaskIns, weighted_metrics
from kcfed.server.strategy.clustered import ClusteredFedAvg
from kcfed.server.strategy.fedavg import (
    FedAdagrad,
    FedAdam,
    FedAvg,
    FedAvgM,
    FedProx,
    FedYogi,
    FitSettings,
)
from kcfed.server.strategy.kcfed import KCFed
from kcfed.server.strategy.serveropt import ServerOpt, ServerOptSpec

BUILTINS: dict[str, str] = {
    "fedavg": "kcfed.server.strategy.fedavg:FedAvg",
    "fedavgm": "kcfed.server.strategy.fedavg:FedAvgM",
    "fedadam": "kcfed.server.strategy.fedavg:FedAdam",
    "fedyogi": "kcfed.server.strategy.fedavg:FedYogi",
    "fedadagrad": "kcfed.server.strategy.fedavg:FedAdagrad",
    "fedprox": "kcfed.server.strategy.fedavg:FedProx",
    "clustered": "kcfed.server.strategy.clustered:ClusteredFedAvg",
    "kcfed": "kcfed.server.strategy.kcfed:KCFed",
}
"""Built-in strategy names for ``--strategy``."""

__all__ = [
    "BUILTINS",
    "ClientRes",
    "ClusteredFedAvg",
    "Failure",
    "FedAdagrad",
    "FedAdam",
    "FedAvg",
    "FedAvgM",
    "FedProx",
    "FedYogi",
    "FitSettings",
    "KCFed",
    "ServerOpt",
    "ServerOptSpec",
    "Strategy",
    "TaskIns",
    "WeightedMeanAccumulator",
    "apply_delta",
    "check_strategy_args",
    "load_strategy",
    "strategy_target",
    "weighted_mean",
    "weighted_metrics",
]


def strategy_target(spec: str) -> str:
    """The ``module:Class`` a strategy spec names (a built-in name or ``module:Class`` itself):
    ``fedavg`` and ``kcfed.server.strategy.fedavg:FedAvg`` are one strategy."""
    return BUILTINS.get(spec.lower(), spec) if ":" not in spec else spec


def _cwd_on_path() -> None:
    """Put the current directory first on ``sys.path`` unless it is there (uvicorn and Flower
    import an app from it too; a console script's ``sys.path[0]`` is its bin folder)."""
    cwd = os.getcwd()
    if "" not in sys.path and cwd not in sys.path:
        sys.path.insert(0, cwd)


def _import(spec: str) -> Callable[..., Any]:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise StrategyError(f"strategy {spec!r}: use a built-in name or package.module:ClassName")
    _cwd_on_path()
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
    target = strategy_target(spec)
    if ":" not in target:
        known = ", ".join(sorted(BUILTINS))
        raise StrategyError(f"unknown strategy {spec!r}: built-ins are {known}, or module:Class")
    factory = _import(target)
    kwargs = check_strategy_args(factory, dict(args or {}), spec)
    try:
        strategy = factory(**kwargs)
    except (TypeError, ValueError) as exc:
        raise StrategyError(f"cannot build strategy {spec!r}: {exc}") from exc
    if not isinstance(strategy, Strategy):
        for hook in ("configure_fit", "aggregate_fit"):
            if not callable(getattr(strategy, hook, None)):
                raise StrategyError(f"{spec} built a {type(strategy).__name__} without {hook}()")
    return strategy


def _signature(factory: Callable[..., Any]) -> inspect.Signature | None:
    """The signature with its annotations resolved where they can be (``None``: none known)."""
    try:
        return inspect.signature(factory, eval_str=True)
    except (NameError, TypeError, SyntaxError, AttributeError):  # unresolvable annotations
        pass
    except ValueError:
        return None
    try:
        return inspect.signature(factory)
    except (TypeError, ValueError):
        return None


def _type_name(ann: Any) -> str:
    origin = typing.get_origin(ann)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(ann))
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(ann))
    if ann is type(None):
        return "None"
    if isinstance(ann, type) and origin is None:
        return ann.__name__
    return str(ann).replace("typing.", "").replace("collections.abc.", "")


_SEQUENCES = (list, tuple, set, frozenset, collections.abc.Sequence, collections.abc.Set,
              collections.abc.Collection, collections.abc.Iterable)
_MAPPINGS = (dict, collections.abc.Mapping, collections.abc.MutableMapping)


def _accepts(ann: Any, value: Any) -> bool:
    """Whether ``value`` fits annotation ``ann`` (``True`` where it cannot tell)."""
    if ann is inspect.Parameter.empty or ann is Any or isinstance(ann, str | typing.TypeVar):
        return True
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(a, value) for a in args)
    if origin is Literal:
        return value in args
    if origin is typing.Annotated:
        return _accepts(args[0], value)
    if ann is type(None) or ann is None:
        return value is None
    if ann is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if ann is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in _MAPPINGS:
        return isinstance(value, Mapping) and (
            len(args) != 2
            or all(_accepts(args[0], k) and _accepts(args[1], v) for k, v in value.items())
        )
    if origin in _SEQUENCES:
        if not isinstance(value, list | tuple | set | frozenset):
            return isinstance(value, str) and origin in (collections.abc.Sequence,
                                                         collections.abc.Iterable,
                                                         collections.abc.Collection)
        if origin is tuple:
            return True
        return len(args) != 1 or all(_accepts(args[0], v) for v in value)
    if isinstance(ann, type) and origin is None:
        try:
            return isinstance(value, ann)
        except TypeError:
            return True
    return True  # Callable, protocols, other typing forms: let the constructor decide


def _only_str(ann: Any) -> bool:
    if ann is str:
        return True
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        return str in typing.get_args(ann) and not any(
            a in (int, float) for a in typing.get_args(ann)
        )
    return False


def check_strategy_args(
    factory: Callable[..., Any], kwargs: Mapping[str, Any], spec: str = ""
) -> dict[str, Any]:
    """``kwargs`` checked against ``factory``'s signature (names, then annotated types), as the
    factory will get them; :class:`~kcfed.errors.StrategyError` with one line otherwise."""
    out = dict(kwargs)
    sig = _signature(factory)
    if sig is None:
        return out  # no signature available (builtins): let the call decide
    what = f"strategy {spec or getattr(factory, '__name__', '?')!r}"
    params = {n: p for n, p in sig.parameters.items()
              if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
    if not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        unknown = sorted(set(out) - set(params))
        if unknown:
            names = ", ".join(unknown)
            accepted = ", ".join(sorted(params)) or "none"
            raise StrategyError(
                f"{what} has no argument {names}; it accepts: {accepted}"
            )
    for name, value in list(out.items()):
        p = params.get(name)
        if p is None:
            continue
        ann = p.annotation
        if _only_str(ann) and isinstance(value, int | float) and not isinstance(value, bool):
            out[name] = value = json.dumps(value)  # tag=3 means the text "3"
        if not _accepts(ann, value):
            raise StrategyError(
                f"{what}: argument {name} must be {_type_name(ann)}, got {value!r}"
            )
    try:
        sig.bind(**out)
    except TypeError as exc:
        raise StrategyError(f"bad arguments for {what}: {exc}") from exc
    return out
