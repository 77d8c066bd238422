"""The wire messages of secure aggregation (:mod:`kcfed.privacy.secagg`), kinds of the main
:data:`~kcfed.protocol.messages.Message` union since protocol 8, validated like the others.

A fit task of a secure federation carries its aggregation's settings (:class:`SecAggSettings`,
``Task.secagg``); the fit reply carries the client's stage-0 keys (:class:`SecAggKeys`,
``Reply.secagg_keys``) and no arrays. The other stages are messages of their own, each naming
its aggregation (``session``) and the client it is from or for; the server's go on the client's
task key, the client's on its reply key (:mod:`kcfed.server.secure`, :mod:`kcfed.client.secure`).
Field names are those of the state machines' message classes.

======================== ================ ===================================================
kind                     direction        purpose
======================== ================ ===================================================
secagg_keyring           server → client  stage 1: the members, the neighbours' public keys
secagg_shares            client → server  stage 1: one sealed share pair per neighbour
secagg_forward           server → client  stage 2: the sealed share pairs addressed to it and
                                          the weight scale ``s = 1 / sum n``
secagg_masked            client → server  stage 2: the masked vector, the complaints
secagg_unmask            server → client  stage 3: who is alive, who dropped
secagg_reveal            client → server  stage 3: its shares of the alive's ``b``, the dropped's
                                          ``s_sk``
======================== ================ ===================================================

Sizes are fixed and checked here: public keys and commitments 32 bytes, a share 66 bytes, a
sealed share pair 160 (``tests/test_secagg_messages.py`` checks they are the state machines').
"""

from __future__ import annotations

from typing import Annotated, Final, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict

from kcfed.protocol.fields import Id, NDArray, _Msg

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
    "SecAggReveal",
    "SecAggSettings",
    "SecAggShares",
    "SecAggUnmask",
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


def _check_masked(value: np.ndarray) -> np.ndarray:
    if value.ndim != 1 or value.dtype.str not in ("<u4", "<u8"):
        raise ValueError("a masked vector is one-dimensional, of <u4 or <u8")
    return value


class SecAggSettings(BaseModel):
    """The aggregation a fit task belongs to (``Task.secagg``): its name and the
    :class:`~kcfed.privacy.secagg.SecAggConfig` fields but the shapes, which are the task's
    arrays in name order. With ``contribute=False`` the client sends metrics and no delta (a
    client outside every group, e.g. KCFed's Tag=0) and takes no part in the aggregation."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False)
    session: Session
    contribute: bool = True
    threshold: int = Field(ge=2, le=MAX_MEMBERS)
    clip: float = Field(gt=0, allow_inf_nan=False)
    bits: int = Field(ge=1, le=48)
    mod_bits: int = Field(ge=2, le=64)
    neighbours: int | None = Field(default=None, ge=2, le=MAX_MEMBERS)
    stochastic: bool = False


class SecAggKeys(BaseModel):
    """Stage 0 answer (``AdvertiseKeys``), inside the fit reply (``Reply.secagg_keys``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False)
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
    scale: float = Field(gt=0, le=1, allow_inf_nan=False)
    """``1 / sum n`` over the clients still in at stage 2: each masks ``scale * n_i * delta_i``."""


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


SECAGG_MESSAGE_TYPES: dict[str, type[_Msg]] = {
    "secagg_keyring": SecAggKeyRing,
    "secagg_shares": SecAggShares,
    "secagg_forward": SecAggForward,
    "secagg_masked": SecAggMasked,
    "secagg_unmask": SecAggUnmask,
    "secagg_reveal": SecAggReveal,
}
"""The secure-aggregation kinds of the main union."""
