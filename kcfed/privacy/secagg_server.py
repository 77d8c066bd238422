"""The server's side of secure aggregation (:mod:`kcfed.privacy.secagg`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from kcfed.privacy import secagg_crypto as sc
from kcfed.privacy.secagg_quant import dequantise_sum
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
    _commit,
    _index,
    _modmask,
    _pair_mask,
)

__all__ = ["SecAggServer"]


class SecAggServer:
    """The server's side of one aggregation over ``candidates`` (the clients asked to join).

    Feed each stage's answers to ``receive_*`` (a refused message raises
    :class:`SecAggMessageError` and its sender is left out); then call the next stage's
    ``*_requests`` to close the stage (when all answered or the engine's deadline passed);
    finally :meth:`finish`. ``revealed`` records which secret of which client was rebuilt."""

    def __init__(self, config: SecAggConfig, candidates: Sequence[str]) -> None:
        config.check_group(len(set(candidates)))
        self.config = config
        self.candidates = frozenset(candidates)
        self._ctx = config.context
        self._stage = 0
        self._keys: dict[str, AdvertiseKeys] = {}
        self._members: tuple[str, ...] = ()
        self._graph: dict[str, frozenset[str]] = {}
        self._shares: dict[str, Mapping[str, bytes]] = {}
        self._u2: frozenset[str] = frozenset()
        self._masked: dict[str, MaskedInput] = {}
        self._alive: tuple[str, ...] = ()
        self._dropped: tuple[str, ...] = ()
        self._unmask: dict[str, UnmaskShares] = {}
        self.rejected: dict[str, str] = {}
        self.revealed: dict[str, str] = {}

    # ---------------------------------------------------------------- helpers

    def _refuse(self, sender: str, reason: str, message: str) -> SecAggMessageError:
        self.rejected.setdefault(sender, reason)
        return SecAggMessageError(sender, reason, message)

    def _check_sender(self, sender: str, stage: int, expected: Sequence[str] | frozenset[str],
                      seen: Mapping[str, object]) -> None:
        if sender not in self.candidates:
            raise SecAggMessageError(sender, "unknown_sender", "not a client of this aggregation")
        # a late, repeated or unasked message is refused; the sender's accepted ones stand
        if self._stage != stage:
            raise SecAggMessageError(sender, "stage", f"a stage-{stage} message at stage "
                                     f"{self._stage}")
        if sender in self.rejected:
            raise SecAggMessageError(sender, self.rejected[sender], "already refused")
        if sender in seen:
            raise SecAggMessageError(sender, "duplicate", f"a second stage-{stage} message")
        if sender not in expected:
            raise SecAggMessageError(sender, "stage", f"not asked for stage {stage}")

    def _close(self, stage: int, survivors: int, what: str) -> None:
        if self._stage != stage:
            raise SecAggError(f"secure aggregation: stage {stage + 1} requested at stage "
                              f"{self._stage}")
        if survivors < self.config.threshold:
            self._stage = -1
            raise SecAggError(f"secure aggregation failed: {survivors} clients {what}, fewer than"
                              f" the threshold {self.config.threshold}; no sum revealed")
        self._stage = stage + 1

    # ----------------------------------------------------------------- stage 0

    def receive_keys(self, msg: AdvertiseKeys) -> None:
        self._check_sender(msg.client_id, 0, self.candidates, self._keys)
        for k in (msg.enc_key, msg.mask_key, msg.self_mask_commit):
            if not isinstance(k, bytes) or len(k) != sc.KEY_BYTES:
                raise self._refuse(msg.client_id, "size", "keys and commitment are 32 bytes")
        try:
            sc.check_public_key(msg.enc_key)
            sc.check_public_key(msg.mask_key)
        except ValueError:
            raise self._refuse(msg.client_id, "malformed", "a public key is of low order") from None
        seen = {k for m in self._keys.values() for k in (m.enc_key, m.mask_key)}
        if msg.enc_key == msg.mask_key or {msg.enc_key, msg.mask_key} & seen:
            raise self._refuse(msg.client_id, "protocol", "a public key repeats")
        self._keys[msg.client_id] = msg

    def key_rings(self) -> dict[str, KeyRing]:
        """Close stage 0: each member's :class:`KeyRing`."""
        self._close(0, len(self._keys), "advertised keys")
        self._members = tuple(sorted(self._keys))
        self._graph = sc.neighbour_graph(self._members, self.config.neighbours, self._ctx)
        return {u: KeyRing(self._members, {v: (self._keys[v].enc_key, self._keys[v].mask_key)
                                           for v in sorted(self._graph[u])})
                for u in self._members}

    # ----------------------------------------------------------------- stage 1

    def receive_shares(self, msg: EncryptedShares) -> None:
        u = msg.client_id
        self._check_sender(u, 1, self._members, self._shares)
        if set(msg.shares) != self._graph[u]:
            raise self._refuse(u, "malformed", "shares are not addressed to exactly its "
                               "neighbours")
        if any(not isinstance(c, bytes) or len(c) != SEALED_SHARE_BYTES
               for c in msg.shares.values()):
            raise self._refuse(u, "size", f"an encrypted share is not {SEALED_SHARE_BYTES} "
                               "bytes")
        self._shares[u] = msg.shares

    def forwarded_shares(self) -> dict[str, ForwardedShares]:
        """Close stage 1: each sender's :class:`ForwardedShares` (from the senders ``U2``)."""
        self._close(1, len(self._shares), "shared their keys")
        self._u2 = frozenset(self._shares)
        return {u: ForwardedShares({v: self._shares[v][u] for v in sorted(self._graph[u])
                                    if v in self._u2})
                for u in sorted(self._u2)}

    # ----------------------------------------------------------------- stage 2

    def receive_masked(self, msg: MaskedInput) -> None:
        u = msg.client_id
        self._check_sender(u, 2, self._u2, self._masked)
        cfg = self.config
        y = msg.masked
        if not isinstance(y, np.ndarray) or y.dtype != cfg.dtype or y.shape != (cfg.length,):
            raise self._refuse(u, "size", f"the masked vector is not {cfg.length} of "
                               f"{cfg.dtype.str}")
        if cfg.mod_bits < 8 * cfg.dtype.itemsize and y.size and int(y.max()) > _modmask(cfg):
            raise self._refuse(u, "malformed", f"masked values exceed {cfg.mod_bits} bits")
        peers = self._graph[u] & self._u2
        if not set(msg.complaints) <= peers or len(set(msg.complaints)) != len(msg.complaints):
            raise self._refuse(u, "malformed", "complaints name clients that sent it no share")
        self._masked[u] = msg

    def unmask_requests(self) -> dict[str, UnmaskRequest]:
        """Close stage 2: who is summed (``alive``), whose mask keys are rebuilt (``dropped``).

        A client some survivor complained about is left out of the sum."""
        if self._stage != 2:
            raise SecAggError(f"secure aggregation: stage 3 requested at stage {self._stage}")
        accused = {v for m in self._masked.values() for v in m.complaints}
        for v in sorted(accused):
            self.rejected.setdefault(v, "undecryptable")
        alive = sorted(set(self._masked) - accused)
        self._close(2, len(alive), "sent a valid masked input")
        dropped = sorted(v for v in self._u2 - set(alive)
                         if any(v in self._masked_with(u) for u in alive))
        self._alive, self._dropped = tuple(alive), tuple(dropped)
        assert not set(self._alive) & set(self._dropped)
        request = UnmaskRequest(self._alive, self._dropped)
        return {u: request for u in self._alive}

    def _masked_with(self, u: str) -> frozenset[str]:
        return (self._graph[u] & self._u2) - set(self._masked[u].complaints)

    # ----------------------------------------------------------------- stage 3

    def receive_unmask(self, msg: UnmaskShares) -> None:
        u = msg.client_id
        self._check_sender(u, 3, self._alive, self._unmask)
        holds = self._graph[u] | {u}
        for shares, asked in ((msg.self_mask_shares, self._alive),
                              (msg.mask_key_shares, self._dropped)):
            if not set(shares) <= set(asked) & holds:
                raise self._refuse(u, "protocol", "shares of secrets not asked for or not held")
            if any(not isinstance(s, bytes) or len(s) != sc.SHARE_BYTES
                   for s in shares.values()):
                raise self._refuse(u, "size", f"a share is not {sc.SHARE_BYTES} bytes")
        self._unmask[u] = msg

    def _rebuild(self, owner: str, kind: str) -> bytes:
        if self.revealed.get(owner, kind) != kind:
            raise SecAggError(f"secure aggregation: rebuilding both secrets of {owner!r} refused")
        index = _index(self._members)
        points = [(index[h], getattr(m, kind)[owner])
                  for h, m in sorted(self._unmask.items()) if owner in getattr(m, kind)]
        what = "self mask" if kind == "self_mask_shares" else "mask key"
        if len(points) < self.config.threshold:
            self._stage = -1
            raise SecAggError(f"secure aggregation failed: {len(points)} shares of {owner!r}'s "
                              f"{what}, fewer than the threshold {self.config.threshold}; no sum"
                              " revealed")
        try:
            secret = sc.combine(points, self.config.threshold)
        except ValueError:
            secret = b""
        expected = (self._keys[owner].self_mask_commit if kind == "self_mask_shares"
                    else self._keys[owner].mask_key)
        got = (_commit(self._ctx, secret) if kind == "self_mask_shares" and secret
               else sc.public_key(secret) if secret else b"")
        if got != expected:
            self._stage = -1
            raise SecAggError(f"secure aggregation failed: the shares of {owner!r}'s {what} do "
                              "not rebuild it (a holder sent a wrong share); no sum revealed")
        self.revealed[owner] = kind
        return secret

    def finish(self) -> SecAggResult:
        """Close stage 3: the unmasked sum of the survivors, dequantised."""
        self._close(3, len(self._unmask), "sent their unmask shares")
        cfg = self.config
        total = np.zeros(cfg.length, cfg.dtype)
        for u in self._alive:
            total += self._masked[u].masked
        for u in self._alive:
            total -= sc.mask_stream(self._rebuild(u, "self_mask_shares"), cfg.length, cfg.dtype)
        for v in self._dropped:
            sk = self._rebuild(v, "mask_key_shares")
            for u in self._alive:
                if v in self._masked_with(u):
                    m = _pair_mask(cfg, sk, self._keys[u].mask_key)
                    if u < v:
                        total -= m
                    else:
                        total += m
        total &= cfg.dtype.type(_modmask(cfg))
        n = len(self._alive)
        flat = dequantise_sum(total, n, cfg.clip, cfg.bits)
        arrays, pos = {}, 0
        for name, shape in cfg.shapes:
            size = int(np.prod(shape, dtype=np.int64))
            arrays[name] = flat[pos:pos + size].reshape(shape)
            pos += size
        dropped = tuple(sorted(self.candidates - set(self._alive)))
        return SecAggResult(arrays, total, self._alive, dropped, dict(self.rejected))
