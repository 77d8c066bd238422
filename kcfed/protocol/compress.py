"""Update compression: how a fit's delta travels smaller, negotiated per federation.

The server names one codec for its federation (``kcfed-server --compress``) and puts it in every
fit task (``Task.compress``); the client compresses each float delta it sends with it, says so
in the result (``ModelResult.compression``) and the server decompresses before any strategy sees
the delta (so every strategy works unchanged on float deltas of the shapes and dtypes it sent).

========== =============================================== ==========================
codec      on the wire, per float array of ``n`` values    error per value ``v``
========== =============================================== ==========================
``none``   the delta in the sent dtype                     none
``fp16``   ``<f2``, the sent shape                         ``2**-11 |v| + 2**-25``
``int8``   ``|i1``, the sent shape; a scale                ``s / 2 = max|v| / 254``
           ``s = max|v| / 127`` (a float in the head)
``topk:F`` the ``k = ceil(F n)`` largest ``|v|`` (``<f4``) kept exact, the rest 0
           and their flat indices (``<i4``, increasing)
========== =============================================== ==========================

int8 rounds to the nearest level (not stochastically: the error bound is half a level, and error
feedback removes the bias nearest rounding has). ``int8`` and ``topk`` keep **error feedback** at
the client (:class:`ErrorFeedback`): what the compressed delta left out is added to the next delta
of the same model and array, so the sum of what the server received tracks the sum of the true
deltas to within one round's error (``max|v|/254`` for int8; for top-k the residual's norm stays
below ``q/(1-q)`` times the largest delta's norm, ``q = sqrt(1 - k/n)``), instead of the errors
adding up round after round. ``fp16`` keeps none (its relative error is 2**-11).

Only floating arrays (``<f2``, ``<f4``, ``<f8``) are compressed; any other array (a step counter,
say) travels as a plain delta in its dtype. Everything here is pure numpy: the client and the
server share the decoding (:func:`decode_array`), so the error feedback's idea of what the server
got is exactly what it gets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np

from kcfed.protocol.messages import all_finite

__all__ = [
    "CODECS",
    "MAX_SCALE",
    "MAX_TOPK_SIZE",
    "NONE",
    "Codec",
    "CompressionError",
    "ErrorFeedback",
    "Packed",
    "check_array",
    "check_result",
    "compressible",
    "decode_array",
    "decode_result",
    "encode_array",
    "parse_codec",
    "split",
    "wire_nbytes",
]

CODECS: Final = ("none", "fp16", "int8", "topk")
FP16_MAX: Final = float(np.finfo(np.float16).max)
F32_MAX: Final = float(np.finfo(np.float32).max)
MAX_TOPK_SIZE: Final = 2**31 - 1
"""top-k's indices are int32: an array of more values than this is refused."""
MAX_SCALE: Final = F32_MAX / 128
"""The largest int8 scale accepted (for a float16 array, float16's largest / 128): every
decoded value stays finite."""


class CompressionError(ValueError):
    """A codec spec that cannot be parsed, or a delta this codec cannot carry."""


@dataclass(frozen=True)
class Codec:
    """A parsed codec: ``kind`` (one of :data:`CODECS`) and, for top-k, the kept ``fraction``."""

    kind: str = "none"
    fraction: float = 1.0

    @property
    def spec(self) -> str:
        """The canonical text: ``none``, ``fp16``, ``int8``, ``topk:0.01``."""
        return f"topk:{self.fraction:g}" if self.kind == "topk" else self.kind

    @property
    def active(self) -> bool:
        return self.kind != "none"

    @property
    def feedback(self) -> bool:
        """Whether the client keeps error feedback for this codec."""
        return self.kind in ("int8", "topk")

    def k(self, n: int) -> int:
        """top-k: how many of ``n`` values are kept (at least one of a non-empty array)."""
        return min(n, max(1, math.ceil(self.fraction * n))) if n else 0


NONE: Final = Codec()


def parse_codec(spec: str) -> Codec:
    """``none``, ``fp16``, ``int8`` or ``topk:F`` (``0 < F <= 1``; ``topk`` alone is 0.01)."""
    text = (spec or "none").strip().lower()
    if text in ("none", "fp16", "int8"):
        return Codec(text)
    if text == "topk" or text.startswith("topk:"):
        raw = text.partition(":")[2] or "0.01"
        try:
            fraction = float(raw)
        except ValueError:
            fraction = math.nan
        if not 0 < fraction <= 1:
            raise CompressionError(f"topk:{raw}: the fraction kept must be a number in (0, 1],"
                                  " e.g. topk:0.01")
        return Codec("topk", fraction)
    raise CompressionError(f"unknown compression {spec!r}; use none, fp16, int8 or topk:F"
                           " (F the fraction of values kept, e.g. topk:0.01)")


