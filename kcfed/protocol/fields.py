"""The field types and base class every wire message shares (:mod:`kcfed.protocol.messages`,
:mod:`kcfed.protocol.secagg_messages`): ids, arrays, scalars, the protocol version."""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Final, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict

__all__ = [
    "ALLOWED_DTYPES",
    "MAX_DIMS",
    "MAX_NAME_LEN",
    "PROTOCOL_VERSION",
    "ArrayDict",
    "Id",
    "NDArray",
    "OpName",
    "Scalar",
    "ScalarDict",
    "check_id",
]

PROTOCOL_VERSION: Final = 8
"""The protocol version this build speaks; a message with another one is refused. 2 added
held replies (``Task.hold_reply``, ``Task.upload``, ``Reply.status="held"``,
``Reply.held_bytes``); 3 added same-host lanes (``Hello.lane``, ``Hello.lane_token``,
``Welcome.lane``; :mod:`kcfed.protocol.lane`); 4 added client instances (``Hello.instance``,
``Welcome.instance``, ``ErrorMsg.instance``, the ``duplicate_id`` refusal); 5 added data
layouts (``Hello.layout``, the ``layout`` refusal); 6 added update compression
(``Task.compress``, ``ModelResult.compression``, ``ModelResult.scales``,
``ModelResult.indices``; :mod:`kcfed.protocol.compress`); 7 chunked frames
(:mod:`kcfed.protocol.chunks`); 8 added secure aggregation (``Task.secagg``,
``Reply.secagg_keys`` and the ``secagg_*`` kinds; :mod:`kcfed.protocol.secagg_messages`)."""

ALLOWED_DTYPES = frozenset(
    {"<f2", "<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "|i1", "|u1", "<u2", "<u4", "<u8", "|b1"}
)
"""Array dtypes accepted on the wire (little-endian numeric and bool; never object/structured)."""

MAX_NAME_LEN = 256
MAX_DIMS = 8
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")

Scalar = bool | int | float | str
OpName = Literal["fit", "evaluate", "get_parameters"]


def check_id(value: str) -> str:
    """A client id or federation name: 1–64 of ``[A-Za-z0-9_.-]``, starting alphanumeric.

    Ids become key-expression chunks, so ``/``, ``*``, ``$``, ``?`` and ``#`` are never allowed.
    """
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ValueError(
            f"invalid id {value!r}: use 1-64 characters of A-Z a-z 0-9 _ . - starting with a"
            " letter or digit"
        )
    return value


def _check_array(value: Any) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"expected a numpy array, got {type(value).__name__}")
    if value.dtype.str not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {value.dtype.str} is not allowed on the wire")
    if value.ndim > MAX_DIMS:
        raise ValueError(f"array has {value.ndim} dimensions, at most {MAX_DIMS} allowed")
    return value


def _check_names(value: dict[str, Any]) -> dict[str, Any]:
    for name in value:
        if not name or len(name) > MAX_NAME_LEN:
            raise ValueError(f"array or model name must be 1-{MAX_NAME_LEN} characters")
    return value


def _check_scalars(value: dict[str, Any]) -> dict[str, Any]:
    for k, v in value.items():
        if not k or len(k) > MAX_NAME_LEN:
            raise ValueError(f"key {k!r}: keys must be 1-{MAX_NAME_LEN} characters")
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"value of {k!r} is not finite")
        if isinstance(v, str) and len(v) > 4096:
            raise ValueError(f"value of {k!r} is longer than 4096 characters")
    return value


NDArray = Annotated[Any, BeforeValidator(_check_array)]
ArrayDict = Annotated[dict[str, NDArray], AfterValidator(_check_names)]
ScalarDict = Annotated[dict[str, Scalar], AfterValidator(_check_scalars)]
Id = Annotated[str, AfterValidator(check_id)]


class _Msg(BaseModel):
    model_config = ConfigDict(
        frozen=True, extra="forbid", arbitrary_types_allowed=True, strict=False
    )
    protocol: Literal[8] = PROTOCOL_VERSION
