"""The cryptographic pieces of secure aggregation (:mod:`kcfed.privacy.secagg`), on the
``cryptography`` package (``pip install 'kcfed[privacy]'``).

- **Key agreement**: X25519 key pairs (raw 32-byte keys); a shared key is
  HKDF-SHA256(X25519(sk_u, pk_v)) with the aggregation's context as salt and the key's purpose
  as info, so the keys of one aggregation are useless in another.
- **Authenticated encryption** of the shares one client sends another through the server:
  AES-256-GCM, a random 96-bit nonce per message, the context, sender and recipient as
  associated data (a share cannot be replayed to another pair or aggregation).
- **Shamir secret sharing** of 32-byte secrets over the prime field of ``p = 2**521 - 1``: a
  random polynomial of degree ``t - 1`` with the secret as constant term, one point per holder
  at ``x`` = the holder's index; any ``t`` points give the secret back (Lagrange at 0), fewer
  give nothing about it.
- **Mask streams**: the AES-256-CTR keystream of a 32-byte seed (zero IV; each seed masks one
  vector) read as little-endian ``uint32`` or ``uint64`` words.
- **Neighbour graphs**: everyone with everyone (SecAgg, Bonawitz et al. 2017) or SecAgg+'s
  random ``k``-regular graph (Bell et al. 2020): a Harary-style ring, each client joined to the
  ``k / 2`` clients on either side, over the members ordered by ``SHA-256(seed || id)``, so the
  server and every client derive the same graph from the round's seed with no numpy in between.
"""

from __future__ import annotations

import hashlib
import os
import secrets
from collections.abc import Sequence

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "CIPHERTEXT_OVERHEAD",
    "KEY_BYTES",
    "PRIME",
    "SHARE_BYTES",
    "agree",
    "check_public_key",
    "combine",
    "mask_stream",
    "neighbour_graph",
    "new_keypair",
    "open_sealed",
    "public_key",
    "seal",
    "split",
]

KEY_BYTES = 32
PRIME = 2**521 - 1
"""The Mersenne prime ``2**521 - 1``: the field of the Shamir shares (a 32-byte secret fits)."""
SHARE_BYTES = 66
"""One share's ``y`` as big-endian bytes (``ceil(521 / 8)``)."""
_NONCE = 12
CIPHERTEXT_OVERHEAD = _NONCE + 16
"""The nonce and the GCM tag: a sealed message is this much longer than its plaintext."""


def new_keypair() -> tuple[bytes, bytes]:
    """A fresh X25519 ``(secret key, public key)``, raw 32 bytes each."""
    sk = X25519PrivateKey.generate()
    return sk.private_bytes_raw(), sk.public_key().public_bytes_raw()


def public_key(secret_key: bytes) -> bytes:
    """The X25519 public key of a raw secret key."""
    return X25519PrivateKey.from_private_bytes(secret_key).public_key().public_bytes_raw()


def agree(secret_key: bytes, peer_public: bytes, purpose: bytes, context: bytes) -> bytes:
    """The 32-byte key two clients share for ``purpose`` in the aggregation ``context``.

    Raises ``ValueError`` for a public key that is not 32 bytes or gives the all-zero secret
    (a low-order point)."""
    if len(peer_public) != KEY_BYTES:
        raise ValueError(f"a public key is {KEY_BYTES} bytes, got {len(peer_public)}")
    shared = X25519PrivateKey.from_private_bytes(secret_key).exchange(
        X25519PublicKey.from_public_bytes(peer_public))
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=context,
                info=b"kcfed-secagg/" + purpose).derive(shared)


def check_public_key(public: bytes) -> None:
    """``ValueError`` unless ``public`` is a 32-byte X25519 key that is not of low order (a
    low-order point makes every shared secret all-zero, whatever the other key)."""
    agree(X25519PrivateKey.generate().private_bytes_raw(), public, b"check", b"")


def seal(key: bytes, plaintext: bytes, aad: bytes) -> bytes:
    """``nonce || AES-GCM(key, plaintext, aad)``."""
    nonce = os.urandom(_NONCE)
    return nonce + AESGCM(key).encrypt(nonce, plaintext, aad)