def compressible(dtype: str) -> bool:
    """Whether arrays of ``dtype`` (a dtype string of the wire) are compressed."""
    return dtype in ("<f2", "<f4", "<f8")


@dataclass(frozen=True)
class Packed:
    """One array as it travels: ``data``, and for int8 its ``scale``, for top-k ``indices``."""

    data: np.ndarray
    scale: float | None = None
    indices: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return (self.data.nbytes + (4 if self.scale is not None else 0)
                + (self.indices.nbytes if self.indices is not None else 0))


def encode_array(codec: Codec, v: np.ndarray) -> Packed:
    """``v`` (a float array) compressed with ``codec``; raises :class:`CompressionError` for a
    value fp16 cannot hold or an array too large for int32 indices. Another array is kept."""
    if not compressible(v.dtype.str):
        return Packed(v)
    if codec.kind == "fp16":
        if v.size and float(np.max(np.abs(v))) > FP16_MAX:
            raise CompressionError(f"a delta value of {float(np.max(np.abs(v))):.3g} is beyond"
                                   f" float16's range ({FP16_MAX:g}); use int8 or none")
        return Packed(v.astype(np.float16))
    if codec.kind == "int8":
        top = float(np.max(np.abs(v))) if v.size else 0.0
        scale = top / 127.0
        if scale > MAX_SCALE:
            raise CompressionError(f"a delta value of {top:.3g} is beyond int8's scale range")
        if scale == 0.0 or not math.isfinite(scale):  # a NaN scale: the server refuses it
            return Packed(np.zeros(v.shape, np.int8), scale)
        q = np.multiply(v, v.dtype.type(1.0 / scale))  # in v's dtype: |q| <= 127 (+ rounding)
        np.rint(q, out=q)
        np.clip(q, -127, 127, out=q)
        return Packed(q.astype(np.int8), scale)
    if codec.kind == "topk":
        flat = v.reshape(-1)
        if flat.size > MAX_TOPK_SIZE:
            raise CompressionError(f"an array of {flat.size} values is too large for top-k")
        k = codec.k(flat.size)
        if k == flat.size:
            idx = np.arange(k, dtype=np.int32)
        else:
            idx = np.sort(np.argpartition(np.abs(flat), flat.size - k)[flat.size - k:])
            idx = idx.astype(np.int32)
        return Packed(flat[idx].astype(np.float32), indices=idx)
    return Packed(v)


