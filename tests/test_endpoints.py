"""Endpoints and timeouts are checked before anything connects or waits: one line, at once."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from kcfed.errors import TransportError
from kcfed.protocol.link import build_config, check_endpoint


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "udp/10.0.0.2:1", "tls/hub.example.org:65535", "quic/[::1]:7447",
    "ws/localhost:8080", "tcp/my_host-1.lan:7447", "tcp/127.0.0.1:7447?iface=lo",
    "tcp/127.0.0.1:7447#so_sndbuf=65000", "unixsock-stream//tmp/kcfed.sock",
])
def test_zenoh_endpoints_pass_as_they_are(endpoint: str) -> None:
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(("endpoint", "reason"), [
    ("127.0.0.1:7447", "has no protocol"),
    ("http://127.0.0.1:7447", "is a URL"),
    ("tcp://127.0.0.1:7447", "is a URL"),
    ("http/127.0.0.1:80", "unknown protocol 'http'"),
    ("serial//dev/ttyUSB0", "unknown protocol 'serial'"),
    ("tcp/127.0.0.1", "has no port"),
    ("tcp/127.0.0.1:", "has no port"),
    ("tcp/127.0.0.1:0", "port must be 1-65535"),
    ("tcp/127.0.0.1:65536", "port must be 1-65535"),
    ("tcp/127.0.0.1:http", "port must be 1-65535"),
    ("tcp/:7447", "is not a host name or address"),
    ("tcp/bad host:7447", "is not a host name or address"),
    ("tcp/[::zz]:7447", "is not an IPv6 address"),
    ("unixsock-stream/", "give a socket path"),
])
def test_bad_endpoints_get_a_one_line_reason(endpoint: str, reason: str) -> None:
    with pytest.raises(ValueError, match=r"^endpoint .*") as err:
        check_endpoint(endpoint)
    assert reason in str(err.value) and "\n" not in str(err.value)


def test_listening_may_ask_for_any_free_port() -> None:
    assert check_endpoint("tcp/127.0.0.1:0", listen=True) == "tcp/127.0.0.1:0"


def test_build_config_refuses_a_bad_endpoint_before_zenoh_sees_it() -> None:
    with pytest.raises(TransportError, match="has no protocol") as err:
        build_config(mode="client", connect=["127.0.0.1:7447"])
    assert "Json5" not in str(err.value) and ".rs" not in str(err.value)
    with pytest.raises(TransportError, match="has no port"):
        build_config(mode="router", listen=["tcp/127.0.0.1"])


def _main(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], prog: str,
          module: str, *args: str) -> tuple[int, list[str]]:
    """Run a console script's ``main()`` in this process; its exit code and stderr lines."""
    import importlib
    import signal

    monkeypatch.setattr(sys, "argv", [prog, *args])
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with pytest.raises(SystemExit) as exc:
            importlib.import_module(module).main()
    finally:  # a CLI may have set its own (terminate_as_interrupt)
        for s, h in handlers.items():
            signal.signal(s, h)
    code = exc.value.code
    return (code if isinstance(code, int) else 1), capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize(("prog", "module", "args", "code", "text"), [
    ("kcfed-client", "kcfed.client.cli", ["--app", "apps:make_client", "-e", "127.0.0.1:7447"],
     2, "error: --connect: endpoint '127.0.0.1:7447' has no protocol"),
    ("kcfed-client", "kcfed.client.cli", ["--app", "apps:make_client", "-e", "http://h:80"],
     2, "error: --connect: endpoint 'http://h:80' is a URL"),
    ("kcfed-client", "kcfed.client.cli", ["--app", "apps:make_client", "-e", "tcp/h"],
     2, "error: --connect: endpoint 'tcp/h' has no port"),
    ("kcfed-client", "kcfed.client.cli", ["--app", "apps:make_client", "-l", "tcp/h:99999"],
     2, "error: --listen: endpoint 'tcp/h:99999': port must be 0-65535"),
    ("kcfed-router", "kcfed.cli.router", ["-l", "127.0.0.1:7447"],
     2, "error: --listen: endpoint '127.0.0.1:7447' has no protocol"),
    ("kcfed-router", "kcfed.cli.router", ["-e", "tcp/hub"],
     2, "error: --connect: endpoint 'tcp/hub' has no port"),
    ("kcfed-server", "kcfed.server.cli", ["--listen", "127.0.0.1:7447", "--no-progress"],
     2, "error: --listen: endpoint '127.0.0.1:7447' has no protocol"),
    ("kcfed-client", "kcfed.client.cli", ["--app", "apps:make_client", "--join-timeout", "-1"],
     2, "error: Invalid value for '--join-timeout'"),
    ("kcfed-server", "kcfed.server.cli", ["--join-timeout", "-1"],
     2, "error: Invalid value for '--join-timeout'"),
    ("kcfed-sim", "kcfed.sim.cli", ["federation", "-f", ".", "--timeout", "-1"],
     2, "error: Invalid value for '--timeout'"),
    ("kcfed-experiment", "kcfed.experiments.cli", ["list", "--timeout", "-5"],
     2, "error: Invalid value for '--timeout'"),
])
def test_bad_endpoints_and_negative_timeouts_are_one_line_errors(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], prog: str, module: str,
    args: list[str], code: int, text: str,
) -> None:
    got, lines = _main(monkeypatch, capsys, prog, module, *args)
    assert got == code, lines
    said = [line for line in lines if not line.startswith("note: ")]  # the server's note on --state
    assert len(said) == 1 and said[0].startswith(text), lines


def test_a_blocked_link_is_closed_only_after_kcfeds_wait_unless_a_config_file_says(
        tmp_path: Path) -> None:
    from kcfed.protocol.link import BLOCK_CLOSE_US

    key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    assert json.loads(build_config().get_json(key)) == BLOCK_CLOSE_US
    own = tmp_path / "zenoh.json5"
    own.write_text(json.dumps({"transport": {"link": {"tx": {"queue": {"congestion_control": {
        "block": {"wait_before_close": 7_000_000}}}}}}}))
    assert json.loads(build_config(config_file=own).get_json(key)) == 7_000_000
    assert json.loads(build_config(overrides={key: 1_000_000}).get_json(key)) == 1_000_000
