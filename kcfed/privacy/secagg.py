"""Secure aggregation: the server learns the sum of the surviving clients' quantised deltas and
nothing else (Bonawitz et al., "Practical Secure Aggregation for Privacy-Preserving Machine
Learning", CCS 2017, the semi-honest protocol of its Fig. 4; with SecAgg+'s sparse neighbour
graph, Bell et al., "Secure Single-Server Aggregation with (Poly)Logarithmic Overhead", CCS 2020).

Pure state machines, no network: :class:`SecAggServer` and one :class:`SecAggClient` per client
exchange the message objects below; the engine carries them. Stages:

0. **advertise keys** (client → server, :class:`AdvertiseKeys`): two X25519 public keys (one to
   encrypt shares, one to agree masks) and a SHA-256 commitment to a fresh self-mask seed ``b_u``.
   The clients that answer are ``U1``; the server sends each its neighbours' keys
   (:class:`KeyRing`).
1. **share keys** (client → server, :class:`EncryptedShares`): Shamir shares (threshold ``t``) of
   ``b_u`` and of the mask secret key ``s_sk_u``, one pair per neighbour, each encrypted to that
   neighbour (AES-GCM under their agreed key); the client keeps its own pair. Senders are
   ``U2``; the server forwards each ciphertext to its recipient (:class:`ForwardedShares`).
2. **masked input** (client → server, :class:`MaskedInput`): ``y_u = q_u + PRG(b_u) + sum over
   neighbours v in U2 of ±PRG(s_uv)`` modulo ``2**mod_bits`` (``+`` if ``u < v`` by id), where
   ``q_u`` is the quantised delta (:mod:`kcfed.privacy.secagg_quant`) and ``s_uv`` the agreed mask
   key. A share that does not decrypt is a *complaint* naming its sender; the complained-about
   client is left out of the sum. Senders of valid inputs are ``U3``.
3. **unmask** (server → ``U3``, :class:`UnmaskRequest`; answers :class:`UnmaskShares`): for each
   client of ``U3`` its shares of ``b``, for each client of ``U2 \\ U3`` that a survivor masked
   with its shares of ``s_sk``; never both for one client (the server's rule, and each client
   refuses a request that asks both). With ``t`` shares of each, the server removes the self
   masks and the dropped clients' pairwise masks and dequantises the sum
   (:meth:`SecAggServer.finish`).

Fewer than ``t`` clients at any stage, or fewer than ``t`` shares of a secret the server needs,
is a :class:`SecAggError` and no sum. A malformed, wrongly sized, duplicate or out-of-stage
message is a :class:`SecAggMessageError` naming its sender and a ``reason`` code; the server
then leaves that client out (as a dropout at that stage) and goes on. Randomness (keys, seeds,
the Shamir polynomials) comes from the operating system's CSPRNG.
"""

from kcfed.privacy.secagg_client import SecAggClient
from kcfed.privacy.secagg_server import SecAggServer
from kcfed.privacy.secagg_types import (
    SEALED_SHARE_BYTES,
    AdvertiseKeys,
    EncryptedShares,
    ForwardedShares,
    KeyRing,
    MaskedInput,
    SecAggConfig,
    SecAggError,
    SecAggMessageError,
    SecAggResult,
    UnmaskRequest,
    UnmaskShares,
    default_threshold,
)

__all__ = [
    "SEALED_SHARE_BYTES",
    "AdvertiseKeys",
    "EncryptedShares",
    "ForwardedShares",
    "KeyRing",
    "MaskedInput",
    "SecAggClient",
    "SecAggConfig",
    "SecAggError",
    "SecAggMessageError",
    "SecAggResult",
    "SecAggServer",
    "UnmaskRequest",
    "UnmaskShares",
    "default_threshold",
]
