"""The client's task loop: announce, wait for instructions, answer, and survive server restarts.

:func:`handle_task` turns one :class:`~kcfed.protocol.messages.Task` into a
:class:`~kcfed.protocol.messages.Reply` by calling the user's client (the NumPyClient shape of
:mod:`kcfed.client.api`). For ``fit`` it sends the *delta* (new minus received) of exactly the
arrays it received, so only the shared layers travel and the server can average gradients as the
KCFed paper does; the client's own data never leaves it.

:class:`ClientLoop` runs over a :class:`~kcfed.protocol.transport.ClientTransport`: it says hello
until the server welcomes it (again after every server restart: the server's liveliness token
tells it), handles tasks one at a time on its own thread, drops stale and duplicate tasks, and
exits when the server reports the federation finished (unless told to stay). A welcomed client
that sees its server publish ``waiting`` says hello again (at most once a ``hello_interval``):
the server waits for clients it counts as ready, and if it has lost this one (its liveliness
token went away and came back while this side saw nothing), the hello makes it ready again
instead of both sides waiting for each other. A task with
``hold_reply`` is answered by :class:`HeldReplies`: the encoded answer is kept and a short
``held`` reply says it is ready; the server's ``upload`` task for it sends it. Every message it
refuses is counted by reason in :attr:`ClientLoop.rejections` (logged one by one for the first few
of each reason, then as a periodic summary, and in full when the loop ends).

Each :class:`ClientLoop` draws a random ``instance`` (protocol 4) and says it in its hellos. It
takes only a welcome for its own instance, runs no task before one, and stops with
:class:`RefusedError` when the server refuses its instance (``duplicate_id``: another process
with this client id is connected); a refusal naming another instance (that other process's,
which shares this task key) is ignored.
"""

from __future__ import annotations

import json
import logging
import secrets
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from kcfed import __version__
from kcfed.client.api import check_evaluate_return, check_fit_return, check_parameters
from kcfed.client.secure import SecureRefusedError, SecureRounds
from kcfed.errors import KcfedError, TransportError
from kcfed.protocol.codec import encode, encode_reserved
from kcfed.protocol.compress import (
    CompressionError,
    ErrorFeedback,
    compressible,
    parse_codec,
)
from kcfed.protocol.messages import (
    DUPLICATE_ID,
    LAYOUT_MISMATCH,
    DataLayout,
    ErrorMsg,
    Hello,
    ModelResult,
    Reply,
    SecAggForward,
    SecAggKeyRing,
    SecAggUnmask,
    Status,
    Task,
    Welcome,
)
from kcfed.ratelog import RateLimitedWarnings

if TYPE_CHECKING:
    from kcfed.protocol.transport import ClientTransport

log = logging.getLogger(__name__)

__all__ = [
    "HOLD_MIN_BYTES",
    "ClientLoop",
    "HeldReplies",
    "RefusedError",
    "answer_task",
    "client_layout",
    "handle_task",
]

HOLD_MIN_BYTES = 64 * 1024
"""An answer smaller than this is sent at once even when the server asked to hold it."""


class RefusedError(KcfedError):
    """The server refused this client process (``code``: why, e.g. ``duplicate_id``)."""

    def __init__(self, message: str, code: str) -> None:
        super().__init__(message)
        self.code = code


def client_layout(client: Any) -> DataLayout | None:
    """What the client says one sample of its data is: its ``data_layout()`` (a
    :class:`~kcfed.protocol.messages.DataLayout` or a dict of ``channels`` and
    ``sample_rate_hz``), ``None`` if it has no such method or returns ``None``. A wrong value
    is a ``TypeError`` naming the method."""
    hook = getattr(client, "data_layout", None)
    if not callable(hook):
        return None
    value = hook()
    if value is None or isinstance(value, DataLayout):
        return value
    try:
        return DataLayout.model_validate(value)
    except (ValueError, TypeError) as exc:
        raise TypeError(f"data_layout() must return None, a DataLayout or a dict of channels"
                        f" (names in column order) and sample_rate_hz (Hz), got {value!r}:"
                        f" {' '.join(str(exc).split())[:200]}") from None


