"""The Gaussian mechanism of DP-FedAvg: clip a model delta to an L2 bound, add Gaussian noise.

McMahan, Ramage, Talwar, Zhang, "Learning Differentially Private Recurrent Language Models"
(ICLR 2018), with the formulas of Flower's wrappers (``flwr`` 1.42,
``flwr.supercore.differential_privacy``), which the tests compare against:

- the norm of a delta is the L2 norm of all its arrays flattened together;
- clipping scales the whole delta by ``min(1, clip_norm / norm)`` (FlatClip);
- noise is ``N(0, std²)`` per coordinate, drawn in float64 and cast to each array's dtype, with
  ``std = noise_multiplier * clip_norm / n``: ``n = 1`` when a client noises its own delta
  (the ``client`` placement), ``n`` = the number of deltas averaged when the server noises a
  mean of clipped deltas (the ``server`` placement, Flower's
  ``DifferentialPrivacyServerSideFixedClipping``).

The DP parameters travel in a fit's config under :data:`CONFIG_KEYS`. Noise comes from numpy's
PCG64 generator seeded from the operating system's entropy (as Flower's and Opacus's default
mode): not a cryptographic generator.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from kcfed.buffers import Arrays

__all__ = [
    "CONFIG_KEYS",
    "DEFAULT_DELTA",
    "PLACEMENTS",
    "DPSettings",
    "add_gaussian_noise",
    "clip_delta",
    "delta_norm",
    "noise_std",
    "parse_dp",
    "privatize_update",
]

Placement = Literal["client", "server"]
PLACEMENTS: tuple[Placement, ...] = ("client", "server")

DEFAULT_DELTA = 1e-5
"""The delta at which kcfed states epsilon (clients and server alike)."""

CONFIG_KEYS = ("dp_noise_multiplier", "dp_clip_norm")
"""The fit-config keys that ask a client to clip and noise its delta (client placement)."""


@dataclass(frozen=True)
class DPSettings:
    """What ``--dp noise_multiplier=1.0,clip_norm=0.5[,placement=client|server]`` says."""

    noise_multiplier: float
    clip_norm: float
    placement: Placement = "client"
    delta: float = DEFAULT_DELTA

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_multiplier) and self.noise_multiplier > 0):
            raise ValueError(f"noise_multiplier must be > 0 (0 gives no privacy; to clip"
                             f" alone use the strategy's clip_norm), got"
                             f" {self.noise_multiplier!r}")
        if not (math.isfinite(self.clip_norm) and self.clip_norm > 0):
            raise ValueError(f"clip_norm must be > 0, got {self.clip_norm!r}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be client or server, got {self.placement!r}")
        if not 0 < self.delta < 1:
            raise ValueError(f"delta must be in (0, 1), got {self.delta!r}")

    def to_config(self) -> dict[str, float]:
        """The fit-config entries that ask a client to privatize its delta."""
        return {"dp_noise_multiplier": self.noise_multiplier, "dp_clip_norm": self.clip_norm}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> DPSettings | None:
        """The client-placement settings a fit config asks for (``None``: it asks for no DP);
        ``ValueError`` for a malformed or partial request."""
        present = [k for k in CONFIG_KEYS if k in config]
        if not present:
            return None
        if len(present) != len(CONFIG_KEYS):
            missing = sorted(set(CONFIG_KEYS) - set(present))
            raise ValueError(f"fit config asks for differential privacy without {missing[0]}")
        values = []
        for key in CONFIG_KEYS:
            v = config[key]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"fit config {key} must be a number, got {v!r}")
            values.append(float(v))
        return cls(noise_multiplier=values[0], clip_norm=values[1], placement="client")


def parse_dp(spec: str) -> DPSettings:
    """``noise_multiplier=1.0,clip_norm=0.5[,placement=client|server][,delta=1e-5]``;
    ``ValueError`` naming what is wrong."""
    fields: dict[str, str] = {}
    for part in spec.split(","):
        if not part.strip():
            continue
        key, eq, value = part.partition("=")
        key = key.strip()
        if not eq or not value.strip():
            raise ValueError(f"{part.strip()!r} is not key=value")
        if key not in ("noise_multiplier", "clip_norm", "placement", "delta"):
            raise ValueError(f"unknown key {key!r} (noise_multiplier, clip_norm, placement,"
                             " delta)")
        if key in fields:
            raise ValueError(f"{key} given twice")
        fields[key] = value.strip()
    for key in ("noise_multiplier", "clip_norm"):
        if key not in fields:
            raise ValueError(f"{key}=... is required")
    numbers: dict[str, float] = {}
    for key in ("noise_multiplier", "clip_norm", "delta"):
        if key in fields:
            try:
                numbers[key] = float(fields[key])
            except ValueError:
                raise ValueError(f"{key} must be a number, got {fields[key]!r}") from None
    placement = fields.get("placement", "client")
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be client or server, got {placement!r}")
    return DPSettings(placement=placement, **numbers)


def delta_norm(arrays: Mapping[str, np.ndarray]) -> float:
    """The L2 norm of all arrays flattened together (float64 sums)."""
    total = 0.0
    for a in arrays.values():
        flat = np.asarray(a, dtype=np.float64).ravel()
        total += float(np.dot(flat, flat))
    return math.sqrt(total)


def clip_delta(arrays: Mapping[str, np.ndarray], clip_norm: float) -> tuple[Arrays, float]:
    """``arrays`` scaled by ``min(1, clip_norm / norm)`` (new arrays, same dtypes), and that
    factor (1.0 for a zero delta)."""
    norm = delta_norm(arrays)
    scale = 1.0 if norm <= clip_norm else clip_norm / norm
    out = {k: (np.array(a) if scale == 1.0
               else (np.asarray(a, dtype=np.float64) * scale).astype(np.asarray(a).dtype))
           for k, a in arrays.items()}
    return out, scale


def noise_std(noise_multiplier: float, clip_norm: float, num_averaged: int = 1) -> float:
    """``noise_multiplier * clip_norm / num_averaged`` (Flower's ``compute_stdv``)."""
    if num_averaged < 1:
        raise ValueError(f"num_averaged must be >= 1, got {num_averaged}")
    return float(noise_multiplier * clip_norm / num_averaged)


def add_gaussian_noise(
    arrays: Mapping[str, np.ndarray], std: float, rng: np.random.Generator | None = None
) -> Arrays:
    """New arrays: each of ``arrays`` plus ``N(0, std²)`` per coordinate (drawn in float64,
    the sum cast to the array's dtype)."""
    gen = rng if rng is not None else np.random.default_rng()
    out: Arrays = {}
    for k, a in arrays.items():
        arr = np.asarray(a)
        noisy = arr.astype(np.float64) + gen.normal(0.0, std, arr.shape)
        out[k] = noisy.astype(arr.dtype)
    return out


def privatize_update(
    sent: Mapping[str, np.ndarray],
    new: Mapping[str, np.ndarray],
    settings: DPSettings,
    rng: np.random.Generator | None = None,
) -> tuple[Arrays, float]:
    """The client placement: ``sent + clip(new - sent) + noise`` for every array of ``sent``
    (what the client then sends the delta of), and the clipping factor applied."""
    delta = {k: np.asarray(new[k], dtype=np.float64) - np.asarray(v, dtype=np.float64)
             for k, v in sent.items()}
    clipped, scale = clip_delta(delta, settings.clip_norm)
    noisy = add_gaussian_noise(clipped, noise_std(settings.noise_multiplier, settings.clip_norm),
                               rng)
    out = {k: (np.asarray(v, dtype=np.float64) + noisy[k]).astype(np.asarray(new[k]).dtype)
           for k, v in sent.items()}
    return out, scale
