"""Federations whose server and clients reach each other only through ``kcfed-router``s."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from conftest import read_metrics
from secutil import client_args, client_tls, make_certs, server_args, server_tls
from typer.testing import CliRunner

from kcfed.cli.router import app as router_app
from kcfed.launch import Federation, Proc, free_port

pytestmark = pytest.mark.slow


def _router(fed: Federation, name: str, listen: str, *extra: str, ready: bool = True) -> Proc:
    """Start ``kcfed-router``; with ``ready``, wait (bounded) until it says it is up."""
    proc = fed.spawn(name, ["-m", "kcfed.cli.router", "--listen", listen, *extra])
    deadline = time.monotonic() + 30
    while ready and " up; listening on " not in proc.output():
        assert proc.alive(), proc.output()
        assert time.monotonic() < deadline, f"{name} not up after 30 s: {proc.output()}"
        time.sleep(0.05)
    return proc


def _run(fed: Federation, tmp_path: Path, server_flags: list[str],
         clients: dict[str, list[str]], rounds: int = 3) -> list[dict]:
    state = tmp_path / "state"
    fed.server = fed.spawn("server", server_args(["--mode", "client", *server_flags], state,
                                                 rounds=rounds))
    fed._server_names.add("server")
    for cid, flags in clients.items():
        fed.spawn(cid, client_args(cid, flags[0], flags[1:]))
    fed.wait_server(timeout=90)
    codes = {cid: fed.procs[cid].wait(30) for cid in clients}
    assert codes == dict.fromkeys(clients, 0), codes
    rounds_done = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds_done] == list(range(1, rounds + 1))
    assert all(r["num_clients"] == len(clients) and r["failures"] == {} for r in rounds_done)
    return rounds_done


def _stop_router(router: Proc) -> str:
    """SIGTERM is the normal way to stop a router: exit code 143, and its log."""
    router.signal(signal.SIGTERM)
    assert router.wait(15) == 143, router.output()[-2000:]
    return router.output()


def test_federation_through_one_router(fed: Federation, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{fed.port}"
    router = _router(fed, "router", ep)
    _run(fed, tmp_path, ["--connect", ep], {"a": [ep], "b": [ep]})
    out = _stop_router(router)
    assert out.count("link up:") >= 3, out  # the server and both clients
    assert "router stopped" in out


def test_federation_through_two_chained_routers(fed: Federation, tmp_path: Path) -> None:
    hub = f"tcp/127.0.0.1:{fed.port}"
    spoke = f"tcp/127.0.0.1:{free_port()}"
    r2 = _router(fed, "spoke", spoke, "--connect", hub)  # up first: it retries the hub
    r1 = _router(fed, "hub", hub)
    _run(fed, tmp_path, ["--connect", hub], {"a": [spoke], "b": [spoke]})
    assert "link up:" in _stop_router(r2)
    assert "link up:" in _stop_router(r1)


def test_mtls_and_acl_at_the_edge_of_a_two_site_federation(fed: Federation,
                                                           tmp_path: Path) -> None:
    """Factories authenticate at their site's router (mTLS, CN = id), which enforces the ACL;
    the server and the site routers authenticate to the hub with their own certificates."""
    certs = make_certs(tmp_path / "certs", ["a", "b"], servers="server hub spoke")
    acl = tmp_path / "acl.json5"
    res = CliRunner().invoke(router_app, ["acl", "--clients", "a,b", "--server", "server",
                                          "--server", "hub", "--out", str(acl)])
    assert res.exit_code == 0, res.output
    hub = f"tls/127.0.0.1:{fed.port}"
    spoke = f"tls/127.0.0.1:{free_port()}"
    r1 = _router(fed, "hub", hub, *server_tls(certs, "hub"))
    r2 = _router(fed, "spoke", spoke, "--connect", hub, *server_tls(certs, "spoke"),
                 "--acl", str(acl))
    _run(fed, tmp_path, ["--connect", hub, *server_tls(certs, "server")],
         {cid: [spoke, *client_tls(certs, cid)] for cid in ("a", "b")})
    spoke_log = _stop_router(r2)
    assert "as a" in spoke_log and "as b" in spoke_log, spoke_log  # the clients' CNs
    _stop_router(r1)
