"""Quantisation of float deltas for secure aggregation: floats in ``[-clip, clip]`` to integers
modulo ``2**mod_bits``, and back for a sum of ``n`` of them.

A value ``x`` is clipped to ``[-clip, clip]`` and mapped to one of ``L = 2**bits`` levels::

    q = round((clip_x + clip) * (L - 1) / (2 * clip))          in [0, L - 1]

``round`` is round-to-nearest (``np.rint``) by default, or stochastic rounding
(``floor(v + U)``, ``U`` uniform on ``[0, 1)``: unbiased, twice the worst-case error). The sum of
``n`` quantised values is at most ``n * (L - 1)``, which must stay below ``2**mod_bits`` so that
the sum modulo ``2**mod_bits`` is the true sum (:func:`check_capacity`). Dequantising the sum
``S`` of ``n`` clients gives ``S * step - n * clip`` with ``step = 2 * clip / (L - 1)``.

**Error bound** (:func:`error_bound`): per coordinate, the dequantised sum differs from the sum
of the *clipped* inputs by at most ``n * step / 2`` (nearest) or ``n * step`` (stochastic), plus
float64 rounding, which the bound's margin of ``n * clip * 2**-40`` covers. Values outside
``[-clip, clip]`` are clipped first: the bound is to the sum of clipped values, and clipping is
the caller's choice of range.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["check_capacity", "dequantise_sum", "error_bound", "quantise", "step"]

_MARGIN = 2.0**-40


def _levels(clip: float, bits: int) -> int:
    if not (math.isfinite(clip) and clip > 0):
        raise ValueError(f"clip must be a finite number > 0, got {clip}")
    if not 1 <= bits <= 48:
        raise ValueError(f"bits must be 1-48, got {bits}")
    return (1 << bits) - 1


def step(clip: float, bits: int) -> float:
    """The distance between two quantisation levels, ``2 * clip / (2**bits - 1)``."""
    return 2.0 * clip / _levels(clip, bits)


def check_capacity(n: int, bits: int, mod_bits: int) -> None:
    """Raise ``ValueError`` unless a sum of ``n`` values of ``bits`` fits modulo ``2**mod_bits``."""
    if n < 1:
        raise ValueError(f"the number of clients must be >= 1, got {n}")
    if n * ((1 << bits) - 1) >= 1 << mod_bits:
        raise ValueError(
            f"a sum of {n} values of {bits} bits overflows {mod_bits}-bit integers: use fewer"
            f" bits or a larger modulus (need n * (2**bits - 1) < 2**mod_bits)")


def quantise(x: np.ndarray, clip: float, bits: int, *, stochastic: bool = False,
             rng: np.random.Generator | None = None) -> np.ndarray:
    """``x`` clipped to ``[-clip, clip]`` and quantised to ``bits`` bits, as ``uint64``."""
    levels = _levels(clip, bits)
    v = (np.clip(np.asarray(x, dtype=np.float64), -clip, clip) + clip) * (levels / (2.0 * clip))
    if stochastic:
        gen = rng if rng is not None else np.random.default_rng()
        q = np.floor(v + gen.random(v.shape))
    else:
        q = np.rint(v)
    return np.clip(q, 0, levels).astype(np.uint64)


def dequantise_sum(total: np.ndarray, n: int, clip: float, bits: int) -> np.ndarray:
    """The float64 sum of ``n`` clients' values whose quantised sum is ``total``."""
    levels = _levels(clip, bits)
    return np.asarray(total, dtype=np.float64) * (2.0 * clip / levels) - n * clip


def error_bound(n: int, clip: float, bits: int, *, stochastic: bool = False) -> float:
    """The largest difference, per coordinate, between :func:`dequantise_sum` of ``n`` clients
    and the sum of their clipped values."""
    per_client = step(clip, bits) * (1.0 if stochastic else 0.5)
    return n * (per_client + clip * _MARGIN)
