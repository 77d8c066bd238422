"""The wire: every message kind and dtype round-trips; every malformed input is rejected clearly."""

from __future__ import annotations

import struct
import typing
from pathlib import Path

import msgpack
import numpy as np
import pytest
from pydantic import BaseModel

from kcfed.errors import DecodeError, ProtocolError, ValidationError, VersionError
from kcfed.protocol import (
    ALLOWED_DTYPES,
    MESSAGE_TYPES,
    ErrorMsg,
    Hello,
    Keys,
    ModelResult,
    Reply,
    Status,
    Task,
    Welcome,
    decode,
    encode,
)
from kcfed.protocol.codec import MAGIC

ROOT = Path(__file__).resolve().parents[1]


def _arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for i, dt in enumerate(sorted(ALLOWED_DTYPES)):
        dtype = np.dtype(dt)
        if dtype.kind == "b":
            a = rng.integers(0, 2, size=(3, 2)).astype(dtype)
        elif dtype.kind in "iu":
            a = rng.integers(0, 100, size=(2, 3, 4)).astype(dtype)
        else:
            a = rng.standard_normal((5, 7)).astype(dtype)
        out[f"a{i}.{dt}"] = a
    out["scalar"] = np.array(3.5, dtype=np.float32)
    out["empty"] = np.zeros((0, 4), dtype=np.float32)
    out["fortran"] = np.asfortranarray(rng.standard_normal((4, 6)).astype(np.float32))
    return out


def _all_messages() -> list[BaseModel]:
    arrays = _arrays(np.random.default_rng(0))
    return [
        Hello(client_id="factory-1", properties={"n": 3, "x": 0.5, "ok": True, "s": "a"}),
        Welcome(client_id="factory-1", server_id="srv", server_round=4),
        Task(
            task_id="t-1",
            server_round=2,
            op="fit",
            models={"global": arrays, "P2": {"w": arrays["scalar"]}},
            config={"lr": 0.01, "local_epochs": 2, "name": "x", "flag": False},
            timeout_s=30.0,
        ),
        Task(task_id="t-2", server_round=0, op="get_parameters", timeout_s=5),
        Task(task_id="t-4", server_round=3, op="fit", timeout_s=5, compress="topk:0.01",
             models={"global": {"w": arrays["scalar"]}}),
        Reply(
            task_id="t-1",
            server_round=2,
            client_id="factory-1",
            op="fit",
            results={
                "global": ModelResult(
                    num_examples=40, metrics={"acc": 0.9}, arrays=arrays, arrays_kind="delta"
                )
            },
        ),
        Reply(
            task_id="t-4",
            server_round=3,
            client_id="factory-1",
            op="fit",
            results={
                "global": ModelResult(
                    num_examples=4, arrays={"w": np.arange(3, dtype=np.int8),
                                            "v": np.ones(2, np.float32)}, arrays_kind="delta",
                    compression="int8", scales={"w": 0.25},
                    indices={"v": np.array([0, 9], np.int32)},
                )
            },
        ),
        Reply(
            task_id="t-3",
            server_round=2,
            client_id="f",
            op="evaluate",
            status="error",
            error="boom",
        ),
        ErrorMsg(client_id="f", task_id="t", code="decode", message="bad"),
        Status(server_id="s", state="running", server_round=3, num_rounds=10, num_clients=2),
    ]


def _equal(a: typing.Any, b: typing.Any) -> bool:
    if isinstance(a, np.ndarray):
        return (
            isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == np.ascontiguousarray(b).tobytes()
        )
    if isinstance(a, BaseModel):
        return type(a) is type(b) and all(
            _equal(getattr(a, f), getattr(b, f)) for f in type(a).model_fields
        )
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("msg", _all_messages(), ids=lambda m: m.kind)
def test_round_trip_every_kind(msg: BaseModel) -> None:
    out = decode(bytes(encode(msg)))
    assert _equal(msg, out)


