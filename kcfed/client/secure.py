"""A client's side of secure aggregation over the task loop (protocol 8; docs/privacy.md).

A fit task with ``secagg`` (:class:`~kcfed.protocol.messages.SecAggSettings`) is run as any
fit; then :meth:`SecureRounds.fit` keeps the delta here and answers with the metrics,
``num_examples`` and this client's stage-0 keys, no arrays. The server's stage messages
(``secagg_keyring``, ``secagg_forward``, ``secagg_unmask``) are answered by
:meth:`SecureRounds.handle` with the :class:`~kcfed.privacy.secagg.SecAggClient` of that
aggregation: the shares, then the masked ``scale * num_examples * delta``, then the unmask
shares. A client answers stage 2 once per aggregation name, ever (a second ``secagg_forward``
for a name is refused), and a request that would reveal both secrets of one client is refused
by the state machine. A kept delta is dropped when its aggregation ends, fails, or
a fit of a later round arrives.

The cryptography comes from ``kcfed[privacy]``; a client without it answers a secure fit with
an error saying so.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from kcfed.errors import KcfedError
from kcfed.protocol.messages import (
    Reply,
    SecAggForward,
    SecAggKeyRing,
    SecAggKeys,
    SecAggMasked,
    SecAggReveal,
    SecAggShares,
    SecAggUnmask,
    Task,
)

log = logging.getLogger(__name__)

__all__ = ["NEEDS_CRYPTOGRAPHY", "SecureRefusedError", "SecureRounds"]

NEEDS_CRYPTOGRAPHY = ("secure aggregation needs the cryptography package: pip install"
                      " 'kcfed[privacy]'")


class SecureRefusedError(KcfedError):
    """A stage message this client will not answer; ``reason`` is the code it is counted by."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class _Open:
    machine: Any  # SecAggClient
    delta: dict[str, np.ndarray]
    num_examples: int
    server_round: int


class SecureRounds:
    """The aggregations this client takes part in, by name."""

    def __init__(self, client_id: str) -> None:
        self.client_id = client_id
        self._open: dict[str, _Open] = {}
        self._masked: deque[str] = deque(maxlen=4096)  # names answered at stage 2

    def __len__(self) -> int:
        return len(self._open)

    def fit(self, task: Task, reply: Reply) -> Reply:
        """The reply to send for a secure fit ``task`` whose plain ``reply`` (with deltas) is
        given: no arrays; the stage-0 keys if this client contributes."""
        s = task.secagg
        assert s is not None
        for session, o in list(self._open.items()):
            if o.server_round < task.server_round:
                del self._open[session]
        if reply.status != "ok":
            return reply
        stripped = {m: r.model_copy(update={"arrays": {}, "arrays_kind": "none"})
                    for m, r in reply.results.items()}
        if not s.contribute:
            return reply.model_copy(update={"results": stripped})

        def error(text: str) -> Reply:
            log.error("task %s: %s", task.task_id, text)
            return reply.model_copy(update={"status": "error", "results": {},
                                            "error": text[:4096]})

        if task.compress:
            return error("secure aggregation does not take compressed deltas")
        if len(reply.results) != 1:
            return error("a secure fit sums the delta of exactly one model")
        try:
            from kcfed.privacy import secagg as sa
        except ImportError:
            return error(NEEDS_CRYPTOGRAPHY)
        ((_, r),) = reply.results.items()
        names = sorted(r.arrays)
        try:
            cfg = sa.SecAggConfig(s.session, tuple((n, r.arrays[n].shape) for n in names),
                                  s.threshold, s.clip, s.bits, s.mod_bits, s.neighbours,
                                  s.stochastic)
        except ValueError as exc:
            return error(f"secure aggregation: {exc}")
        machine = sa.SecAggClient(self.client_id, cfg)
        adv = machine.advertise()
        self._open[s.session] = _Open(machine, {n: np.asarray(r.arrays[n]) for n in names},
                                      r.num_examples, task.server_round)
        keys = SecAggKeys(enc_key=adv.enc_key, mask_key=adv.mask_key,
                          self_mask_commit=adv.self_mask_commit)
        return reply.model_copy(update={"results": stripped, "secagg_keys": keys})

    def handle(self, msg: SecAggKeyRing | SecAggForward | SecAggUnmask) -> Any:
        """The answer to a stage message; :class:`SecureRefusedError` if there is none to give."""
        o = self._open.get(msg.session)
        if msg.client_id != self.client_id:
            raise SecureRefusedError("client_mismatch", f"a {msg.kind} for {msg.client_id!r}")
        if o is None:
            raise SecureRefusedError("secagg_session", f"a {msg.kind} for {msg.session!r}, an "
                                "aggregation this client is not in")
        from kcfed.privacy import secagg as sa

        try:
            if isinstance(msg, SecAggKeyRing):
                shares = o.machine.share_keys(sa.KeyRing(tuple(msg.members), dict(msg.keys)))
                return SecAggShares(client_id=self.client_id, session=msg.session,
                                    shares=dict(shares.shares))
            if isinstance(msg, SecAggForward):
                if msg.session in self._masked:
                    raise SecureRefusedError("secagg_repeat",
                                             f"a second stage 2 of {msg.session!r}")
                self._masked.append(msg.session)
                w = float(msg.scale) * o.num_examples
                scaled = {n: np.asarray(d, dtype=np.float64) * w for n, d in o.delta.items()}
                out = o.machine.masked_input(sa.ForwardedShares(dict(msg.shares)), scaled)
                o.delta = {}
                return SecAggMasked(client_id=self.client_id, session=msg.session,
                                    masked=out.masked, complaints=out.complaints)
            del self._open[msg.session]
            rev = o.machine.unmask(sa.UnmaskRequest(tuple(msg.alive), tuple(msg.dropped)))
            return SecAggReveal(client_id=self.client_id, session=msg.session,
                                self_mask_shares=dict(rev.self_mask_shares),
                                mask_key_shares=dict(rev.mask_key_shares))
        except sa.SecAggError as exc:
            self._open.pop(msg.session, None)
            raise SecureRefusedError("secagg_refused", str(exc)) from None
