"""Who takes part: the clients alive (liveliness token) and greeted (said ``hello``).

A client is *ready* when it is both; the round engine sends tasks to ready clients only.

**One process per client id** (protocol 4): a hello from another process (``instance``) than
the one that holds a connected id is refused (:meth:`Membership.hello` says so); the round
engine answers it with an ``error`` of code ``duplicate_id`` naming that instance
(:class:`~kcfed.protocol.messages.InstanceClaims`), and logs and counts each refused process
once (:meth:`Membership.first_refusal`). The process already connected is not disturbed.
"""

from __future__ import annotations

from kcfed.protocol.messages import InstanceClaims

__all__ = ["MAX_REFUSED", "Membership"]

MAX_REFUSED = 10_000
"""Refused (id, instance, code) remembered (to log each once)."""


class Membership:
    """The clients alive and greeted, and which process (instance) holds each id."""

    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.greeted: set[str] = set()
        self.claims = InstanceClaims()
        self._refused: set[tuple[str, str, str]] = set()  # (id, instance, why) refused, logged

    @property
    def ready(self) -> list[str]:
        """Clients that are alive (liveliness token) and have said hello, sorted."""
        return sorted(self.alive & self.greeted)

    def joined(self, client_id: str) -> bool:
        """Its liveliness token appeared; whether that made it ready (it had said hello)."""
        was_ready = client_id in self.alive and client_id in self.greeted
        self.alive.add(client_id)
        self.claims.joined(client_id)
        return client_id in self.greeted and not was_ready

    def left(self, client_id: str) -> None:
        """Its liveliness token went away: it must say hello again, any process may claim it."""
        self.alive.discard(client_id)
        self.greeted.discard(client_id)
        self.claims.left(client_id)
        self._refused = {r for r in self._refused if r[0] != client_id}

    def hello(self, client_id: str, instance: str) -> bool | None:
        """A hello from process ``instance``: ``None`` if refused (another process holds the
        id), else whether it is new (the id's first since its token last went away)."""
        if not self.claims.claim(client_id, instance):
            return None
        new = client_id not in self.greeted
        self.greeted.add(client_id)
        return new

    def first_refusal(self, client_id: str, instance: str, code: str = "duplicate_id") -> bool:
        """Whether this is the first refusal of process ``instance`` for ``client_id`` with
        ``code``."""
        key = (client_id, instance, code)
        first = key not in self._refused
        if first and len(self._refused) < MAX_REFUSED:
            self._refused.add(key)
        return first
