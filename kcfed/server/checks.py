"""What the round engine checks of a client's reply, and which task it may answer.

Every reply is checked against the instruction it answers (:func:`check_reply`: operation, model
and array names, dtypes, shapes, finite values, ``num_examples > 0``); one that fails a check is
a :class:`~kcfed.server.strategy.base.Failure` of that client for the round, with the check's
reason (a secure fit, :mod:`kcfed.server.secure`: metrics and the stage-0 keys, no arrays). A
message that cannot be tied to a pending task is *rejected* instead (counted by
reason and otherwise ignored): :meth:`Tasks.untied` says why (a second answer is a
``duplicate``; a reply to a task that already failed (its deadline passed, its client's
liveliness token went away) or closed is ``stale``; any other ``unknown_task``). The first
reply tied to a pending task settles it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from kcfed.protocol.compress import NONE, Codec, check_result, split
from kcfed.protocol.messages import Reply, SecAggSettings, all_finite

__all__ = ["KEEP_EXCHANGES", "MAX_CLOSED_TASKS", "Pending", "Tasks", "check_reply"]

KEEP_EXCHANGES = 4
"""Exchanges whose per-client outcomes are kept (to call a late reply a duplicate)."""
MAX_CLOSED_TASKS = 100_000
"""Closed task ids remembered (a reply to an older one is an ``unknown_task``)."""

Sent = dict[str, dict[str, tuple[tuple[int, ...], str]]]
"""What a task sent: model -> array name -> (shape, dtype)."""


@dataclass
class Pending:
    """A task sent to one client, whose reply has not come."""

    task_id: str
    client_id: str
    op: str
    server_round: int
    sent: Sent
    codec: Codec = NONE  # a fit's deltas come compressed with it
    secagg: SecAggSettings | None = None  # a secure fit: metrics, keys if a member, no arrays


def check_reply(
    msg: Reply, p: Pending, checked: bool = False, nonfinite: str | None = None
) -> tuple[str, str] | None:
    """The first problem of a reply against its task, as (reason, detail), or None.

    With ``checked``, the transport already looked for NaN/Inf in every float array while it
    decoded the reply (on its own thread), and ``nonfinite`` names the first bad one. A fit
    of a compressing federation (``p.codec``) must say that codec and carry its form of each
    array (:func:`kcfed.protocol.compress.check_result`: ``compression``, ``shape``,
    ``dtype``, ``scale``, ``indices``).
    """
    if msg.op != p.op:
        return "wrong_op", f"reply is for {msg.op}, task was {p.op}"
    if p.op in ("fit", "evaluate") and set(msg.results) != set(p.sent):
        return "models", f"results for {sorted(msg.results)}, task sent {sorted(p.sent)}"
    if p.op == "fit" and p.secagg is not None:
        return _check_secure(msg, p.secagg)
    if p.op == "get_parameters" and not msg.results:
        return "models", "no parameters returned"
    for model, r in msg.results.items():
        if p.op != "fit" and (r.compression or r.scales or r.indices):
            return "compression", f"{model}: only a fit's delta may be compressed"
        if p.op != "get_parameters" and r.num_examples <= 0:
            return "num_examples", f"{model}: num_examples must be > 0, got {r.num_examples}"
        if p.op == "evaluate":
            if r.loss is None or not math.isfinite(r.loss):
                return "nonfinite", f"{model}: loss is {r.loss}"
            continue
        if p.op == "fit":
            sent = p.sent[model]
            if r.arrays_kind != "delta":
                return "arrays_kind", f"{model}: fit must return a delta, got {r.arrays_kind}"
            if set(r.arrays) != set(sent):
                missing = sorted(set(sent) - set(r.arrays))
                extra = sorted(set(r.arrays) - set(sent))
                return "names", f"{model}: missing {missing[:5]}, unexpected {extra[:5]}"
            if r.compression != (p.codec.spec if p.codec.active else ""):
                return "compression", (f"{model}: compressed as {r.compression or 'none'!r},"
                                       f" the federation's is {p.codec.spec!r}")
            problem = check_result(p.codec, split(r.arrays, r.scales, r.indices),
                                   (set(r.scales) | set(r.indices)) - set(r.arrays), sent)
            if problem is not None:
                return problem[0], f"{model}/{problem[1]}"
        elif not r.arrays:
            return "models", f"{model}: no parameters returned"
        if checked:  # the transport checked every array as it decoded the reply
            continue
        for name, a in r.arrays.items():
            if a.dtype.kind in "fc" and not all_finite(a):
                return "nonfinite", f"{model}/{name} has NaN or Inf values"
    if checked and nonfinite is not None:
        return "nonfinite", f"{nonfinite} has NaN or Inf values"
    return None


def _check_secure(msg: Reply, secagg: SecAggSettings) -> tuple[str, str] | None:
    """A secure fit's reply: ``num_examples`` and metrics, no arrays; the keys iff a member."""
    for model, r in msg.results.items():
        if r.arrays or r.indices or r.scales or r.arrays_kind != "none":
            return "secagg_arrays", f"{model}: a secure fit's reply carries no arrays"
        if r.num_examples <= 0:
            return "num_examples", f"{model}: num_examples must be > 0, got {r.num_examples}"
    if secagg.contribute and msg.secagg_keys is None:
        return "secagg_keys", "a secure fit's reply carries no stage-0 keys"
    if not secagg.contribute and msg.secagg_keys is not None:
        return "secagg_keys", "keys from a client outside the aggregation"
    return None


