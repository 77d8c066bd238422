"""The wire messages of secure aggregation (kcfed.protocol.secagg_messages, kinds of the main
union): a whole aggregation with every message encoded and decoded, round trips, and the refusal
of bad frames."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from kcfed.errors import ValidationError, VersionError
from kcfed.privacy import secagg as sa
from kcfed.privacy import secagg_crypto as sc
from kcfed.protocol.codec import decode, encode
from kcfed.protocol.messages import MESSAGE_TYPES, ModelResult, Reply, Task
from kcfed.protocol.secagg_messages import (
    KEY_BYTES,
    SEALED_SHARE_BYTES,
    SECAGG_MESSAGE_TYPES,
    SHARE_BYTES,
    SecAggForward,
    SecAggKeyRing,
    SecAggKeys,
    SecAggMasked,
    SecAggReveal,
    SecAggSettings,
    SecAggShares,
    SecAggUnmask,
)

IDS = [f"c{i}" for i in range(6)]
SHAPES = (("w", (40, 25)), ("b", (25,)))
S = "fed/round-1/cluster-0"


def wire(msg):
    """``msg`` through the codec, as the engine would carry it."""
    out = decode(encode(msg))
    assert out.kind == msg.kind
    return out


def fields(msg, cls) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in msg.model_dump().items() if k in names}


def test_sizes_are_the_state_machines() -> None:
    assert KEY_BYTES == sc.KEY_BYTES
    assert SHARE_BYTES == sc.SHARE_BYTES
    assert SEALED_SHARE_BYTES == sa.SEALED_SHARE_BYTES


def test_a_whole_aggregation_over_the_codec_gives_the_sum() -> None:
    settings = SecAggSettings(session=S, threshold=3, clip=0.5, bits=16, mod_bits=32)
    task = wire(Task(task_id="t", server_round=1, op="fit", timeout_s=9, secagg=settings))
    got = task.secagg
    assert got == settings
    cfg = sa.SecAggConfig(shapes=SHAPES, **{
        k: v for k, v in got.model_dump().items()
        if k in {f.name for f in dataclasses.fields(sa.SecAggConfig)}})
    assert cfg == sa.SecAggConfig(S, SHAPES, 3, 0.5, 16, 32)
    rng = np.random.default_rng(0)
    data = {u: {n: rng.normal(0, 0.1, s).astype(np.float32) for n, s in SHAPES} for u in IDS}
    server = sa.SecAggServer(cfg, IDS)
    clients = {u: sa.SecAggClient(u, cfg) for u in IDS}
    for c in clients.values():
        a = c.advertise()
        keys = SecAggKeys(**{k: v for k, v in dataclasses.asdict(a).items() if k != "client_id"})
        reply = wire(Reply(task_id="t", server_round=1, client_id=a.client_id, op="fit",
                           results={"m": ModelResult(num_examples=3)}, secagg_keys=keys))
        assert reply.secagg_keys is not None
        server.receive_keys(sa.AdvertiseKeys(client_id=reply.client_id,
                                             **reply.secagg_keys.model_dump()))
    for u, ring in server.key_rings().items():
        m = wire(SecAggKeyRing(client_id=u, session=S, members=ring.members, keys=ring.keys))
        out = clients[u].share_keys(sa.KeyRing(**fields(m, sa.KeyRing)))
        m2 = wire(SecAggShares(session=S, client_id=u, shares=out.shares))
        server.receive_shares(sa.EncryptedShares(**fields(m2, sa.EncryptedShares)))
    dropped = IDS[-1]
    for u, fw in server.forwarded_shares().items():
        m = wire(SecAggForward(client_id=u, session=S, shares=fw.shares, scale=0.25))
        out = clients[u].masked_input(sa.ForwardedShares(**fields(m, sa.ForwardedShares)), data[u])
        if u == dropped:
            continue
        m2 = wire(SecAggMasked(session=S, client_id=u, masked=out.masked,
                               complaints=out.complaints))
        assert not m2.masked.flags.writeable  # a read-only view of the frame, as decoded
        server.receive_masked(sa.MaskedInput(**fields(m2, sa.MaskedInput)))
    for u, req in server.unmask_requests().items():
        m = wire(SecAggUnmask(client_id=u, session=S, alive=req.alive, dropped=req.dropped))
        out = clients[u].unmask(sa.UnmaskRequest(**fields(m, sa.UnmaskRequest)))
        m2 = wire(SecAggReveal(session=S, client_id=u, self_mask_shares=out.self_mask_shares,
                               mask_key_shares=out.mask_key_shares))
        server.receive_unmask(sa.UnmaskShares(**fields(m2, sa.UnmaskShares)))
    result = server.finish()
    survivors = IDS[:-1]
    for n, _ in SHAPES:
        plain = sum(data[u][n].astype(np.float64) for u in survivors)
        assert np.abs(result.arrays[n] - plain).max() <= cfg.error_bound(len(survivors))


def _key(i: int) -> bytes:
    return bytes([i]) * KEY_BYTES


GOOD = {
    "ring": SecAggKeyRing(client_id="c1", session=S, members=("c1", "c2"),
                          keys={"c2": (_key(4), _key(5))}),
    "masked": SecAggMasked(client_id="c1", session=S, masked=np.arange(7, dtype="<u8"),
                           complaints=("c2",)),
    "reveal": SecAggReveal(client_id="c1", session=S, self_mask_shares={"c2": bytes(66)},
                           mask_key_shares={}),
}


@pytest.mark.parametrize("name", sorted(GOOD))
def test_round_trips(name) -> None:
    msg = GOOD[name]
    out = decode(encode(msg))
    if name == "masked":
        np.testing.assert_array_equal(out.masked, msg.masked)
        assert out.model_copy(update={"masked": msg.masked}).complaints == msg.complaints
    else:
        assert out == msg


def _frame(msg, **change) -> bytes:
    """``msg``'s frame with fields of the head changed (arrays kept)."""
    frame = encode(msg)
    head_len = int.from_bytes(frame[4:8], "little")
    head = msgpack.unpackb(frame[8:8 + head_len], raw=False, use_list=True)
    head.update(change)
    new = msgpack.packb(head, use_bin_type=True)
    assert len(new) == head_len or not isinstance(msg, SecAggMasked)
    return frame[:4] + len(new).to_bytes(4, "little") + new + frame[8 + head_len:]