def _for_client(client: Any, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    # Decoded arrays are read-only views of the received bytes; the user's code gets copies,
    # unless it said it only reads them (NumPyClient.copy_parameters)
    if getattr(client, "copy_parameters", True) is False:
        return dict(arrays)
    return {k: np.array(v) for k, v in arrays.items()}


def _run(client: Any, task: Task, client_id: str) -> tuple[Reply, dict[int, np.ndarray]]:
    """Run ``task`` on ``client``: the reply, and for a fit the arrays its deltas come from.

    A fit's reply holds the *received* arrays as stand-ins for its deltas; the second value maps
    each stand-in's ``id`` to the array ``fit()`` returned for it (the delta is that minus the
    stand-in), so the caller computes the deltas where it wants them (:func:`handle_task`: new
    arrays; :func:`answer_task`: straight into the encoded frame).
    """
    t0 = time.monotonic()
    config = dict(task.config)
    results: dict[str, ModelResult] = {}
    pending: dict[int, np.ndarray] = {}
    try:
        from kcfed.privacy.ledger import privacy_for  # DP: docs/privacy.md

        privacy = privacy_for(client)
        if task.op == "get_parameters":
            privacy.check_upload(task.op, config)
            params = check_parameters(client.get_parameters(config))
            results["global"] = ModelResult(num_examples=0, arrays=params, arrays_kind="parameters")
        for model, sent in task.models.items():
            if task.op == "fit":
                dp = privacy.before_fit(config)
                new, n, metrics = check_fit_return(client.fit(_for_client(client, sent), config))
                missing = sorted(set(sent) - set(new))
                if missing:
                    raise TypeError(
                        f"fit() did not return the arrays it was given: missing {missing[:5]}"
                    )
                for name, old in sent.items():
                    value = new[name]
                    if value.shape != old.shape:
                        raise TypeError(
                            f"fit() returned {name} with shape {value.shape}, received {old.shape}"
                        )
                    pending[id(old)] = value
                if dp is not None:  # clip and noise what the deltas are computed from
                    noisy, dp_metrics = privacy.after_fit(dp, sent, {k: new[k] for k in sent})
                    pending.update((id(old), noisy[k]) for k, old in sent.items())
                    metrics = {**metrics, **dp_metrics}
                results[model] = ModelResult(
                    num_examples=n, metrics=metrics, arrays=dict(sent), arrays_kind="delta"
                )
            elif task.op == "evaluate":
                ret = client.evaluate(_for_client(client, sent), config)
                loss, n, metrics = check_evaluate_return(ret)
                results[model] = ModelResult(num_examples=n, loss=loss, metrics=metrics)
    except Exception as exc:
        from kcfed.privacy.ledger import PrivacyBudgetError

        if isinstance(exc, PrivacyBudgetError):  # expected, and said in full in the reply
            log.warning("task %s (%s) refused: %s", task.task_id, task.op, exc)
        elif isinstance(exc, KcfedError):  # kcfed's own errors are one line that says it all
            log.error("task %s (%s) failed: %s", task.task_id, task.op, exc)
        else:
            log.exception("task %s (%s) failed", task.task_id, task.op)
        return Reply(
            task_id=task.task_id,
            server_round=task.server_round,
            client_id=client_id,
            op=task.op,
            status="error",
            error=f"{type(exc).__name__}: {exc}"[:4096],
            duration_s=time.monotonic() - t0,
        ), {}
    return Reply(
        task_id=task.task_id,
        server_round=task.server_round,
        client_id=client_id,
        op=task.op,
        results=results,
        duration_s=time.monotonic() - t0,
    ), pending


def _delta(value: np.ndarray, old: np.ndarray, out: np.ndarray) -> np.ndarray:
    # one pass: value is cast to old's dtype on the fly
    return np.subtract(value, old, dtype=old.dtype, casting="unsafe", out=out)


def _compressed(reply: Reply, pending: dict[int, np.ndarray], task: Task,
                feedback: ErrorFeedback) -> Reply:
    """A fit's reply with its deltas compressed by ``task.compress`` (float arrays only; error
    feedback from ``feedback``), or an error reply if this client cannot do it."""
    try:
        codec = parse_codec(task.compress)
        results = {}
        for model, r in reply.results.items():
            arrays: dict[str, np.ndarray] = {}
            scales: dict[str, float] = {}
            indices: dict[str, np.ndarray] = {}
            for name, old in r.arrays.items():
                delta = _delta(pending[id(old)], old, np.empty(old.shape, old.dtype))
                if not compressible(old.dtype.str):
                    arrays[name] = delta
                    continue
                packed = feedback.compress(codec, model, name, delta)
                arrays[name] = packed.data
                if packed.scale is not None:
                    scales[name] = packed.scale
                if packed.indices is not None:
                    indices[name] = packed.indices
            results[model] = r.model_copy(update={
                "arrays": arrays, "scales": scales, "indices": indices,
                "compression": codec.spec})
    except CompressionError as exc:
        log.error("task %s: cannot compress the delta: %s", task.task_id, exc)
        return reply.model_copy(update={
            "status": "error", "results": {},
            "error": f"this client cannot send its delta as {task.compress!r}: {exc}"[:4096]})
    return reply.model_copy(update={"results": results})


def handle_task(client: Any, task: Task, client_id: str,
                feedback: ErrorFeedback | None = None) -> Reply:
    """Run ``task`` on ``client`` and build the reply (an error reply if the client raised).

    A fit task with ``compress`` gets its deltas compressed, with the error feedback kept in
    ``feedback`` (``None``: none kept beyond this task)."""
    reply, pending = _run(client, task, client_id)
    if not pending:
        return reply
    if task.compress:
        return _compressed(reply, pending, task,
                           feedback if feedback is not None else ErrorFeedback())
    results = {}
    for model, r in reply.results.items():
        deltas = {name: _delta(pending[id(old)], old, np.empty(old.shape, old.dtype))
                  for name, old in r.arrays.items()}
        results[model] = r.model_copy(update={"arrays": deltas})
    return reply.model_copy(update={"results": results})


def answer_task(
    client: Any, task: Task, client_id: str,
    into: Callable[[int], memoryview | None] | None = None,
    feedback: ErrorFeedback | None = None,
) -> bytes | bytearray | memoryview:
    """:func:`handle_task`, encoded: the frame to send. A fit's deltas are computed straight
    into the frame (:func:`kcfed.protocol.codec.encode_reserved`), not into arrays that are then
    copied in: the same bytes, two model-sized memory passes fewer. ``into`` may give the buffer
    to build that frame in (a lane slot, the transport's ``reply_buffer``). A compressed fit
    (``task.compress``) is compressed first, as :func:`handle_task` does, then copied in."""
    reply, pending = _run(client, task, client_id)
    if not pending:
        return encode(reply)
    if task.compress:
        reply = _compressed(reply, pending, task,
                            feedback if feedback is not None else ErrorFeedback())
        frame, views = encode_reserved(reply, into)
        for r in reply.results.values():
            for a in (*r.arrays.values(), *r.indices.values()):
                views[id(a)][...] = a
        return frame
    frame, views = encode_reserved(reply, into)
    for r in reply.results.values():
        for old in r.arrays.values():
            _delta(pending[id(old)], old, views[id(old)])
    return frame


class HeldReplies:
    """The answers this client keeps until the server pulls them (protocol 2's held replies).

    :meth:`answer` runs a task and returns the frame to send now: the encoded reply; or, for a
    task with ``hold_reply`` whose reply is at least :data:`HOLD_MIN_BYTES`, a short ``held``
    reply (the encoded answer is kept); or, for an ``upload`` task, the kept answer (an error
    reply if none is kept for that task id). A kept answer is dropped once it is sent, when its
    task's ``timeout_s`` has passed, or when a task of a later round arrives.

    ``feedback`` holds the error feedback of compressed fits (:mod:`kcfed.protocol.compress`),
    for as long as this process runs.
    """

    def __init__(self) -> None:
        # task id -> (frame, round, expiry)
        self._held: dict[str, tuple[bytes | bytearray | memoryview, int, float]] = {}
        self.feedback = ErrorFeedback()

    def __len__(self) -> int:
        return len(self._held)

    def answer(
        self, client: Any, task: Task, client_id: str,
        into: Callable[[int], memoryview | None] | None = None,
    ) -> bytes | bytearray | memoryview:
        """The frame to send for ``task``; ``into`` as for :func:`answer_task` (not used for an
        answer that may be kept: a kept answer lives in its own memory)."""
        now = time.monotonic()
        for tid, (_, rnd, expires) in list(self._held.items()):
            if expires < now or rnd < task.server_round:
                del self._held[tid]
        if task.upload:
            kept = self._held.pop(task.task_id, None)
            if kept is not None:
                return kept[0]
            return encode(Reply(
                task_id=task.task_id, server_round=task.server_round, client_id=client_id,
                op=task.op, status="error",
                error="no answer is held for this task (it expired or was never computed)",
            ))  # fmt: skip
        t0 = time.monotonic()
        frame = answer_task(client, task, client_id, None if task.hold_reply else into,
                            self.feedback)
        if not task.hold_reply or len(frame) < HOLD_MIN_BYTES:
            return frame
        self._held[task.task_id] = (frame, task.server_round, now + task.timeout_s)
        return encode(Reply(
            task_id=task.task_id, server_round=task.server_round, client_id=client_id,
            op=task.op, status="held", duration_s=time.monotonic() - t0, held_bytes=len(frame),
        ))  # fmt: skip


class ClientLoop:
    """Serve tasks from the server until the federation finishes.

    Args:
        join_timeout: seconds to wait for the first welcome (``None``: forever).
        exit_on_finish: return when the server publishes ``finished``.
        hello_interval: how often hello is repeated until the server welcomes this client.
    """

    def __init__(
        self,
        client: Any,
        transport: ClientTransport,
        client_id: str,
        *,
        join_timeout: float | None = 60.0,
        exit_on_finish: bool = True,
        hello_interval: float = 1.0,
        properties: dict[str, Any] | None = None,
        layout: DataLayout | None = None,
    ) -> None:
        self.client = client
        self.layout = layout if layout is not None else client_layout(client)
        self.transport = transport
        self.client_id = client_id
        self.join_timeout = join_timeout
        self.exit_on_finish = exit_on_finish
        self.hello_interval = hello_interval
        self.properties = dict(properties or {})
        self.welcomed = False
        self.instance = secrets.token_hex(8)  # this process, told apart from others of its id
        self.tasks_done = 0
        self.rejections: Counter[str] = Counter()
        self._recent: deque[str] = deque(maxlen=256)
        self._server: str | None = None
        self._last_hello = 0.0
        self._warn = RateLimitedWarnings(log)
        self.held = HeldReplies()
        self.secure = SecureRounds(client_id)

    def _reject(self, reason: str, msg: str, *args: Any) -> None:
        self.rejections[reason] += 1
        self._warn(reason, msg, *args)

    def _hello(self) -> None:
        self._last_hello = time.monotonic()
        fields = self.transport.hello_fields()
        msg = Hello(
            client_id=self.client_id, properties=self.properties, software=f"kcfed {__version__}",
            instance=self.instance, lane=fields.get("lane", ""),
            lane_token=fields.get("lane_token", ""), router=fields.get("router", ""),
            layout=self.layout,
        )
        self.transport.send_hello(encode(msg))

    def run(self) -> int:
        """Serve until finished; returns the number of tasks answered."""
        try:
            return self._run()
        finally:
            self._warn.flush()
            log.info(
                "client %s rejected %d messages by reason: %s",
                self.client_id,
                sum(self.rejections.values()),
                json.dumps(dict(sorted(self.rejections.items()))),
            )

    def _run(self) -> int:
        start = time.monotonic()
        while True:
            now = time.monotonic()
            if not self.welcomed:
                if (
                    self.join_timeout is not None
                    and self._server is None
                    and now - start > self.join_timeout
                ):
                    raise TransportError(
                        f"no kcfed server welcomed client {self.client_id!r} within"
                        f" {self.join_timeout:g} s (is the server running, on this federation?)"
                    )
                if now - self._last_hello >= self.hello_interval:
                    self._hello()
            ev = self.transport.next_event(self.hello_interval)
            if ev is None:
                continue
            if ev.kind == "server_up":
                log.info("server is up; saying hello")
                self.welcomed = False
                self._last_hello = 0.0
            elif ev.kind == "server_down":
                log.warning("server went away; waiting for it to come back")
                self.welcomed = False
            elif ev.kind == "rejected":
                self._reject(ev.reason, "rejected a message on %s (%s): %s", ev.key, ev.reason,
                             ev.detail)
            elif ev.kind == "message":
                if (isinstance(ev.message, Status) and ev.key
                        and not self.transport.is_status_key(ev.key)):
                    # only the server may publish on the status key (ACL); one on the task key
                    # is someone else's, and a forged "finished" would end this client
                    self._reject("wrong_key", "a status message on %s", ev.key)
                    continue
                if self._on_message(ev.message, ev.received):
                    return self.tasks_done

    def _on_message(self, msg: Any, received: float) -> bool:
        if isinstance(msg, Welcome):
            if msg.client_id == self.client_id and msg.instance not in ("", self.instance):
                log.debug("a welcome for another process with id %s", msg.client_id)
            elif msg.client_id == self.client_id:
                if not self.welcomed:
                    log.info("welcomed by %s at round %d", msg.server_id, msg.server_round)
                self.welcomed = True
                self._server = msg.server_id
            else:
                self._reject("client_mismatch", "a welcome for %r", msg.client_id)
        elif isinstance(msg, Task):
            if self._server is None:  # never welcomed: another process's task (same key)
                self._reject("not_welcomed", "dropping task %s: not welcomed yet", msg.task_id)
                return False
            self.welcomed = True
            if not msg.upload:  # an upload names the task whose answer it asks for
                if msg.task_id in self._recent:
                    self._reject("duplicate", "dropping duplicate task %s", msg.task_id)
                    return False
                self._recent.append(msg.task_id)
            if time.monotonic() - received > msg.timeout_s:
                self._reject("stale", "dropping task %s: its deadline passed while queued",
                             msg.task_id)
                return False
            log.info("round %d: %s%s", msg.server_round, msg.op,
                     " (upload)" if msg.upload else " (secure)" if msg.secagg
                     else " (hold)" if msg.hold_reply else "")
            if msg.secagg is not None and msg.op == "fit" and not msg.upload:
                # the delta stays here; the reply says metrics, num_examples and the keys
                reply = handle_task(self.client, msg, self.client_id, self.held.feedback)
                self.transport.send_reply(encode(self.secure.fit(msg, reply)))
            else:
                self.transport.send_reply(self.held.answer(self.client, msg, self.client_id,
                                                           self.transport.reply_buffer))
            if not msg.upload:
                self.tasks_done += 1
        elif isinstance(msg, SecAggKeyRing | SecAggForward | SecAggUnmask):
            if self._server is None:
                self._reject("not_welcomed", "dropping %s: not welcomed yet", msg.kind)
                return False
            try:
                answer = self.secure.handle(msg)
            except SecureRefusedError as exc:
                self._reject(exc.reason, "secure aggregation %s: %s", msg.session, exc)
                return False
            self.transport.send_reply(encode(answer))
        elif isinstance(msg, ErrorMsg) and msg.code in (DUPLICATE_ID, LAYOUT_MISMATCH):
            if msg.client_id == self.client_id and msg.instance == self.instance:
                raise RefusedError(
                    f"the server refused client {self.client_id!r} ({msg.code}):"
                    f" {msg.message or 'its id is connected from another process'}",
                    msg.code,
                )
            log.debug("a %s refusal for another process with id %s", msg.code, msg.client_id)
        elif isinstance(msg, Status):
            if msg.state == "finished" and self.exit_on_finish and self.welcomed:
                log.info("the server finished the federation after round %d", msg.server_round)
                return True
            if (msg.state == "waiting" and self.welcomed and msg.server_id == self._server
                    and time.monotonic() - self._last_hello >= self.hello_interval):
                # it waits for clients: if it has lost this one, this makes it ready again
                log.debug("the server is waiting for clients; saying hello again")
                self._hello()
        else:
            self._reject("unexpected_kind", "a %s message on the task key", type(msg).__name__)
        return False
