"""Every message kcfed puts on the wire, as frozen pydantic v2 models.

There are exactly twelve kinds, one discriminated union (:data:`Message`): the six below and
the six ``secagg_*`` kinds of secure aggregation (:mod:`kcfed.protocol.secagg_messages`).

======== ================ =================================================================
kind     direction        purpose
======== ================ =================================================================
hello    client → server  "I am ``client_id`` (process ``instance``) and ready for tasks" (sent
                          again until welcomed)
welcome  server → client  the server has registered the client (that ``instance`` of it)
task     server → client  an instruction: ``fit``, ``evaluate`` or ``get_parameters`` on one or
                          several named models, a config dict of scalars, round, task id, timeout;
                          or ``upload``: send the reply held for ``task_id`` now
reply    client → server  the answer to a task: status, and per model the metrics, named
                          arrays (a delta or parameters) and ``num_examples``; or ``held``: the
                          answer is ready, ``held_bytes`` long, and waits for an ``upload``
error    either way       a peer could not accept a message (its reason code and text); from
                          the server, ``duplicate_id``: a hello refused (names its ``instance``)
status   server → all     the server's state: waiting, running (round n), finished
======== ================ =================================================================

No field carries raw recordings: arrays travel only as model parameters or deltas inside a
``task`` or ``reply``, and the rest are ids, scalars and short strings. ``tests/test_protocol.py``
checks that this list is the whole wire.

**Held replies** (protocol 2) bound the server's memory for replies in flight: when too many
model-sized replies could arrive at once, the server sends a task with ``hold_reply=True``. The
client runs it as usual, keeps the encoded answer and sends a short ``reply`` with
``status="held"``; the server pulls the answer with a ``task`` of the same ``task_id`` and
``upload=True`` once earlier replies are folded in. The clients still compute in parallel; only
their uploads take turns.

**Instances** (protocol 4) tell apart two processes that claim one client id. Each client
process draws a random ``instance`` and says it in every hello. While a client id is connected
(its liveliness token is there), the server welcomes only the instance it first welcomed for it;
a hello of another instance is answered with an ``error`` of code ``duplicate_id`` naming that
instance. Both processes subscribe to the same task key, so the welcome and the refusal name the
instance they are for: only the refused process stops, and it runs no task before a welcome of
its own. When the id's token goes away (the client exited), the server forgets the instance, so
a restarted client (a new instance) is welcomed; a restarted server knows no instance yet and
welcomes whoever says hello first.

**Data layouts** (protocol 5): a client that trains on recordings says in its hello what one
sample of its data is (:class:`DataLayout`: the channels, in order, and the sample rate). A
server with a federation layout refuses a hello whose layout differs with an ``error`` of code
``layout`` that says what differs (models trained on other inputs cannot be averaged); a hello
without a layout (an app with data of its own kind) is not checked.

**Compression** (protocol 6): a fit task's ``compress`` names the federation's codec; the reply's
results say it in ``compression`` and carry each float delta in its form, with int8's
``scales`` and top-k's ``indices`` (:mod:`kcfed.protocol.compress`).

**Chunks** (protocol 7): a frame larger than two chunks that goes through zenoh (not by lane)
travels as chunks, the server's to several clients round-robin (:mod:`kcfed.protocol.chunks`);
the messages themselves are unchanged.

**Secure aggregation** (protocol 8): a fit task of a secure federation names its aggregation
(``Task.secagg``); its reply carries metrics, ``num_examples`` and the client's stage-0 keys
(``Reply.secagg_keys``) but no arrays, and the ``secagg_*`` kinds carry stages 1-3, the
server's on the client's task key, the client's on its reply key.
"""

from __future__ import annotations

import math
from typing import Annotated, Final, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from kcfed.protocol.fields import (
    ALLOWED_DTYPES,
    MAX_DIMS,
    MAX_NAME_LEN,
    PROTOCOL_VERSION,
    ArrayDict,
    Id,
    OpName,
    Scalar,
    ScalarDict,
    _check_names,
    _Msg,
    check_id,
)
from kcfed.protocol.secagg_messages import (
    SecAggForward,
    SecAggKeyRing,
    SecAggKeys,
    SecAggMasked,
    SecAggReveal,
    SecAggSettings,
    SecAggShares,
    SecAggUnmask,
)

