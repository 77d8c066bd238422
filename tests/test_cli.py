"""The command-line tools: help a newcomer can act on, one-line errors for common mistakes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kcfed.client.cli import app as client_app
from kcfed.launch import free_port
from kcfed.server.cli import app as server_app

TESTS = Path(__file__).resolve().parent
runner = CliRunner()


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True,
                          timeout=timeout, env=env, stdin=subprocess.DEVNULL)


def test_help_shows_a_runnable_example() -> None:
    r = runner.invoke(server_app, ["--help"])
    assert r.exit_code == 0
    assert "kcfed-server --strategy fedavg --listen tcp/127.0.0.1:7447" in r.output
    for flag in ("--connect", "--listen", "--mode", "--config", "--min-clients", "--state"):
        assert flag in r.output
    r = runner.invoke(client_app, ["--help"])
    assert r.exit_code == 0
    assert "kcfed-client --connect tcp/127.0.0.1:7447 --data ./factory1" in r.output
    assert "--app" in r.output


def test_client_needs_data_or_app() -> None:
    r = runner.invoke(client_app, [])
    assert r.exit_code == 2
    assert "error: give --data FOLDER" in r.output


def test_bad_pairs_and_ids_are_one_line_errors() -> None:
    r = runner.invoke(server_app, ["--strategy-arg", "novalue"])
    assert r.exit_code == 2 and "error: --strategy-arg takes key=value" in r.output
    r = runner.invoke(client_app, ["--app", "apps:make_client", "--id", "bad/id"])
    assert r.exit_code == 2 and "error: --id:" in r.output


def test_unknown_strategy_is_a_clean_error() -> None:
    r = _run("-m", "kcfed.server.cli", "--strategy", "nope", "--listen",
             f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1].startswith("error: unknown strategy 'nope'")
    assert "Traceback" not in r.stderr


def test_unreachable_server_is_a_one_line_error() -> None:
    port = free_port()
    r = _run("-m", "kcfed.client.cli", "--connect", f"tcp/127.0.0.1:{port}", "--app",
             "apps:make_client", "--id", "c1", "--join-timeout", "1")
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: cannot open the zenoh session to tcp/127.0.0.1:"), r.stderr
    assert "Traceback" not in r.stderr


def test_bad_data_folder_is_a_one_line_error(tmp_path: Path) -> None:
    r = _run("-m", "kcfed.client.cli", "--data", str(tmp_path / "missing"), "--id", "c1")
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "missing" in last, r.stderr
    assert "Traceback" not in r.stderr


def test_bad_flags_are_one_line_errors() -> None:
    for args, text in [
        (["--rounds", "x"], "error: Invalid value for '--rounds'"),
        (["--bogus"], "error: No such option"),  # typer's wording, or click's (typer < 0.21)
    ]:
        r = _run("-m", "kcfed.server.cli", *args)
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(text), r.stderr
        assert "--bogus" in lines[0] or "--rounds" in lines[0], r.stderr


def test_the_network_flags_default_per_command(tmp_path: Path) -> None:
    from kcfed.cli.network import ENDPOINT, session_args

    far = "tcp/10.0.0.1:7447"
    config = tmp_path / "zenoh.json5"
    server = session_args("server", {"mode": "router", "lease_ms": None})
    assert (server["listen"], server["connect"]) == ([ENDPOINT], [])
    assert (server["mode"], server["lease_ms"], server["zenoh_overrides"]) == ("router", None, {})
    assert session_args("server", {"connect": [far]})["listen"] == []
    assert session_args("server", {"config": config})["listen"] == [ENDPOINT]
    client = session_args("client", {"mode": "client", "lease_ms": 500})
    assert (client["listen"], client["connect"], client["lease_ms"]) == ([], [ENDPOINT], 500)
    assert session_args("client", {"listen": [far]})["connect"] == []
    router = session_args("router", {"config": config})
    assert (router["listen"], router["config_file"]) == ([], str(config))
    assert "mode" not in router and "lease_ms" not in router
    assert session_args("router", {})["listen"] == [ENDPOINT]


def test_router_acl_out_is_written_whole_for_the_router_to_read(tmp_path: Path) -> None:
    import stat

    from kcfed.cli.router import app as router_app

    out = tmp_path / "etc" / "acl.json5"
    r = runner.invoke(router_app, ["acl", "--clients", "factory1,factory2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "factory2" in out.read_text()
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~_umask()
    assert [p.name for p in out.parent.iterdir()] == ["acl.json5"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@pytest.mark.parametrize("command", [
    ["kcfed.server.cli"], ["kcfed.client.cli"], ["kcfed.sim.cli", "generate"],
    ["kcfed.experiments.cli"], ["kcfed.cli.router"], ["kcfed.data.cli", "import"]])
def test_help_shows_defaults_as_plain_brackets(command: list[str]) -> None:
    r = _run("-m", *command, "--help")
    assert r.returncode == 0, r.stderr
    assert "[default:" in r.stdout and "\\[" not in r.stdout, r.stdout
