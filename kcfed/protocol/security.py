"""TLS, mutual TLS, user/password and access control, as zenoh config overrides.

:func:`security_overrides` turns kcfed's security options into ``{zenoh config key: value}``, fed
to :func:`~kcfed.protocol.link.build_config` as ``overrides=``. The keys are zenoh 1.x's
(verified on loopback with eclipse-zenoh 1.10.2)::

    listening side (server, router)        connecting side (client; a server or router with -e)
    transport/link/tls/listen_certificate  transport/link/tls/root_ca_certificate
    transport/link/tls/listen_private_key  transport/link/tls/enable_mtls            (mTLS)
    transport/link/tls/root_ca_certificate transport/link/tls/connect_certificate    (mTLS)
    transport/link/tls/enable_mtls (mTLS)  transport/link/tls/connect_private_key    (mTLS)
    transport/auth/usrpwd/dictionary_file  transport/auth/usrpwd/{user, password}
    access_control (see kcfed.protocol.acl)

Both ends of a mutual-TLS link must set ``enable_mtls``. user/password is a challenge-response
check, not encryption: pair it with TLS. A rejected peer is never told why: its session open
simply times out (the listener logs the reason).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import zenoh

from kcfed.errors import KcfedError, TransportError

Role = Literal["server", "client", "router"]

TLS = "transport/link/tls"
USRPWD = "transport/auth/usrpwd"

__all__ = ["Role", "check_acl", "load_acl_file", "security_overrides"]


def _file(path: str | Path, flag: str) -> str:
    p = Path(path).expanduser()
    if not p.is_file():
        raise TransportError(f"{flag} {path}: no such file")
    try:
        with p.open("rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise TransportError(f"{flag} {path}: cannot read it ({exc.strerror})") from exc
    return str(p.resolve())


def _check_usrpwd_file(path: str) -> None:
    for n, line in enumerate(Path(path).read_text(errors="replace").splitlines(), 1):
        if line.strip() and ":" not in line:
            raise TransportError(f"--usrpwd-file {path} line {n}: expected user:password")


def security_overrides(
    *,
    role: Role,
    tls_ca: str | Path | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
    mtls: bool = False,
    user: str | None = None,
    password: str | None = None,
    usrpwd_file: str | Path | None = None,
    acl_file: str | Path | None = None,
) -> dict[str, Any]:
    """Zenoh config overrides for kcfed's security options (empty when none is given).

    Args:
        role: ``server`` or ``router`` listen (and may connect to a router); ``client`` connects.
        tls_ca: the CA certificate that signed the other end's certificate (PEM).
        tls_cert: this node's certificate (PEM): the listening certificate of a server or
            router, the client certificate of a client under mTLS.
        tls_key: the private key of ``tls_cert`` (PEM).
        mtls: mutual TLS: both ends present a certificate signed by ``tls_ca``.
        user: user name presented when connecting (zenoh usrpwd).
        password: its password.
        usrpwd_file: ``user:password`` lines the server or router checks connecting peers
            against.
        acl_file: a JSON5/JSON file holding zenoh's ``access_control`` section (or a config
            with one), for a server or router.

    Raises:
        TransportError: a file is missing or unreadable, or the options do not fit together
            (one line, naming the flag).
    """
    if role not in ("server", "client", "router"):
        raise KcfedError(f"role must be server, client or router, got {role!r}")
    listens = role != "client"
    out: dict[str, Any] = {}
    ca = _file(tls_ca, "--tls-ca") if tls_ca else None
    cert = _file(tls_cert, "--tls-cert") if tls_cert else None
    key = _file(tls_key, "--tls-key") if tls_key else None
    if (cert is None) != (key is None):
        raise TransportError("--tls-cert and --tls-key go together: give both or neither")
    if ca is not None:
        out[f"{TLS}/root_ca_certificate"] = ca
    if listens and cert is not None:
        out[f"{TLS}/listen_certificate"] = cert
        out[f"{TLS}/listen_private_key"] = key
    if mtls:
        if cert is None:
            raise TransportError("--mtls needs this node's certificate: --tls-cert and --tls-key")
        if ca is None:
            raise TransportError("--mtls needs --tls-ca (the CA that signed the other end's cert)")
        out[f"{TLS}/enable_mtls"] = True
        # the same certificate identifies this node when it connects (client; router to hub)
        out[f"{TLS}/connect_certificate"] = cert
        out[f"{TLS}/connect_private_key"] = key
    elif role == "client" and cert is not None:
        raise TransportError("--tls-cert on a client is a client certificate: add --mtls")
    if (user is None) != (password is None):
        missing = "--password (or KCFED_PASSWORD)" if password is None else "--user"
        raise TransportError(f"user/password authentication needs {missing} too")
    if user is not None:
        if not user or ":" in user:
            raise TransportError(f"--user must be non-empty and without ':', got {user!r}")
        out[f"{USRPWD}/user"] = user
        out[f"{USRPWD}/password"] = password
    if usrpwd_file is not None:
        if not listens:
            raise TransportError("--usrpwd-file is for a server or router (the listening side)")
        path = _file(usrpwd_file, "--usrpwd-file")
        _check_usrpwd_file(path)
        out[f"{USRPWD}/dictionary_file"] = path
    if acl_file is not None:
        if not listens:
            raise TransportError("--acl is for a server or router (where clients connect)")
        out["access_control"] = load_acl_file(acl_file)
    return out


def load_acl_file(path: str | Path) -> dict[str, Any]:
    """Read zenoh's ``access_control`` section from a JSON5/JSON file, checked by zenoh itself.

    The file holds either the section (``{enabled: true, rules: [...], ...}``) or a zenoh config
    with an ``access_control`` key.
    """
    text = Path(_file(path, "--acl")).read_text()
    section: Any = None
    try:  # a whole zenoh config with an access_control key
        section = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
    except Exception:
        section = None
    if not isinstance(section, dict) or not section.get("enabled"):
        try:  # the section alone
            wrapped = zenoh.Config.from_json5("{access_control: " + text + "\n}")
            section = json.loads(wrapped.get_json("access_control"))
        except Exception as exc:
            raise TransportError(
                f"--acl {path}: not a zenoh access_control section: {_detail(exc)}"
            ) from exc
    if not isinstance(section, dict) or not section.get("enabled"):
        raise TransportError(f"--acl {path}: access control is not enabled (enabled: true)")
    return _without_nulls(section)


def _without_nulls(obj: Any) -> Any:
    """zenoh writes every optional field back as ``null``: drop them, as the file had them."""
    if isinstance(obj, dict):
        return {k: _without_nulls(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_without_nulls(v) for v in obj]
    return obj


def _detail(exc: BaseException) -> str:
    return " ".join(str(exc).split(" at /")[0].split())


def check_acl(section: Mapping[str, Any]) -> None:
    """Raise :class:`TransportError` unless zenoh accepts ``section`` as ``access_control``."""
    try:
        zenoh.Config.from_json5(json.dumps({"access_control": dict(section)}))
    except Exception as exc:
        raise TransportError(f"invalid access_control section: {_detail(exc)}") from exc