def test_every_dtype_round_trips_bit_for_bit() -> None:
    arrays = _arrays(np.random.default_rng(1))
    arrays["nan"] = np.array([np.nan, np.inf, -np.inf, 1.0], dtype=np.float32)
    msg = Task(task_id="t", server_round=1, op="fit", models={"m": arrays}, timeout_s=1)
    got = decode(bytes(encode(msg))).models["m"]
    assert set(got) == set(arrays)
    for k, a in arrays.items():
        assert got[k].dtype == a.dtype and got[k].shape == a.shape
        assert got[k].tobytes() == np.ascontiguousarray(a).tobytes()


def test_decoded_arrays_are_zero_copy_read_only_views() -> None:
    a = np.arange(1000, dtype=np.float32)
    frame = bytes(encode(Task(task_id="t", server_round=1, op="fit", models={"m": {"a": a}},
                              timeout_s=1)))
    got = decode(frame).models["m"]["a"]
    assert not got.flags.writeable
    assert got.base is not None  # a view of the received buffer, not a copy
    assert np.shares_memory(got, np.frombuffer(frame, dtype=np.uint8))


def _frame(head: typing.Any, tail: bytes = b"") -> bytes:
    packed = msgpack.packb(head, use_bin_type=True)
    buf = MAGIC + struct.pack("<I", len(packed)) + packed
    if not tail:
        return buf
    return buf + b"\0" * ((-len(buf)) % 64) + tail


def _array_ext(dtype: str, shape: list[int], off: int, nbytes: int) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([dtype, shape, off, nbytes]))


def _task_head(**over: typing.Any) -> dict[str, typing.Any]:
    head = Task(task_id="t", server_round=1, op="fit", timeout_s=1).model_dump()
    head.update(over)
    return head


@pytest.mark.parametrize(
    ("data", "error", "reason"),
    [
        (b"", DecodeError, "not_msgpack"),
        (b"\x00\x01random bytes that are not a frame", DecodeError, "not_msgpack"),
        (MAGIC + struct.pack("<I", 999) + b"\x81", DecodeError, "not_msgpack"),
        (MAGIC + struct.pack("<I", 2) + b"\xc1\xc1", DecodeError, "not_msgpack"),
        (_frame([1, 2, 3]), DecodeError, "not_msgpack"),
        (_frame({"kind": "bogus", "protocol": 1}), ValidationError, "unknown_kind"),
        (_frame({"protocol": 1}), ValidationError, "unknown_kind"),
        (_frame({**_task_head(), "protocol": 7}), VersionError, "version"),  # an older peer
        (_frame({**_task_head(), "protocol": 9}), VersionError, "version"),
        (_frame({k: v for k, v in _task_head().items() if k != "protocol"}), VersionError,
         "version"),
        (_frame({**_task_head(), "extra_field": 1}), ValidationError, "invalid_fields"),
        (_frame({k: v for k, v in _task_head().items() if k != "task_id"}), ValidationError,
         "invalid_fields"),
        (_frame(_task_head(op="train")), ValidationError, "invalid_fields"),
        (_frame(_task_head(models={"m": {"a": _array_ext("|O", [1], 0, 8)}}), b"\0" * 64),
         DecodeError, "dtype"),
        (_frame(_task_head(models={"m": {"a": _array_ext(">f4", [2], 0, 8)}}), b"\0" * 64),
         DecodeError, "dtype"),
        (_frame(_task_head(models={"m": {"a": _array_ext("<f4", [3], 0, 8)}}), b"\0" * 64),
         DecodeError, "length_mismatch"),
        (_frame(_task_head(models={"m": {"a": _array_ext("<f4", [64], 0, 256)}}), b"\0" * 64),
         DecodeError, "length_mismatch"),
        (_frame(_task_head(models={"m": {"a": _array_ext("<f4", [-1], 0, 4)}}), b"\0" * 64),
         DecodeError, "bad_array"),
        (_frame(_task_head(models={"m": {"a": msgpack.ExtType(7, b"x")}})), DecodeError,
         "bad_array"),
        (_frame(_task_head(models={"m": {"a": [1.0, 2.0]}})), ValidationError, "invalid_fields"),
        (_frame(_task_head(config={"x": [1, 2]})), ValidationError, "invalid_fields"),
        (_frame(Hello(client_id="ok").model_dump() | {"client_id": "a/b"}), ValidationError,
         "invalid_fields"),
        (_frame(Hello(client_id="ok").model_dump() | {"client_id": "*"}), ValidationError,
         "invalid_fields"),
    ],
)
def test_rejections(data: bytes, error: type[ProtocolError], reason: str) -> None:
    with pytest.raises(error) as info:
        decode(data)
    assert info.value.reason == reason
    assert str(info.value)  # a clear message, never empty


