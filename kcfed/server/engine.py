"""The round engine: a loop that takes a strategy and a transport.

It owns membership (liveliness tokens plus a ``hello``), the bounded waits (``min_clients`` with a
join timeout, a deadline per exchange), the checks of every reply against the instruction it
answers (round, task id, client id, model and array names, dtypes, shapes, finite values,
``num_examples > 0``), the counting of failures and rejected messages by reason, checkpoints and
the metrics log. The strategy only decides what to send and how to aggregate
(:mod:`kcfed.server.strategy.base`).

A reply that fails a check is a :class:`~kcfed.server.strategy.base.Failure` of that client for the
round, with the check's reason; a message that cannot be tied to a pending task (unknown or
finished task, another round, a client id that does not match the key it came on, a duplicate) is
*rejected*: counted by reason, logged (the first few of each reason, then a periodic summary, so a
flood cannot stall the loop), and otherwise ignored. The first reply tied to a pending task
settles it: a second answer is a ``duplicate``; a reply to a task that already failed (its
deadline passed, its client's liveliness token went away) or closed is ``stale``.

**One process per client id** (protocol 4): a hello from another process (``instance``) than
the one that holds a connected id is refused with an ``error`` of code ``duplicate_id`` naming
that instance (:class:`~kcfed.protocol.messages.InstanceClaims`); the server logs one warning
per refused process and counts it in the rejections. The process already connected is not
disturbed.

:attr:`RoundEngine.rounds_run` and :attr:`RoundEngine.fits_ok` tell whether the run's rounds
brought any successful fit; :meth:`RoundEngine.no_fit_reason` says why not, with the failed fits
counted by reason (:func:`kcfed.server.run_server` raises :class:`NoFitError` with it).

Every record the engine emits carries the ``run_id`` of this run; the ``start`` record of a
resumed run names the run it resumes (``resumes``).

**Replies in flight are bounded in bytes** (``max_inflight_bytes``): when the model-sized
replies a fit could bring at once would exceed the budget, the tasks past it go out with
``hold_reply``. Those clients train at the same time as the others but keep their answer and send
a short ``held`` reply; the engine pulls each answer (a task with ``upload=True``) as soon as the
replies in flight leave room. Without this, every client's reply arrives at once and the
transport holds them all while the strategy folds them in one by one: the server's memory grew by
one model per client (bench/RESULTS.md, "Held replies"). A held reply's client that leaves, or whose
answer is not pulled in before the deadline, fails as any other. A client whose last large reply
came through zenoh's shared memory (it runs on the server's host) is left out of the budget:
until the server reads such a reply it lies in the client's memory, not the server's, and
pulling it would only add a round trip.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from kcfed.errors import KcfedError
from kcfed.protocol.codec import encode
from kcfed.protocol.keys import kind_of
from kcfed.protocol.messages import (
    DUPLICATE_ID,
    ErrorMsg,
    Hello,
    InstanceClaims,
    Reply,
    Status,
    Task,
    Welcome,
    all_finite,
)
from kcfed.protocol.transport import SHM_MIN_BYTES, Event, ServerTransport
from kcfed.ratelog import RateLimitedWarnings
from kcfed.server.state import ServerState, normal_args
from kcfed.server.strategy.base import Arrays, ClientRes, Failure, Strategy, TaskIns

log = logging.getLogger(__name__)

__all__ = [
    "INFLIGHT_MIN_BYTES",
    "INFLIGHT_MODELS",
    "BaseModelStore",
    "NoFitError",
    "NotEnoughClientsError",
    "RoundEngine",
    "parse_inflight_mb",
]

INFLIGHT_MIN_BYTES = 64 << 20
"""The smallest automatic budget of replies in flight (64 MiB)."""
INFLIGHT_MODELS = 4
"""The automatic budget is this many of the exchange's largest model (or the minimum above)."""


KEEP_EXCHANGES = 4
"""Exchanges whose per-client outcomes the engine keeps (to call a late reply a duplicate)."""
MAX_CLOSED_TASKS = 100_000
"""Closed task ids remembered (a reply to an older one is an ``unknown_task``)."""


def parse_inflight_mb(text: str) -> int | str | None:
    """A ``--max-inflight-mb`` value as ``max_inflight_bytes``: ``auto``, ``0`` (no limit: every
    reply may come at once) or a number of MiB. ``ValueError`` otherwise."""
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        mib = float(text)
    except ValueError:
        mib = -1.0
    if not 0 <= mib < math.inf:
        raise ValueError(f"expected auto, 0 or a number of MiB, got {text!r}")
    return None if mib == 0 else max(1, int(mib * 1024 * 1024))


class NotEnoughClientsError(KcfedError):
    """Fewer clients than ``min_clients`` were connected within the join timeout."""


class NoFitError(KcfedError):
    """Rounds ran, but not one fit of any client succeeded in them."""


