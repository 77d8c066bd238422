"""KCFed over the real multi-process federation on simulated factories (the demo, reduced).

The outcome asserted must not hang on a few points of accuracy, which move with the CPU's
floating-point kernels. What decides it here, measured on this set-up across seeds and kernels
(``ATEN_CPU_CAPABILITY=avx2|default``; docs/simulator.md, "How decidable SCM is at demo size"):

- base models trained on reference factories of 15 runs per state score 0.70-0.95 on the
  few-shot clients of their own family and at least 0.13 less on the other family's, so the
  clustering (argmax, Eq. 1) is decided by a wide margin (with 5-run reference factories it was
  not: 0.05, and the gear client flipped to the peg cluster on another CPU);
- a newcomer from a robot cell that shares nothing with the peg and gear stations (kcfed's
  synthetic factory) scores 0.0-0.25 on both base models, and ``accuracy_floor=0.5`` sits 0.2
  from both sides, so the Tag (and so KAM) is decided by a wide margin too. A ring client is
  not decidable at this size (0.40-0.76 on its nearest base model, overlapping the in-family
  clients' 0.70-0.95), nor is any threshold rule that compares a client with one or two
  few-shot peers (the demo's ``loo``); the threshold rules' maths are unit-tested in
  ``test_kcfed.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from kcfed.data import write_synthetic_factory
from kcfed.server.registry import BaseModelRegistry
from kcfed.sim.demo import run_demo

pytestmark = pytest.mark.slow


@pytest.mark.timeout(1500)  # simulation and base models included, on a loaded 2-core machine
def test_kcfed_clusters_families_and_accumulates_a_new_task(tmp_path: Path) -> None:
    foreign = write_synthetic_factory(tmp_path / "elsewhere" / "foreign-a", runs_per_state=7,
                                      num_samples=600, seed=3)
    res = run_demo(tmp_path, tasks=("P1", "P2", "G1", "G2"), references=("P2", "G2"),
                   newcomers=[foreign], runs=16, train_runs=5, test_runs=5, reference_runs=15,
                   rounds=3, base_epochs=20, augment=8, workers=2,
                   strategy_args={"threshold_rule": "floor", "accuracy_floor": 0.5})
    rows = {r["client"]: r for r in res.table}
    assert set(rows) == {"P1-a", "P2-a", "G1-a", "G2-a", "foreign-a"}
    # SCM put each peg and gear factory with its family's base model, similar (Tag=1)...
    for cid, cluster in (("P1-a", "P2"), ("P2-a", "P2"), ("G1-a", "G2"), ("G2-a", "G2")):
        assert rows[cid]["cluster"] == cluster and rows[cid]["tag"] == 1, rows[cid]
    # ...and found the foreign factory new (Tag=0): KAM made its best model a new base model
    assert rows["foreign-a"]["tag"] == 0, rows["foreign-a"]
    assert res.new_base_models == ["kam-foreign-a"]
    assert all(ok for ok, _ in res.checks), res.checks
    entries = BaseModelRegistry(tmp_path / "registry").entries()
    assert list(entries) == ["P2", "G2", "kam-foreign-a"]
    assert entries["kam-foreign-a"]["origin"] == "kam"
    assert entries["kam-foreign-a"]["client_id"] == "foreign-a"
    assert entries["P2"]["origin"] == "prior" and entries["P2"]["task"] == "P2"
    assert res.plot.exists() and (tmp_path / "accuracy.json").exists()
    # every factory trained in every round it was given, and kept a best model locally
    for folder in [*(tmp_path / "factories" / n for n in rows if n != "foreign-a"), foreign]:
        assert (folder / "kcfed-client" / "best_model.npz").exists()
