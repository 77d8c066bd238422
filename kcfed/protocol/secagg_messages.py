"""The wire messages of secure aggregation (:mod:`kcfed.privacy.secagg`), as frozen pydantic
models validated like the others of :mod:`kcfed.protocol.messages`.

They are a union of their own (:data:`SecAggMessage`, :data:`SECAGG_MESSAGE_TYPES`), decoded
with :func:`decode_secagg`; they are not kinds of the main :data:`~kcfed.protocol.messages.Message`
union, and the server and client do not send them yet. Every message names its aggregation
(``session``, the :class:`~kcfed.privacy.secagg.SecAggConfig`'s) and the client it is from or for.
Field names are those of the state machines' message classes, so
``AdvertiseKeys(**msg.model_dump(include={...}))`` converts one into the other.

======================== ================ ===================================================
kind                     direction        purpose
======================== ================ ===================================================
secagg_setup             server → client  stage 0: the aggregation's parameters
secagg_keys              client → server  stage 0: two X25519 public keys, commitment to ``b_u``
secagg_keyring           server → client  stage 1: the members, the neighbours' public keys
secagg_shares            client → server  stage 1: one sealed share pair per neighbour
secagg_forward           server → client  stage 2: the sealed share pairs addressed to it
secagg_masked            client → server  stage 2: the masked vector, the complaints
secagg_unmask            server → client  stage 3: who is alive, who dropped
secagg_reveal            client → server  stage 3: its shares of the alive's ``b``, the dropped's
                                          ``s_sk``
======================== ================ ===================================================

Sizes are fixed and checked here: public keys and commitments 32 bytes, a share 66 bytes, a
sealed share pair 160 (``tests/test_secagg_messages.py`` checks they are the state machines').
"""

from __future__ import annotations

from typing import Annotated, Any, Final, Literal

import numpy as np
from pydantic import AfterValidator, Field, Strict

from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode
from kcfed.protocol.messages import MAX_DIMS, MAX_NAME_LEN, Id, NDArray, _Msg

__all__ = [
    "KEY_BYTES",
    "MAX_MEMBERS",
    "SEALED_SHARE_BYTES",
    "SECAGG_MESSAGE_TYPES",
    "SHARE_BYTES",
    "SecAggForward",
    "SecAggKeyRing",
    "SecAggKeys",
    "SecAggMasked",
    "SecAggMessage",
    "SecAggReveal",
    "SecAggSetup",
    "SecAggShares",
    "SecAggUnmask",
    "decode_secagg",
]

KEY_BYTES: Final = 32
SHARE_BYTES: Final = 66
SEALED_SHARE_BYTES: Final = 2 * SHARE_BYTES + 12 + 16
MAX_MEMBERS: Final = 4096
"""The most clients one aggregation takes (4096 values of 20 bits fit a 32-bit sum)."""


def _unique(value: tuple[str, ...]) -> tuple[str, ...]:
    if len(set(value)) != len(value):
        raise ValueError("client ids repeat")
    return value


Key = Annotated[bytes, Strict(), Field(min_length=KEY_BYTES, max_length=KEY_BYTES)]
Share = Annotated[bytes, Strict(), Field(min_length=SHARE_BYTES, max_length=SHARE_BYTES)]
Sealed = Annotated[bytes, Strict(), Field(min_length=SEALED_SHARE_BYTES,
                                          max_length=SEALED_SHARE_BYTES)]
Ids = Annotated[tuple[Id, ...], Field(max_length=MAX_MEMBERS), AfterValidator(_unique)]
Session = Annotated[str, Field(min_length=1, max_length=256)]


def _check_shapes(value: tuple[tuple[str, tuple[int, ...]], ...]
                  ) -> tuple[tuple[str, tuple[int, ...]], ...]:
    names = [n for n, _ in value]
    if not names or len(set(names)) != len(names):
        raise ValueError("shapes must name at least one array, each once")
    for name, shape in value:
        if not 1 <= len(name) <= MAX_NAME_LEN or len(shape) > MAX_DIMS:
            raise ValueError(f"array {name[:40]!r}: name of 1-{MAX_NAME_LEN} characters, at most"
                             f" {MAX_DIMS} dimensions")
        if any(d < 0 for d in shape):
            raise ValueError(f"array {name[:40]!r}: negative dimension")
    return value