def decode_array(codec: Codec, p: Packed, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """The float array of ``shape`` and ``dtype`` that ``p`` stands for (checked first:
    :func:`check_array`)."""
    if not compressible(dtype):
        return p.data
    if codec.kind == "int8":
        return np.multiply(p.data, np.dtype(dtype).type(p.scale or 0.0), dtype=dtype)
    if codec.kind == "topk":
        out = np.zeros(int(np.prod(shape, dtype=np.int64)), dtype=dtype)
        assert p.indices is not None
        out[p.indices] = p.data
        return out.reshape(shape)
    return p.data.astype(dtype)


def check_array(
    codec: Codec, p: Packed, shape: tuple[int, ...], dtype: str
) -> tuple[str, str] | None:
    """What is wrong with ``p`` as ``codec``'s form of an array of ``shape`` and ``dtype``, as
    (reason, detail), or ``None``. Reasons: ``shape``, ``dtype``, ``scale``, ``indices``,
    ``compression`` (a scale or indices where the codec has none)."""
    if not compressible(dtype):
        codec = NONE
    got = tuple(p.data.shape)
    if codec.kind != "int8" and p.scale is not None:
        return "compression", f"a scale, but {codec.spec} has none"
    if codec.kind != "topk" and p.indices is not None:
        return "compression", f"indices, but {codec.spec} has none"
    if codec.kind in ("fp16", "int8"):
        want = "<f2" if codec.kind == "fp16" else "|i1"
        if got != shape:
            return "shape", f"shape {got}, expected {shape}"
        if p.data.dtype.str != want:
            return "dtype", f"dtype {p.data.dtype.str}, {codec.spec} sends {want}"
        if codec.kind == "int8":
            s = p.scale
            if s is None:
                return "scale", "no scale"
            limit = min(MAX_SCALE, float(np.finfo(dtype).max) / 128)
            if not (isinstance(s, float) and math.isfinite(s) and 0 <= s <= limit):
                return "scale", f"scale {s!r} is not finite, non-negative and at most {limit:.3g}"
            if p.data.size and int(np.min(p.data)) < -127:
                return "compression", "int8 value -128 (levels are -127..127)"
        return None
    if codec.kind == "topk":
        n = int(np.prod(shape, dtype=np.int64))
        k = codec.k(n)
        idx = p.indices
        if idx is None:
            return "indices", "no indices"
        if p.data.dtype.str != "<f4":
            return "dtype", f"values of dtype {p.data.dtype.str}, top-k sends <f4"
        if idx.dtype.str != "<i4":
            return "indices", f"indices of dtype {idx.dtype.str}, top-k sends <i4"
        if got != (k,) or tuple(idx.shape) != (k,):
            return "indices", (f"{got[0] if len(got) == 1 else got} values and"
                               f" {tuple(idx.shape)} indices, {codec.spec} of {n} keeps {k}")
        if k and (int(idx[0]) < 0 or int(idx[-1]) >= n):
            return "indices", f"an index outside [0, {n})"
        if k > 1 and not bool(np.all(idx[1:] > idx[:-1])):
            return "indices", "indices are not strictly increasing"
        return None
    if got != shape:
        return "shape", f"shape {got}, expected {shape}"
    if p.data.dtype.str != dtype:
        return "dtype", f"dtype {p.data.dtype.str}, expected {dtype}"
    return None


def wire_nbytes(codec: Codec, shape: tuple[int, ...], dtype: str) -> int:
    """The bytes one array of ``shape`` and ``dtype`` takes on the wire with ``codec``."""
    n = int(np.prod(shape, dtype=np.int64))
    if not compressible(dtype):
        return n * np.dtype(dtype).itemsize
    if codec.kind == "fp16":
        return 2 * n
    if codec.kind == "int8":
        return n + 4
    if codec.kind == "topk":
        return 8 * codec.k(n)
    return n * np.dtype(dtype).itemsize


class ErrorFeedback:
    """A client's compression residuals, per model and array, kept in the process's memory.

    :meth:`compress` adds the residual of ``(model, name)`` to the delta, compresses the sum and
    keeps what the compression left out for next time. A residual whose array changed shape or
    dtype (another model under the same name) is dropped. The residuals live as long as the
    client process: a restarted client starts from none (it loses at most one round's
    compression error). Memory: one array of each compressed array's size per model.
    """

    def __init__(self) -> None:
        self._residual: dict[tuple[str, str], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._residual)

    def residual(self, model: str, name: str) -> np.ndarray | None:
        return self._residual.get((model, name))

    def compress(self, codec: Codec, model: str, name: str, delta: np.ndarray) -> Packed:
        """``delta`` (a float array the caller gives up: it may be written into) compressed,
        with this store's residual folded in when ``codec`` keeps error feedback."""
        if not codec.feedback:
            return encode_array(codec, delta)
        key = (model, name)
        r = self._residual.get(key)
        v = delta
        if r is not None and r.shape == delta.shape and r.dtype == delta.dtype:
            np.add(v, r, out=v)
        p = encode_array(codec, v)
        # what the server will not get: v minus exactly what it will decode
        np.subtract(v, decode_array(codec, p, v.shape, v.dtype.str), out=v)
        if all_finite(v):
            self._residual[key] = v
        else:  # a NaN or Inf delta (refused by the server) must not spoil later ones
            self._residual.pop(key, None)
        return p

    def clear(self) -> None:
        self._residual.clear()


def split(arrays: Mapping[str, np.ndarray], scales: Mapping[str, float],
          indices: Mapping[str, np.ndarray]) -> dict[str, Packed]:
    """A result's wire fields, as one :class:`Packed` per array name."""
    return {n: Packed(a, scales.get(n), indices.get(n)) for n, a in arrays.items()}


def check_result(codec: Codec, packed: Mapping[str, Packed], extra: set[str],
                 sent: Mapping[str, tuple[tuple[int, ...], str]]) -> tuple[str, str] | None:
    """The first problem of one model's compressed delta (:func:`split`; ``extra``: names of
    scales or indices without an array) against what was ``sent`` (name -> (shape, dtype)),
    as (reason, "name: detail"), or ``None``. The names must already match ``sent``."""
    if extra:
        return "compression", f"scales or indices for {sorted(extra)[:5]}, which it has no array of"
    for name, p in packed.items():
        shape, dtype = sent[name]
        problem = check_array(codec, p, shape, dtype)
        if problem is not None:
            return problem[0], f"{name}: {problem[1]}"
    return None


def decode_result(codec: Codec, packed: Mapping[str, Packed],
                  sent: Mapping[str, tuple[tuple[int, ...], str]]) -> dict[str, np.ndarray]:
    """One model's checked compressed delta as float arrays of the sent shapes and dtypes."""
    return {name: decode_array(codec, p, *sent[name]) for name, p in packed.items()}
