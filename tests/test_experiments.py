"""Every paper experiment at its ``--quick`` size, through the ``kcfed-experiment`` CLI.

Each test runs one command in a subprocess (a real server and client processes over zenoh),
bounded, and checks the JSON it writes: its structure, accuracies in [0, 1], the number of rounds
and of clients. The simulated runs are cached in one folder for the whole module.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("pybullet")  # the simulator's tests

# Each quick experiment takes about a minute alone (a few federations of 2 clients); a busy
# machine can make it several.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sim-cache")


def run(name: str, out: Path, cache: Path, *extra: str, timeout: float = 800) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "kcfed.experiments.cli", name, "--quick", "--out", str(out),
           "--cache", str(cache), "--workers", "2", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / f"{name}.md").read_text().strip()
    doc: dict[str, Any] = json.loads((out / f"{name}.json").read_text())
    assert doc["experiment"] == name and doc["quick"] is True and doc["seconds"] > 0
    for fig in doc["figures"]:
        assert (out / fig).stat().st_size > 1000
    assert "###" in proc.stdout  # the markdown tables are printed
    return doc


def unit(x: Any) -> bool:
    return isinstance(x, int | float) and 0.0 <= x <= 1.0


def curve_ok(curve: list[Any], rounds: int) -> bool:
    return len(curve) == rounds and all(unit(v) for v in curve)


def test_table2_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("table2", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert res["train_sizes"] == size["train_sizes"] and res["tasks"] == size["tasks"]
    for n in res["train_sizes"]:
        rows = res["per_size"][str(n)]
        assert set(rows) == set(size["tasks"])
        for row in rows.values():
            assert row["epochs"] == size["epochs"]
            for key in ("best_test_accuracy", "last_test_accuracy", "last_train_accuracy"):
                assert unit(row[key]), row
            assert row["best_test_accuracy"] >= row["last_test_accuracy"]
    assert set(res["decline"]) == {*size["tasks"], "Average"}
    assert all(-1 <= v <= 1 for v in res["decline"].values())
    assert res["paper"]["5"][-1] == 0.8398


def test_fig3_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("fig3", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert set(res["arms"]) == {"ALL", "Full0", "Full1", "Full2"}
    n_clients = len(size["tasks"]) * size["copies"]
    for arm in res["arms"].values():
        assert arm["rounds"] == size["rounds"] and len(arm["clients"]) == n_clients
        for key in ("mean_test_accuracy", "mean_received_test_accuracy", "mean_train_accuracy"):
            assert curve_ok(arm[key], size["rounds"]), (key, arm[key])


def test_fig4_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("fig4", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert set(res["arms"]) == {"Local", "Hard-Federated", "Uniform-Federated"}
    for arm in res["arms"].values():
        assert arm["rounds"] == size["rounds"]
        assert len(arm["clients"]) == len(size["tasks"]) * size["copies"]
        assert unit(arm["final_train_accuracy"]) and unit(arm["final_test_accuracy"])
        assert curve_ok(arm["mean_best_test_accuracy"], size["rounds"])


def test_fig5_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("fig5", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert set(res["base_models"]) == {"P2", "G2"} and all(map(unit, res["base_models"].values()))
    assert set(res["scm"]) == set(res["clients"])
    assert len(res["clients"]) == len(size["tasks"]) * size["copies"]
    for row in res["scm"].values():
        assert row["cluster"] in ("P2", "G2") and row["tag"] in (0, 1)
        assert set(row["acc"]) == {"P2", "G2"} and all(map(unit, row["acc"].values()))
    assert unit(res["purity"])
    assert curve_ok(res["fedavg_mean_test_accuracy"], size["rounds"])
    assert 1 <= res["kcfed_rounds"] <= size["rounds"]
    for c in res["clusters"]:
        assert all(v is None or unit(v) for v in res["cluster_test_accuracy"][c])


def test_fig5_quick_on_task_channels_from_wrist_sensors(tmp_path: Path, cache: Path) -> None:
    """``channels=task`` and ``wrench=wrist`` reach the factory folders and the JSON, and the
    federations train on the task layout (a joint-layout server would refuse these clients)."""
    doc = run("fig5", tmp_path, cache, "--set", "channels=task", "--set", "wrench=wrist")
    assert doc["size"]["channels"] == "task" and doc["size"]["wrench"] == "wrist"
    manifests = list((tmp_path / "data").glob("*/*/kcfed-data.json"))
    assert manifests
    for m in manifests:
        meta = json.loads(m.read_text())["meta"]
        assert meta["channels"] == "task" and meta["station"]["wrench"] == "wrist"
    res = doc["results"]
    assert len(res["clients"]) == len(doc["size"]["tasks"]) * doc["size"]["copies"]
    assert curve_ok(res["fedavg_mean_test_accuracy"], doc["size"]["rounds"])


def test_kam_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("kam", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert res["rings"] == size["rings"]
    for ring, per in res["per_ring"].items():
        a = per["a"]
        assert a["client"] == f"{ring}-a" and a["tag"] in (0, 1)
        assert len(a["scm"]) == 2 * size["peers"] + 1
        assert a["new_base_models"] == ([f"kam-{ring}-a"] if a["tag"] == 0 else [])
        for when in ("before", "after"):
            b = per[when]
            assert len(b["clients"]) == size["newcomers"]
            assert 1 <= b["rounds_run"] <= size["rounds"]
            assert unit(b["final_accuracy"])
            assert b["rounds_to_target"] is None or 1 <= b["rounds_to_target"] <= b["rounds_run"]
            bases = {"P2", "G2"} | ({f"kam-{ring}-a"} if when == "after" else set())
            if when == "after" and a["tag"] == 1:
                bases = {"P2", "G2"}
            assert all(set(row["acc"]) == bases for row in b["scm"].values())


def test_baselines_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("baselines", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    assert len(res["seeds"]) == size["seeds"]
    assert len(res["clients"]) == len(size["tasks"]) * size["copies"]
    for seed in res["seeds"]:
        methods = res["per_seed"][str(seed)]
        assert list(methods) == res["methods"]
        for name, row in methods.items():
            assert row["rounds"] == size["rounds"] or name == "KCFed", name
            assert unit(row["mean_test_accuracy"]), (name, row)
            assert all(v is None or unit(v) for v in row["curve"])
        for name in ("IFCA (2 clusters)", "Oracle clustering", "KCFed"):
            assert unit(methods[name]["purity"])
        assert methods["Oracle clustering"]["purity"] == 1.0
        assert 0 <= methods["KCFed"]["tag0"] <= len(res["clients"])


def test_privacy_quick(tmp_path: Path, cache: Path) -> None:
    doc = run("privacy", tmp_path, cache)
    res, size = doc["results"], doc["size"]
    arms = res["arms"]
    assert list(arms) == ["KCFed", "KCFed + secure aggregation", "FedAvg",
                          "FedAvg + secure aggregation",
                          *[f"KCFed + DP (noise multiplier {s:g})" for s in size["dp_noise"]]]
    for name, arm in arms.items():
        assert arm["rounds"] == size["rounds"], name
        assert curve_ok(arm["mean_test_accuracy"], size["rounds"])
        assert arm["median_round_s"] > 0 and arm["failures"] == 0, (name, arm)
        if "secure" in name:  # every group went through the protocol (a KCFed cluster with
            # one Tag=1 member is skipped: a sum of one reveals it); FedAvg's one group summed
            assert set(arm["secagg_groups"]) <= {"ok", "skipped"}, arm["secagg_groups"]
            if name.startswith("FedAvg"):
                assert arm["secagg_groups"] == {"ok": size["rounds"]}
        else:
            assert "secagg_groups" not in arm, name
        if "DP" in name:  # each client's ledger: one DP fit per round, composed
            from kcfed.privacy.accountant import epsilon

            s = float(name.rsplit(" ", 1)[1].rstrip(")"))
            assert arm["epsilon_max"] == pytest.approx(epsilon([(s, size["rounds"])], 1e-5))
        else:
            assert "epsilon_max" not in arm
    assert set(arms["KCFed"]["scm"]) == set(res["clients"])
    assert unit(arms["KCFed + secure aggregation"]["purity"])