def test_truncated_frames_are_rejected_never_crash() -> None:
    frame = bytes(encode(_all_messages()[2]))
    for cut in range(0, len(frame), max(1, len(frame) // 200)):
        with pytest.raises(ProtocolError):
            decode(frame[:cut])


def test_trailing_bytes_are_rejected() -> None:
    frame = bytes(encode(_all_messages()[2]))
    with pytest.raises(DecodeError) as info:
        decode(frame + b"\0")
    assert info.value.reason == "length_mismatch"


def test_size_limit() -> None:
    frame = bytes(encode(Task(task_id="t", server_round=1, op="fit",
                              models={"m": {"a": np.zeros(1000, np.float32)}}, timeout_s=1)))
    assert decode(frame, max_bytes=len(frame))
    with pytest.raises(DecodeError) as info:
        decode(frame, max_bytes=len(frame) - 1)
    assert info.value.reason == "too_large"


def test_encode_refuses_object_arrays_and_models_refuse_them_too() -> None:
    with pytest.raises(ValueError):
        Task(task_id="t", server_round=1, op="fit",
             models={"m": {"a": np.array([object()])}}, timeout_s=1)
    with pytest.raises(ValueError):
        Task(task_id="t", server_round=1, op="fit", models={"m": {"a": [1, 2]}}, timeout_s=1)


def test_messages_are_frozen_and_forbid_extra_fields() -> None:
    h = Hello(client_id="a")
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen-instance error
        h.client_id = "b"  # type: ignore[misc]
    with pytest.raises(Exception):  # noqa: B017
        Hello(client_id="a", samples=[1, 2])  # type: ignore[call-arg]


def _array_fields(model: type[BaseModel], path: str = "") -> set[str]:
    """Dotted paths of every field that can hold numpy arrays, recursively."""
    found: set[str] = set()
    for name, field in model.model_fields.items():
        text = repr(field.annotation) + repr(field.metadata)
        if "_check_array" in text or "NDArray" in text:
            found.add(f"{path}{name}")
        for arg in typing.get_args(field.annotation) or (field.annotation,):
            for sub in typing.get_args(arg) or (arg,):
                if isinstance(sub, type) and issubclass(sub, BaseModel):
                    found |= _array_fields(sub, f"{path}{name}.")
    return found


def test_the_wire_has_no_place_for_recordings() -> None:
    # Exactly these kinds exist...
    assert set(MESSAGE_TYPES) == {"hello", "welcome", "task", "reply", "error", "status",
                                  "secagg_keyring", "secagg_shares", "secagg_forward",
                                  "secagg_masked", "secagg_unmask", "secagg_reveal"}
    # ...arrays can only travel as a task's models or a reply's model results...
    holders = set()
    for cls in MESSAGE_TYPES.values():
        holders |= {f"{cls.__name__}.{p}" for p in _array_fields(cls)}
    # (a secure aggregation's masked vector: uniformly random without the other clients' masks)
    assert holders == {"Task.models", "Reply.results.arrays", "Reply.results.indices",
                       "SecAggMasked.masked"}
    # ...and no field is named for raw data.
    banned = {"data", "recording", "recordings", "samples", "runs", "signal", "x", "images"}
    for cls in [*MESSAGE_TYPES.values(), ModelResult]:
        assert not banned & set(cls.model_fields), cls.__name__


def test_keys_layout_and_client_ids() -> None:
    k = Keys("fed1")
    assert k.task("c1") == "kcfed/fed1/task/c1"
    assert k.reply("c1") == "kcfed/fed1/reply/c1"
    assert k.alive("c1") == "kcfed/fed1/alive/c1"
    assert k.client_of("kcfed/fed1/reply/c1") == "c1"
    assert k.client_of("kcfed/other/reply/c1") is None
    assert k.client_of("kcfed/fed1/reply/c1/x") is None
    with pytest.raises(ValueError):
        Keys("a/b")


def test_encode_reserved_gives_the_bytes_of_encode_once_its_views_are_filled() -> None:
    from kcfed.protocol.codec import encode_reserved

    rng = np.random.default_rng(3)
    arrays = {"a": rng.standard_normal((13, 7)).astype(np.float32), "z": np.zeros(0, np.int8),
              "b": rng.integers(0, 9, 65).astype(np.uint8), "s": np.asarray(2.5, np.float64),
              "t": np.zeros((0,), np.float32)}
    msg = Task(task_id="t", server_round=3, op="fit", models={"m": arrays}, timeout_s=9)
    stand_ins = {k: np.full(v.shape, 7, v.dtype) for k, v in arrays.items()}  # values unused
    frame, views = encode_reserved(msg.model_copy(update={"models": {"m": stand_ins}}))
    assert isinstance(frame, bytearray) and set(views) == {id(v) for v in stand_ins.values()}
    for k, v in stand_ins.items():
        views[id(v)][...] = arrays[k]
    assert bytes(frame) == encode(msg)
    same = np.ones(3, np.float32)
    with pytest.raises(ValueError, match="its own object"):
        encode_reserved(msg.model_copy(update={"models": {"m": {"x": same, "y": same}}}))


def test_encode_parts_cover_the_frame_of_encode_bit_for_bit() -> None:
    from kcfed.buffers import empty_backed
    from kcfed.protocol.codec import encode_parts

    rng = np.random.default_rng(8)
    backed = empty_backed((33, 5), np.float32)
    backed[...] = rng.standard_normal((33, 5))
    arrays = {"backed": backed, "plain": rng.standard_normal(77).astype(np.float64),
              "z": np.zeros(0, np.int8), "s": np.asarray(3, np.int64),
              "strided": rng.standard_normal((6, 8)).astype(np.float32)[:, ::2],
              "view": backed[1:], "end": np.zeros((0, 3), np.float32)}
    msg = Task(task_id="t", server_round=1, op="fit", models={"m": arrays}, timeout_s=5)
    size, parts = encode_parts(msg)
    want = encode(msg)
    assert size == len(want)
    buf, pos = bytearray(size), 0
    for off, chunk in parts:
        assert off >= pos  # in order, never overlapping
        data = chunk if isinstance(chunk, (bytes, bytearray)) else chunk.tobytes()
        buf[off : off + len(data)] = data
        pos = off + len(data)
    assert bytes(buf) == want
    # the backed array is handed over as its own bytearray, the others are not
    assert any(c is backed.base.base.obj for _, c in parts)
    assert not any(isinstance(c, bytearray) and len(c) == arrays["view"].nbytes for _, c in parts)
    assert empty_backed((0, 4), np.float32).shape == (0, 4)


def test_shared_memory_message_gives_the_frame_of_encode() -> None:
    from kcfed.buffers import empty_backed
    from kcfed.protocol.shm import Prepared, ShmPayloads

    big = empty_backed((600_000,), np.float32)
    big[...] = np.arange(big.size, dtype=np.float32)
    msg = Task(task_id="t", server_round=2, op="fit", timeout_s=5,
               models={"m": {"w": big, "b": np.ones(9, np.float16)}})
    shm = ShmPayloads()
    payload = Prepared(msg, shm, None).payload()
    if shm.enabled and shm.used:
        assert payload.to_bytes() == encode(msg)
    else:  # no shared memory on this machine: the plain frame
        assert payload == encode(msg)
    small = Task(task_id="t", server_round=2, op="fit", timeout_s=5,
                 models={"m": {"b": np.ones(9, np.float16)}})
    assert Prepared(small, ShmPayloads(), None).payload() == encode(small)  # small: plain
    assert Prepared(msg, ShmPayloads(False), None).payload() == encode(msg)
