"""Flow control of an exchange: which task goes out when, and which reply may come when.

Two bounds, both decided here, while the round engine (:mod:`kcfed.server.engine`) sends:

- **Tasks out at once** (``max_parallel``). Clients on one host then take turns instead of all
  training together: with ``max_parallel`` = the host's cores a round of many local clients runs
  at the speed of the cores, without the time slicing of more busy processes than cores (Flower's
  simulation limits its actors the same way). The next task goes out as soon as one is settled.
- **Replies in flight, in bytes** (``max_inflight_bytes``). When the model-sized replies a fit
  could bring at once would exceed the budget, the tasks past it go out with ``hold_reply``.
  Those clients train at the same time as the others but keep their answer and send a short
  ``held`` reply; each answer is pulled (a task with ``upload=True``) as soon as the replies in
  flight leave room, in the order the clients announced them. Without this, every client's reply
  arrives at once and the transport holds them all while the strategy folds them in one by one:
  the server's memory grows by one model per client (measured in bench/RESULTS.md, "Held
  replies"). One reply always may come, however large.
  A client whose last large reply came through zenoh's shared memory (it runs on the server's
  host) is left out of the budget: until the server reads such a reply it lies in the client's
  memory, not the server's, and pulling it would only add a round trip.

:class:`FlowControl` is pure bookkeeping (no clock, no network): ``tests/test_flow.py``.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Container, Sequence
from typing import NamedTuple

__all__ = [
    "INFLIGHT_MIN_BYTES",
    "INFLIGHT_MODELS",
    "FlowControl",
    "Turn",
    "parse_inflight_mb",
]

INFLIGHT_MIN_BYTES = 64 << 20
"""The smallest automatic budget of replies in flight (64 MiB)."""
INFLIGHT_MODELS = 4
"""The automatic budget is this many of the exchange's largest model (or the minimum above)."""

Key = tuple[str, str]
"""A task of one client: (task id, client id)."""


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


class Turn(NamedTuple):
    """A client's turn for its task: send it (asking to hold the answer if ``hold``), or, if it
    is not ``connected`` any more, count it as not sent."""

    group: int  # the index of the task in :meth:`FlowControl.begin`'s list
    client_id: str
    hold: bool
    connected: bool = True


