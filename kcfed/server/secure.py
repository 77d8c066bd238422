"""The server's side of secure aggregation in a round (protocol 8; docs/privacy.md).

With ``--secure-aggregation`` the round engine (:mod:`kcfed.server.engine`) runs each fit task
as one aggregation group per model: the clients the strategy counts (``contributes``: all of
FedAvg's sample, a cluster's members for ClusteredFedAvg, a cluster's Tag=1 clients for KCFed)
are its members; the task's other clients send metrics and no delta. :meth:`SecureStep.plan`
splits the fit tasks so; the fit replies bring each member's metrics, ``num_examples`` and
stage-0 keys (no arrays); then the engine runs stages 1-3 (:mod:`kcfed.privacy.secagg`) for
every group at once, each stage closed when all have answered or its deadline passed, and
hands the strategy one result per group: the weighted mean of the survivors' deltas
(:meth:`~kcfed.server.strategy.base.Strategy.accumulate_group`), from their masked sum.

Weighting: stage 2's request carries ``s = 1 / sum n`` over the members still in at stage 2;
each masks ``s * n_i * delta_i`` (so every masked value stays within ``clip``), and the server
rescales the dequantised sum by ``sum n`` (stage 2) over ``sum n`` (survivors).

A group smaller than 2 or than its threshold is not aggregated that round (its clients send
metrics only). A group with too few survivors at any stage fails: its members' fits fail with
reason ``secagg``, nothing of its sum is revealed and its model stays as it was; a member
summed no further (dropped, refused) fails with ``secagg_dropout``. The aggregation's name
(``session``) is the run id, the round, an attempt counter and the model.

:func:`check_secure` refuses, at start-up, what cannot work on masked updates: the robust
aggregators (``median``, ``trimmed_mean``, ``max_norm_ratio``) and ``clip_norm`` need each
client's delta, ``--dp placement=server`` clips each delta on the server, compressed deltas are
not summable integers, and KCFed's ``kam`` uploads a client's own model.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from kcfed.protocol.messages import SecAggSettings
from kcfed.server.strategy.base import ClientRes, TaskIns

log = logging.getLogger(__name__)

__all__ = [
    "NEEDS_CRYPTOGRAPHY",
    "SecureGroup",
    "SecureSettings",
    "SecureStep",
    "check_secure",
    "parse_secagg",
]

NEEDS_CRYPTOGRAPHY = ("--secure-aggregation needs the cryptography package: pip install"
                      " 'kcfed[privacy]'")


@dataclass(frozen=True)
class SecureSettings:
    """``--secagg``'s values. ``threshold`` ``None``: a majority of each secret's holders
    (:func:`~kcfed.privacy.secagg.default_threshold`); ``neighbours`` ``None``: everyone with
    everyone (SecAgg), else SecAgg+'s ``k``; ``clip`` and ``bits`` the quantisation, summed
    modulo ``2**mod_bits``; ``timeout`` each stage's deadline in seconds (``None``: the
    round timeout)."""

    threshold: int | None = None
    clip: float = 1.0
    bits: int = 20
    mod_bits: int = 32
    neighbours: int | None = None
    timeout: float | None = None

    def __post_init__(self) -> None:
        if self.threshold is not None and self.threshold < 2:
            raise ValueError(f"threshold must be >= 2, got {self.threshold}")
        if not (math.isfinite(self.clip) and self.clip > 0):
            raise ValueError(f"clip must be a number > 0, got {self.clip}")
        if not 1 <= self.bits < self.mod_bits:
            raise ValueError(f"bits must be 1 to mod_bits - 1 ({self.mod_bits - 1}), got"
                             f" {self.bits}")
        if self.mod_bits not in (32, 64):
            raise ValueError(f"mod_bits must be 32 or 64, got {self.mod_bits}")
        if self.neighbours is not None and (self.neighbours < 2 or self.neighbours % 2):
            raise ValueError(f"neighbours must be an even number >= 2, got {self.neighbours}")
        if (self.neighbours is not None and self.threshold is not None
                and self.threshold > self.neighbours + 1):
            raise ValueError(f"threshold {self.threshold} is more than the neighbours + 1 ="
                             f" {self.neighbours + 1} holders of each secret")
        if self.timeout is not None and not self.timeout > 0:
            raise ValueError(f"timeout must be > 0, got {self.timeout}")


_INTS = ("threshold", "bits", "mod_bits", "neighbours")
_FLOATS = ("clip", "timeout")


def parse_secagg(spec: str) -> SecureSettings:
    """``threshold=T,clip=C,bits=B,mod_bits=32|64,neighbours=K,timeout=S`` (each optional);
    ``ValueError`` naming what is wrong."""
    values: dict[str, Any] = {}
    for part in spec.split(","):
        if not part.strip():
            continue
        key, eq, value = (x.strip() for x in part.partition("="))
        if not eq or not value:
            raise ValueError(f"{part.strip()!r} is not key=value")
        if key not in _INTS + _FLOATS:
            raise ValueError(f"unknown key {key!r} ({', '.join(_INTS + _FLOATS)})")
        if key in values:
            raise ValueError(f"{key} given twice")
        try:
            values[key] = int(value) if key in _INTS else float(value)
        except ValueError:
            kind = "an integer" if key in _INTS else "a number"
            raise ValueError(f"{key} must be {kind}, got {value!r}") from None
    return SecureSettings(**values)


def check_secure(strategy: Any, compress: str) -> None:
    """``ValueError`` (one line) if ``strategy`` or the codec cannot run on masked updates."""
    if compress not in ("", "none"):
        raise ValueError(f"--secure-aggregation sums integers: it cannot take --compress"
                         f" {compress} (use none)")
    dp = getattr(strategy, "dp", None)
    if getattr(dp, "placement", None) == "server":
        raise ValueError("--secure-aggregation hides each client's delta: --dp placement=server"
                         " clips them on the server (use placement=client)")
    inner = getattr(strategy, "inner", strategy)
    aggregator = getattr(inner, "aggregator", "mean")
    if aggregator != "mean":
        raise ValueError(f"--secure-aggregation gives the server a sum only: aggregator="
                         f"{aggregator} needs every client's delta (use mean)")
    for arg in ("max_norm_ratio", "clip_norm"):
        if getattr(inner, arg, None) is not None:
            raise ValueError(f"--secure-aggregation gives the server a sum only: {arg} needs"
                             " every client's delta")
    if getattr(inner, "kam", False):
        raise ValueError("--secure-aggregation: kcfed's kam=true uploads Tag=0 clients' own"
                         " models to the server (use --strategy-arg kam=false)")
    if not getattr(strategy, "streaming", False):
        raise ValueError("--secure-aggregation needs a strategy that takes a weighted mean "
                         "(streaming); this one needs every client's delta")


@dataclass
class SecureGroup:
    """One aggregation: the members of one fit task that count, and its state machine."""

    session: str
    model: str
    members: tuple[str, ...]
    config: Any  # SecAggConfig
    server: Any  # SecAggServer
    sent: dict[str, tuple[tuple[int, ...], str]]
    weights: dict[str, int] = field(default_factory=dict)  # member -> num_examples (fit reply)
    u2_weight: int = 0  # sum n over the members still in at stage 2
    failed: str = ""
    summed: tuple[str, ...] = ()
    error_bound: float | None = None

    def record(self) -> dict[str, Any]:
        """This group's line in the round record's ``secagg``."""
        out: dict[str, Any] = {"model": self.model, "members": len(self.members),
                               "threshold": self.config.threshold,
                               "status": "failed" if self.failed else "ok",
                               "summed": len(self.summed)}
        if self.failed:
            out["reason"] = self.failed[:300]
        if self.error_bound is not None:
            out["error_bound"] = self.error_bound
        refused = dict(self.server.rejected)
        if refused:
            out["refused"] = refused
        return out


def _finished(g: SecureGroup) -> dict[str, Any]:
    return {"r": g.server.finish()}


class SecureStep:
    """One round's secure aggregations (the engine drives the stages)."""

    def __init__(self, settings: SecureSettings, name: str, timeout: float) -> None:
        self.settings = settings
        self.name = name
        self.timeout = settings.timeout or timeout
        self.groups: dict[str, SecureGroup] = {}
        self.skipped: list[dict[str, Any]] = []
        self.stage_kind = ""
        self.waiting: set[tuple[str, str]] = set()

    def plan(self, tasks: Sequence[TaskIns], contributes: Callable[[str], bool]
             ) -> tuple[list[TaskIns], list[SecAggSettings | None]]:
        """The fit tasks split into members and metrics-only clients, each with its settings."""
        from kcfed.privacy import secagg as sa

        s = self.settings
        out: list[TaskIns] = []
        how: list[SecAggSettings | None] = []
        for t in tasks:
            if t.op != "fit":
                out.append(t)
                how.append(None)
                continue
            if len(t.models) != 1:
                raise ValueError("secure aggregation sums one model per fit task; this strategy"
                                 f" sends {len(t.models)}")
            ((model, arrays),) = t.models.items()
            session = f"{self.name}-{model}"[:256]
            members = tuple(c for c in t.client_ids if contributes(c))
            others = tuple(c for c in t.client_ids if c not in members)
            n = len(members)
            k = s.neighbours if s.neighbours is not None and s.neighbours < n - 1 else None
            threshold = s.threshold or sa.default_threshold(n, k)
            settings = SecAggSettings(session=session, threshold=max(2, threshold),
                                      clip=s.clip, bits=s.bits, mod_bits=s.mod_bits,
                                      neighbours=k)
            why = ""
            if n < max(2, threshold):
                why = f"{n} contributing clients, fewer than the threshold {max(2, threshold)}"
            else:
                try:
                    names = sorted(arrays)
                    config = sa.SecAggConfig(session, tuple((a, arrays[a].shape) for a in names),
                                             threshold, s.clip, s.bits, s.mod_bits, k)
                    server = sa.SecAggServer(config, members)
                except (ValueError, sa.SecAggError) as exc:
                    why = str(exc)
            if why:  # not aggregated this round: everyone sends metrics only
                log.warning("secure aggregation of %s not run this round: %s", model, why)
                self.skipped.append({"model": model, "members": n, "status": "skipped",
                                     "reason": why[:300]})
                others, members = t.client_ids, ()
            else:
                self.groups[session] = SecureGroup(
                    session, model, members, config, server,
                    {a: (tuple(arrays[a].shape), np.asarray(arrays[a]).dtype.str)
                     for a in names})
                out.append(replace(t, client_ids=members))
                how.append(settings)
            if others:
                out.append(replace(t, client_ids=others))
                how.append(settings.model_copy(update={"contribute": False}))
        return out, how

    # -- what arrives ------------------------------------------------------------------------
    def fit_reply(self, session: str, client_id: str, keys: Any, num_examples: int
                  ) -> tuple[str, str] | None:
        """A member's fit reply: its keys into stage 0; the rejection (reason, detail) if
        they are refused."""
        from kcfed.privacy import secagg as sa

        g = self.groups.get(session)
        if g is None:
            return "secagg_session", f"keys for {session!r}, no aggregation of this round"
        try:
            g.server.receive_keys(sa.AdvertiseKeys(client_id, keys.enc_key, keys.mask_key,
                                                   keys.self_mask_commit))
        except sa.SecAggMessageError as exc:
            return f"secagg_{exc.reason}", str(exc)
        g.weights[client_id] = int(num_examples)
        return None

    def receive(self, msg: Any, client_id: str) -> tuple[str, str] | None:
        """A stage message of ``client_id`` into its group; the rejection (reason, detail)
        if it is refused (its sender is then left out of that aggregation)."""
        from kcfed.privacy import secagg as sa

        g = self.groups.get(msg.session)
        if g is None:
            return "secagg_session", f"{msg.kind} for {msg.session!r}, no aggregation now"
        if msg.kind == self.stage_kind:
            self.waiting.discard((msg.session, client_id))
        try:
            if msg.kind == "secagg_shares":
                g.server.receive_shares(sa.EncryptedShares(client_id, dict(msg.shares)))
            elif msg.kind == "secagg_masked":
                g.server.receive_masked(sa.MaskedInput(client_id, msg.masked,
                                                       tuple(msg.complaints)))
            else:
                g.server.receive_unmask(sa.UnmaskShares(client_id, dict(msg.self_mask_shares),
                                                        dict(msg.mask_key_shares)))
        except sa.SecAggMessageError as exc:
            return f"secagg_{exc.reason}", str(exc)
        return None

    def left(self, client_id: str) -> None:
        self.waiting = {k for k in self.waiting if k[1] != client_id}

    # -- the stages' requests ----------------------------------------------------------------
    def _live(self) -> list[SecureGroup]:
        return [g for g in self.groups.values() if not g.failed]

    def _close(self, g: SecureGroup, fn: Callable[[], Mapping[str, Any]]) -> Mapping[str, Any]:
        from kcfed.privacy import secagg as sa

        try:
            return fn()
        except sa.SecAggError as exc:
            g.failed = str(exc)
            log.warning("secure aggregation of %s failed: %s", g.model, exc)
            return {}

    def key_rings(self) -> dict[tuple[str, str], Any]:
        """Close stage 0: each member's ``secagg_keyring``."""
        from kcfed.protocol.messages import SecAggKeyRing

        out: dict[tuple[str, str], Any] = {}
        for g in self._live():
            for u, ring in self._close(g, g.server.key_rings).items():
                out[(g.session, u)] = SecAggKeyRing(client_id=u, session=g.session,
                                                    members=ring.members, keys=dict(ring.keys))
        self.stage_kind, self.waiting = "secagg_shares", set()
        return out

    def forwards(self) -> dict[tuple[str, str], Any]:
        """Close stage 1: each sender's ``secagg_forward`` with the weight scale."""
        from kcfed.protocol.messages import SecAggForward

        out: dict[tuple[str, str], Any] = {}
        for g in self._live():
            fw = self._close(g, g.server.forwarded_shares)
            g.u2_weight = sum(g.weights[u] for u in fw)
            for u, f in fw.items():
                out[(g.session, u)] = SecAggForward(client_id=u, session=g.session,
                                                    shares=dict(f.shares),
                                                    scale=1.0 / g.u2_weight)
        self.stage_kind, self.waiting = "secagg_masked", set()
        return out

    def unmasks(self) -> dict[tuple[str, str], Any]:
        """Close stage 2: each survivor's ``secagg_unmask``."""
        from kcfed.protocol.messages import SecAggUnmask

        out: dict[tuple[str, str], Any] = {}
        for g in self._live():
            for u, req in self._close(g, g.server.unmask_requests).items():
                out[(g.session, u)] = SecAggUnmask(client_id=u, session=g.session,
                                                   alive=req.alive, dropped=req.dropped)
        self.stage_kind, self.waiting = "secagg_reveal", set()
        return out

    def finish(self) -> list[ClientRes]:
        """Close stage 3: per group that succeeded, the weighted mean of its survivors'
        deltas as one result (``client_id`` ``secagg:<model>``, ``num_examples`` their sum)."""
        out = []
        self.stage_kind = ""
        for g in self._live():
            res = self._close(g, partial(_finished, g)).get("r")
            if res is None:
                continue
            g.summed = tuple(res.clients)
            weight = sum(g.weights[u] for u in g.summed)
            rescale = g.u2_weight / weight
            g.error_bound = g.config.error_bound(len(g.summed)) * rescale
            mean = {n: (np.asarray(a, dtype=np.float64) * rescale).astype(g.sent[n][1])
                    for n, a in res.arrays.items()}
            out.append(ClientRes(f"secagg:{g.model}", "fit", g.model, weight, {}, None, mean,
                                 "delta"))
        return out

    def records(self) -> list[dict[str, Any]]:
        return [g.record() for g in self.groups.values()] + self.skipped