_LANE_ID = r"^(kcfed-lane-\d{1,10}-[0-9a-f]{16})?$"
_INSTANCE = r"^([0-9a-f]{8,32})?$"
LAYOUT_MISMATCH: Final = "layout"
"""The ``ErrorMsg.code`` of a hello refused because its data layout is not the federation's."""
DUPLICATE_ID: Final = "duplicate_id"
"""The ``ErrorMsg.code`` of a hello refused because its client id is connected from another
process."""


def _check_channels(value: tuple[str, ...]) -> tuple[str, ...]:
    if not 1 <= len(value) <= 256:
        raise ValueError(f"a layout has 1-256 channels, got {len(value)}")
    for name in value:
        if not 1 <= len(name) <= MAX_NAME_LEN:
            raise ValueError(f"channel name {name[:40]!r}: 1-{MAX_NAME_LEN} characters")
    if len(set(value)) != len(value):
        raise ValueError("channel names repeat")
    return value


class DataLayout(BaseModel):
    """What one sample of a client's data is: ``channels`` in column order, at
    ``sample_rate_hz``. Two layouts are the same only if both are equal (order counts)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False)

    channels: Annotated[tuple[str, ...], AfterValidator(_check_channels)]
    sample_rate_hz: float = Field(gt=0, allow_inf_nan=False)

    def describe(self) -> str:
        """``12 channels (q1..tau6) at 120 Hz``."""
        names = (f"{self.channels[0]}..{self.channels[-1]}" if len(self.channels) > 2
                 else ",".join(self.channels))
        return f"{len(self.channels)} channels ({names}) at {self.sample_rate_hz:g} Hz"

    def difference(self, other: DataLayout) -> str | None:
        """How ``other`` differs from this layout (one line), or ``None`` if it does not."""
        if other == self:
            return None
        parts = []
        if other.sample_rate_hz != self.sample_rate_hz:
            parts.append(f"sample rate {other.sample_rate_hz:g} Hz, the federation's is "
                         f"{self.sample_rate_hz:g} Hz")
        if other.channels != self.channels:
            if len(other.channels) != len(self.channels):
                parts.append(f"{len(other.channels)} channels, the federation's has "
                             f"{len(self.channels)}")
            else:
                k = next(i for i, (a, b) in enumerate(zip(other.channels, self.channels,
                                                          strict=True)) if a != b)
                parts.append(f"channel {k + 1} is {other.channels[k]!r}, the federation's is "
                             f"{self.channels[k]!r}")
        return "; ".join(parts)


KCFED_LAYOUT: Final = DataLayout(
    channels=tuple(f"q{i}" for i in range(1, 7)) + tuple(f"tau{i}" for i in range(1, 7)),
    sample_rate_hz=120.0,
)
"""The layout of kcfed's factory folders (``docs/DATA_FORMAT.md``): six joint positions, then
six joint torques, at 120 Hz; the federation's layout unless the server is told otherwise."""
KCFED_TASK_LAYOUT: Final = DataLayout(
    channels=("x", "y", "z", "rx", "ry", "rz", "fx", "fy", "fz", "mx", "my", "mz"),
    sample_rate_hz=120.0,
)
"""The layout of kcfed's factory folders of the task channel set (``docs/DATA_FORMAT.md``): the
tool centre point's pose in the fixture frame, then the estimated external wrench at it, at
120 Hz."""


class Hello(_Msg):
    """A client announces itself; ``properties`` are scalars the client chooses to share.

    ``lane`` and ``lane_token`` offer a same-host lane (:mod:`kcfed.protocol.lane`): the lane's
    id and the token its probe file holds (both empty: no lane). ``instance`` is the client
    process's random nonce (empty: not given, never refused as a duplicate). ``layout`` is what
    one sample of the client's data is (``None``: not said, not checked). ``router`` is the zenoh
    id of the router the client's session is connected to (empty: none, or not said): clients
    behind one site router share its uplink, and the server sends them chunked tasks one after
    another instead of side by side (:mod:`kcfed.protocol.chunks`)."""

    kind: Literal["hello"] = "hello"
    client_id: Id
    instance: str = Field(default="", pattern=_INSTANCE)
    properties: ScalarDict = Field(default_factory=dict)
    software: str = Field(default="", max_length=128)
    lane: str = Field(default="", pattern=_LANE_ID)
    lane_token: str = Field(default="", pattern=r"^([0-9a-f]{32})?$")
    router: str = Field(default="", pattern=r"^([0-9a-f]{1,32})?$")
    layout: DataLayout | None = None