class FlowControl:
    """Bounds an exchange's tasks out (``max_parallel``) and its replies in flight (bytes).

    Per exchange: :meth:`begin` with the tasks, then :meth:`turns` whenever a task may have been
    settled (:meth:`settled`: answered or failed), :meth:`held` when a client says it holds its
    answer, :meth:`pulls` for the held answers to fetch now, :meth:`unsent` and :meth:`end` at
    the deadline. ``max_inflight_bytes``: ``"auto"`` is :data:`INFLIGHT_MODELS` of the
    exchange's largest reply, at least :data:`INFLIGHT_MIN_BYTES`; an int is that many bytes;
    ``None`` lets every reply come at once.
    """

    def __init__(self, max_parallel: int | None = None,
                 max_inflight_bytes: int | str | None = "auto") -> None:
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
        self.local: set[str] = set()  # clients whose last large reply came in shared memory
        self.inflight = 0  # bytes reserved by the replies of the tasks out
        self.budget: int | None = None  # this exchange's
        self._limit = 1  # tasks out at once in this exchange
        self._groups: list[tuple[str, int]] = []  # (task id, reply size) of each task
        self._queue: deque[tuple[int, str]] = deque()  # (group, client) whose turn has not come
        self._unsent: Counter[int] = Counter()  # per group: clients whose turn has not come
        self._out: dict[Key, int] = {}  # the tasks out, with the bytes their reply reserves
        self._expect: dict[Key, int] = {}  # the size each task's reply should have
        self._holding: deque[Key] = deque()  # held answers not pulled yet, in announced order
        self._held: set[Key] = set()  # tasks whose client said it holds the answer

    # -- clients ---------------------------------------------------------------------------
    def set_local(self, client_id: str, local: bool) -> None:
        """Whether ``client_id``'s last large reply came in shared memory (out of the budget)."""
        (self.local.add if local else self.local.discard)(client_id)

    def client_left(self, client_id: str) -> None:
        self.local.discard(client_id)

    # -- an exchange -----------------------------------------------------------------------
    def begin(self, tasks: Sequence[tuple[str, Sequence[str], int]]) -> None:
        """A new exchange of ``tasks``: (task id, its clients, the size its reply will have:
        a fit's is about its models', other replies count 0)."""
        self.end()
        self._groups = [(task_id, size) for task_id, _, size in tasks]
        for g, (_, clients, _) in enumerate(tasks):
            self._queue.extend((g, cid) for cid in clients)
            if clients:
                self._unsent[g] = len(clients)
        self._limit = self.max_parallel or max(1, len(self._queue))
        self.budget = self._budget(max((size for _, size in self._groups), default=0))

    @property
    def waiting(self) -> bool:
        """Whether some client's turn has not come yet."""
        return bool(self._queue)

    def turns(self, connected: Container[str]) -> list[Turn]:
        """The clients whose turn is now, in order: while fewer than ``max_parallel`` tasks are
        out. Each is out from now on (until :meth:`settled`), its reply's bytes reserved unless
        it must hold its answer (past the budget); one not ``connected`` is dropped."""
        out: list[Turn] = []
        while self._queue and len(self._out) < self._limit:
            g, cid = self._queue.popleft()
            self._unsent[g] -= 1
            if cid not in connected:
                out.append(Turn(g, cid, hold=False, connected=False))
                continue
            task_id, expect = self._groups[g]
            size = 0 if cid in self.local else expect
            hold = not self._room(size)
            self._out[(task_id, cid)] = 0 if hold else size
            self._expect[(task_id, cid)] = expect
            self.inflight += 0 if hold else size
            self.holds += hold
            out.append(Turn(g, cid, hold))
        return out

    def fully_sent(self) -> list[int]:
        """The groups every client of which has had its turn (once each): their frames may go."""
        done = [g for g, n in self._unsent.items() if n == 0]
        for g in done:
            del self._unsent[g]
        return done

    def is_held(self, key: Key) -> bool:
        """Whether the client of ``key`` has said it holds its answer."""
        return key in self._held

    def held(self, key: Key) -> None:
        """The client holds its answer until pulled: it takes none of the budget till then."""
        self._held.add(key)
        self.inflight -= self._out.get(key, 0)
        self._out[key] = 0
        self._holding.append(key)

    def pulls(self) -> list[Key]:
        """The held answers to pull now, in the order announced, with their bytes reserved.

        What an answer must hold counts (the deltas of the arrays sent), not what its client
        says: a client cannot stall the others' uploads by announcing a huge answer, nor slip
        past the budget with a tiny one."""
        out: list[Key] = []
        while self._holding:
            key = self._holding[0]
            if key not in self._out:  # failed meanwhile
                self._holding.popleft()
                continue
            size = self._expect[key]
            if not self._room(size):
                break
            self._holding.popleft()
            self._out[key] = size
            self.inflight += size
            out.append(key)
        return out

    def settled(self, key: Key) -> None:
        """The task of ``key`` was answered or failed: its turn and its bytes are free."""
        self.inflight -= self._out.pop(key, 0)
        self._expect.pop(key, None)

    def unsent(self) -> list[tuple[int, str]]:
        """The (group, client) whose turn never came; they are dropped."""
        out = list(self._queue)
        self._queue.clear()
        return out

    def end(self) -> None:
        """The exchange is over (every task out was settled or failed)."""
        self._groups, self._out, self._expect = [], {}, {}
        self._queue.clear()
        self._unsent.clear()
        self._holding.clear()
        self._held.clear()
        self.inflight = 0

    # -- the budget ------------------------------------------------------------------------
    def _budget(self, largest: int) -> int | None:
        if self.max_inflight_bytes == "auto":
            return max(INFLIGHT_MIN_BYTES, INFLIGHT_MODELS * largest)
        return self.max_inflight_bytes  # type: ignore[return-value]

    def _room(self, size: int) -> bool:
        """Whether a reply of ``size`` bytes may come now (one always may)."""
        return (self.budget is None or size == 0 or self.inflight == 0
                or self.inflight + size <= self.budget)
