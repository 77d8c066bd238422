"""The round engine: a loop that takes a strategy and a transport.

:meth:`RoundEngine.run` waits for ``min_clients``, then runs each round
(:meth:`RoundEngine._round`): an exchange per phase (probes, fit, evaluate:
:meth:`RoundEngine.exchange`), the strategy's aggregation of what came back, a checkpoint and a
:class:`~kcfed.server.records.RoundRecord`. The strategy only decides what to send and how to
aggregate (:mod:`kcfed.server.strategy.base`); the engine runs over five named parts:

- :mod:`kcfed.server.membership`: who is ready (liveliness token plus a ``hello``), one process
  per client id;
- :mod:`kcfed.server.flow`: which task goes out when (``max_parallel``) and which reply may come
  when (the byte budget of replies in flight, held replies pulled in turn);
- :mod:`kcfed.server.checks`: every reply against the task it answers, and the reason a message
  tied to no pending task is rejected;
- :mod:`kcfed.server.records`: the records of ``metrics.jsonl`` (and ``on_record``), each with
  the ``run_id`` of this run.
- :mod:`kcfed.server.secure`: with ``secure``, the fit phase's secure aggregation (groups,
  stages 1-3, one weighted result per group; :meth:`RoundEngine._secure_fit`).

It owns the bounded waits (``min_clients`` with a join timeout, a deadline per exchange), the
counting of failures and of rejected messages by reason (logged: the first few of each reason,
then a periodic summary, so a flood cannot stall the loop), checkpoints and the metrics log. A
client that leaves, or whose held answer is not pulled in before the deadline, fails as any
other.

:attr:`RoundEngine.rounds_run` and :attr:`RoundEngine.fits_ok` tell whether the run's rounds
brought any successful fit; :meth:`RoundEngine.no_fit_reason` says why not, with the failed fits
counted by reason (:func:`kcfed.server.run_server` raises :class:`NoFitError` with it).
"""

from __future__ import annotations

import dataclasses
import logging
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from kcfed.errors import KcfedError
from kcfed.protocol.codec import encode
from kcfed.protocol.compress import NONE, Codec, decode_result, parse_codec, split, wire_nbytes
from kcfed.protocol.keys import kind_of
from kcfed.protocol.messages import (
    DUPLICATE_ID,
    LAYOUT_MISMATCH,
    DataLayout,
    ErrorMsg,
    Hello,
    Reply,
    SecAggMasked,
    SecAggReveal,
    SecAggSettings,
    SecAggShares,
    Status,
    Task,
    Welcome,
)
from kcfed.protocol.transport import SHM_MIN_BYTES, Event, ServerTransport
from kcfed.ratelog import RateLimitedWarnings
from kcfed.server.checks import Pending, Sent, Tasks, check_reply
from kcfed.server.flow import INFLIGHT_MIN_BYTES, INFLIGHT_MODELS, FlowControl, parse_inflight_mb
from kcfed.server.membership import Membership
from kcfed.server.records import (
    EndRecord,
    FinalRecord,
    Record,
    RoundRecord,
    StartRecord,
    clean,
    per_client,
)
from kcfed.server.secure import SecureSettings, SecureStep, check_secure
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


class NotEnoughClientsError(KcfedError):
    """Fewer clients than ``min_clients`` were connected within the join timeout."""


class NoFitError(KcfedError):
    """Rounds ran, but not one fit of any client succeeded in them."""


class BaseModelStore(Protocol):
    """Where new base models go (:class:`kcfed.server.registry.BaseModelRegistry`)."""

    def load(self) -> tuple[dict[str, Arrays], dict[str, dict[str, Any]]]: ...

    def add(self, name: str, arrays: Arrays, meta: dict[str, Any]) -> str: ...


_KEY_OF: dict[type, str] = {Hello: "hello", Reply: "reply", ErrorMsg: "reply",
                            SecAggShares: "reply", SecAggMasked: "reply", SecAggReveal: "reply"}
"""The key kind (``kcfed/<fed>/<kind>/<id>``) each client message must arrive on."""


