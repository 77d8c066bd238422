"""Whole federations: server and clients as separate OS processes over zenoh on loopback."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import read_metrics

from kcfed.atomic import read_npz
from kcfed.data import write_synthetic_factory
from kcfed.launch import Federation

pytestmark = pytest.mark.slow


def _wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_fedavg_with_three_fault_diagnosis_clients(fed: Federation, tmp_path: Path) -> None:
    folders = [
        write_synthetic_factory(tmp_path / f"factory{i}", runs_per_state=6, seed=i,
                                difficulty=6.0)
        for i in range(3)
    ]
    state = tmp_path / "state"
    fed.start_server(strategy="fedavg", rounds=4, min_clients=3, state=state,
                     round_timeout=120, join_timeout=120)
    for i, folder in enumerate(folders):
        fed.start_client(f"factory{i}", data=folder, extra=["--augment", "4"])
    fed.wait_server(timeout=300)
    codes = fed.wait_clients(timeout=30)
    assert codes == {"factory0": 0, "factory1": 0, "factory2": 0}, codes

    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3, 4]
    assert all(r["failures"] == {} and r["num_clients"] == 3 for r in rounds)
    initial = rounds[0]["fit"]["received_test_accuracy"]  # the random initial model
    final = rounds[-1]["evaluate"]["accuracy"]  # the federated model after 4 rounds
    assert final > initial + 0.2, (initial, final)
    # the server's state folder: the last 3 rounds' checkpoints (--keep-checkpoints' default)
    # and the final global model
    assert sorted(p.name for p in (state / "checkpoints").glob("round_*.npz")) == [
        "round_0002.npz", "round_0003.npz", "round_0004.npz"]
    model = read_npz(state / "global_model.npz")
    assert sum(a.size for a in model.values()) == 633_924
    # each client kept its best model in its own folder, and nothing of the server's
    for folder in folders:
        assert (folder / "kcfed-client" / "best_model.npz").exists()


def test_sigkilled_client_does_not_stall_the_round(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(strategy="fedavg", rounds=3, min_clients=2, state=state,
                     round_timeout=60, join_timeout=60)
    for name in ("a", "b", "c"):
        fed.start_client(name, app="apps:make_client",
                         extra=["--app-arg", "delay=1.5", "--app-arg", "target=2"])
    victim = fed.procs["c"]
    _wait_for(lambda: "round 2: fit" in victim.output(), 60, "round 2 to start on c")
    t_kill = time.monotonic()
    victim.signal(signal.SIGKILL)
    fed.wait_server(timeout=60)
    elapsed = time.monotonic() - t_kill
    assert elapsed < 30, f"the run took {elapsed:.1f} s after the kill; the deadline is 60 s"
    rounds = {r["round"]: r for r in read_metrics(state) if r["event"] == "round"}
    assert rounds[2]["failures"] == {"disconnected": 1}
    assert rounds[2]["fit"]["num_results"] == 2
    assert rounds[3]["num_clients"] == 2 and rounds[3]["failures"] == {}


def test_custom_strategy_and_custom_client(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    # clients taking turns (--max-parallel 1) and without shared memory: the same result
    fed.start_server(strategy="apps:HalfStepFedAvg", rounds=3, min_clients=2, state=state,
                     extra=["--strategy-arg", "tag=mine", "--strategy-arg", "evaluate_every=1",
                            "--max-parallel", "1", "--no-shm"])
    fed.start_client("a", app="apps:make_client", extra=["--app-arg", "target=2"])
    fed.start_client("b", app="apps:make_client", extra=["--app-arg", "target=4", "--no-shm"])
    fed.wait_server(timeout=120)
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["fit"]["tag"] for r in rounds] == ["mine"] * 3
    # clients move w halfway to their targets (mean 3); the server takes half of that step
    w = 0.0
    for _ in range(3):
        w += 0.5 * (0.5 * (3.0 - w))
    model = read_npz(state / "global_model.npz")
    np.testing.assert_allclose(model["global/w"], w, rtol=1e-5)
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}


def test_clients_survive_a_server_crash_and_the_run_resumes(fed: Federation,
                                                            tmp_path: Path) -> None:
    state = tmp_path / "state"
    args = dict(strategy="fedavg", rounds=6, min_clients=2, state=state, round_timeout=30,
                join_timeout=60)
    fed.start_server(**args)
    for name, target in (("a", 2), ("b", 4)):
        fed.start_client(name, app="apps:make_client",
                         extra=["--app-arg", "delay=0.3", "--app-arg", f"target={target}"])

    def completed() -> int:
        path = state / "metrics.jsonl"
        if not path.exists():
            return 0
        return sum(1 for r in read_metrics(state) if r["event"] == "round")

    _wait_for(lambda: completed() >= 2, 60, "two completed rounds")
    fed.server.signal(signal.SIGKILL)
    fed.server.wait(10)
    done_before = completed()
    fed.start_server(name="server2", **args)
    fed.wait_server(timeout=120)
    rounds = [r["round"] for r in read_metrics(state) if r["event"] == "round"]
    assert rounds == [1, 2, 3, 4, 5, 6], rounds
    starts = [r for r in read_metrics(state) if r["event"] == "start"]
    assert [s["start_round"] for s in starts] == [1, done_before + 1]
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}
    # the result is the same as an uninterrupted run: w moves halfway to the mean target 3
    w = 0.0
    for _ in range(6):
        w += 0.5 * (3.0 - w)
    np.testing.assert_allclose(read_npz(state / "global_model.npz")["global/w"], w, rtol=1e-5)
