"""kcfed-server at first contact: what it prints per round, what it says about saving, how it
loads a user's strategy and checks its arguments."""

from __future__ import annotations

import inspect
import io
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer

from kcfed.client import NumPyClient, handle_task
from kcfed.errors import StrategyError
from kcfed.launch import free_port
from kcfed.server import FedAvg, MemoryTransport, RoundEngine, run_server
from kcfed.server.cli import _Display, app, round_line
from kcfed.server.strategy import BUILTINS, load_strategy

TESTS = Path(__file__).resolve().parent
KCFED_SERVER = Path(sys.executable).with_name("kcfed-server")


def _option(name: str) -> Any:
    command = typer.main.get_command(app)
    return next(p for p in command.params if name in getattr(p, "opts", ()))


def _record(**kw: object) -> dict:
    return {"event": "round", "round": 3, "num_clients": 2, "duration_s": 1.5,
            "fit": {"train_loss": 0.25, "train_accuracy": 0.9, "num_results": 2},
            "evaluate": {"loss": 0.5, "accuracy": 0.8}, "failures": {"timeout": 1}, **kw}


def test_the_round_line_shows_the_fit_and_evaluate_metrics() -> None:
    line = round_line(_record())
    assert line == ("round 3: clients=2 fit[train_loss=0.2500 train_accuracy=0.9000]"
                    " evaluate[accuracy=0.8000 loss=0.5000] failures=1 (1.50 s)")
    # printed as plain text: rich's markup must not swallow the bracketed metrics
    display = _Display(5, enabled=False)
    out = io.StringIO()
    display.console.file = out
    display({"event": "start", "start_round": 1})
    display(_record())
    display.stop()
    assert "fit[train_loss=0.2500 train_accuracy=0.9000]" in out.getvalue()
    assert "evaluate[accuracy=0.8000 loss=0.5000]" in out.getvalue()


def test_help_names_every_builtin_and_the_defaults() -> None:
    help_text = _option("--strategy").help or ""
    for name in BUILTINS:
        assert name in help_text.split("(")[1].split(")")[0], help_text
    assert _option("--keep-checkpoints").default == 3
    assert inspect.signature(run_server).parameters["keep_checkpoints"].default == 3
    assert "--reset" in _option("--reset").opts


class Broken(NumPyClient):
    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32)}

    def fit(self, parameters, config):
        raise RuntimeError("disk full")


class Good(Broken):
    def fit(self, parameters, config):
        return {k: v + 1 for k, v in parameters.items()}, 5, {}


def test_a_run_without_a_successful_fit_says_why() -> None:
    t = MemoryTransport()
    t.add_client("a", lambda task: handle_task(Broken(), task, "a"))
    eng = RoundEngine(FedAvg(evaluate_every=0), t, num_rounds=2, min_clients=1,
                      round_timeout=2, join_timeout=2)
    eng.run()
    assert eng.rounds_run == 2 and eng.fits_ok == 0
    why = eng.no_fit_reason()
    assert why is not None
    assert why.startswith("no fit succeeded in 2 rounds (failures: client_error x2; first: a:")
    assert "disk full" in why and "\n" not in why
    # one good fit in the run: no complaint
    t = MemoryTransport()
    t.add_client("a", lambda task: handle_task(Broken(), task, "a"))
    t.add_client("b", lambda task: handle_task(Good(), task, "b"))
    good = RoundEngine(FedAvg(evaluate_every=0, initial_parameters={"w": np.zeros(4, np.float32)}),
                       t, num_rounds=1, min_clients=2, round_timeout=2, join_timeout=2)
    good.run()
    assert good.fits_ok == 1 and good.no_fit_reason() is None


def test_strategy_arguments_are_checked_against_the_signature() -> None:
    with pytest.raises(StrategyError) as info:
        load_strategy("fedavg", {"server_lr": "abc"})
    assert str(info.value) == "strategy 'fedavg': argument server_lr must be float, got 'abc'"
    with pytest.raises(StrategyError) as info:
        load_strategy("fedavg", {"serverlr": 1})
    msg = str(info.value)
    assert msg.startswith("strategy 'fedavg' has no argument serverlr; it accepts: ")
    assert "server_lr" in msg and "fraction_fit" in msg
    with pytest.raises(StrategyError, match=r"argument num_clusters must be int, got 2\.5"):
        load_strategy("clustered", {"num_clusters": 2.5})
    with pytest.raises(StrategyError, match="argument local_epochs must be int or None"):
        load_strategy("fedavg", {"local_epochs": "two"})
    assert load_strategy("fedavg", {"server_lr": 1}).server_lr == 1  # an int for a float
    assert load_strategy("fedavg", {"share": ["conv", "full0"], "local_epochs": None})
    # a number for a str-only argument is its text; a user's **kwargs take any name
    s = load_strategy("apps:HalfStepFedAvg", {"tag": 3, "seed": 1})
    assert s.tag == "3"  # type: ignore[attr-defined]


def test_a_user_strategy_is_imported_from_the_current_directory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "cwd_strategy_mod.py").write_text(
        "from kcfed.server.strategy import FedAvg\n\n"
        "class Mine(FedAvg):\n"
        "    def __init__(self, *, rate: float = 1.0) -> None:\n"
        "        super().__init__(server_lr=rate)\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "cwd_strategy_mod", raising=False)
    s = load_strategy("cwd_strategy_mod:Mine", {"rate": 0.5})
    assert type(s).__name__ == "Mine" and s.server_lr == 0.5  # type: ignore[attr-defined]
    assert sys.path[0] == str(tmp_path)


@pytest.mark.skipif(not KCFED_SERVER.exists(), reason="kcfed-server console script not installed")
def test_the_console_script_checks_a_cwd_strategy_before_opening_zenoh(tmp_path: Path) -> None:
    """The console script's sys.path[0] is its bin folder, not the current directory; and a
    bad argument is refused before zenoh is opened (port 1 could not be listened on)."""
    (tmp_path / "mystrat.py").write_text(
        "from kcfed.server.strategy import FedAvg\n\nclass S(FedAvg):\n    pass\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for arg, text in [("server_lr=abc", "argument server_lr must be float, got 'abc'"),
                      ("bogus=1", "has no argument bogus; it accepts: ")]:
        r = subprocess.run(
            [str(KCFED_SERVER), "--strategy", "mystrat:S", "--strategy-arg", arg,
             "--listen", "tcp/127.0.0.1:1", "--join-timeout", "1", "--no-progress"],
            capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env,
            stdin=subprocess.DEVNULL)
        assert r.returncode == 1, r.stderr
        errors = [x for x in r.stderr.splitlines() if x.startswith("error:")]
        assert len(errors) == 1 and text in errors[0], r.stderr
        assert "Traceback" not in r.stderr


def test_without_state_the_server_says_the_model_is_not_saved() -> None:
    from kcfed.server.cli import NO_STATE_NOTE

    assert "--state" in NO_STATE_NOTE and "not saved" in NO_STATE_NOTE
    r = subprocess.run(
        [sys.executable, "-m", "kcfed.server.cli", "--listen", f"tcp/127.0.0.1:{free_port()}",
         "--join-timeout", "0.5", "--no-progress"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(TESTS)})
    assert r.returncode == 1
    assert f"note: {NO_STATE_NOTE}" in r.stderr.splitlines()
