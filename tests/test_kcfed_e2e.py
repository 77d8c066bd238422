"""KCFed over the real multi-process federation on simulated factories (the demo, reduced)."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pybullet")  # the simulator's tests

from kcfed.server.registry import BaseModelRegistry
from kcfed.sim.demo import run_demo

pytestmark = pytest.mark.slow


@pytest.mark.timeout(1500)  # simulation and base models included, on a loaded 2-core machine
def test_kcfed_clusters_families_and_accumulates_the_ring_task(tmp_path: Path) -> None:
    res = run_demo(tmp_path, tasks=("P1", "P2", "G1", "G2", "R1"), references=("P2", "G2"),
                   runs=16, train_runs=5, test_runs=5, reference_runs=15, rounds=3,
                   base_epochs=20, augment=8, workers=2)
    rows = {r["client"]: r for r in res.table}
    assert set(rows) == {"P1-a", "P2-a", "G1-a", "G2-a", "R1-a"}
    # SCM put each peg and gear factory with its family's base model, similar (Tag=1)...
    for cid, cluster in (("P1-a", "P2"), ("P2-a", "P2"), ("G1-a", "G2"), ("G2-a", "G2")):
        assert rows[cid]["cluster"] == cluster and rows[cid]["tag"] == 1, rows[cid]
    # ...and found the ring factory new (Tag=0): KAM made its best model a new base model
    assert rows["R1-a"]["tag"] == 0, rows["R1-a"]
    assert res.new_base_models == ["kam-R1-a"]
    entries = BaseModelRegistry(tmp_path / "registry").entries()
    assert list(entries) == ["P2", "G2", "kam-R1-a"]
    assert entries["kam-R1-a"]["origin"] == "kam" and entries["kam-R1-a"]["client_id"] == "R1-a"
    assert entries["P2"]["origin"] == "prior" and entries["P2"]["task"] == "P2"
    assert res.plot.exists() and (tmp_path / "accuracy.json").exists()
    # every factory trained in every round it was given, and kept a best model locally
    for name in rows:
        assert (tmp_path / "factories" / name / "kcfed-client" / "best_model.npz").exists()
