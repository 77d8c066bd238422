"""Zenoh access control for a federation: each factory writes and reads only its own keys.

:func:`acl_config` builds zenoh's ``access_control`` section (zenoh 1.10 schema: ``rules``,
``subjects``, ``policies``; verified on loopback, allowed and denied directions alike) for the
router the factories connect to: the kcfed server in router mode, or a ``kcfed-router``. With
``default_permission: "deny"`` a client whose name is ``<id>`` (its certificate's CN under mTLS, or
its usrpwd user name) may::

    ingress  put                             kcfed/<fed>/hello/<id>, kcfed/<fed>/reply/<id>
    ingress  liveliness_token                kcfed/<fed>/alive/<id>
    ingress  declare_subscriber              kcfed/<fed>/task/<id>, kcfed/<fed>/status
    egress   put                             kcfed/<fed>/task/<id>, kcfed/<fed>/status
    ingress  declare_liveliness_subscriber,  kcfed/<fed>/server
             liveliness_query
    egress   liveliness_token                kcfed/<fed>/server
    ingress  query / egress reply            kcfed/<fed>/server/**   (server-side queryables)
    egress   declare_subscriber              kcfed/<fed>/hello/*, kcfed/<fed>/reply/*

and nothing else. Traps found by experiment:

* Denials are silent: a denied put, token or subscription simply never arrives.
* Liveliness and queries are denied too under deny-by-default; a liveliness subscriber needs
  ``declare_liveliness_subscriber`` in and ``liveliness_token`` out, a ``get`` needs ``query`` in
  and ``reply`` out.
* A *declared publisher* (kcfed's clients declare theirs) sends only where it knows of a matching
  subscriber, learnt from the router's ``declare_subscriber`` going *out*: without the last rule
  the client's replies never leave it, even on its own key.
* A subscription is allowed only if its key expression is *included* in a rule's: a client's
  ``task/*`` or ``**`` subscription is refused outright, and egress ``put`` rules stop another
  factory's tasks even if a subscription slipped through.

The server (and routers between sites) are named in ``server_subject`` and may do anything under
``kcfed/<fed>/**``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Literal

from kcfed.protocol.keys import Keys
from kcfed.protocol.messages import check_id

SubjectKind = Literal["cert_common_names", "usernames"]

ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""Every ``messages`` name zenoh 1.10's access control knows."""

__all__ = ["ALL_MESSAGES", "SubjectKind", "acl_config", "acl_json5"]


def _rule(rid: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def acl_config(
    clients: Sequence[str],
    *,
    federation: str = "default",
    by: SubjectKind = "cert_common_names",
    server_subject: str | Sequence[str] = "server",
) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a federation of ``clients``.

    Args:
        clients: the client ids; each is also the name it authenticates with (``by``).
        federation: the federation name (key prefix ``kcfed/<federation>``).
        by: how sessions are named: ``cert_common_names`` (mutual TLS, CN = client id) or
            ``usernames`` (usrpwd user = client id).
        server_subject: the name(s) of the server's session, and of routers linking sites, when
            they connect to the router enforcing this (full access to ``kcfed/<federation>/**``).
            A server that *is* the router is local and needs no subject.

    Raises:
        ValueError: no clients, a bad id, a duplicate, or a client named like the server.
    """
    if by not in ("cert_common_names", "usernames"):
        raise ValueError(f"by must be cert_common_names or usernames, got {by!r}")
    ids = [check_id(c) for c in clients]
    if not ids:
        raise ValueError("acl_config needs at least one client id")
    dupes = sorted({c for c in ids if ids.count(c) > 1})
    if dupes:
        raise ValueError(f"duplicate client ids: {', '.join(dupes)}")
    servers = [server_subject] if isinstance(server_subject, str) else list(server_subject)
    clash = sorted(set(servers) & set(ids))
    if clash:
        raise ValueError(f"client ids {', '.join(clash)} are also server subjects")
    if any(not s for s in servers):
        raise ValueError("server subject names must be non-empty")
    keys = Keys(federation)
    rules: list[dict[str, Any]] = [
        _rule("kcfed-routes", "egress", ["declare_subscriber"], [keys.hello("*"), keys.reply("*")]),
        _rule("kcfed-server-presence-in", "ingress",
              ["declare_liveliness_subscriber", "liveliness_query"], [keys.server]),
        _rule("kcfed-server-presence-out", "egress", ["liveliness_token"], [keys.server]),
        _rule("kcfed-queries-in", "ingress", ["query"], [f"{keys.server}/**"]),
        _rule("kcfed-queries-out", "egress", ["reply"], [f"{keys.server}/**"]),
        _rule("kcfed-status", "egress", ["put"], [keys.status]),
        _rule("kcfed-status-subscribe", "ingress", ["declare_subscriber"], [keys.status]),
    ]  # fmt: skip
    shared = [r["id"] for r in rules]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    if servers:
        rules.append(
            {
                "id": "kcfed-server-all",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(ALL_MESSAGES),
                "key_exprs": [f"{keys.prefix}/**"],
            }
        )
        subjects.append({"id": "kcfed-server", by: servers})
        policies.append(
            {"id": "kcfed-server", "rules": ["kcfed-server-all"], "subjects": ["kcfed-server"]}
        )
    for cid in ids:
        own = [
            _rule(f"{cid}-publish", "ingress", ["put"], [keys.hello(cid), keys.reply(cid)]),
            _rule(f"{cid}-presence", "ingress", ["liveliness_token"], [keys.alive(cid)]),
            _rule(f"{cid}-subscribe", "ingress", ["declare_subscriber"], [keys.task(cid)]),
            _rule(f"{cid}-tasks", "egress", ["put"], [keys.task(cid)]),
        ]
        rules += own
        subjects.append({"id": f"client-{cid}", by: [cid]})
        policies.append(
            {
                "id": f"client-{cid}",
                "rules": [*shared, *(r["id"] for r in own)],
                "subjects": [f"client-{cid}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def acl_json5(section: dict[str, Any], *, comment: str = "") -> str:
    """The section as a file ``--acl`` reads (JSON is JSON5), with a ``//`` header comment."""
    head = "".join(f"// {line}\n" for line in comment.splitlines()) if comment else ""
    return head + json.dumps(section, indent=2) + "\n"