class BaseModelStore(Protocol):
    """Where new base models go (:class:`kcfed.server.registry.BaseModelRegistry`)."""

    def load(self) -> tuple[dict[str, Arrays], dict[str, dict[str, Any]]]: ...

    def add(self, name: str, arrays: Arrays, meta: dict[str, Any]) -> str: ...


_KEY_OF: dict[type, str] = {Hello: "hello", Reply: "reply", ErrorMsg: "reply"}
"""The key kind (``kcfed/<fed>/<kind>/<id>``) each client message must arrive on."""


@dataclass
class _Pending:
    task_id: str
    client_id: str
    op: str
    server_round: int
    sent: dict[str, dict[str, tuple[tuple[int, ...], str]]]  # model -> name -> (shape, dtype)
    sent_at: float
    reserved: int = 0  # bytes of the in-flight budget this task's reply may use
    expect: int = 0  # the size its reply should have (a fit's: the task's arrays)
    held: bool = False  # the client said its answer is held (until the server pulls it)


@dataclass
class _Group:
    """One task sent to several clients: its frame (and the held variant, made on demand)."""

    task_id: str
    ins: TaskIns
    payload: Any
    sent: dict[str, dict[str, tuple[tuple[int, ...], str]]]
    msg: Task
    reply_bytes: int
    held_payload: Any = None


