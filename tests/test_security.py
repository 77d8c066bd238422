"""TLS, mutual TLS, user/password and access control: the overrides, the ACL, whole federations."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from conftest import read_metrics
from secutil import client_args, client_tls, make_certs, server_args, server_tls
from typer.testing import CliRunner

from kcfed.cli.router import app as router_app
from kcfed.errors import TransportError
from kcfed.launch import Federation
from kcfed.protocol.acl import ALL_MESSAGES, acl_config
from kcfed.protocol.security import check_acl, load_acl_file, security_overrides

TLS = "transport/link/tls"

# ---------------------------------------------------------------- security_overrides (fast)


@pytest.fixture
def pem(tmp_path: Path) -> dict[str, str]:
    """Placeholder PEM files (the overrides only check that they exist and are readable)."""
    out = {}
    for name in ("ca.pem", "cert.pem", "key.pem", "users.txt"):
        p = tmp_path / name
        p.write_text("a:secret\n" if name == "users.txt" else "-----BEGIN-----\n")
        out[name.split(".")[0]] = str(p)
    return out


def test_no_options_no_overrides() -> None:
    assert security_overrides(role="server") == {}
    assert security_overrides(role="client") == {}


def test_server_tls_and_mtls(pem: dict[str, str]) -> None:
    tls = security_overrides(role="server", tls_cert=pem["cert"], tls_key=pem["key"])
    assert tls == {
        f"{TLS}/listen_certificate": pem["cert"],
        f"{TLS}/listen_private_key": pem["key"],
    }
    mtls = security_overrides(role="server", tls_ca=pem["ca"], tls_cert=pem["cert"],
                              tls_key=pem["key"], mtls=True)
    assert mtls == {
        f"{TLS}/root_ca_certificate": pem["ca"],
        f"{TLS}/listen_certificate": pem["cert"],
        f"{TLS}/listen_private_key": pem["key"],
        f"{TLS}/enable_mtls": True,
        f"{TLS}/connect_certificate": pem["cert"],  # when it connects to a router itself
        f"{TLS}/connect_private_key": pem["key"],
    }


def test_client_tls_and_mtls(pem: dict[str, str]) -> None:
    assert security_overrides(role="client", tls_ca=pem["ca"]) == {
        f"{TLS}/root_ca_certificate": pem["ca"]
    }
    out = security_overrides(role="client", tls_ca=pem["ca"], tls_cert=pem["cert"],
                             tls_key=pem["key"], mtls=True)
    assert out == {
        f"{TLS}/root_ca_certificate": pem["ca"],
        f"{TLS}/enable_mtls": True,
        f"{TLS}/connect_certificate": pem["cert"],
        f"{TLS}/connect_private_key": pem["key"],
    }
    assert f"{TLS}/listen_certificate" not in out


def test_usrpwd(pem: dict[str, str]) -> None:
    assert security_overrides(role="client", user="a", password="s") == {
        "transport/auth/usrpwd/user": "a",
        "transport/auth/usrpwd/password": "s",
    }
    assert security_overrides(role="server", usrpwd_file=pem["users"]) == {
        "transport/auth/usrpwd/dictionary_file": pem["users"]
    }


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(role="client", tls_ca="/nope/ca.pem"), "--tls-ca /nope/ca.pem: no such file"),
        (dict(role="server", tls_cert="CERT"), "--tls-cert and --tls-key go together"),
        (dict(role="server", tls_cert="CERT", tls_key="KEY", mtls=True), "--mtls needs --tls-ca"),
        (dict(role="client", tls_ca="CA", mtls=True), "--mtls needs this node's certificate"),
        (dict(role="client", tls_cert="CERT", tls_key="KEY"), "add --mtls"),
        (dict(role="client", user="a"), "needs --password (or KCFED_PASSWORD)"),
        (dict(role="client", password="x"), "needs --user"),
        (dict(role="client", usrpwd_file="USERS"), "--usrpwd-file is for a server or router"),
        (dict(role="client", acl_file="CA"), "--acl is for a server or router"),
        (dict(role="server", usrpwd_file="/nope/users"), "--usrpwd-file /nope/users: no such"),
        (dict(role="server", acl_file="/nope/acl.json5"), "--acl /nope/acl.json5: no such file"),
        (dict(role="server", usrpwd_file="CA"), "line 1: expected user:password"),
    ],
)
def test_bad_options_are_one_line_errors(pem: dict[str, str], kwargs: dict, message: str) -> None:
    names = {"CA": pem["ca"], "CERT": pem["cert"], "KEY": pem["key"], "USERS": pem["users"]}
    kwargs = {k: names.get(v, v) if isinstance(v, str) else v for k, v in kwargs.items()}
    with pytest.raises(TransportError) as info:
        security_overrides(**kwargs)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_role() -> None:
    with pytest.raises(Exception, match="role must be server, client or router"):
        security_overrides(role="peer")  # type: ignore[arg-type]


# ---------------------------------------------------------------- acl_config (fast)


def _policy_rules(acl: dict, subject_name: str) -> list[dict]:
    subject = next(s["id"] for s in acl["subjects"]
                   if subject_name in s.get("cert_common_names", s.get("usernames", [])))
    ids = [r for p in acl["policies"] if subject in p["subjects"] for r in p["rules"]]
    by_id = {r["id"]: r for r in acl["rules"]}
    return [by_id[i] for i in ids]


def _allowed(acl: dict, who: str, flow: str, message: str) -> set[str]:
    return {k for r in _policy_rules(acl, who) if flow in r["flows"] and message in r["messages"]
            for k in r["key_exprs"]}


def test_acl_keeps_each_client_to_its_own_keys() -> None:
    acl = acl_config(["a", "b"], federation="f1", by="usernames")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    p = "kcfed/f1"
    assert _allowed(acl, "a", "ingress", "put") == {f"{p}/hello/a", f"{p}/reply/a"}
    assert _allowed(acl, "a", "ingress", "liveliness_token") == {f"{p}/alive/a"}
    assert _allowed(acl, "a", "ingress", "declare_subscriber") == {f"{p}/task/a", f"{p}/status"}
    assert _allowed(acl, "a", "egress", "put") == {f"{p}/task/a", f"{p}/status"}
    assert _allowed(acl, "a", "ingress", "declare_liveliness_subscriber") == {f"{p}/server"}
    assert _allowed(acl, "a", "egress", "liveliness_token") == {f"{p}/server"}
    assert _allowed(acl, "a", "ingress", "query") == {f"{p}/server/**"}
    assert _allowed(acl, "a", "egress", "reply") == {f"{p}/server/**"}
    # route discovery for the client's declared publishers (see the module docstring)
    assert _allowed(acl, "a", "egress", "declare_subscriber") == {f"{p}/hello/*", f"{p}/reply/*"}
    assert _allowed(acl, "a", "ingress", "declare_queryable") == set()
    assert _allowed(acl, "a", "ingress", "delete") == set()
    # nothing of b's is anywhere in a's rules
    assert not any("/b" in k for r in _policy_rules(acl, "a") for k in r["key_exprs"])
    # the server subject may do everything under the federation's prefix
    (server_rule,) = _policy_rules(acl, "server")
    assert server_rule["key_exprs"] == [f"{p}/**"]
    assert set(server_rule["flows"]) == {"ingress", "egress"}
    assert set(server_rule["messages"]) == set(ALL_MESSAGES)
    check_acl(acl)  # zenoh itself accepts the section


def test_acl_subjects_by_cert_common_names() -> None:
    acl = acl_config(["factory-1"], server_subject=["server", "hub"])
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["client-factory-1"] == {"id": "client-factory-1",
                                             "cert_common_names": ["factory-1"]}
    assert subjects["kcfed-server"] == {"id": "kcfed-server",
                                        "cert_common_names": ["server", "hub"]}
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    check_acl(acl)
    assert all(s["id"] != "kcfed-server" for s in acl_config(["a"], server_subject=[])["subjects"])


@pytest.mark.parametrize(
    ("clients", "kwargs", "message"),
    [
        ([], {}, "at least one client"),
        (["a", "a"], {}, "duplicate client ids: a"),
        (["server"], {}, "also server subjects"),
        (["a/b"], {}, "invalid id"),
        (["a"], {"by": "zids"}, "by must be"),
    ],
)
def test_acl_config_errors(clients: list[str], kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        acl_config(clients, **kwargs)


def test_check_acl_rejects_what_zenoh_rejects() -> None:
    acl = acl_config(["a"])
    acl["rules"][0]["messages"] = ["publish"]
    with pytest.raises(TransportError, match="unknown variant `publish`"):
        check_acl(acl)


def test_acl_cli_writes_a_file_the_server_loads(tmp_path: Path) -> None:
    out = tmp_path / "acl.json5"
    res = CliRunner().invoke(router_app, ["acl", "--clients", "a, b", "--by", "usernames",
                                          "--federation", "f2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_text().startswith("// kcfed access control")
    section = load_acl_file(out)
    assert section == acl_config(["a", "b"], federation="f2", by="usernames")
    assert security_overrides(role="server", acl_file=out) == {"access_control": section}
    # a whole zenoh config holding the section is read too
    whole = tmp_path / "zenoh.json5"
    whole.write_text("// a config\n{mode: 'router', access_control: " + json.dumps(section) + "}")
    assert load_acl_file(whole) == section
    bad = tmp_path / "bad.json5"
    bad.write_text("{enabled: true, rules: [{id: 'x'}]}")
    with pytest.raises(TransportError, match="not a zenoh access_control section"):
        load_acl_file(bad)
    off = tmp_path / "off.json5"
    off.write_text("{enabled: false}")
    with pytest.raises(TransportError, match="not enabled"):
        load_acl_file(off)
    res = CliRunner().invoke(router_app, ["acl", "--clients", "a", "--by", "zids"])
    assert res.exit_code == 2 and "--by must be" in res.output


# ---------------------------------------------------------------- whole federations (slow)


def _spawn_server(fed: Federation, tmp_path: Path, flags: list[str], **kw) -> None:
    fed.server = fed.spawn("server", server_args(flags, tmp_path / "state", **kw))
    fed._server_names.add("server")


def _finished(fed: Federation, names: list[str], timeout: float = 60) -> None:
    fed.wait_server(timeout=timeout)
    codes = {n: fed.procs[n].wait(30) for n in names}
    assert codes == dict.fromkeys(names, 0), codes


def _rounds(tmp_path: Path) -> list[dict]:
    return [r for r in read_metrics(tmp_path / "state") if r["event"] == "round"]


@pytest.mark.slow
def test_tls_federation(fed: Federation, tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs", [])
    ep = f"tls/127.0.0.1:{fed.port}"
    _spawn_server(fed, tmp_path, ["--listen", ep, *server_tls(certs, mtls=False)])
    for cid in ("a", "b"):
        fed.spawn(cid, client_args(cid, ep, client_tls(certs, None)))
    _finished(fed, ["a", "b"])
    rounds = _rounds(tmp_path)
    assert [r["round"] for r in rounds] == [1, 2, 3]
    assert all(r["num_clients"] == 2 and r["failures"] == {} for r in rounds)


def _refused_within(proc, timeout: float) -> float:
    t0 = time.monotonic()
    rc = proc.wait(timeout)
    took = time.monotonic() - t0
    assert rc != 0, proc.output()
    errors = [line for line in proc.output().splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "cannot open the zenoh session" in errors[0], proc.output()
    return took


@pytest.mark.slow
def test_mtls_refuses_clients_without_a_valid_certificate(fed: Federation,
                                                          tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs", ["a", "b", "c"])
    other = make_certs(tmp_path / "other-ca", ["c"])
    ep = f"tls/127.0.0.1:{fed.port}"
    _spawn_server(fed, tmp_path, ["--listen", ep, *server_tls(certs)])
    intruders = {
        "nocert": fed.spawn("nocert", client_args("nocert", ep, client_tls(certs, None),
                                                  join_timeout=5)),
        "otherca": fed.spawn("otherca", client_args("c", ep, client_tls(other, "c"),
                                                    join_timeout=5)),
    }
    for cid in ("a", "b"):
        fed.spawn(cid, client_args(cid, ep, client_tls(certs, cid)))
    took = {name: _refused_within(p, 30) for name, p in intruders.items()}
    assert all(t < 15 for t in took.values()), took
    _finished(fed, ["a", "b"])
    assert all(r["num_clients"] == 2 for r in _rounds(tmp_path))


@pytest.mark.slow
def test_usrpwd_refuses_a_wrong_password(fed: Federation, tmp_path: Path) -> None:
    certs = make_certs(tmp_path / "certs", [])
    users = tmp_path / "users.txt"
    users.write_text("a:secret-a\nb:secret-b\n")
    ep = f"tls/127.0.0.1:{fed.port}"
    _spawn_server(fed, tmp_path, ["--listen", ep, *server_tls(certs, mtls=False),
                                  "--usrpwd-file", str(users)])
    wrong = fed.spawn("wrong", client_args("a2", ep, [*client_tls(certs, None), "--user", "a",
                                                     "--password", "guess"], join_timeout=5))
    fed.spawn("a", client_args("a", ep, [*client_tls(certs, None), "--user", "a",
                                         "--password", "secret-a"]))
    fed.env["KCFED_PASSWORD"] = "secret-b"  # the password from the environment
    fed.spawn("b", client_args("b", ep, [*client_tls(certs, None), "--user", "b"]))
    _refused_within(wrong, 30)
    _finished(fed, ["a", "b"])
    assert all(r["num_clients"] == 2 for r in _rounds(tmp_path))


@pytest.mark.slow
def test_acl_factory_cannot_forge_replies_or_read_other_tasks(fed: Federation,
                                                             tmp_path: Path) -> None:
    import zenoh

    certs = make_certs(tmp_path / "certs", ["a", "b"])
    acl = tmp_path / "acl.json5"
    res = CliRunner().invoke(router_app, ["acl", "--clients", "a,b", "--out", str(acl)])
    assert res.exit_code == 0, res.output
    ep = f"tls/127.0.0.1:{fed.port}"
    _spawn_server(fed, tmp_path, ["--listen", ep, *server_tls(certs), "--acl", str(acl)],
                  rounds=4)
    slow = ["--app-arg", "delay=0.5"]
    fed.spawn("a", client_args("a", ep, [*client_tls(certs, "a"), *slow]))
    fed.spawn("b", client_args("b", ep, [*client_tls(certs, "b"), *slow, "--log-level", "DEBUG"]))

    def raw_session(name: str) -> zenoh.Session:
        """A raw zenoh session authenticated by ``name``'s certificate."""
        conf = zenoh.Config()
        items = {f"{TLS}/root_ca_certificate": str(certs / "ca.pem"), f"{TLS}/enable_mtls": True,
                 f"{TLS}/connect_certificate": str(certs / f"{name}.pem"),
                 f"{TLS}/connect_private_key": str(certs / f"{name}.key"),
                 "mode": "client", "connect/endpoints": [ep], "connect/timeout_ms": 30000,
                 "scouting/multicast/enabled": False}
        for k, v in items.items():
            conf.insert_json5(k, json.dumps(v))
        return zenoh.open(conf)

    seen: dict[str, list[tuple[str, bytes]]] = {k: [] for k in ("task/a", "task/b", "task/*",
                                                                  "reply/b")}
    lock = threading.Lock()

    def recorder(name: str):
        def cb(sample) -> None:
            with lock:
                seen[name].append((str(sample.key_expr), sample.payload.to_bytes()))
        return cb

    # an observer with the server's credentials sees every reply that reaches the router on B's key
    observer = raw_session("server")
    # factory A's own raw session, authenticated by a's certificate, trying to act as B
    session = raw_session("a")
    try:
        declared = [observer.declare_subscriber("kcfed/default/reply/b", recorder("reply/b"))]
        declared += [session.declare_subscriber(f"kcfed/default/{k}", recorder(k))
                     for k in ("task/a", "task/b", "task/*")]
        declared.append(session.liveliness().declare_token("kcfed/default/alive/b"))
        forged = 0
        while fed.server.alive() and forged < 200:
            session.put("kcfed/default/reply/b", b"forged by a")  # denied: never arrives
            session.put("kcfed/default/reply/a", b"garbage on a's own key")  # allowed: rejected
            forged += 1
            time.sleep(0.05)
        fed.wait_server(timeout=90)
        time.sleep(0.3)
        for d in declared:
            d.undeclare()
    finally:
        session.close()
        observer.close()
    codes = {n: fed.procs[n].wait(30) for n in ("a", "b")}
    assert codes == {"a": 0, "b": 0}, codes

    server_log = fed.server.output()
    # the positive control: A's session reaches the server on its own key ...
    assert "rejected a message from a (not_msgpack)" in server_log, server_log[-2000:]
    # ... but nothing it put on B's key ever arrived: not at the server, not at the observer,
    # which did receive B's honest replies
    assert "rejected a message from b" not in server_log
    assert all(payload != b"forged by a" for _, payload in seen["reply/b"])
    assert len(seen["reply/b"]) >= 4, len(seen["reply/b"])
    rounds = _rounds(tmp_path)
    assert [r["round"] for r in rounds] == [1, 2, 3, 4]
    assert all(r["num_clients"] == 2 and r["failures"] == {} for r in rounds)
    assert set(rounds[-1]["rejections_total"]) <= {"not_msgpack"}
    # A read its own tasks and none of B's, while B got all of its own (the ``task/*`` subscription
    # is refused at the router; locally it still sees what arrives for ``task/a``)
    assert seen["task/b"] == [], seen["task/b"]
    assert {key for key, _ in seen["task/*"]} <= {"kcfed/default/task/a"}
    assert len(seen["task/a"]) >= 1, seen  # its subscription may start after round 1
    b_log = fed.procs["b"].output()
    assert "federation finished after" in b_log and "rejected 0 messages" in b_log
    assert forged > 5