class Tasks:
    """The tasks waiting for a reply, and enough of the settled ones to name a late reply.

    Which (task, client) was answered or failed (timed out, disconnected, rejected) is kept for
    the last :data:`KEEP_EXCHANGES` exchanges, so a late reply is told ``duplicate`` from
    ``stale``; older ones are dropped (a long federation must not grow by clients x rounds), and
    a reply to one of their tasks is ``stale`` while the task id is among the last
    :data:`MAX_CLOSED_TASKS` closed.
    """

    def __init__(self) -> None:
        self.pending: dict[tuple[str, str], Pending] = {}
        # the engine's strings (task id, client id), not a message's decoded copies: two
        # strings and a tuple less per client and round
        self._done: set[tuple[str, str]] = set()
        self._failed: set[tuple[str, str]] = set()
        self._exchanges: deque[set[str]] = deque()  # the task ids of the latest exchanges
        self._closed: set[str] = set()
        self._closed_order: deque[str] = deque()

    def answered(self, key: tuple[str, str]) -> Pending:
        """The task of ``key`` has its (valid) reply."""
        p = self.pending.pop(key)
        self._done.add((p.task_id, p.client_id))
        return p

    def failed(self, key: tuple[str, str]) -> Pending:
        """The task of ``key`` failed: a reply to it from now on is ``stale``."""
        p = self.pending.pop(key)
        self._failed.add((p.task_id, p.client_id))
        return p

    def untied(self, key: tuple[str, str]) -> str:
        """Why a reply of ``key`` = (task id, client id) has no pending task: the reason."""
        if key in self._done:
            return "duplicate"
        if key in self._failed or key[0] in self._closed:
            return "stale"
        return "unknown_task"

    def close(self, task_ids: Sequence[str]) -> None:
        """Remember an exchange's tasks as closed; forget the bookkeeping of old exchanges."""
        for tid in task_ids:
            if tid not in self._closed:
                self._closed.add(tid)
                self._closed_order.append(tid)
        while len(self._closed_order) > MAX_CLOSED_TASKS:
            self._closed.discard(self._closed_order.popleft())
        self._exchanges.append(set(task_ids))
        if len(self._exchanges) > KEEP_EXCHANGES:
            old = self._exchanges.popleft()
            self._done = {k for k in self._done if k[0] not in old}
            self._failed = {k for k in self._failed if k[0] not in old}