def _check_masked(value: np.ndarray) -> np.ndarray:
    if value.ndim != 1 or value.dtype.str not in ("<u4", "<u8"):
        raise ValueError("a masked vector is one-dimensional, of <u4 or <u8")
    return value


class SecAggSetup(_Msg):
    """Stage 0, to each candidate: the :class:`~kcfed.privacy.secagg.SecAggConfig`."""

    kind: Literal["secagg_setup"] = "secagg_setup"
    client_id: Id
    server_round: int = Field(ge=0)
    session: Session
    shapes: Annotated[tuple[tuple[Annotated[str, Field(max_length=MAX_NAME_LEN)],
                                  tuple[Annotated[int, Field(ge=0)], ...]], ...],
                      Field(min_length=1, max_length=4096), AfterValidator(_check_shapes)]
    threshold: int = Field(ge=2, le=MAX_MEMBERS)
    clip: float = Field(gt=0, allow_inf_nan=False)
    bits: int = Field(ge=1, le=48)
    mod_bits: int = Field(ge=2, le=64)
    neighbours: int | None = Field(default=None, ge=2, le=MAX_MEMBERS)
    stochastic: bool = False


class SecAggKeys(_Msg):
    """Stage 0 answer (``AdvertiseKeys``)."""

    kind: Literal["secagg_keys"] = "secagg_keys"
    client_id: Id
    session: Session
    enc_key: Key
    mask_key: Key
    self_mask_commit: Key


class SecAggKeyRing(_Msg):
    """Stage 1, to each member (``KeyRing``)."""

    kind: Literal["secagg_keyring"] = "secagg_keyring"
    client_id: Id
    session: Session
    members: Ids
    keys: Annotated[dict[Id, tuple[Key, Key]], Field(max_length=MAX_MEMBERS)]


class SecAggShares(_Msg):
    """Stage 1 answer (``EncryptedShares``): recipient -> sealed share pair."""

    kind: Literal["secagg_shares"] = "secagg_shares"
    client_id: Id
    session: Session
    shares: Annotated[dict[Id, Sealed], Field(max_length=MAX_MEMBERS)]


class SecAggForward(_Msg):
    """Stage 2, to each sender (``ForwardedShares``): sender -> sealed share pair."""

    kind: Literal["secagg_forward"] = "secagg_forward"
    client_id: Id
    session: Session
    shares: Annotated[dict[Id, Sealed], Field(max_length=MAX_MEMBERS)]


class SecAggMasked(_Msg):
    """Stage 2 answer (``MaskedInput``)."""

    kind: Literal["secagg_masked"] = "secagg_masked"
    client_id: Id
    session: Session
    masked: Annotated[NDArray, AfterValidator(_check_masked)]
    complaints: Ids = ()


class SecAggUnmask(_Msg):
    """Stage 3, to each survivor (``UnmaskRequest``)."""

    kind: Literal["secagg_unmask"] = "secagg_unmask"
    client_id: Id
    session: Session
    alive: Ids
    dropped: Ids = ()


class SecAggReveal(_Msg):
    """Stage 3 answer (``UnmaskShares``)."""

    kind: Literal["secagg_reveal"] = "secagg_reveal"
    client_id: Id
    session: Session
    self_mask_shares: Annotated[dict[Id, Share], Field(max_length=MAX_MEMBERS)]
    mask_key_shares: Annotated[dict[Id, Share], Field(max_length=MAX_MEMBERS)]


SecAggMessage = Annotated[
    SecAggSetup | SecAggKeys | SecAggKeyRing | SecAggShares | SecAggForward | SecAggMasked
    | SecAggUnmask | SecAggReveal, Field(discriminator="kind")]
SECAGG_MESSAGE_TYPES: dict[str, type[_Msg]] = {
    "secagg_setup": SecAggSetup,
    "secagg_keys": SecAggKeys,
    "secagg_keyring": SecAggKeyRing,
    "secagg_shares": SecAggShares,
    "secagg_forward": SecAggForward,
    "secagg_masked": SecAggMasked,
    "secagg_unmask": SecAggUnmask,
    "secagg_reveal": SecAggReveal,
}


def decode_secagg(data: bytes | bytearray | memoryview, *,
                  max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Any:
    """Decode and validate one secure-aggregation frame (:func:`~kcfed.protocol.codec.decode`'s
    errors and reason codes; another kind is ``unknown_kind``)."""
    return decode(data, max_bytes=max_bytes, types=SECAGG_MESSAGE_TYPES)
