"""The key-expression layout, built in this one module.

::

    kcfed/<federation>/server          liveliness token of the server
    kcfed/<federation>/alive/<client>  liveliness token of a client (presence)
    kcfed/<federation>/hello/<client>  Hello, client -> server
    kcfed/<federation>/task/<client>   Welcome and Task, server -> client
    kcfed/<federation>/reply/<client>  Reply and ErrorMsg, client -> server
    kcfed/<federation>/status          Status, server -> everyone

A client writes only under its own id (``hello/<id>``, ``reply/<id>``, ``alive/<id>``) and reads
only ``task/<id>``, ``status`` and ``server``: that is what access control enforces in ``deploy/``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from kcfed.protocol.messages import check_id

ROOT = "kcfed"
DEFAULT_FEDERATION = "default"

__all__ = ["DEFAULT_FEDERATION", "Keys", "kind_of"]


@dataclass(frozen=True)
class Keys:
    """Key expressions of one federation."""

    federation: str = DEFAULT_FEDERATION

    def __post_init__(self) -> None:
        check_id(self.federation)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.federation}"

    @property
    def server(self) -> str:
        return f"{self.prefix}/server"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    def alive(self, client_id: str = "*") -> str:
        return f"{self.prefix}/alive/{client_id}"

    def hello(self, client_id: str = "*") -> str:
        return f"{self.prefix}/hello/{client_id}"

    def task(self, client_id: str = "*") -> str:
        return f"{self.prefix}/task/{client_id}"

    def reply(self, client_id: str = "*") -> str:
        return f"{self.prefix}/reply/{client_id}"

    def client_of(self, key: str) -> str | None:
        """The client id a ``.../<kind>/<client>`` key belongs to (``None`` if not one of ours)."""
        parts = str(key).split("/")
        if len(parts) != 4 or parts[0] != ROOT or parts[1] != self.federation:
            return None
        try:
            # interned: the ids a swarm's events carry, and the engine keeps, share one string
            return sys.intern(check_id(parts[3]))
        except ValueError:
            return None


def kind_of(key: str) -> str | None:
    """The ``<kind>`` of a ``kcfed/<federation>/<kind>/<client>`` key (``hello``, ``reply``, ...);
    ``None`` for any other key."""
    parts = str(key).split("/")
    return parts[2] if len(parts) == 4 and parts[0] == ROOT else None
