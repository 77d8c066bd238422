"""The configuration, messages, results and errors of secure aggregation
(:mod:`kcfed.privacy.secagg`), and the helpers its client and server share."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from kcfed.errors import KcfedError
from kcfed.privacy import secagg_crypto as sc
from kcfed.privacy.secagg_quant import check_capacity, error_bound

__all__ = [
    "SEALED_SHARE_BYTES",
    "AdvertiseKeys",
    "EncryptedShares",
    "ForwardedShares",
    "KeyRing",
    "MaskedInput",
    "SecAggConfig",
    "SecAggError",
    "SecAggMessageError",
    "SecAggResult",
    "UnmaskRequest",
    "UnmaskShares",
    "default_threshold",
]

_SHARE_PLAIN = 2 * sc.SHARE_BYTES
SEALED_SHARE_BYTES = _SHARE_PLAIN + sc.CIPHERTEXT_OVERHEAD
"""The size of one encrypted share pair (``b`` and ``s_sk``) from one client to another."""


class SecAggError(KcfedError):
    """A secure aggregation cannot go on (one line: why); nothing of the sum is revealed."""


class SecAggMessageError(SecAggError):
    """A message of ``sender`` was refused; ``reason`` is a stable code to count by
    (``unknown_sender``, ``duplicate``, ``stage``, ``malformed``, ``size``, ``protocol``)."""

    def __init__(self, sender: str, reason: str, message: str) -> None:
        super().__init__(f"secure aggregation: message from {sender!r} refused ({reason}): "
                         f"{message}")
        self.sender = sender
        self.reason = reason


def default_threshold(n: int, neighbours: int | None = None) -> int:
    """A majority of the holders of each secret: ``h // 2 + 1`` with ``h = n`` for the full
    graph, ``k + 1`` for ``k`` neighbours (each client holds a share of its own secrets)."""
    holders = n if neighbours is None or neighbours >= n - 1 else neighbours + 1
    return holders // 2 + 1


@dataclass(frozen=True)
class SecAggConfig:
    """One aggregation, as the server announces it and every client checks it.

    ``session`` names it (federation, round, group); ``shapes`` are the arrays summed, in order;
    ``threshold`` is ``t``; ``clip`` and ``bits`` the quantisation; ``mod_bits`` the modulus
    (32: ``uint32`` on the wire, else ``uint64``); ``neighbours`` SecAgg+'s ``k`` (``None``:
    everyone with everyone); ``stochastic`` the rounding."""

    session: str
    shapes: tuple[tuple[str, tuple[int, ...]], ...]
    threshold: int
    clip: float = 1.0
    bits: int = 20
    mod_bits: int = 32
    neighbours: int | None = None
    stochastic: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "shapes", tuple((str(n), tuple(int(d) for d in s))
                                                 for n, s in self.shapes))
        if self.threshold < 2:
            raise ValueError(f"threshold must be >= 2, got {self.threshold}")
        if not 2 <= self.mod_bits <= 64:
            raise ValueError(f"mod_bits must be 2-64, got {self.mod_bits}")
        if self.bits >= self.mod_bits:
            raise ValueError(f"bits ({self.bits}) must be below mod_bits ({self.mod_bits})")
        if self.neighbours is not None:
            if self.neighbours < 2 or self.neighbours % 2:
                raise ValueError(f"neighbours must be an even number >= 2, got {self.neighbours}")
            if self.threshold > self.neighbours + 1:
                raise ValueError(f"threshold {self.threshold} is more than the {self.neighbours}"
                                 " + 1 holders of each secret")
        names = [n for n, _ in self.shapes]
        if not names or len(set(names)) != len(names):
            raise ValueError("shapes must name at least one array, each once")
        if any(d < 0 for _, s in self.shapes for d in s):
            raise ValueError("array shapes must be non-negative")
        error_bound(1, self.clip, self.bits)  # checks clip and bits

    @property
    def length(self) -> int:
        """The number of integers summed (all arrays flattened)."""
        return sum(int(np.prod(s, dtype=np.int64)) for _, s in self.shapes)

    @property
    def dtype(self) -> np.dtype:
        """The masked vector's dtype: ``<u4`` up to 32 bits, else ``<u8``."""
        return np.dtype("<u4" if self.mod_bits <= 32 else "<u8")

    @property
    def context(self) -> bytes:
        """SHA-256 of every field: binds keys, ciphertexts and the graph to this aggregation."""
        doc = json.dumps([self.session, [[n, list(s)] for n, s in self.shapes], self.threshold,
                          self.clip, self.bits, self.mod_bits, self.neighbours, self.stochastic])
        return hashlib.sha256(b"kcfed-secagg-v1\0" + doc.encode()).digest()

    def check_group(self, n: int) -> None:
        """``SecAggError`` unless ``n`` clients can take part (capacity, threshold)."""
        if n < self.threshold:
            raise SecAggError(f"secure aggregation: {n} clients, fewer than the threshold "
                              f"{self.threshold}")
        try:
            check_capacity(n, self.bits, self.mod_bits)
        except ValueError as exc:
            raise SecAggError(f"secure aggregation: {exc}") from None

    def error_bound(self, n: int) -> float:
        """The per-coordinate bound on the float sum of ``n`` clients."""
        return error_bound(n, self.clip, self.bits, stochastic=self.stochastic)


