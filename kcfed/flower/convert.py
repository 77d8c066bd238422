"""Flower's values to kcfed's and back: positional arrays, ``Scalar`` dicts (with ``bytes``)."""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kcfed.errors import KcfedError

Scalar = bool | int | float | str

BYTES_PREFIX = "flwr-bytes:"
"""A Flower ``bytes`` value ``v`` under key ``k`` travels as ``{"flwr-bytes:k": base64(v)}``:
kcfed's config and metrics hold ``bool``, ``int``, ``float`` and ``str`` only."""

__all__ = [
    "BYTES_PREFIX",
    "FlowerError",
    "from_named",
    "from_scalars",
    "one_line",
    "to_named",
    "to_scalars",
]


class FlowerError(KcfedError):
    """A Flower app or strategy broke Flower's contract (one line, as Flower words it)."""


def one_line(exc: BaseException | str) -> str:
    """An exception's message (Flower's are multi-line) on one line."""
    text = " ".join(w for w in str(exc).split() if set(w) - {"-", "="})  # no rule lines
    return text or type(exc).__name__


def to_named(arrays: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Flower's ``NDArrays`` list as kcfed's named arrays ``0000``, ``0001``, ..."""
    return {f"{i:04d}": a for i, a in enumerate(arrays)}


def from_named(arrays: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """kcfed's named arrays back to Flower's list, in the order of their names' numbers."""
    try:
        order = sorted(arrays, key=int)
    except ValueError:
        raise FlowerError(
            "a Flower app takes positional arrays (named 0000, 0001, ...),"
            f" got {sorted(arrays)[:3]}"
        ) from None
    return [arrays[k] for k in order]


def to_scalars(values: Mapping[str, Any], what: str = "config") -> dict[str, Scalar]:
    """A Flower ``Scalar`` dict (``bool``, ``int``, ``float``, ``str``, ``bytes``) as kcfed's."""
    out: dict[str, Scalar] = {}
    for k, v in values.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, bytes):
            out[BYTES_PREFIX + k] = base64.b64encode(v).decode("ascii")
        elif isinstance(v, bool | int | float | str):
            out[k] = v
        else:
            raise FlowerError(
                f"{what} value {k!r} is a {type(v).__name__}; Flower's Scalar is bool, bytes,"
                " float, int or str"
            )
    return out


def from_scalars(values: Mapping[str, Any]) -> dict[str, Any]:
    """kcfed's scalars back to a Flower ``Scalar`` dict (``flwr-bytes:`` keys decoded)."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        if k.startswith(BYTES_PREFIX) and isinstance(v, str):
            out[k[len(BYTES_PREFIX):]] = base64.b64decode(v)
        else:
            out[k] = v
    return out