class RoundEngine:
    """Runs ``num_rounds`` rounds of ``strategy`` over ``transport``.

    Args:
        num_rounds: the round limit (the strategy may stop earlier).
        min_clients: clients that must be connected before a round starts.
        round_timeout: seconds the engine waits for the replies of one exchange.
        join_timeout: seconds it waits for ``min_clients`` before giving up with
            :class:`NotEnoughClientsError`.
        state: where checkpoints and the metrics log go; a folder with a completed round is
            resumed from.
        strategy_args: the arguments the strategy was built with, recorded in ``state.json``
            (a resume with other ones is refused: :meth:`ServerState.check_resume`).
        run_id: this run's id in every record (default: a new random one).
        on_record: called with every metrics record (progress display).
        monitor: called, on the engine's thread, with :meth:`snapshot` whenever membership,
            the phase of a round or its deadline change (at most every 0.2 s for rejections):
            the live dashboard's feed. It must be quick and must not raise.
        max_parallel: at most this many tasks out at once in an exchange (``None``: all at
            once). Clients on one host then take turns instead of all training together: with
            ``max_parallel`` = the host's cores a round of many local clients runs at the speed
            of the cores, without the time slicing of more busy processes than cores (Flower's
            simulation limits its actors the same way). The next task goes out as soon as one
            is settled; a client that left before its turn counts as ``not_connected``.
        max_inflight_bytes: the budget of model-sized replies in flight at once (see the
            module's docstring): ``"auto"`` (default) is :data:`INFLIGHT_MODELS` of the
            exchange's largest task model, at least :data:`INFLIGHT_MIN_BYTES`; an int is that
            many bytes; ``None`` lets every reply come at once. One reply always may, however
            large.
    """

    def __init__(
        self,
        strategy: Strategy,
        transport: ServerTransport,
        *,
        num_rounds: int,
        min_clients: int = 1,
        round_timeout: float = 600.0,
        join_timeout: float = 300.0,
        state: ServerState | None = None,
        server_id: str | None = None,
        strategy_spec: str = "",
        strategy_args: Mapping[str, Any] | None = None,
        run_id: str | None = None,
        on_record: Callable[[dict[str, Any]], None] | None = None,
        poll_interval: float = 0.25,
        registry: BaseModelStore | None = None,
        monitor: Callable[[dict[str, Any]], None] | None = None,
        max_parallel: int | None = None,
        max_inflight_bytes: int | str | None = "auto",
    ) -> None:
        if max_parallel is not None and max_parallel < 1:
            raise ValueError(f"max_parallel must be >= 1, got {max_parallel}")
        if not (max_inflight_bytes in (None, "auto") or (
            isinstance(max_inflight_bytes, int) and not isinstance(max_inflight_bytes, bool)
            and max_inflight_bytes >= 1
        )):
            raise ValueError(
                "max_inflight_bytes must be 'auto', None or an int >= 1,"
                f" got {max_inflight_bytes!r}"
            )
        self.max_parallel = max_parallel
        self.max_inflight_bytes = max_inflight_bytes
        self.holds = 0  # tasks sent with hold_reply, over the run
        self.lane_replies = 0  # accepted replies that came by lane ref (same host), over the run
        if num_rounds < 1:
            raise ValueError(f"num_rounds must be >= 1, got {num_rounds}")
        if min_clients < 1:
            raise ValueError(f"min_clients must be >= 1, got {min_clients}")
        if not round_timeout > 0 or not join_timeout > 0:
            raise ValueError("round_timeout and join_timeout must be > 0")
        self.strategy = strategy
        self.transport = transport
        self.num_rounds = int(num_rounds)
        self.min_clients = int(min_clients)
        self.round_timeout = float(round_timeout)
        self.join_timeout = float(join_timeout)
        self.state = state
        self.server_id = server_id or f"server-{uuid.uuid4().hex[:8]}"
        self.strategy_spec = strategy_spec or getattr(strategy, "name", type(strategy).__name__)
        self.strategy_args = None if strategy_args is None else normal_args(strategy_args)
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.on_record = on_record
        self.poll_interval = poll_interval
        self.registry = registry
        self.alive: set[str] = set()
        self.greeted: set[str] = set()
        self.claims = InstanceClaims()  # which process (instance) holds each client id
        self._refused: set[tuple[str, str]] = set()  # (id, instance) refused and logged
        self.fits_ok = 0  # successful fit results in this run's rounds
        self.rounds_run = 0  # rounds this run completed (not those it resumed after)
        self._fit_failures: Counter[str] = Counter()  # this run's failed fits by reason
        self._first_fit_failure = ""
        self.rejections: Counter[str] = Counter()
        self.failures: Counter[str] = Counter()
        self.current_round = 0
        self._pending: dict[tuple[str, str], _Pending] = {}
        self._inflight = 0  # bytes reserved by the pending tasks' replies
        self._budget: int | None = None  # the current exchange's in-flight budget
        self._holding: deque[tuple[str, str]] = deque()  # held answers, in the order announced
        self._local: set[str] = set()  # clients whose last large reply came in shared memory
        # (task, client) answered, and failed (timed out, disconnected, rejected): kept for the
        # last KEEP_EXCHANGES exchanges, so a late reply is told "duplicate" from "stale"; older
        # ones are dropped (a long federation must not grow by clients x rounds), and a reply to
        # one of their tasks is "stale"
        self._done: set[tuple[str, str]] = set()
        self._failed: set[tuple[str, str]] = set()
        self._exchanges: deque[set[str]] = deque()  # the task ids of the latest exchanges
        self._warn = RateLimitedWarnings(log)
        self._closed_tasks: set[str] = set()  # the last MAX_CLOSED_TASKS closed task ids
        self._closed_order: deque[str] = deque()
        self._round_rejections: Counter[str] = Counter()
        self._state_name = "waiting"
        self.monitor = monitor
        self._phase = "waiting"
        self._deadline: float | None = None  # wall-clock end of the current exchange
        self._notified = 0.0
        self._dirty = False

    # -- membership --------------------------------------------------------------------------
    @property
    def ready(self) -> list[str]:
        """Clients that are alive (liveliness token) and have said hello, sorted."""
        return sorted(self.alive & self.greeted)

    def snapshot(self) -> dict[str, Any]:
        """What the engine knows now (copies): membership, round, phase, deadline, counters."""
        return {
            "time": time.time(),
            "server_id": self.server_id,
            "strategy": self.strategy_spec,
            "state": self._state_name,
            "phase": self._phase,
            "round": self.current_round,
            "num_rounds": self.num_rounds,
            "min_clients": self.min_clients,
            "round_timeout": self.round_timeout,
            "deadline": self._deadline,
            "alive": sorted(self.alive),
            "ready": self.ready,
            "pending": sorted({p.client_id for p in self._pending.values()}),
            "rejections": dict(self.rejections),
            "failures": dict(self.failures),
        }

    def _notify(self, force: bool = True) -> None:
        if self.monitor is None:
            return
        now = time.monotonic()
        if not force and now - self._notified < 0.2:
            self._dirty = True
            return
        self._notified, self._dirty = now, False
        try:
            self.monitor(self.snapshot())
        except Exception as exc:  # a broken monitor must not stop the federation
            log.warning("monitor failed: %r; disabled", exc)
            self.monitor = None

    def _next_event(self, timeout: float) -> Event | None:
        ev = self.transport.next_event(timeout)
        if self._dirty:
            self._notify(force=False)
        return ev

    def _reject(self, reason: str, detail: str, client_id: str | None, key: str = "") -> None:
        self.rejections[reason] += 1
        self._round_rejections[reason] += 1
        self._notify(force=False)
        self._warn(reason, "rejected a message from %s (%s): %s", client_id or key or "?", reason,
                   detail)

    def _welcome(self, cid: str, *, new: bool) -> None:
        msg = Welcome(client_id=cid, server_id=self.server_id, server_round=self.current_round,
                      lane=self.transport.lane_for(cid),
                      instance=self.claims.owner.get(cid, ""))
        self.transport.send(cid, encode(msg))
        if new:
            log.info("client %s connected (%d ready)", cid, len(self.ready))

    def _refuse_duplicate(self, cid: str, instance: str) -> None:
        """Answer a hello of a second process claiming ``cid`` with ``duplicate_id``."""
        first = (cid, instance) not in self._refused
        if first and len(self._refused) < 10_000:
            self._refused.add((cid, instance))
        if first:
            self.rejections[DUPLICATE_ID] += 1
            self._round_rejections[DUPLICATE_ID] += 1
            log.warning("refused a second client with id %s (%s): that id is already connected"
                        " from another process; give each client its own --id", cid, DUPLICATE_ID)
            self._notify(force=False)
        msg = ErrorMsg(client_id=cid, code=DUPLICATE_ID, instance=instance,
                       message=f"client id {cid!r} is already connected from another process;"
                       " give each client its own --id")
        self.transport.send(cid, encode(msg))

    def _handle(self, ev: Event, results: list[ClientRes], failures: list[Failure]) -> None:
        cid = ev.client_id
        if ev.kind == "joined" and cid:
            was_ready = cid in self.alive and cid in self.greeted
            self.alive.add(cid)
            self.claims.joined(cid)
            if cid in self.greeted and not was_ready:
                self._welcome(cid, new=True)
            self._notify()
        elif ev.kind == "left" and cid:
            self.alive.discard(cid)
            self.greeted.discard(cid)
            self.claims.left(cid)
            self._refused = {r for r in self._refused if r[0] != cid}
            self._local.discard(cid)
            for key, p in list(self._pending.items()):
                if p.client_id == cid:
                    self._fail(key, "disconnected", "its liveliness token went away", failures)
            log.info("client %s left (%d ready)", cid, len(self.ready))
            self._notify()
        elif ev.kind == "rejected":
            self._reject(ev.reason, ev.detail, cid, ev.key)
        elif ev.kind == "message":
            self._handle_message(ev, results, failures)

    def _handle_message(self, ev: Event, results: list[ClientRes], failures: list[Failure]) -> None:
        msg, cid = ev.message, ev.client_id
        if cid is None:
            self._reject("bad_key", f"message on key {ev.key!r}", None, ev.key)
            return
        want = _KEY_OF.get(type(msg))
        got = kind_of(ev.key) if ev.key else None
        if want is not None and got is not None and got != want:
            # under access control a client may put on its own hello and reply keys: the key's
            # kind must match the message's too
            self._reject("wrong_key", f"{msg.kind} on a {got} key", cid, ev.key)
            return
        if isinstance(msg, Hello):
            if msg.client_id != cid:
                self._reject("client_mismatch", f"hello claims {msg.client_id!r}", cid)
                return
            if not self.claims.claim(cid, msg.instance):
                self._refuse_duplicate(cid, msg.instance)
                return
            new = cid not in self.greeted
            self.greeted.add(cid)
            if cid in self.alive:
                self._welcome(cid, new=new)
            if new:
                self._notify()
        elif isinstance(msg, Reply):
            if ev.nbytes >= SHM_MIN_BYTES:  # only frames this large may use shared memory
                (self._local.add if ev.shm else self._local.discard)(cid)
            self._handle_reply(msg, cid, results, failures, ev)
        elif isinstance(msg, ErrorMsg):
            key = (msg.task_id or "", cid)
            if msg.client_id not in (None, cid):
                self._reject("client_mismatch", f"error claims {msg.client_id!r}", cid)
            elif key in self._pending:
                self._fail(key, "client_error", f"{msg.code}: {msg.message}", failures)
            else:
                self._reject(f"client_reported_{msg.code}"[:64], msg.message, cid)
        else:
            self._reject("unexpected_kind", f"{type(msg).__name__} sent by a client", cid)

    # -- replies -----------------------------------------------------------------------------
    def _fail(
        self, key: tuple[str, str], reason: str, detail: str, failures: list[Failure]
    ) -> None:
        p = self._pending.pop(key)
        self._inflight -= p.reserved
        self._failed.add((p.task_id, p.client_id))  # the engine's strings, not a message's
        self.failures[reason] += 1
        failures.append(Failure(p.client_id, p.op, reason, detail))  # type: ignore[arg-type]
        self._notify(force=False)
        log.warning("client %s failed %s: %s (%s)", p.client_id, p.op, reason, detail)

    def _handle_reply(
        self, msg: Reply, cid: str, results: list[ClientRes], failures: list[Failure],
        ev: Event | None = None,
    ) -> None:
        if msg.client_id != cid:
            self._reject("client_mismatch", f"reply on {cid}'s key claims {msg.client_id!r}", cid)
            return
        key = (msg.task_id, cid)
        p = self._pending.get(key)
        if p is None:
            if key in self._done:
                reason = "duplicate"
            elif key in self._failed or msg.task_id in self._closed_tasks:
                reason = "stale"
            else:
                reason = "unknown_task"
            self._reject(reason, f"reply to task {msg.task_id!r}", cid)
            return
        if msg.server_round != p.server_round:
            self._reject("wrong_round", f"round {msg.server_round}, task is {p.server_round}", cid)
            return
        if msg.status == "error":
            self._fail(key, "client_error", msg.error or "client reported an error", failures)
            return
        if msg.status == "held":
            if p.held:
                self._reject("duplicate", f"second held reply to task {msg.task_id!r}", cid)
                return
            if msg.results:
                self._fail(key, "models", "a held reply carries results", failures)
                return
            p.held = True
            self._inflight -= p.reserved  # its answer waits at the client until pulled
            p.reserved = 0
            self._holding.append(key)
            return
        problem = _check_results(msg, p, checked=ev is not None and ev.finite_checked,
                                 nonfinite=ev.nonfinite if ev is not None else None)
        if problem is not None:
            reason, detail = problem
            self._fail(key, reason, detail, failures)
            return
        self._pending.pop(key)
        self._inflight -= p.reserved
        # kept for KEEP_EXCHANGES exchanges: the task's shared id and the engine's client id,
        # not the reply's decoded copies (two strings and a tuple less per client and round)
        self._done.add((p.task_id, p.client_id))
        if ev is not None and ev.lane:
            self.lane_replies += 1
        for model, r in msg.results.items():
            res = ClientRes(
                client_id=cid,
                op=p.op,  # type: ignore[arg-type]
                model=model,
                num_examples=r.num_examples,
                metrics=dict(r.metrics),
                loss=r.loss,
                arrays=dict(r.arrays),
                arrays_kind=r.arrays_kind,
            )
            if p.op == "fit" and self.strategy.streaming:
                self.strategy.accumulate_fit(p.server_round, res)
                res = ClientRes(
                    res.client_id,
                    res.op,
                    model,
                    res.num_examples,
                    res.metrics,
                    res.loss,
                    {},
                    res.arrays_kind,
                )
            results.append(res)

    # -- exchanges ---------------------------------------------------------------------------
    def pump(self, timeout: float) -> None:
        """Handle network events for up to ``timeout`` seconds (between rounds, while waiting)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            ev = self._next_event(max(0.0, min(left, self.poll_interval)))
            if ev is not None:
                self._handle(ev, [], [])
            if left <= 0:
                return

    def exchange(
        self, server_round: int, tasks: Sequence[TaskIns]
    ) -> tuple[list[ClientRes], list[Failure]]:
        """Send ``tasks``, wait for their replies until the deadline, return what came back."""
        results: list[ClientRes] = []
        failures: list[Failure] = []
        task_ids: list[str] = []
        groups: list[_Group] = []
        waiting: deque[tuple[int, str]] = deque()  # (group, client) not sent yet

        def payload_of(msg: Task) -> Any:  # once per group, however many clients receive it
            return self.transport.prepare_message(msg)  # straight into shared memory if it can

        for t in tasks:
            task_id = f"r{server_round}-{t.op}-{uuid.uuid4().hex[:12]}"
            task_ids.append(task_id)
            msg = Task(
                task_id=task_id,
                server_round=server_round,
                op=t.op,
                models={m: dict(a) for m, a in t.models.items()},
                config=dict(t.config),
                timeout_s=self.round_timeout,
            )
            payload = payload_of(msg)
            sent = {
                m: {n: (tuple(a.shape), a.dtype.str) for n, a in arrays.items()}
                for m, arrays in msg.models.items()
            }
            waiting.extend((len(groups), cid) for cid in t.client_ids)
            # a fit's reply is a delta of the arrays sent: about as large as the task's models
            size = sum(a.nbytes for m in msg.models.values() for a in m.values())
            groups.append(_Group(task_id, t, payload, sent, msg, size if t.op == "fit" else 0))
        limit = self.max_parallel or max(1, len(waiting))
        unsent = Counter(g for g, _ in waiting)
        self._budget = self._inflight_budget(max((g.reply_bytes for g in groups), default=0))
        self._inflight = 0
        self._holding.clear()

        def dispatch() -> None:
            by_group: dict[tuple[int, bool], list[str]] = {}
            ready = set(self.ready)
            while waiting and len(self._pending) < limit:
                g, cid = waiting.popleft()
                unsent[g] -= 1
                group = groups[g]
                if cid not in ready:
                    self.failures["not_connected"] += 1
                    failures.append(Failure(cid, group.ins.op, "not_connected", "not connected"))
                    continue
                size = 0 if cid in self._local else group.reply_bytes
                hold = not self._room(size)
                self._pending[(group.task_id, cid)] = _Pending(
                    group.task_id, cid, group.ins.op, server_round, group.sent, time.monotonic(),
                    reserved=0 if hold else size, expect=group.reply_bytes,
                )
                self._inflight += 0 if hold else size
                by_group.setdefault((g, hold), []).append(cid)
            for (g, hold), targets in by_group.items():
                group = groups[g]
                if hold:
                    self.holds += len(targets)
                    if group.held_payload is None:  # the same task, asking to hold the answer
                        held = group.msg.model_copy(update={"hold_reply": True})
                        group.held_payload = payload_of(held)
                self.transport.send_many(targets, group.held_payload if hold else group.payload)
            for g in list(unsent):
                if unsent[g] == 0:  # every client of the group has it: let its frames go
                    groups[g].payload = groups[g].held_payload = None
                    del unsent[g]

        def pull() -> None:
            while self._holding:
                p = self._pending.get(self._holding[0])
                if p is None:  # failed meanwhile
                    self._holding.popleft()
                    continue
                # what the answer must hold (the deltas of the arrays sent), not what the client
                # says: a client cannot stall the others' uploads by announcing a huge answer,
                # nor slip past the budget with a tiny one
                size = p.expect
                if not self._room(size):
                    return
                self._holding.popleft()
                p.reserved = size
                self._inflight += size
                left = max(1.0, deadline - time.monotonic())
                up = Task(task_id=p.task_id, server_round=p.server_round, op=p.op,  # type: ignore[arg-type]
                          timeout_s=left, upload=True)
                self.transport.send(p.client_id, encode(up))

        deadline = time.monotonic() + self.round_timeout
        dispatch()
        self._phase = tasks[0].op if tasks else self._phase
        self._deadline = time.time() + self.round_timeout
        self._notify()
        while self._pending or waiting:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ev = self._next_event(min(left, self.poll_interval))
            if ev is not None:
                self._handle(ev, results, failures)
            if self._holding:
                pull()
            if waiting:
                dispatch()
        for g, cid in waiting:  # never sent: the round's time ran out before their turn
            self.failures["timeout"] += 1
            failures.append(Failure(cid, groups[g].ins.op, "timeout",
                                    f"not sent within {self.round_timeout:g} s (max_parallel)"))
        waiting.clear()
        groups.clear()
        for key in list(self._pending):
            self._fail(key, "timeout", f"no reply within {self.round_timeout:g} s", failures)
        self._holding.clear()
        self._inflight = 0
        self._close_tasks(task_ids)
        self.transport.end_exchange()  # lane slots of two exchanges ago may be rewritten now
        self._deadline = None
        self._phase = "aggregating"
        self._notify()
        return results, failures

    def _close_tasks(self, task_ids: Sequence[str]) -> None:
        """Remember an exchange's tasks as closed; forget the bookkeeping of old exchanges."""
        for tid in task_ids:
            if tid not in self._closed_tasks:
                self._closed_tasks.add(tid)
                self._closed_order.append(tid)
        while len(self._closed_order) > MAX_CLOSED_TASKS:
            self._closed_tasks.discard(self._closed_order.popleft())
        self._exchanges.append(set(task_ids))
        if len(self._exchanges) > KEEP_EXCHANGES:
            old = self._exchanges.popleft()
            self._done = {k for k in self._done if k[0] not in old}
            self._failed = {k for k in self._failed if k[0] not in old}

    def _inflight_budget(self, largest: int) -> int | None:
        if self.max_inflight_bytes == "auto":
            return max(INFLIGHT_MIN_BYTES, INFLIGHT_MODELS * largest)
        return self.max_inflight_bytes  # type: ignore[return-value]

    def _room(self, size: int) -> bool:
        """Whether a reply of ``size`` bytes may come now (one always may)."""
        return (self._budget is None or size == 0 or self._inflight == 0
                or self._inflight + size <= self._budget)

    def wait_for_clients(self, n: int, timeout: float) -> list[str]:
        """Wait until ``n`` clients are ready; raise :class:`NotEnoughClientsError` on timeout."""
        deadline = time.monotonic() + timeout
        last_status = 0.0
        while len(self.ready) < n:
            now = time.monotonic()
            if now >= deadline:
                raise NotEnoughClientsError(
                    f"only {len(self.ready)} of the {n} clients needed (min_clients) were"
                    f" connected within {timeout:g} s"
                    + (f": {', '.join(self.ready)}" if self.ready else "")
                )
            if now - last_status > 2.0:
                self._publish_status("waiting")
                last_status = now
            ev = self._next_event(min(deadline - now, self.poll_interval))
            if ev is not None:
                self._handle(ev, [], [])
        return self.ready

    def _announce_finished(self, repeats: int = 3, interval: float = 0.2) -> None:
        """Say "finished" a few times, handling events between: plain pub/sub gives no
        delivery guarantee to a subscriber that is busy or reconnecting, and the session may
        close right after."""
        for _ in range(repeats):
            self._publish_status("finished")
            self.pump(interval)

    def _publish_status(self, state: str) -> None:
        changed = state != self._state_name
        self._state_name = state
        if state != "running":
            self._phase = state
        if changed or state == "running":
            self._notify()
        msg = Status(
            server_id=self.server_id,
            state=state,  # type: ignore[arg-type]
            server_round=self.current_round,
            num_rounds=self.num_rounds,
            num_clients=len(self.ready),
        )
        try:
            self.transport.publish_status(encode(msg))
        except Exception as exc:
            log.debug("status not published: %r", exc)

    def _fetch_initial_parameters(self) -> None:
        for cid in self.ready:
            results, _ = self.exchange(0, [TaskIns("get_parameters", (cid,))])
            for r in results:
                if r.arrays:
                    log.info("initial parameters taken from client %s", cid)
                    self.strategy.set_initial_parameters(r.arrays)
                    return
        raise KcfedError("no client returned initial parameters (get_parameters)")

    # -- the loop ----------------------------------------------------------------------------
    def _emit(self, record: dict[str, Any]) -> None:
        record = {**record, "run_id": self.run_id}
        if self.state is not None:
            self.state.append_metrics(record)
        if self.on_record is not None:
            self.on_record(record)

    def run(self) -> dict[str, Arrays]:
        """Run the federation; returns the final global model(s)."""
        start = 1
        final_done = False
        resumes: str | None = None
        if self.registry is not None:
            models, meta = self.registry.load()
            self.strategy.set_base_models(models, meta)
        if self.state is not None:
            meta_file = self.state.read_meta() or {}
            final_done = bool(meta_file.get("final_done"))
            resume = self.state.load()
            if resume is not None:
                self.strategy.load_state_dict(resume.strategy_state, resume.models)
                start = resume.completed_round + 1
                resumes = str(resume.meta.get("run_id") or "") or None
                self.state.truncate_metrics(resume.completed_round)
                log.info("resuming after round %d from %s", resume.completed_round, self.state.root)
        self.current_round = start - 1
        self._emit(
            {
                "event": "start",
                "time": time.time(),
                "server_id": self.server_id,
                "strategy": self.strategy_spec,
                "start_round": start,
                "num_rounds": self.num_rounds,
                "resumes": resumes,
                **({} if self.strategy_args is None else {"strategy_args": self.strategy_args}),
            }
        )
        self.rounds_run = 0
        try:
            if start > self.num_rounds and final_done:
                log.info("all %d rounds are already complete", self.num_rounds)
                self._announce_finished()
                return self.strategy.global_models()
            fetch = False
            if not self.strategy.global_models():
                fetch = self.strategy.initialize_parameters() is None
            self.wait_for_clients(self.min_clients, self.join_timeout)
            if fetch:
                self._fetch_initial_parameters()
            for server_round in range(start, self.num_rounds + 1):
                self.current_round = server_round
                self.wait_for_clients(self.min_clients, self.join_timeout)
                record = self._round(server_round)
                self.rounds_run += 1
                self._emit(record)
                if self.strategy.should_stop(server_round):
                    log.info("strategy stopped after round %d", server_round)
                    break
            self._final()
            self._announce_finished()
        finally:
            self._warn.flush()
            self._emit(
                {
                    "event": "end",
                    "time": time.time(),
                    "round": self.current_round,
                    "rejections": dict(self.rejections),
                    "failures": dict(self.failures),
                }
            )
        return self.strategy.global_models()

    def no_fit_reason(self) -> str | None:
        """Why this run's rounds brought no successful fit (one line), or ``None`` if some fit
        succeeded or no round ran."""
        ran = self.rounds_run
        if not ran or self.fits_ok:
            return None
        rounds = f"{ran} round{'s' if ran != 1 else ''}"
        if not self._fit_failures:
            return f"no fit succeeded in {rounds}: the strategy sent no fit task"
        counts = ", ".join(f"{r} x{n}" for r, n in self._fit_failures.most_common())
        return (f"no fit succeeded in {rounds} (failures: {counts}; first:"
                f" {self._first_fit_failure})")

    def _persist_knowledge(self) -> list[str]:
        new = self.strategy.pop_base_models()
        if not new:
            return []
        if self.registry is None:
            log.warning("no base-model registry: %d new base models not kept", len(new))
            return []
        names = []
        for name, (arrays, meta) in new.items():
            names.append(self.registry.add(name, arrays, meta))
            log.info("new base model %s (%s)", names[-1], meta.get("origin", "?"))
        return names

    def _final(self) -> None:
        """The strategy's tasks after the last round (e.g. KAM uploads), then mark it done."""
        failures_before = Counter(self.failures)
        tasks = self.strategy.configure_final(self.current_round, self.ready)
        metrics: dict[str, Any] = {}
        if tasks:
            results, failures = self.exchange(self.current_round, tasks)
            metrics = self.strategy.aggregate_final(self.current_round, results, failures)
        added = self._persist_knowledge()
        if tasks or added:
            self._emit({"event": "final", "round": self.current_round, "time": time.time(),
                        "final": _clean(metrics), "new_base_models": added,
                        "failures": dict(self.failures - failures_before)})
        if self.state is not None:
            self.state.mark_final_done()

    def _round(self, server_round: int) -> dict[str, Any]:
        t0 = time.monotonic()
        failures_before = Counter(self.failures)
        holds_before, lanes_before = self.holds, self.lane_replies
        self._publish_status("running")
        assign_tasks = self.strategy.configure_assign(server_round, self.ready)
        assign_metrics: dict[str, Any] = {}
        if assign_tasks:
            assign_res, assign_fail = self.exchange(server_round, assign_tasks)
            assign_metrics = self.strategy.aggregate_assign(server_round, assign_res, assign_fail)
        clients = self.ready
        fit_tasks = self.strategy.configure_fit(server_round, clients)
        fit_res, fit_fail = self.exchange(server_round, fit_tasks)
        self.fits_ok += len(fit_res)
        self._fit_failures.update(f.reason for f in fit_fail)
        if fit_fail and not self._first_fit_failure:
            f = fit_fail[0]
            self._first_fit_failure = f"{f.client_id}: {f.reason}: {f.detail}"[:300]
        fit_metrics = self.strategy.aggregate_fit(server_round, fit_res, fit_fail)
        eval_tasks = self.strategy.configure_evaluate(server_round, self.ready)
        eval_metrics: dict[str, Any] = {}
        eval_res: list[ClientRes] = []
        if eval_tasks:
            eval_res, eval_fail = self.exchange(server_round, eval_tasks)
            eval_metrics = self.strategy.aggregate_evaluate(server_round, eval_res, eval_fail)
        server_metrics = self.strategy.evaluate(server_round) or {}
        added = self._persist_knowledge()
        duration = time.monotonic() - t0
        if self.state is not None:
            self.state.save_round(
                server_round,
                self.strategy.global_models(),
                self.strategy.state_dict(),
                {
                    "strategy": self.strategy_spec,
                    **({} if self.strategy_args is None
                       else {"strategy_args": self.strategy_args}),
                    "num_rounds": self.num_rounds,
                    "server_id": self.server_id,
                    "run_id": self.run_id,
                },
            )
        round_failures = self.failures - failures_before
        # rejections since the previous round record: those that arrived between rounds count
        # in the next round's record (and always in rejections_total)
        since, self._round_rejections = self._round_rejections, Counter()
        return {
            "event": "round",
            "round": server_round,
            "time": time.time(),
            "duration_s": round(duration, 4),
            "num_clients": len(clients),
            "assign": _clean(assign_metrics),
            "fit": _clean(fit_metrics),
            "evaluate": _clean(eval_metrics),
            "server_evaluate": _clean(server_metrics),
            "fit_clients": _per_client(fit_res),
            "evaluate_clients": _per_client(eval_res),
            "new_base_models": added,
            "failures": dict(round_failures),
            "held_replies": self.holds - holds_before,
            "lane_replies": self.lane_replies - lanes_before,
            "rejections": dict(since),
            "rejections_total": dict(self.rejections),
        }