# ------------------------------------------------------------------------------ messages


@dataclass(frozen=True)
class AdvertiseKeys:
    """Stage 0 answer: the encryption and mask public keys and the commitment to ``b_u``."""

    client_id: str
    enc_key: bytes
    mask_key: bytes
    self_mask_commit: bytes


@dataclass(frozen=True)
class KeyRing:
    """Stage 1 request: the members ``U1`` and each neighbour's ``(enc_key, mask_key)``."""

    members: tuple[str, ...]
    keys: Mapping[str, tuple[bytes, bytes]]


@dataclass(frozen=True)
class EncryptedShares:
    """Stage 1 answer: recipient id -> sealed share pair."""

    client_id: str
    shares: Mapping[str, bytes]


@dataclass(frozen=True)
class ForwardedShares:
    """Stage 2 request: sender id -> sealed share pair addressed to this client."""

    shares: Mapping[str, bytes]


@dataclass(frozen=True)
class MaskedInput:
    """Stage 2 answer: the masked vector and the senders whose shares did not decrypt."""

    client_id: str
    masked: np.ndarray
    complaints: tuple[str, ...] = ()


@dataclass(frozen=True)
class UnmaskRequest:
    """Stage 3 request: whose ``b`` shares (``alive``) and whose ``s_sk`` shares (``dropped``)."""

    alive: tuple[str, ...]
    dropped: tuple[str, ...]


@dataclass(frozen=True)
class UnmaskShares:
    """Stage 3 answer: id -> this client's share of that client's ``b`` / ``s_sk``."""

    client_id: str
    self_mask_shares: Mapping[str, bytes]
    mask_key_shares: Mapping[str, bytes]


@dataclass(frozen=True)
class SecAggResult:
    """The sum of ``clients``' deltas (float64 arrays), its integer form and who took part."""

    arrays: dict[str, np.ndarray]
    int_sum: np.ndarray
    clients: tuple[str, ...]
    dropped: tuple[str, ...]
    rejected: dict[str, str] = field(default_factory=dict)


def _commit(context: bytes, seed: bytes) -> bytes:
    return hashlib.sha256(b"kcfed-secagg-b\0" + context + seed).digest()


def _aad(context: bytes, src: str, dst: str) -> bytes:
    return context + src.encode() + b"\0" + dst.encode()


def _index(members: Sequence[str]) -> dict[str, int]:
    return {u: i + 1 for i, u in enumerate(sorted(members))}


def _pair_mask(config: SecAggConfig, sk: bytes, peer_pk: bytes) -> np.ndarray:
    seed = sc.agree(sk, peer_pk, b"mask", config.context)
    return sc.mask_stream(seed, config.length, config.dtype)


def _modmask(config: SecAggConfig) -> int:
    return (1 << config.mod_bits) - 1
