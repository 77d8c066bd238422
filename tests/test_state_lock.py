"""One server per state folder, resumes that match what the folder records, a run id per start."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kcfed.client import NumPyClient, handle_task
from kcfed.errors import StateError
from kcfed.launch import free_port
from kcfed.server import FedAvg, MemoryTransport, RoundEngine, ServerState
from kcfed.server.report import FederationView, read_records

TESTS = Path(__file__).resolve().parent


class Adder(NumPyClient):
    def get_parameters(self, config):
        return {"w": np.zeros(4, np.float32)}

    def fit(self, parameters, config):
        return {k: v + 1.0 for k, v in parameters.items()}, 10, {"train_loss": 0.5}

    def evaluate(self, parameters, config):
        return 0.25, 10, {"accuracy": 0.75}


def _run_engine(state: ServerState, rounds: int, args: dict | None = None) -> RoundEngine:
    t = MemoryTransport()
    t.add_client("a", lambda task: handle_task(Adder(), task, "a"))
    eng = RoundEngine(FedAvg(evaluate_every=1, **(args or {})), t, num_rounds=rounds,
                      min_clients=1, round_timeout=5, join_timeout=5, state=state,
                      strategy_spec="fedavg", strategy_args=args or {})
    eng.run()
    return eng


def _server(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    return subprocess.run(
        [sys.executable, "-m", "kcfed.server.cli", "--listen", f"tcp/127.0.0.1:{free_port()}",
         "--join-timeout", "1", "--no-progress", *args],
        capture_output=True, text=True, timeout=120, env=env, stdin=subprocess.DEVNULL, cwd=cwd)


def _error_line(r: subprocess.CompletedProcess[str]) -> str:
    lines = r.stderr.strip().splitlines()
    errors = [x for x in lines if x.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    return errors[0]


def test_a_second_server_on_a_locked_folder_exits_at_once_naming_the_holder(
        tmp_path: Path) -> None:
    holder = ServerState(tmp_path / "state")
    holder.lock()
    try:
        r = _server("--state", str(tmp_path / "state"), "--join-timeout", "60")
        assert r.returncode == 1
        line = _error_line(r)
        assert f"in use by another kcfed-server (pid {os.getpid()})" in line, line
        # in-process too: a second lock on the folder is refused while the first is held
        with pytest.raises(StateError, match=f"pid {os.getpid()}"):
            ServerState(tmp_path / "state").lock()
    finally:
        holder.unlock()
    again = ServerState(tmp_path / "state")
    again.lock()  # released: the next server may take it
    again.unlock()


def test_reset_removes_only_what_the_server_writes(tmp_path: Path) -> None:
    state = ServerState(tmp_path)
    _run_engine(state, 2)
    (tmp_path / "base-models").mkdir()
    (tmp_path / "base-models" / "index.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("mine")
    removed = state.reset()
    assert sorted(removed) == ["checkpoints", "global_model.npz", "metrics.jsonl", "state.json"]
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["base-models", "checkpoints", "notes.txt"]
    assert list((tmp_path / "checkpoints").iterdir()) == []
    assert (tmp_path / "base-models" / "index.json").read_text() == "{}"
    assert state.load() is None


def test_resume_must_match_the_recorded_strategy_args_and_rounds(tmp_path: Path) -> None:
    state = ServerState(tmp_path)
    _run_engine(state, 3, {"server_lr": 0.5})
    meta = json.loads((tmp_path / "state.json").read_text())
    assert meta["strategy_args"] == {"server_lr": 0.5}
    # the same strategy, by its name or by its class, with the same arguments: a resume
    state.check_resume("fedavg", {"server_lr": 0.5}, 3)
    state.check_resume("kcfed.server.strategy.fedavg:FedAvg", {"server_lr": 0.5}, 10)
    with pytest.raises(StateError, match=r"strategy 'fedavg', this run asks for 'kcfed'.*"
                                         r"--reset"):
        state.check_resume("kcfed", {"server_lr": 0.5}, 3)
    with pytest.raises(StateError, match=r"server_lr: 0.5 in the state, 1.0 now"):
        state.check_resume("fedavg", {"server_lr": 1.0}, 3)
    with pytest.raises(StateError, match=r"seed: not given in the state, 3 now"):
        state.check_resume("fedavg", {"server_lr": 0.5, "seed": 3}, 3)
    with pytest.raises(StateError, match=r"completed 3 rounds, --rounds asks for 2"):
        state.check_resume("fedavg", {"server_lr": 0.5}, 2)


def test_every_record_carries_its_run_id_and_a_resume_names_the_run_it_resumes(
        tmp_path: Path) -> None:
    state = ServerState(tmp_path)
    first = _run_engine(state, 2)
    second = _run_engine(state, 4)
    assert first.run_id != second.run_id
    records = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all(r.get("run_id") in (first.run_id, second.run_id) for r in records)
    starts = [r for r in records if r["event"] == "start"]
    assert [(s["run_id"], s["resumes"]) for s in starts] == [
        (first.run_id, None), (second.run_id, first.run_id)]
    rounds = [(r["round"], r["run_id"]) for r in records if r["event"] == "round"]
    assert rounds == [(1, first.run_id), (2, first.run_id), (3, second.run_id),
                      (4, second.run_id)]
    assert json.loads((tmp_path / "state.json").read_text())["run_id"] == second.run_id
    # the report reads the log as before: both runs, four rounds
    view = FederationView(read_records(tmp_path))
    assert view.completed_round == 4 and len(view.starts) == 2


def test_the_cli_refuses_a_mismatched_resume_and_reset_starts_afresh(tmp_path: Path) -> None:
    state = tmp_path / "state"
    _run_engine(ServerState(state), 3)
    r = _server("--state", str(state), "--strategy", "kcfed")
    assert r.returncode == 1
    assert "holds 3 rounds of strategy 'fedavg'" in _error_line(r)
    r = _server("--state", str(state), "--rounds", "2")
    assert r.returncode == 1
    assert "completed 3 rounds, --rounds asks for 2" in _error_line(r)
    r = _server("--state", str(state), "--strategy-arg", "server_lr=0.5")
    assert r.returncode == 1
    assert "server_lr: not given in the state, 0.5 now" in _error_line(r)
    assert json.loads((state / "state.json").read_text())["completed_round"] == 3  # untouched
    # --reset: the folder starts afresh, then the server waits for clients (none come)
    r = _server("--state", str(state), "--strategy", "clustered", "--reset")
    assert r.returncode == 1
    assert "clients needed" in _error_line(r)
    assert not (state / "state.json").exists()
    assert [json.loads(x)["event"] for x in (state / "metrics.jsonl").read_text().splitlines()
            ] == ["start", "end"]
    r = _server("--reset")
    assert r.returncode == 2 and "--reset needs --state" in _error_line(r)