def open_sealed(key: bytes, sealed: bytes, aad: bytes) -> bytes:
    """The plaintext of :func:`seal`'s output; ``ValueError`` if it is not authentic."""
    if len(sealed) < CIPHERTEXT_OVERHEAD:
        raise ValueError("ciphertext is too short")
    try:
        return AESGCM(key).decrypt(sealed[:_NONCE], sealed[_NONCE:], aad)
    except InvalidTag:
        raise ValueError("ciphertext does not authenticate") from None


# ---------------------------------------------------------------------------- Shamir


def split(secret: bytes, threshold: int, xs: Sequence[int]) -> list[bytes]:
    """Shares of a 32-byte ``secret``, one for each ``x`` of ``xs`` (distinct, 1 to p-1);
    any ``threshold`` of them reconstruct it."""
    if len(secret) != KEY_BYTES:
        raise ValueError(f"a secret is {KEY_BYTES} bytes, got {len(secret)}")
    if not 1 <= threshold <= len(xs):
        raise ValueError(f"threshold must be 1-{len(xs)}, got {threshold}")
    coeffs = [int.from_bytes(secret, "big")] + [secrets.randbelow(PRIME)
                                                for _ in range(threshold - 1)]
    out = []
    for x in xs:
        y = 0
        for c in reversed(coeffs):  # Horner
            y = (y * x + c) % PRIME
        out.append(y.to_bytes(SHARE_BYTES, "big"))
    return out


def combine(points: Sequence[tuple[int, bytes]], threshold: int) -> bytes:
    """The secret of ``threshold`` or more ``(x, share)`` points (the first ``threshold`` are
    used). ``ValueError`` if there are too few, a share is malformed, or the result is not a
    32-byte secret (the shares do not belong together)."""
    if len(points) < threshold:
        raise ValueError(f"{len(points)} shares, {threshold} needed")
    pts = list(points)[:threshold]
    if len({x for x, _ in pts}) != len(pts):
        raise ValueError("two shares have the same x")
    ys = []
    for _, share in pts:
        if len(share) != SHARE_BYTES:
            raise ValueError(f"a share is {SHARE_BYTES} bytes, got {len(share)}")
        y = int.from_bytes(share, "big")
        if y >= PRIME:
            raise ValueError("a share is not in the field")
        ys.append(y)
    secret = 0
    for i, (xi, _) in enumerate(pts):
        num, den = 1, 1
        for j, (xj, _) in enumerate(pts):
            if i != j:
                num = num * xj % PRIME
                den = den * (xj - xi) % PRIME
        secret = (secret + ys[i] * num * pow(den, -1, PRIME)) % PRIME
    if secret >= 1 << (8 * KEY_BYTES):
        raise ValueError("the shares do not reconstruct a 32-byte secret")
    return secret.to_bytes(KEY_BYTES, "big")


# ----------------------------------------------------------------------- mask streams


def mask_stream(seed: bytes, length: int, dtype: np.dtype) -> np.ndarray:
    """``length`` pseudo-random words of ``dtype`` (``<u4`` or ``<u8``), read-only, from the
    AES-256-CTR keystream of the 32-byte ``seed``."""
    if len(seed) != KEY_BYTES:
        raise ValueError(f"a seed is {KEY_BYTES} bytes, got {len(seed)}")
    dt = np.dtype(dtype).newbyteorder("<")
    enc = Cipher(algorithms.AES(seed), modes.CTR(bytes(16))).encryptor()
    return np.frombuffer(enc.update(bytes(length * dt.itemsize)), dtype=dt)


# --------------------------------------------------------------------- neighbour graph


def neighbour_graph(members: Sequence[str], k: int | None,
                    seed: bytes) -> dict[str, frozenset[str]]:
    """Each member's neighbours: all others (``k`` is ``None`` or at least ``len - 1``), or
    ``k`` of them (``k`` even, >= 2) on SecAgg+'s random ring derived from ``seed``."""
    ids = sorted(set(members))
    n = len(ids)
    if k is None or k >= n - 1:
        return {u: frozenset(ids) - {u} for u in ids}
    if k < 2 or k % 2:
        raise ValueError(f"a neighbour graph needs an even k >= 2, got {k}")
    ring = sorted(ids, key=lambda u: hashlib.sha256(seed + u.encode()).digest())
    half = k // 2
    return {u: frozenset(ring[(i + d) % n] for d in range(-half, half + 1) if d)
            for i, u in enumerate(ring)}