class Welcome(_Msg):
    """The server registered ``client_id``; ``server_round`` is its current round. ``lane`` is
    the server's lane id when it read the client's lane probe (large frames go by lane from
    now on), else empty. ``instance`` is the hello's: the process welcomed (empty: any)."""

    kind: Literal["welcome"] = "welcome"
    client_id: Id
    server_id: str = Field(max_length=128)
    server_round: int = Field(ge=0)
    lane: str = Field(default="", pattern=_LANE_ID)
    instance: str = Field(default="", pattern=_INSTANCE)


class Task(_Msg):
    """An instruction to one client: run ``op`` on each of ``models`` with ``config``.

    ``timeout_s`` is the time the server waits for the reply, counted from when it sent it.
    With ``hold_reply``, the client keeps its answer and says so with a ``held`` reply; a
    later task with the same ``task_id`` and ``upload=True`` (no models) asks for it.
    ``compress`` names the codec a fit's deltas must travel in (:mod:`kcfed.protocol.compress`;
    empty: none); a client that does not know it answers with an error.
    """

    kind: Literal["task"] = "task"
    task_id: str = Field(min_length=1, max_length=128)
    server_round: int = Field(ge=0)
    op: OpName
    models: dict[str, ArrayDict] = Field(default_factory=dict)
    config: ScalarDict = Field(default_factory=dict)
    timeout_s: float = Field(gt=0, le=7 * 24 * 3600)
    hold_reply: bool = False
    upload: bool = False
    compress: str = Field(default="", max_length=64)
    secagg: SecAggSettings | None = None


def _check_scales(value: dict[str, float]) -> dict[str, float]:
    # NaN and Inf pass here: the server refuses them with the reason ``scale``
    return _check_names(value)


