"""Every kcfed process that waits stops on SIGTERM (exit 143) or SIGINT (exit 130), with one line.

Each test starts the real command on 127.0.0.1 at a free port with nothing to wait for (no server
listening, no client coming), waits (bounded) until it is waiting, signals it by its PID and
checks its exit code and what it said after the signal. How fast it stops is measured in
``docs/cli.md``, not asserted here.
"""

from __future__ import annotations

import re
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest

from kcfed.cli.common import Interrupted
from kcfed.launch import Federation, Proc

pytestmark = pytest.mark.slow

SIGNALS = [(signal.SIGTERM, 143, "interrupted by SIGTERM"),
           (signal.SIGINT, 130, "interrupted by SIGINT")]
_LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (DEBUG|INFO) ")


pytestmark = pytest.mark.usefixtures("sigint_default")


def _until(what: str, proc: Proc, ready: Callable[[], bool], timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.alive(), f"{proc.name} exited before {what}: {proc.output()[-2000:]}"
        assert time.monotonic() < deadline, f"{proc.name}: no {what} after {timeout} s"
        time.sleep(0.05)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _stop(proc: Proc, sig: int, code: int, line: str) -> None:
    """Signal ``proc`` by its PID; it ends (bounded) with ``code`` and says ``line`` once."""
    before = len(proc.output())
    proc.signal(sig)
    # a bound, not a timing: a loaded machine can take seconds to unwind a zenoh session
    assert proc.wait(timeout=60) == code, proc.output()[-2000:]
    said = [x for x in proc.output()[before:].splitlines() if x.strip() and not _LOG_LINE.match(x)]
    assert said == [line], proc.output()[-2000:]


class _StoppedHere:
    """A descriptor whose ``__set_name__`` is where the signal lands: Python 3.11 wraps what it
    raises in a ``RuntimeError`` (the exception seen when SIGTERM hit a lazy import)."""

    def __set_name__(self, owner: type, name: str) -> None:
        raise Interrupted(signal.SIGTERM)


@pytest.mark.parametrize("guarded", [False, True])
def test_a_signal_inside_an_import_hook_is_still_a_stop(capsys: pytest.CaptureFixture[str],
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        guarded: bool) -> None:
    import contextlib

    import typer

    from kcfed.cli.common import run_app, user_errors

    app = typer.Typer()

    @app.command()
    def main() -> None:
        with user_errors() if guarded else contextlib.nullcontext():
            type("Lazy", (), {"field": _StoppedHere()})  # a class body, as an import runs it

    monkeypatch.setattr("sys.argv", ["kcfed-test"])
    with pytest.raises(SystemExit) as stopped:
        run_app(app, "kcfed-test", hard_stop=False)
    assert stopped.value.code == 143
    assert capsys.readouterr().err.strip() == "interrupted by SIGTERM"


def test_an_error_without_a_signal_in_its_chain_is_not_taken_for_one() -> None:
    from kcfed.cli.common import signal_in_chain

    try:
        try:
            raise ValueError("inner")
        except ValueError as e:
            raise RuntimeError("outer") from e
    except RuntimeError as exc:
        assert signal_in_chain(exc) is None
    try:
        try:
            raise Interrupted(signal.SIGINT)
        except Interrupted:
            raise RuntimeError("while stopping") from None  # suppressed context: still there
    except RuntimeError as exc:
        assert isinstance(signal_in_chain(exc), Interrupted)


@pytest.mark.parametrize(("sig", "code", "line"), SIGNALS)
def test_a_client_waiting_forever_for_its_server(fed: Federation, sig: int, code: int,
                                                 line: str) -> None:
    # --join-timeout 0, as deploy/kcfed-client@.service and the compose file run it: zenoh
    # waits inside its own open() for an endpoint where nothing listens
    client = fed.start_client("c1", app="apps:make_client", join_timeout=0)
    _until("wait for the server", client, lambda: "ready; connecting to" in client.output())
    _stop(client, sig, code, line)


@pytest.mark.parametrize(("sig", "code", "line"), SIGNALS)
def test_a_client_fleet_waiting_for_its_server(fed: Federation, tmp_path: Path, sig: int,
                                               code: int, line: str) -> None:
    folders = [tmp_path / "f1", tmp_path / "f2"]
    for f in folders:
        f.mkdir()
    fleet = fed.start_fleet(folders, join_timeout=0, extra=["--app", "apps:make_client"])
    _until("fork", fleet, lambda: len(psutil.Process(fleet.pid).children()) == 2
           and "forking 2 clients" in fleet.output())
    children = psutil.Process(fleet.pid).children()
    _stop(fleet, sig, code, line)
    _, alive = psutil.wait_procs(children, timeout=60)
    assert not alive, [p.pid for p in alive]


@pytest.mark.parametrize(("sig", "code", "line"), SIGNALS)
def test_a_server_waiting_for_its_clients(fed: Federation, tmp_path: Path, sig: int, code: int,
                                          line: str) -> None:
    server = fed.start_server(min_clients=2, join_timeout=600, state=tmp_path / "state")
    _until("listen", server, lambda: _listening(fed.port))
    _stop(server, sig, code, line)


@pytest.mark.parametrize(("sig", "code", "line"), SIGNALS)
def test_a_router(fed: Federation, sig: int, code: int, line: str) -> None:
    router = fed.spawn("router", ["-m", "kcfed.cli.router", "--listen", fed.endpoint,
                                  "--connect", "tcp/127.0.0.1:1"])  # a peer router never up
    _until("start", router, lambda: " up; listening on " in router.output())
    _stop(router, sig, code, line)