@pytest.mark.parametrize(("name", "change", "where"), [
    ("ring", {"client_id": "a/b"}, "client_id"),
    ("ring", {"extra": 1}, "extra"),
    ("ring", {"session": ""}, "session"),
    ("ring", {"members": ["c1", "c1"]}, "repeat"),
    ("ring", {"keys": {"c2": [b"x" * 32]}}, "keys"),
    ("reveal", {"self_mask_shares": {"c2": bytes(65)}}, "self_mask_shares"),
    ("reveal", {"mask_key_shares": {"c*": bytes(66)}}, "mask_key_shares"),
])
def test_bad_fields_are_refused(name, change, where) -> None:
    with pytest.raises(ValidationError, match=where) as e:
        decode(_frame(GOOD[name], **change))
    assert e.value.reason == "invalid_fields"


@pytest.mark.parametrize("masked", [np.arange(6, dtype="<f4"), np.zeros((2, 3), "<u4"),
                                    np.arange(4, dtype="<i8")])
def test_a_masked_vector_of_another_kind_is_refused(masked) -> None:
    msg = SecAggMasked.model_construct(kind="secagg_masked", protocol=8, client_id="c1",
                                       session=S, masked=masked, complaints=())
    with pytest.raises(ValidationError, match="masked") as e:
        decode(encode(msg))
    assert e.value.reason == "invalid_fields"


def test_keys_are_checked() -> None:
    good = dict(enc_key=_key(1), mask_key=_key(2), self_mask_commit=_key(3))
    SecAggKeys(**good)
    for bad in ({"enc_key": b"short"}, {"mask_key": "a" * 32}, {"extra": 1}):
        with pytest.raises(ValueError):
            SecAggKeys.model_validate({**good, **bad})


def test_kinds_are_in_the_main_union_and_versions_are_checked() -> None:
    assert set(SECAGG_MESSAGE_TYPES) <= set(MESSAGE_TYPES)
    with pytest.raises(VersionError):
        decode(_frame(GOOD["ring"], protocol=7))
    assert set(SECAGG_MESSAGE_TYPES) == {c.model_fields["kind"].default
                                         for c in SECAGG_MESSAGE_TYPES.values()}


def test_settings_are_checked() -> None:
    good = dict(session=S, threshold=3, clip=1.0, bits=16, mod_bits=32)
    SecAggSettings(**good)
    for bad in ({"session": ""}, {"clip": float("nan")}, {"threshold": 1}, {"bits": 0},
                {"mod_bits": 65}, {"neighbours": 1}):
        with pytest.raises(ValueError):
            SecAggSettings(**{**good, **bad})
