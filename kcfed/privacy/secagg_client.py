"""A client's side of secure aggregation (:mod:`kcfed.privacy.secagg`)."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from kcfed.privacy import secagg_crypto as sc
from kcfed.privacy.secagg_quant import quantise
from kcfed.privacy.secagg_types import (
    _SHARE_PLAIN,
    AdvertiseKeys,
    EncryptedShares,
    ForwardedShares,
    KeyRing,
    MaskedInput,
    SecAggConfig,
    SecAggError,
    UnmaskRequest,
    UnmaskShares,
    _aad,
    _commit,
    _index,
    _modmask,
    _pair_mask,
)

__all__ = ["SecAggClient"]


class SecAggClient:
    """One client's side of an aggregation; each stage method is called once, in order."""

    def __init__(self, client_id: str, config: SecAggConfig) -> None:
        self.client_id = client_id
        self.config = config
        self._ctx = config.context
        self._enc_sk, self._enc_pk = sc.new_keypair()
        self._mask_sk, self._mask_pk = sc.new_keypair()
        self._b = os.urandom(sc.KEY_BYTES)
        self._stage = 0
        self._members: tuple[str, ...] = ()
        self._neighbours: frozenset[str] = frozenset()
        self._keys: dict[str, tuple[bytes, bytes]] = {}
        self._held: dict[str, tuple[bytes, bytes]] = {}  # owner -> (b share, s_sk share)
        self.complaints: tuple[str, ...] = ()

    def _enter(self, stage: int, name: str) -> None:
        if self._stage != stage:
            raise SecAggError(f"secure aggregation: {name} asked out of order (at stage "
                              f"{self._stage})")
        self._stage = stage + 1

    def advertise(self) -> AdvertiseKeys:
        """Stage 0."""
        self._enter(0, "advertise keys")
        return AdvertiseKeys(self.client_id, self._enc_pk, self._mask_pk, _commit(self._ctx,
                                                                                  self._b))

    def share_keys(self, ring: KeyRing) -> EncryptedShares:
        """Stage 1: check the key ring, encrypt one share pair to each neighbour."""
        self._enter(1, "share keys")
        cfg = self.config
        members = tuple(sorted(set(ring.members)))
        if len(members) != len(ring.members) or self.client_id not in members:
            raise SecAggError("secure aggregation: the key ring's members repeat or miss this"
                              " client")
        cfg.check_group(len(members))
        graph = sc.neighbour_graph(members, cfg.neighbours, self._ctx)
        self._members, self._neighbours = members, graph[self.client_id]
        if set(ring.keys) != self._neighbours:
            raise SecAggError("secure aggregation: the key ring does not hold exactly this "
                              "client's neighbours")
        pks = [k for pair in ring.keys.values() for k in pair] + [self._enc_pk, self._mask_pk]
        if any(len(k) != sc.KEY_BYTES for k in pks) or len(set(pks)) != len(pks):
            raise SecAggError("secure aggregation: the key ring's keys are malformed or repeat")
        for v, pair in sorted(ring.keys.items()):
            try:
                for k in pair:
                    sc.check_public_key(k)
            except ValueError:
                raise SecAggError(f"secure aggregation: a public key of {v!r} is of low order"
                                  ) from None
        self._keys = dict(ring.keys)
        index = _index(members)
        holders = sorted(self._neighbours | {self.client_id})
        xs = [index[h] for h in holders]
        b_sh = sc.split(self._b, cfg.threshold, xs)
        sk_sh = sc.split(self._mask_sk, cfg.threshold, xs)
        out: dict[str, bytes] = {}
        for h, bs, ks in zip(holders, b_sh, sk_sh, strict=True):
            if h == self.client_id:
                self._held[h] = (bs, ks)
                continue
            key = sc.agree(self._enc_sk, self._keys[h][0], b"share", self._ctx)
            out[h] = sc.seal(key, bs + ks, _aad(self._ctx, self.client_id, h))
        return EncryptedShares(self.client_id, out)

    def masked_input(self, forwarded: ForwardedShares,
                     arrays: Mapping[str, np.ndarray]) -> MaskedInput:
        """Stage 2: decrypt the shares addressed here, mask the quantised ``arrays``."""
        self._enter(2, "masked input")
        cfg = self.config
        bad = [v for v in forwarded.shares if v not in self._neighbours]
        if bad:
            raise SecAggError(f"secure aggregation: shares forwarded from non-neighbour {bad[0]!r}")
        complaints = []
        for v in sorted(forwarded.shares):
            key = sc.agree(self._enc_sk, self._keys[v][0], b"share", self._ctx)
            try:
                plain = sc.open_sealed(key, forwarded.shares[v], _aad(self._ctx, v,
                                                                      self.client_id))
                if len(plain) != _SHARE_PLAIN:
                    raise ValueError("wrong size")
            except ValueError:
                complaints.append(v)
                continue
            self._held[v] = (plain[:sc.SHARE_BYTES], plain[sc.SHARE_BYTES:])
        self.complaints = tuple(complaints)
        if len(self._held) < cfg.threshold:
            raise SecAggError(f"secure aggregation: only {len(self._held)} clients hold shares of"
                              f" this client's secrets, fewer than the threshold {cfg.threshold}")
        names = [n for n, _ in cfg.shapes]
        if set(arrays) != set(names):
            raise SecAggError("secure aggregation: the arrays to sum are not the configured ones")
        for n, shape in cfg.shapes:
            if tuple(np.shape(arrays[n])) != shape:
                raise SecAggError(f"secure aggregation: array {n!r} has shape "
                                  f"{np.shape(arrays[n])}, the aggregation's is {shape}")
        flat = np.concatenate([np.asarray(arrays[n], dtype=np.float64).reshape(-1)
                               for n in names])
        y = quantise(flat, cfg.clip, cfg.bits, stochastic=cfg.stochastic).astype(cfg.dtype)
        y += sc.mask_stream(self._b, cfg.length, cfg.dtype)
        for v in sorted(self._held):
            if v == self.client_id:
                continue
            m = _pair_mask(cfg, self._mask_sk, self._keys[v][1])
            if self.client_id < v:
                y += m
            else:
                y -= m
        y &= cfg.dtype.type(_modmask(cfg))
        return MaskedInput(self.client_id, y, self.complaints)

    def unmask(self, request: UnmaskRequest) -> UnmaskShares:
        """Stage 3: this client's shares of the survivors' ``b`` and the dropped ``s_sk``.

        Refuses (``SecAggError``) a request that names a client both alive and dropped, names
        this client dropped, names strangers, or has fewer than ``t`` survivors."""
        self._enter(3, "unmask")
        alive, dropped = set(request.alive), set(request.dropped)
        both = alive & dropped
        if both:
            raise SecAggError(f"secure aggregation: the server asks for both secrets of "
                              f"{sorted(both)[0]!r}; refused")
        if self.client_id not in alive:
            raise SecAggError("secure aggregation: the server does not count this client alive;"
                              " refused")
        strangers = (alive | dropped) - set(self._members)
        if strangers:
            raise SecAggError("secure aggregation: the unmask request names "
                              f"{sorted(strangers)[0]!r}, who is not a member; refused")
        if len(alive) < self.config.threshold:
            raise SecAggError(f"secure aggregation: {len(alive)} survivors, fewer than the "
                              f"threshold {self.config.threshold}; refused")
        b = {u: self._held[u][0] for u in sorted(alive) if u in self._held}
        sk = {v: self._held[v][1] for v in sorted(dropped) if v in self._held}
        return UnmaskShares(self.client_id, b, sk)
