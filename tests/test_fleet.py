"""``kcfed-client --data f1 --data f2 ...``: one warm parent forks a client process per folder."""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import read_metrics

from kcfed.atomic import read_npz
from kcfed.data import write_synthetic_factory
from kcfed.launch import Federation, run_federation

pytestmark = pytest.mark.slow


def _factories(root: Path, n: int) -> list[Path]:
    return [write_synthetic_factory(root / f"f{i}", runs_per_state=5, seed=i, difficulty=6.0)
            for i in range(n)]


def test_forked_clients_give_the_same_model_as_separate_processes(tmp_path: Path) -> None:
    # 3 folders on 2 cores: the fleet's children also take turns (--slots defaults to the cores)
    folders = _factories(tmp_path / "data", 3)
    # and with the server's budget of replies in flight at 1 kB: every client but one holds its
    # answer until the server pulls it (protocol 2's held replies), one upload at a time. Without
    # shared memory at the server, so its clients count as remote (local ones are exempt)
    models = {}
    held = ["--max-inflight-mb", "0.001", "--no-shm"]
    for run, launch, server_args in (("fork", "fork", []), ("process", "process", []),
                                     ("held", "fork", held)):
        for f in folders:  # each run starts from the clients' empty kept state
            shutil.rmtree(f / "kcfed-client", ignore_errors=True)
        res = run_federation(folders, out=tmp_path / run, strategy="fedavg", rounds=2,
                             client_args=["--augment", "3"], timeout=300, launch=launch,
                             server_args=server_args)
        rounds = res.rounds
        assert [r["round"] for r in rounds] == [1, 2]
        assert all(set(r["fit_clients"]) == {"f0", "f1", "f2"} for r in rounds)
        assert [r["held_replies"] for r in rounds] == ([2, 2] if run == "held" else [0, 0])
        # one host: the 2.5 MB replies came by lane ref (protocol 3), except without shm
        lanes = run != "held" and os.access("/dev/shm", os.W_OK)
        assert [r["lane_replies"] for r in rounds] == ([3, 3] if lanes else [0, 0])
        models[run] = read_npz(res.state_dir / "global_model.npz")
        logs = sorted(p.name for p in res.logs_dir.iterdir())
        assert logs == (["fleet.log", "server.log"] if launch == "fork"
                        else ["f0.log", "f1.log", "f2.log", "server.log"])
    for run in ("process", "held"):
        assert models["fork"].keys() == models[run].keys()
        for k in models["fork"]:
            assert np.array_equal(models["fork"][k], models[run][k]), (run, k)


def test_stopping_the_fleet_by_its_pid_stops_every_client(fed: Federation,
                                                           tmp_path: Path) -> None:
    folders = _factories(tmp_path / "data", 3)
    state = tmp_path / "state"
    fed.start_server(strategy="fedavg", rounds=1000, min_clients=3, state=state,
                     extra=["--strategy-arg", "evaluate_every=0"])
    fleet = fed.start_fleet(folders, extra=["--augment", "2"])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not [
            r for r in (read_metrics(state) if (state / "metrics.jsonl").exists() else [])
            if r.get("event") == "round"]:
        time.sleep(0.2)
    children = psutil.Process(fleet.pid).children()
    assert len(children) == 3
    fleet.signal(signal.SIGTERM)
    assert fleet.wait(timeout=30) == 143  # stopped by SIGTERM, once its clients are gone
    _, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, [p.pid for p in alive]
    assert not fleet.alive()


def test_one_id_per_folder_or_a_clear_error(fed: Federation, tmp_path: Path) -> None:
    folders = _factories(tmp_path / "data", 2)
    p = fed.start_fleet(folders, ids=["a", "b"], extra=["--id", "c"])
    assert p.wait(timeout=60) == 2
    assert "--id: give one per --data (2), or none" in p.output()
