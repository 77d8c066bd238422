"""Secure aggregation (kcfed.privacy.secagg), no network: the state machines driven in-process.

8 clients with deltas of a small CNN's shapes (about 10^5 float32 in all); the server's sum is
checked against the plain sum of the quantised deltas (exactly) and of the float deltas (within
the stated bound), with dropouts at each stage, too many dropouts, malicious clients and a
curious server.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from kcfed.privacy import secagg_crypto as sc
from kcfed.privacy.secagg import (
    SEALED_SHARE_BYTES,
    EncryptedShares,
    MaskedInput,
    SecAggClient,
    SecAggConfig,
    SecAggError,
    SecAggMessageError,
    SecAggServer,
    UnmaskRequest,
    UnmaskShares,
    default_threshold,
)
from kcfed.privacy.secagg_quant import (
    check_capacity,
    dequantise_sum,
    error_bound,
    quantise,
    step,
)

SHAPES = (("conv.weight", (32, 12, 50)), ("conv.bias", (32,)), ("fc.weight", (10, 8100)),
          ("fc.bias", (10,)))
IDS = [f"factory{i}" for i in range(8)]


def config(threshold: int = 4, **kw) -> SecAggConfig:
    return SecAggConfig(session="fed/round-3/cluster-1", shapes=SHAPES, threshold=threshold, **kw)


def deltas(seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return {u: {n: (rng.normal(0, 0.02, s) + 0.01 * i).astype(np.float32) for n, s in SHAPES}
            for i, u in enumerate(IDS)}


def flat(arrays: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(arrays[n], np.float64).reshape(-1) for n, _ in SHAPES])


class Run:
    """One aggregation; ``drop[s]``: clients silent from stage ``s`` on (0-3)."""

    def __init__(self, cfg: SecAggConfig, data, drop=None, ids=IDS) -> None:
        self.cfg, self.data = cfg, data
        self.drop = {s: set((drop or {}).get(s, ())) for s in range(4)}
        self.server = SecAggServer(cfg, ids)
        self.clients = {u: SecAggClient(u, cfg) for u in ids}
        self.seen: list[MaskedInput] = []
        self.requests: list[UnmaskRequest] = []

    def gone(self, u: str, stage: int) -> bool:
        return any(u in self.drop[s] for s in range(stage + 1))

    def stage0(self) -> None:
        for u, c in self.clients.items():
            if not self.gone(u, 0):
                self.server.receive_keys(c.advertise())
        self.rings = self.server.key_rings()

    def stage1(self) -> None:
        self.sent = {u: self.clients[u].share_keys(r) for u, r in self.rings.items()}
        for u, m in self.sent.items():
            if not self.gone(u, 1):
                self.server.receive_shares(m)
        self.fwd = self.server.forwarded_shares()

    def stage2(self) -> None:
        for u, f in self.fwd.items():
            m = self.clients[u].masked_input(f, self.data[u])
            if not self.gone(u, 2):
                self.seen.append(m)
                self.server.receive_masked(m)
        self.unmask = self.server.unmask_requests()

    def stage3(self):
        for u, r in self.unmask.items():
            self.requests.append(r)
            a = self.clients[u].unmask(r)
            if not self.gone(u, 3):
                self.server.receive_unmask(a)
        return self.server.finish()

    def all(self):
        self.stage0()
        self.stage1()
        self.stage2()
        return self.stage3()


def check_sum(cfg: SecAggConfig, data, result, survivors) -> None:
    assert set(result.clients) == set(survivors)
    q = sum(quantise(flat(data[u]), cfg.clip, cfg.bits).astype(np.int64) for u in survivors)
    np.testing.assert_array_equal(result.int_sum.astype(np.int64), q)
    plain = sum(np.clip(flat(data[u]), -cfg.clip, cfg.clip) for u in survivors)
    got = np.concatenate([result.arrays[n].reshape(-1) for n, _ in SHAPES])
    err = np.abs(got - plain).max()
    assert err <= cfg.error_bound(len(survivors))
    assert err > 0  # 20 bits cannot hold these floats exactly: the bound is what is checked
    for n, s in SHAPES:
        assert result.arrays[n].shape == s


def check_never_both(run: Run) -> None:
    for r in run.requests:
        assert not set(r.alive) & set(r.dropped)
    alive = {u for r in run.requests for u in r.alive}
    dropped = {u for r in run.requests for u in r.dropped}
    assert not alive & dropped
    assert {u for u, k in run.server.revealed.items() if k == "self_mask_shares"} == alive
    assert {u for u, k in run.server.revealed.items() if k == "mask_key_shares"} == dropped


# ----------------------------------------------------------------------------- quantisation


@pytest.mark.parametrize("stochastic", [False, True])
def test_quantised_sum_is_within_the_bound_and_the_bound_is_tight(stochastic) -> None:
    rng = np.random.default_rng(1)
    clip, bits, n = 0.5, 8, 8
    xs = [rng.uniform(-0.7, 0.7, 20000) for _ in range(n)]  # some beyond the clip
    total = sum(quantise(x, clip, bits, stochastic=stochastic, rng=rng) for x in xs)
    err = np.abs(dequantise_sum(total, n, clip, bits) - sum(np.clip(x, -clip, clip) for x in xs))
    bound = error_bound(n, clip, bits, stochastic=stochastic)
    assert err.max() <= bound
    assert bound == pytest.approx(n * step(clip, bits) * (1 if stochastic else 0.5))
    one = np.abs(dequantise_sum(quantise(xs[0], clip, bits), 1, clip, bits)
                 - np.clip(xs[0], -clip, clip))
    assert one.max() > 0.9 * error_bound(1, clip, bits)  # a single value gets near the bound


def test_stochastic_rounding_is_unbiased_and_nearest_is_not() -> None:
    x = np.full(200000, 0.3 * step(1.0, 4) - 1.0)  # 0.3 of a step above the lowest level
    rng = np.random.default_rng(2)
    assert dequantise_sum(quantise(x, 1.0, 4), 1, 1.0, 4).mean() == pytest.approx(-1.0)
    mean = dequantise_sum(quantise(x, 1.0, 4, stochastic=True, rng=rng), 1, 1.0, 4).mean()
    assert mean == pytest.approx(x[0], abs=0.01 * step(1.0, 4))


def test_capacity_and_arguments_are_checked() -> None:
    check_capacity(4096, 20, 32)
    with pytest.raises(ValueError, match="overflows 32-bit"):
        check_capacity(4097, 20, 32)
    with pytest.raises(ValueError, match="clip"):
        quantise(np.zeros(3), 0.0, 8)
    with pytest.raises(ValueError, match="even"):
        config(neighbours=3)
    with pytest.raises(ValueError, match="holders"):
        config(threshold=6, neighbours=4)
    with pytest.raises(ValueError, match="below mod_bits"):
        config(bits=32)
    with pytest.raises(SecAggError, match="overflows"):
        SecAggServer(config(bits=30), IDS)
    assert default_threshold(8) == 5 and default_threshold(100, 10) == 6


# ------------------------------------------------------------------------------- crypto


def test_shamir_any_t_shares_rebuild_the_secret_and_fewer_do_not() -> None:
    secret = bytes(range(32))
    xs = [1, 2, 3, 5, 8, 13]
    shares = list(zip(xs, sc.split(secret, 4, xs), strict=True))
    for subset in itertools.combinations(shares, 4):
        assert sc.combine(list(subset), 4) == secret
    with pytest.raises(ValueError, match="4 needed"):
        sc.combine(shares[:3], 4)
    # three shares fit a polynomial of degree 3 through any fourth point at x=0
    wrong = [(x, y) for x, y in shares[:3]] + [(xs[3], bytes(sc.SHARE_BYTES))]
    with pytest.raises(ValueError):
        assert sc.combine(wrong, 4) != secret


def test_agreed_keys_match_and_sealed_shares_authenticate() -> None:
    a_sk, a_pk = sc.new_keypair()
    b_sk, b_pk = sc.new_keypair()
    k = sc.agree(a_sk, b_pk, b"share", b"ctx")
    assert k == sc.agree(b_sk, a_pk, b"share", b"ctx") != sc.agree(b_sk, a_pk, b"share", b"ctx2")
    box = sc.seal(k, b"hello", b"aad")
    assert sc.open_sealed(k, box, b"aad") == b"hello"
    with pytest.raises(ValueError, match="authenticate"):
        sc.open_sealed(k, box, b"other aad")
    with pytest.raises(ValueError):
        sc.agree(a_sk, bytes(32), b"share", b"ctx")  # a low-order point


def test_mask_streams_are_deterministic_and_uniform() -> None:
    m = sc.mask_stream(b"s" * 32, 100000, np.dtype("<u4"))
    assert np.array_equal(m, sc.mask_stream(b"s" * 32, 100000, np.dtype("<u4")))
    assert not np.array_equal(m, sc.mask_stream(b"t" * 32, 100000, np.dtype("<u4")))
    assert abs(m.astype(np.float64).mean() / 2**32 - 0.5) < 0.01


def test_neighbour_graphs() -> None:
    full = sc.neighbour_graph(IDS, None, b"seed")
    assert all(full[u] == set(IDS) - {u} for u in IDS)
    g = sc.neighbour_graph(IDS, 4, b"seed")
    assert all(len(g[u]) == 4 and u not in g[u] for u in IDS)
    assert all(u in g[v] for u in IDS for v in g[u])  # symmetric
    assert g == sc.neighbour_graph(list(reversed(IDS)), 4, b"seed")
    assert g != sc.neighbour_graph(IDS, 4, b"other seed")


# ------------------------------------------------------------------------- the protocol


def test_the_sum_equals_the_plain_sum_and_no_masked_vector_correlates_with_its_delta() -> None:
    cfg, data = config(), deltas()
    run = Run(cfg, data)
    result = run.all()
    check_sum(cfg, data, result, IDS)
    check_never_both(run)
    assert result.dropped == () and result.rejected == {}
    assert len(run.seen) == 8 and cfg.length > 100000
    for m in run.seen:  # what a spy on the server's traffic sees
        corr = np.corrcoef(m.masked.astype(np.float64), flat(data[m.client_id]))[0, 1]
        assert abs(corr) < 0.05
        assert m.masked.dtype == np.dtype("<u4")


def test_two_clients_dropping_after_the_masked_input_are_recovered_from_shares() -> None:
    cfg, data = config(), deltas(1)
    run = Run(cfg, data, drop={2: IDS[2:4]})  # shared keys, never sent a masked input
    result = run.all()
    survivors = [u for u in IDS if u not in IDS[2:4]]
    check_sum(cfg, data, result, survivors)
    assert set(run.requests[0].dropped) == set(IDS[2:4])
    check_never_both(run)


def test_two_dropping_after_key_advertising_and_two_after_sharing() -> None:
    cfg, data = config(), deltas(2)
    run = Run(cfg, data, drop={1: IDS[:2], 2: IDS[5:7]})
    result = run.all()
    check_sum(cfg, data, result, [IDS[2], IDS[3], IDS[4], IDS[7]])
    assert set(result.dropped) == set(IDS[:2] + IDS[5:7])
    assert set(run.requests[0].dropped) == set(IDS[5:7])  # the first two masked with nobody
    check_never_both(run)
    only_stage1 = Run(cfg, data, drop={1: IDS[:2]})
    check_sum(cfg, data, only_stage1.all(), IDS[2:])
    assert only_stage1.requests[0].dropped == ()


def test_a_dropout_during_unmask_is_covered_by_the_other_holders() -> None:
    cfg, data = config(), deltas(3)
    run = Run(cfg, data, drop={3: IDS[:1]})  # its masked input counts; its shares are missing
    check_sum(cfg, data, run.all(), IDS)


@pytest.mark.parametrize("stage", [0, 1, 2, 3])
def test_too_many_dropouts_fail_the_round_with_a_reason_and_no_sum(stage) -> None:
    cfg, data = config(threshold=5), deltas(4)
    run = Run(cfg, data, drop={stage: IDS[:4]})
    with pytest.raises(SecAggError, match="fewer than the threshold 5; no sum revealed") as e:
        run.all()
    assert "\n" not in str(e.value)
    with pytest.raises(SecAggError):
        run.server.finish()  # a failed aggregation stays failed


def test_secagg_plus_graph_gives_the_same_sum_with_dropouts() -> None:
    cfg, data = config(threshold=3, neighbours=4), deltas(5)
    run = Run(cfg, data, drop={2: IDS[6:]})
    result = run.all()
    check_sum(cfg, data, result, IDS[:6])
    assert all(len(m.shares) == 4 for m in run.sent.values())
    assert all(len(r.keys) == 4 for r in run.rings.values())
    check_never_both(run)


# -------------------------------------------------------------------- malicious clients


def test_a_wrongly_sized_share_message_is_refused_by_name_and_the_round_goes_on() -> None:
    cfg, data = config(), deltas(6)
    run = Run(cfg, data)
    run.stage0()
    evil = IDS[0]
    for u, r in run.rings.items():
        m = run.clients[u].share_keys(r)
        if u == evil:
            m = EncryptedShares(u, {v: c[:-1] for v, c in m.shares.items()})
            with pytest.raises(SecAggMessageError, match=f"'{evil}' refused \\(size\\)") as e:
                run.server.receive_shares(m)
            assert e.value.sender == evil and e.value.reason == "size"
            continue
        run.server.receive_shares(m)
    with pytest.raises(SecAggMessageError) as dup:
        run.server.receive_shares(m)
    assert dup.value.reason == "duplicate" and dup.value.sender == IDS[-1]
    run.fwd = run.server.forwarded_shares()
    run.stage2()
    result = run.stage3()
    check_sum(cfg, data, result, IDS[1:])
    assert result.rejected == {evil: "size"}


def test_undecryptable_shares_are_complained_about_and_their_sender_left_out() -> None:
    cfg, data = config(), deltas(7)
    run = Run(cfg, data)
    run.stage0()
    evil = IDS[3]
    run.sent = {u: run.clients[u].share_keys(r) for u, r in run.rings.items()}
    run.sent[evil] = EncryptedShares(evil, {v: bytes(SEALED_SHARE_BYTES)
                                            for v in run.sent[evil].shares})
    for m in run.sent.values():
        run.server.receive_shares(m)
    run.fwd = run.server.forwarded_shares()
    run.stage2()
    assert all(m.complaints == (evil,) for m in run.seen if m.client_id != evil)
    result = run.stage3()
    check_sum(cfg, data, result, [u for u in IDS if u != evil])
    assert result.rejected == {evil: "undecryptable"}
    check_never_both(run)


def test_bad_masked_vectors_are_refused_by_name_and_treated_as_dropouts() -> None:
    cfg, data = config(), deltas(8)
    run = Run(cfg, data)
    run.stage0()
    run.stage1()
    bad = {IDS[0]: lambda y: y.astype("<u8"), IDS[1]: lambda y: y[:-1],
           IDS[2]: lambda y: y.reshape(2, -1)}
    for u, f in run.fwd.items():
        m = run.clients[u].masked_input(f, data[u])
        if u in bad:
            with pytest.raises(SecAggMessageError) as e:
                run.server.receive_masked(replace(m, masked=bad[u](m.masked)))
            assert e.value.sender == u and e.value.reason == "size"
            with pytest.raises(SecAggMessageError, match="already refused"):
                run.server.receive_masked(m)  # the good one, too late: refused
        else:
            run.server.receive_masked(m)
    with pytest.raises(SecAggMessageError) as e:
        run.server.receive_masked(replace(m, client_id="stranger"))
    assert e.value.reason == "unknown_sender"
    run.unmask = run.server.unmask_requests()
    check_sum(cfg, data, run.stage3(), IDS[3:])


def test_a_client_accusing_everyone_cannot_isolate_one_delta() -> None:
    cfg, data = config(), deltas(9)
    run = Run(cfg, data)
    run.stage0()
    run.stage1()
    evil = IDS[0]
    for u, f in run.fwd.items():
        m = run.clients[u].masked_input(f, data[u])
        if u == evil:
            m = replace(m, complaints=tuple(v for v in IDS if v != evil))
        run.server.receive_masked(m)
    with pytest.raises(SecAggError, match="1 clients sent a valid masked input"):
        run.server.unmask_requests()


def test_a_wrong_share_at_unmask_fails_the_round_without_a_sum() -> None:
    cfg, data = config(), deltas(10)
    run = Run(cfg, data, drop={2: IDS[7:]})
    run.stage0()
    run.stage1()
    run.stage2()
    for u, r in run.unmask.items():
        a = run.clients[u].unmask(r)
        if u == IDS[0]:
            b = dict(a.self_mask_shares)
            b[IDS[1]] = bytes(sc.SHARE_BYTES)
            a = UnmaskShares(u, b, a.mask_key_shares)
        run.server.receive_unmask(a)
    with pytest.raises(SecAggError, match="do not rebuild it"):
        run.server.finish()


# ----------------------------------------------------------------------- a curious server


def test_a_client_refuses_to_give_both_secrets_of_one_client() -> None:
    cfg, data = config(), deltas(11)
    run = Run(cfg, data)
    run.stage0()
    run.stage1()
    run.stage2()
    c = run.clients[IDS[0]]
    with pytest.raises(SecAggError, match=f"both secrets of '{IDS[1]}'; refused"):
        c.unmask(UnmaskRequest(tuple(IDS), (IDS[1],)))
    with pytest.raises(SecAggError, match="out of order"):  # no second request either
        c.unmask(UnmaskRequest(tuple(IDS), ()))
    alive = tuple(IDS[:5])
    with pytest.raises(SecAggError, match="not count this client alive"):
        run.clients[IDS[6]].unmask(UnmaskRequest(alive, (IDS[6],)))
    with pytest.raises(SecAggError, match="fewer than the threshold"):
        run.clients[IDS[1]].unmask(UnmaskRequest(IDS[1:4], ()))
    with pytest.raises(SecAggError, match="not a member"):
        run.clients[IDS[2]].unmask(UnmaskRequest((*alive, "stranger"), ()))
    # an honest request: shares of b for the alive, of s_sk for the dropped, never a secret
    a = run.clients[IDS[3]].unmask(UnmaskRequest(alive, tuple(IDS[5:])))
    assert set(a.self_mask_shares) == set(alive) and set(a.mask_key_shares) == set(IDS[5:])
    assert run.clients[IDS[3]]._b not in a.self_mask_shares.values()


def test_the_server_never_rebuilds_both_secrets_even_when_asked_twice() -> None:
    cfg, data = config(), deltas(12)
    run = Run(cfg, data, drop={2: IDS[:2]})
    run.all()
    with pytest.raises(SecAggError, match=f"both secrets of '{IDS[0]}' refused"):
        run.server._rebuild(IDS[0], "self_mask_shares")  # a dropped client's b: never


def test_a_client_checks_the_key_ring() -> None:
    cfg = config()
    server = SecAggServer(cfg, IDS)
    clients = {u: SecAggClient(u, cfg) for u in IDS}
    ads = {u: c.advertise() for u, c in clients.items()}
    for a in ads.values():
        server.receive_keys(a)
    rings = server.key_rings()
    r = rings[IDS[0]]
    with pytest.raises(SecAggError, match="exactly this client's neighbours"):
        clients[IDS[0]].share_keys(replace(r, keys={k: v for k, v in r.keys.items()
                                                    if k != IDS[1]}))
    keys = dict(rings[IDS[1]].keys)
    keys[IDS[2]] = keys[IDS[3]]
    with pytest.raises(SecAggError, match="malformed or repeat"):
        clients[IDS[1]].share_keys(replace(rings[IDS[1]], keys=keys))
    with pytest.raises(SecAggError, match="fewer than the threshold"):
        clients[IDS[2]].share_keys(replace(rings[IDS[2]], members=tuple(IDS[:3])))
    with pytest.raises(SecAggMessageError) as e:
        server.receive_keys(ads[IDS[0]])
    assert e.value.reason == "stage"


def test_low_order_public_keys_are_refused() -> None:
    cfg = config()
    server = SecAggServer(cfg, IDS)
    clients = {u: SecAggClient(u, cfg) for u in IDS}
    ads = {u: c.advertise() for u, c in clients.items()}
    with pytest.raises(SecAggMessageError) as e:
        server.receive_keys(replace(ads[IDS[0]], mask_key=bytes(32)))
    assert e.value.sender == IDS[0] and e.value.reason == "malformed"
    for u in IDS[1:]:
        server.receive_keys(ads[u])
    rings = server.key_rings()
    keys = dict(rings[IDS[1]].keys)
    keys[IDS[2]] = (keys[IDS[2]][0], (1).to_bytes(32, "little"))
    with pytest.raises(SecAggError, match=f"key of '{IDS[2]}' is of low order"):
        clients[IDS[1]].share_keys(replace(rings[IDS[1]], keys=keys))