@dataclass
class _Group:
    """One task sent to several clients: its frame (and the held variant, made on demand)."""

    task_id: str
    ins: TaskIns
    payload: Any
    sent: Sent
    msg: Task
    reply_bytes: int  # a fit's reply is a delta of the arrays sent (in the federation's codec)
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
            once; :mod:`kcfed.server.flow`). A client that left before its turn counts as
            ``not_connected``.
        max_inflight_bytes: the budget of model-sized replies in flight at once
            (:mod:`kcfed.server.flow`): ``"auto"`` (default) is :data:`INFLIGHT_MODELS` of the
            exchange's largest task model, at least :data:`INFLIGHT_MIN_BYTES`; an int is that
            many bytes; ``None`` lets every reply come at once. One reply always may, however
            large.
        data_layout: the federation's data layout: a hello that says another one is refused
            with an ``error`` of code ``layout`` naming the difference (``None``: not checked;
            :class:`~kcfed.protocol.messages.DataLayout`).
        compress: the federation's update compression (``none``, ``fp16``, ``int8``,
            ``topk:F``; :mod:`kcfed.protocol.compress`): every fit task names it, and each reply's
            delta is checked and decompressed before the strategy sees it (float arrays of the
            shapes and dtypes sent). Each round record's ``compression`` has the fit replies'
            bytes on the wire against their float bytes.
        secure: secure aggregation's settings (:mod:`kcfed.server.secure`; ``None``: off).
            The server then sees each group's sum of deltas only; a strategy or codec that
            needs single deltas is refused with ``ValueError`` (:func:`check_secure`). Each
            round record's ``secagg`` lists the round's groups.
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
        data_layout: DataLayout | None = None,
        compress: str | Codec = "none",
        secure: SecureSettings | None = None,
    ) -> None:
        self.codec = compress if isinstance(compress, Codec) else parse_codec(compress)
        if secure is not None:
            check_secure(strategy, self.codec.spec)
        self.secure = secure
        self._secure: SecureStep | None = None  # this round's, while it runs
        self._attempts = 0
        self._bytes: Counter[str] = Counter()  # this round's fit replies: count, wire, float
        self.flow = FlowControl(max_parallel, max_inflight_bytes)  # checks both
        self.data_layout = data_layout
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
        self.members = Membership()
        self.tasks = Tasks()  # pending, and the recently settled
        self.current_round = 0
        # this run's counts
        self.rounds_run = 0  # rounds this run completed (not those it resumed after)
        self.fits_ok = 0  # successful fit results in this run's rounds
        self._fit_failures: Counter[str] = Counter()  # failed fits by reason
        self._first_fit_failure = ""
        self.failures: Counter[str] = Counter()
        self.rejections: Counter[str] = Counter()
        self._round_rejections: Counter[str] = Counter()  # since the last round record
        self._warn = RateLimitedWarnings(log)
        self.lane_replies = 0  # accepted replies that came by lane ref (same host)
        # the live feed (monitor)
        self.monitor = monitor
        self._state_name = "waiting"
        self._phase = "waiting"
        self._deadline: float | None = None  # wall-clock end of the current exchange
        self._notified = 0.0
        self._dirty = False

    @property
    def ready(self) -> list[str]:
        """Clients that are alive (liveliness token) and have said hello, sorted."""
        return self.members.ready

    @property
    def max_parallel(self) -> int | None:
        return self.flow.max_parallel

    @property
    def max_inflight_bytes(self) -> int | str | None:
        return self.flow.max_inflight_bytes

    @property
    def holds(self) -> int:
        """Tasks sent with ``hold_reply``, over the run."""
        return self.flow.holds

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> dict[str, Arrays]:
        """Run the federation; returns the final global model(s)."""
        start, final_done, resumes = self._load()
        self.current_round = start - 1
        self._emit(StartRecord(
            time=time.time(), server_id=self.server_id, strategy=self.strategy_spec,
            start_round=start, num_rounds=self.num_rounds, resumes=resumes,
            strategy_args=self.strategy_args,
        ))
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
            self._emit(EndRecord(time=time.time(), round=self.current_round,
                                 rejections=dict(self.rejections), failures=dict(self.failures)))
        return self.strategy.global_models()

    def _round(self, server_round: int) -> RoundRecord:
        t0 = time.monotonic()
        failures_before = Counter(self.failures)
        holds_before, lanes_before = self.holds, self.lane_replies
        self._bytes = Counter()
        self._publish_status("running")
        assign_tasks = self.strategy.configure_assign(server_round, self.ready)
        assign_metrics: dict[str, Any] = {}
        if assign_tasks:
            assign_res, assign_fail = self.exchange(server_round, assign_tasks)
            assign_metrics = self.strategy.aggregate_assign(server_round, assign_res, assign_fail)
        clients = self.ready
        fit_tasks = self.strategy.configure_fit(server_round, clients)
        secagg: list[dict[str, Any]] = []
        if self.secure is None:
            fit_res, fit_fail = self.exchange(server_round, fit_tasks)
        else:
            fit_res, fit_fail, secagg = self._secure_fit(server_round, fit_tasks)
        self._count_fits(fit_res, fit_fail)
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
        self._checkpoint(server_round)
        # rejections since the previous round record: those that arrived between rounds count
        # in the next round's record (and always in rejections_total)
        since, self._round_rejections = self._round_rejections, Counter()
        return RoundRecord(
            round=server_round,
            time=time.time(),
            duration_s=round(duration, 4),
            num_clients=len(clients),
            assign=clean(assign_metrics),
            fit=clean(fit_metrics),
            evaluate=clean(eval_metrics),
            server_evaluate=clean(server_metrics),
            fit_clients=per_client(fit_res),
            evaluate_clients=per_client(eval_res),
            new_base_models=added,
            failures=dict(self.failures - failures_before),
            held_replies=self.holds - holds_before,
            lane_replies=self.lane_replies - lanes_before,
            compression=self._compression_record(),
            rejections=dict(since),
            rejections_total=dict(self.rejections),
            secagg=secagg,
        )

    def exchange(
        self, server_round: int, tasks: Sequence[TaskIns],
        secure: Sequence[SecAggSettings | None] | None = None,
    ) -> tuple[list[ClientRes], list[Failure]]:
        """Send ``tasks``, wait for their replies until the deadline, return what came back.
        ``secure`` gives each task's secure aggregation (:meth:`_secure_fit`)."""
        results: list[ClientRes] = []
        failures: list[Failure] = []
        groups = [self._group(server_round, t, None if secure is None else secure[i])
                  for i, t in enumerate(tasks)]
        task_ids = [g.task_id for g in groups]
        self.flow.begin([(g.task_id, g.ins.client_ids, g.reply_bytes) for g in groups])
        deadline = time.monotonic() + self.round_timeout
        self._dispatch(groups, failures)
        self._phase = tasks[0].op if tasks else self._phase
        self._deadline = time.time() + self.round_timeout
        self._notify()
        while self.tasks.pending or self.flow.waiting:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ev = self._next_event(min(left, self.poll_interval))
            if ev is not None:
                self._handle(ev, results, failures)
            for key in self.flow.pulls():
                self._pull(self.tasks.pending[key], deadline)
            if self.flow.waiting:
                self._dispatch(groups, failures)
        for g, cid in self.flow.unsent():  # never sent: the round's time ran out before their turn
            self.failures["timeout"] += 1
            failures.append(Failure(cid, groups[g].ins.op, "timeout",
                                    f"not sent within {self.round_timeout:g} s (max_parallel)"))
        groups.clear()
        for key in list(self.tasks.pending):
            self._fail(key, "timeout", f"no reply within {self.round_timeout:g} s", failures)
        self.flow.end()
        self.tasks.close(task_ids)
        self.transport.end_exchange()  # lane slots of two exchanges ago may be rewritten now
        self._deadline = None
        self._phase = "aggregating"
        self._notify()
        return results, failures

    # -- secure aggregation ------------------------------------------------------------------
    def _secure_fit(
        self, server_round: int, tasks: Sequence[TaskIns]
    ) -> tuple[list[ClientRes], list[Failure], list[dict[str, Any]]]:
        """The fit phase under secure aggregation (:mod:`kcfed.server.secure`): the fit
        exchange (members answer with keys, no arrays), stages 1-3 for every group at once,
        then one weighted result per group that succeeded for the strategy
        (:meth:`~kcfed.server.strategy.base.Strategy.accumulate_group`). Members not summed
        fail: ``secagg`` if their group failed, else ``secagg_dropout``."""
        assert self.secure is not None
        self._attempts += 1
        step = SecureStep(self.secure, f"{self.run_id}-r{server_round}-a{self._attempts}",
                          self.round_timeout)
        try:
            tasks, how = step.plan(tasks, self.strategy.contributes)
        except ValueError as exc:
            raise KcfedError(f"secure aggregation: {exc}") from None
        self._secure = step
        try:
            results, failures = self.exchange(server_round, tasks, how)
            self._secure_stage(step, step.key_rings(), "secagg1")
            self._secure_stage(step, step.forwards(), "secagg2", budget=True)
            self._secure_stage(step, step.unmasks(), "secagg3")
            sums = step.finish()
        finally:
            self._secure = None
        for r in sums:
            self.strategy.accumulate_group(server_round, r)
        groups = {g.model: g for g in step.groups.values()}
        kept: list[ClientRes] = []
        failures = list(failures)
        for r in results:
            g = groups.get(r.model)
            if g is None or r.client_id not in g.members or r.client_id in g.summed:
                kept.append(r)
                continue
            reason = "secagg" if g.failed else "secagg_dropout"
            detail = g.failed or "not in the secure sum (dropped or refused in a later stage)"
            self.failures[reason] += 1
            failures.append(Failure(r.client_id, "fit", reason, detail[:300]))
        return kept, failures, step.records()

    def _secure_stage(self, step: SecureStep, out: Mapping[tuple[str, str], Any], phase: str,
                      budget: bool = False) -> None:
        """Send a stage's requests and handle events until every one is answered, its client
        left, or the stage's deadline passed. With ``budget`` (stage 2: model-sized answers)
        at most the byte budget's worth of requests are unanswered at once."""
        queue = deque(sorted(out.items()))
        slots = None
        if budget and step.groups and self.flow.max_inflight_bytes is not None:
            size = max(g.config.length * g.config.dtype.itemsize for g in step.groups.values())
            limit = self.flow.max_inflight_bytes
            limit = (max(INFLIGHT_MIN_BYTES, INFLIGHT_MODELS * size) if limit == "auto"
                     else int(limit))
            slots = max(1, limit // max(1, size))
        deadline = time.monotonic() + step.timeout
        self._phase, self._deadline = phase, time.time() + step.timeout
        self._notify()
        while True:
            while queue and (slots is None or len(step.waiting) < slots):
                (session, cid), msg = queue.popleft()
                if cid in self.ready:  # one that left is a dropout of this stage
                    step.waiting.add((session, cid))
                    self.transport.send(cid, encode(msg))
            left = deadline - time.monotonic()
            if not (step.waiting or queue) or left <= 0:
                break
            ev = self._next_event(min(left, self.poll_interval))
            if ev is not None:
                self._handle(ev, [], [])
        # answers already received when the deadline passed still count (a bounded drain)
        for _ in range(4 * len(out) + 16):
            if not step.waiting:
                break
            ev = self._next_event(0.0)
            if ev is None:
                break
            self._handle(ev, [], [])
        step.waiting.clear()
        self._deadline = None

    def _secure_reply(self, msg: Reply, secagg: SecAggSettings, cid: str,
                      results: list[ClientRes]) -> None:
        """A secure fit's (checked) reply: its metrics as the client's result, its keys into
        its group's stage 0."""
        for model, r in msg.results.items():
            results.append(ClientRes(cid, "fit", model, r.num_examples, dict(r.metrics), r.loss))
        if secagg.contribute and self._secure is not None and msg.secagg_keys is not None:
            n = sum(r.num_examples for r in msg.results.values())
            problem = self._secure.fit_reply(secagg.session, cid, msg.secagg_keys, n)
            if problem is not None:
                self._reject(*problem, cid)

    def _secure_message(self, msg: SecAggShares | SecAggMasked | SecAggReveal, cid: str) -> None:
        if msg.client_id != cid:
            self._reject("client_mismatch", f"{msg.kind} on {cid}'s key claims"
                         f" {msg.client_id!r}", cid)
        elif self._secure is None:
            self._reject("secagg_session", f"{msg.kind} while no secure aggregation runs", cid)
        else:
            problem = self._secure.receive(msg, cid)
            if problem is not None:
                self._reject(*problem, cid)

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
            self._emit(FinalRecord(round=self.current_round, time=time.time(),
                                   final=clean(metrics), new_base_models=added,
                                   failures=dict(self.failures - failures_before)))
        if self.state is not None:
            self.state.mark_final_done()

    # -- around the loop ---------------------------------------------------------------------
    def _load(self) -> tuple[int, bool, str | None]:
        """Base models from the registry, a checkpoint from the state folder: (the first round
        to run, whether the final phase is done, the run id resumed)."""
        start, final_done, resumes = 1, False, None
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
        return start, final_done, resumes

    def _emit(self, record: Record) -> None:
        record.run_id = self.run_id
        data = record.to_json()
        if self.state is not None:
            self.state.append_metrics(data)
        if self.on_record is not None:
            self.on_record(data)

    def _checkpoint(self, server_round: int) -> None:
        if self.state is None:
            return
        self.state.save_round(
            server_round,
            self.strategy.global_models(),
            self.strategy.state_dict(),
            {
                "strategy": self.strategy_spec,
                **({} if self.strategy_args is None else {"strategy_args": self.strategy_args}),
                "num_rounds": self.num_rounds,
                "server_id": self.server_id,
                "run_id": self.run_id,
            },
        )

    def _count_fits(self, results: Sequence[ClientRes], failures: Sequence[Failure]) -> None:
        self.fits_ok += len(results)
        self._fit_failures.update(f.reason for f in failures)
        if failures and not self._first_fit_failure:
            f = failures[0]
            self._first_fit_failure = f"{f.client_id}: {f.reason}: {f.detail}"[:300]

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

    def _fetch_initial_parameters(self) -> None:
        for cid in self.ready:
            results, _ = self.exchange(0, [TaskIns("get_parameters", (cid,))])
            for r in results:
                if r.arrays:
                    log.info("initial parameters taken from client %s", cid)
                    self.strategy.set_initial_parameters(r.arrays)
                    return
        raise KcfedError("no client returned initial parameters (get_parameters)")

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

    # -- sending -----------------------------------------------------------------------------
    def _group(self, server_round: int, t: TaskIns,
               secagg: SecAggSettings | None = None) -> _Group:
        task_id = f"r{server_round}-{t.op}-{uuid.uuid4().hex[:12]}"
        msg = Task(
            task_id=task_id,
            server_round=server_round,
            op=t.op,
            models={m: dict(a) for m, a in t.models.items()},
            config=dict(t.config),
            timeout_s=self.round_timeout,
            compress=self.codec.spec if t.op == "fit" and self.codec.active else "",
            secagg=secagg,
        )
        sent = {
            m: {n: (tuple(a.shape), a.dtype.str) for n, a in arrays.items()}
            for m, arrays in msg.models.items()
        }
        size = sum(wire_nbytes(self.codec, a.shape, a.dtype.str)
                   for m in msg.models.values() for a in m.values())
        big = t.op == "fit" and secagg is None  # a secure fit's reply carries no arrays
        return _Group(task_id, t, self._payload(msg), sent, msg, size if big else 0)

    def _dispatch(self, groups: list[_Group], failures: list[Failure]) -> None:
        """Send the tasks whose turn has come (:meth:`FlowControl.turns`), a frame per batch."""
        batches: dict[tuple[int, bool], list[str]] = {}
        for turn in self.flow.turns(set(self.ready)):
            group = groups[turn.group]
            if not turn.connected:
                self.failures["not_connected"] += 1
                failures.append(Failure(turn.client_id, group.ins.op, "not_connected",
                                        "not connected"))
                continue
            self.tasks.pending[(group.task_id, turn.client_id)] = Pending(
                group.task_id, turn.client_id, group.ins.op, group.msg.server_round, group.sent,
                self.codec if group.msg.compress else NONE, group.msg.secagg)
            batches.setdefault((turn.group, turn.hold), []).append(turn.client_id)
        for (g, hold), targets in batches.items():
            group = groups[g]
            if hold and group.held_payload is None:  # the same task, asking to hold the answer
                held = group.msg.model_copy(update={"hold_reply": True})
                group.held_payload = self._payload(held)
            self._send(targets, group.held_payload if hold else group.payload)
        for g in self.flow.fully_sent():  # every client of the group has it: let its frames go
            groups[g].payload = groups[g].held_payload = None

    def _pull(self, p: Pending, deadline: float) -> None:
        """Ask for a held answer (a task with ``upload``) with what is left of the deadline."""
        left = max(1.0, deadline - time.monotonic())
        up = Task(task_id=p.task_id, server_round=p.server_round, op=p.op,  # type: ignore[arg-type]
                  timeout_s=left, upload=True)
        self.transport.send(p.client_id, encode(up))

    def _payload(self, msg: Task) -> Any:
        """What goes out for ``msg``: made once per group, however many clients receive it
        (straight into shared memory or a lane when the transport can)."""
        return self.transport.prepare_message(msg)

    def _send(self, targets: list[str], payload: Any) -> None:
        self.transport.send_many(targets, payload)

    # -- events ------------------------------------------------------------------------------
    def _handle(self, ev: Event, results: list[ClientRes], failures: list[Failure]) -> None:
        cid = ev.client_id
        if ev.kind == "joined" and cid:
            if self.members.joined(cid):
                self._welcome(cid, new=True)
            self._notify()
        elif ev.kind == "left" and cid:
            self.members.left(cid)
            self.flow.client_left(cid)
            for key, p in list(self.tasks.pending.items()):
                if p.client_id == cid:
                    self._fail(key, "disconnected", "its liveliness token went away", failures)
            if self._secure is not None:
                self._secure.left(cid)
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
            why = (None if self.data_layout is None or msg.layout is None
                   else self.data_layout.difference(msg.layout))
            if why:
                self._refuse(cid, msg.instance, LAYOUT_MISMATCH,
                             f"its data is {msg.layout.describe()}: {why}; the federation"  # type: ignore[union-attr]
                             " trains on other inputs (resample or map the recordings with"
                             " kcfed-data import)")
                return
            new = self.members.hello(cid, msg.instance)
            if new is None:
                self._refuse(cid, msg.instance, DUPLICATE_ID,
                             "that id is already connected from another process; give each"
                             " client its own --id")
                return
            if cid in self.members.alive:
                self._welcome(cid, new=new)
            if new:
                self._notify()
        elif isinstance(msg, Reply):
            if ev.nbytes >= SHM_MIN_BYTES:  # only frames this large may use shared memory
                self.flow.set_local(cid, ev.shm)
            self._handle_reply(msg, cid, results, failures, ev)
        elif isinstance(msg, SecAggShares | SecAggMasked | SecAggReveal):
            self._secure_message(msg, cid)
        elif isinstance(msg, ErrorMsg):
            key = (msg.task_id or "", cid)
            if msg.client_id not in (None, cid):
                self._reject("client_mismatch", f"error claims {msg.client_id!r}", cid)
            elif key in self.tasks.pending:
                self._fail(key, "client_error", f"{msg.code}: {msg.message}", failures)
            else:
                self._reject(f"client_reported_{msg.code}"[:64], msg.message, cid)
        else:
            self._reject("unexpected_kind", f"{type(msg).__name__} sent by a client", cid)

    def _handle_reply(
        self, msg: Reply, cid: str, results: list[ClientRes], failures: list[Failure], ev: Event,
    ) -> None:
        if msg.client_id != cid:
            self._reject("client_mismatch", f"reply on {cid}'s key claims {msg.client_id!r}", cid)
            return
        key = (msg.task_id, cid)
        p = self.tasks.pending.get(key)
        if p is None:
            self._reject(self.tasks.untied(key), f"reply to task {msg.task_id!r}", cid)
            return
        if msg.server_round != p.server_round:
            self._reject("wrong_round", f"round {msg.server_round}, task is {p.server_round}", cid)
            return
        if msg.status == "error":
            self._fail(key, "client_error", msg.error or "client reported an error", failures)
            return
        if msg.status == "held":
            if self.flow.is_held(key):
                self._reject("duplicate", f"second held reply to task {msg.task_id!r}", cid)
            elif msg.results:
                self._fail(key, "models", "a held reply carries results", failures)
            else:
                self.flow.held(key)  # its answer waits at the client until pulled
            return
        problem = check_reply(msg, p, checked=ev.finite_checked, nonfinite=ev.nonfinite)
        if problem is not None:
            self._fail(key, *problem, failures)
            return
        self.tasks.answered(key)
        self.flow.settled(key)
        if p.secagg is not None:
            self._secure_reply(msg, p.secagg, cid, results)
            return
        if ev.lane:
            self.lane_replies += 1
        for model, r in msg.results.items():
            arrays = dict(r.arrays)
            if p.op == "fit":
                packed = split(r.arrays, r.scales, r.indices)
                self._bytes.update(replies=1, wire=sum(x.nbytes for x in packed.values()),
                                   dense=sum(wire_nbytes(NONE, *p.sent[model][n])
                                             for n in packed))
                if p.codec.active:  # the strategy sees float deltas of the sent shapes
                    arrays = decode_result(p.codec, packed, p.sent[model])
            res = ClientRes(cid, p.op, model, r.num_examples, dict(r.metrics),  # type: ignore[arg-type]
                            r.loss, arrays, r.arrays_kind)
            if p.op == "fit" and self.strategy.streaming:
                self.strategy.accumulate_fit(p.server_round, res)
                res = dataclasses.replace(res, arrays={})
            results.append(res)

    def _compression_record(self) -> dict[str, Any]:
        """The round's fit replies: codec, count, bytes on the wire, float bytes, their ratio."""
        b = self._bytes
        return {"codec": self.codec.spec, "replies": b["replies"], "bytes": b["wire"],
                "dense_bytes": b["dense"],
                "ratio": round(b["dense"] / b["wire"], 3) if b["wire"] else None}

    def _fail(
        self, key: tuple[str, str], reason: str, detail: str, failures: list[Failure]
    ) -> None:
        p = self.tasks.failed(key)
        self.flow.settled(key)
        self.failures[reason] += 1
        failures.append(Failure(p.client_id, p.op, reason, detail))  # type: ignore[arg-type]
        self._notify(force=False)
        log.warning("client %s failed %s: %s (%s)", p.client_id, p.op, reason, detail)

    def _reject(self, reason: str, detail: str, client_id: str | None, key: str = "") -> None:
        self.rejections[reason] += 1
        self._round_rejections[reason] += 1
        self._notify(force=False)
        self._warn(reason, "rejected a message from %s (%s): %s", client_id or key or "?", reason,
                   detail)

    def _welcome(self, cid: str, *, new: bool) -> None:
        msg = Welcome(client_id=cid, server_id=self.server_id, server_round=self.current_round,
                      lane=self.transport.lane_for(cid),
                      instance=self.members.claims.owner.get(cid, ""))
        self.transport.send(cid, encode(msg))
        if new:
            log.info("client %s connected (%d ready)", cid, len(self.ready))

    def _refuse(self, cid: str, instance: str, code: str, why: str) -> None:
        """Answer a hello with an ``error`` of ``code`` (``duplicate_id``, ``layout``): logged
        and counted once per process, sent every time (the client stops on it)."""
        if self.members.first_refusal(cid, instance, code):
            self.rejections[code] += 1
            self._round_rejections[code] += 1
            who = "a second client with id" if code == DUPLICATE_ID else "client"
            log.warning("refused %s %s (%s): %s", who, cid, code, why)
            self._notify(force=False)
        msg = ErrorMsg(client_id=cid, code=code, instance=instance,
                       message=f"client {cid!r}: {why}"[:4096])
        self.transport.send(cid, encode(msg))

    # -- status and the live feed ------------------------------------------------------------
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
            "alive": sorted(self.members.alive),
            "ready": self.ready,
            "pending": sorted({p.client_id for p in self.tasks.pending.values()}),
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