def _per_client(results: Sequence[ClientRes]) -> dict[str, dict[str, Any]]:
    """Each client's metrics by client id (``client/model`` if it had several models)."""
    counts = Counter(r.client_id for r in results)
    out: dict[str, dict[str, Any]] = {}
    for r in results:
        key = r.client_id if counts[r.client_id] == 1 else f"{r.client_id}/{r.model}"
        out[key] = {**_clean(r.metrics), "model": r.model, "loss": r.loss,
                    "num_examples": r.num_examples}
    return out


def _clean(metrics: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in metrics.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def _check_results(
    msg: Reply, p: _Pending, checked: bool = False, nonfinite: str | None = None
) -> tuple[str, str] | None:
    """The first problem of a reply against its task, as (reason, detail), or None.

    With ``checked``, the transport already looked for NaN/Inf in every float array while it
    decoded the reply (on its own thread), and ``nonfinite`` names the first bad one.
    """
    if msg.op != p.op:
        return "wrong_op", f"reply is for {msg.op}, task was {p.op}"
    if p.op in ("fit", "evaluate") and set(msg.results) != set(p.sent):
        return "models", f"results for {sorted(msg.results)}, task sent {sorted(p.sent)}"
    if p.op == "get_parameters" and not msg.results:
        return "models", "no parameters returned"
    for model, r in msg.results.items():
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
            for name, a in r.arrays.items():
                shape, dtype = sent[name]
                if tuple(a.shape) != shape:
                    return "shape", f"{model}/{name}: shape {tuple(a.shape)}, expected {shape}"
                if a.dtype.str != dtype:
                    return "dtype", f"{model}/{name}: dtype {a.dtype.str}, expected {dtype}"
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
