"""A Flower strategy's own state as JSON, for kcfed's checkpoints.

Flower's legacy strategies keep their state in plain attributes: FedAdam's ``current_weights``,
``m_t`` and ``v_t``, FedAvgM's ``momentum_vector``, the adaptive DP wrapper's ``clipping_norm``
(and the wrapped strategy's own). :func:`capture` takes every attribute that is a scalar, an
array, a list of arrays, ``Parameters``, a dict of scalars or a nested strategy (functions and
other objects are the constructor's business, not state); :func:`restore` sets them back on a
strategy built with the same arguments. Arrays travel as base64 ``.npy`` bytes in
``state.json``.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping
from typing import Any

import numpy as np
from flwr.common import Parameters, ndarrays_to_parameters, parameters_to_ndarrays
from flwr.server.strategy import Strategy as FlwrStrategy

__all__ = ["capture", "restore"]

_SKIP = object()


def _b64(a: np.ndarray) -> str:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _array(text: str) -> np.ndarray:
    return np.load(io.BytesIO(base64.b64decode(text)), allow_pickle=False)


def _encode(v: Any) -> Any:
    if v is None or isinstance(v, bool | int | float | str):
        return v
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return {"ndarray": _b64(v)}
    if isinstance(v, Parameters):
        return {"parameters": [_b64(a) for a in parameters_to_ndarrays(v)]}
    if isinstance(v, list | tuple) and all(isinstance(a, np.ndarray) for a in v):
        return {"ndarrays": [_b64(a) for a in v]}
    if isinstance(v, FlwrStrategy):
        return {"strategy": capture(v)}
    if isinstance(v, dict) and all(isinstance(k, str) and isinstance(x, bool | int | float | str)
                                   for k, x in v.items()):
        return {"dict": dict(v)}
    return _SKIP


def _decode(v: Any) -> Any:
    if not isinstance(v, dict):
        return v
    if "ndarray" in v:
        return _array(v["ndarray"])
    if "parameters" in v:
        return ndarrays_to_parameters([_array(t) for t in v["parameters"]])
    if "ndarrays" in v:
        return [_array(t) for t in v["ndarrays"]]
    return dict(v["dict"])


def capture(strategy: FlwrStrategy) -> dict[str, Any]:
    """The strategy's state: its attributes that are data, JSON-encoded."""
    out: dict[str, Any] = {}
    for name, value in vars(strategy).items():
        enc = _encode(value)
        if enc is not _SKIP:
            out[name] = enc
    return out


def restore(strategy: FlwrStrategy, state: Mapping[str, Any]) -> None:
    """Set what :func:`capture` took back on ``strategy`` (built with the same arguments)."""
    for name, enc in state.items():
        if isinstance(enc, dict) and "strategy" in enc:
            restore(getattr(strategy, name), enc["strategy"])
        else:
            setattr(strategy, name, _decode(enc))