class ModelResult(BaseModel):
    """What a client returns for one model of a task.

    A compressed delta (:mod:`kcfed.protocol.compress`) says its codec in ``compression``;
    ``arrays`` then hold each float array in that codec's form, ``scales`` int8's per-array
    scales and ``indices`` top-k's flat indices (both empty otherwise)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)
    num_examples: int = Field(ge=0)
    loss: float | None = None
    metrics: ScalarDict = Field(default_factory=dict)
    arrays: ArrayDict = Field(default_factory=dict)
    arrays_kind: Literal["none", "delta", "parameters"] = "none"
    compression: str = Field(default="", max_length=64)
    scales: Annotated[dict[str, float], AfterValidator(_check_scales)] = Field(
        default_factory=dict)
    indices: ArrayDict = Field(default_factory=dict)


class Reply(_Msg):
    """A client's answer to a task. On ``status="error"``, ``error`` says why; on
    ``status="held"`` (no results), the answer of ``held_bytes`` waits for an upload task."""

    kind: Literal["reply"] = "reply"
    task_id: str = Field(min_length=1, max_length=128)
    server_round: int = Field(ge=0)
    client_id: Id
    op: OpName
    status: Literal["ok", "error", "held"] = "ok"
    results: dict[str, ModelResult] = Field(default_factory=dict)
    error: str = Field(default="", max_length=4096)
    duration_s: float = Field(default=0.0, ge=0)
    held_bytes: int = Field(default=0, ge=0)
    secagg_keys: SecAggKeys | None = None


class ErrorMsg(_Msg):
    """A peer could not accept a message (``code`` is the rejection reason). ``instance``
    names the client process it is for (:data:`DUPLICATE_ID`: the refused one)."""

    kind: Literal["error"] = "error"
    client_id: Id | None = None
    task_id: str | None = Field(default=None, max_length=128)
    code: str = Field(max_length=64)
    message: str = Field(default="", max_length=4096)
    instance: str = Field(default="", pattern=_INSTANCE)


class Status(_Msg):
    """The server's state, broadcast on the federation's status key."""

    kind: Literal["status"] = "status"
    server_id: str = Field(max_length=128)
    state: Literal["waiting", "running", "finished"]
    server_round: int = Field(ge=0)
    num_rounds: int = Field(ge=0)
    num_clients: int = Field(ge=0)


def all_finite(a: np.ndarray) -> bool:
    """Whether every value of ``a`` is finite.

    Fast path for float32/float64: ``dot(a, a)`` is a sum of squares, so it is NaN or Inf if any
    value is (no cancellation) and one BLAS pass tells; only when it is not finite (a bad value,
    or squares too large for the dtype) is the exact element-wise check run.
    """
    if a.dtype in (np.float32, np.float64) and a.size:
        flat = a.reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            square_sum = float(np.dot(flat, flat))
        if math.isfinite(square_sum):
            return True
    return bool(np.isfinite(a).all())


def first_nonfinite(reply: Reply) -> str | None:
    """``model/array`` of the first float array of ``reply`` with a NaN or Inf, or ``None``."""
    for model, r in reply.results.items():
        for name, a in r.arrays.items():
            if a.dtype.kind in "fc" and not all_finite(a):
                return f"{model}/{name}"
    return None


class InstanceClaims:
    """Protocol 4's rule of which process owns a client id, kept by each server-side party that
    must agree on it (the engine, the transport's lane bookkeeping).

    While an id is connected (:meth:`joined`, until :meth:`left`), the first instance that said
    hello owns it and :meth:`claim` refuses any other; while it is not connected, the latest
    hello's instance does (its liveliness token may simply not have arrived yet). A hello
    without an instance is never refused. Both parties see the liveliness events and hellos in
    one order, so they decide alike.
    """

    def __init__(self) -> None:
        self.owner: dict[str, str] = {}
        self._alive: set[str] = set()

    def joined(self, client_id: str) -> None:
        self._alive.add(client_id)

    def left(self, client_id: str) -> None:
        self._alive.discard(client_id)
        self.owner.pop(client_id, None)

    def claim(self, client_id: str, instance: str) -> bool:
        """Whether a hello of ``instance`` for ``client_id`` is accepted (and now owns it)."""
        if not instance:
            return True
        known = self.owner.get(client_id)
        if known is not None and known != instance and client_id in self._alive:
            return False
        self.owner[client_id] = instance
        return True


Message = Annotated[
    Hello | Welcome | Task | Reply | ErrorMsg | Status | SecAggKeyRing | SecAggShares
    | SecAggForward | SecAggMasked | SecAggUnmask | SecAggReveal, Field(discriminator="kind")]
MESSAGE_TYPES: dict[str, type[_Msg]] = {
    "hello": Hello,
    "welcome": Welcome,
    "task": Task,
    "reply": Reply,
    "error": ErrorMsg,
    "status": Status,
    "secagg_keyring": SecAggKeyRing,
    "secagg_shares": SecAggShares,
    "secagg_forward": SecAggForward,
    "secagg_masked": SecAggMasked,
    "secagg_unmask": SecAggUnmask,
    "secagg_reveal": SecAggReveal,
}

__all__ = [
    "ALLOWED_DTYPES",
    "DUPLICATE_ID",
    "KCFED_LAYOUT",
    "KCFED_TASK_LAYOUT",
    "LAYOUT_MISMATCH",
    "MAX_DIMS",
    "MAX_NAME_LEN",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "DataLayout",
    "ErrorMsg",
    "Hello",
    "InstanceClaims",
    "Message",
    "ModelResult",
    "OpName",
    "Reply",
    "Scalar",
    "SecAggForward",
    "SecAggKeyRing",
    "SecAggKeys",
    "SecAggMasked",
    "SecAggReveal",
    "SecAggSettings",
    "SecAggShares",
    "SecAggUnmask",
    "Status",
    "Task",
    "Welcome",
    "all_finite",
    "check_id",
    "first_nonfinite",
]
