"""The demo's pure parts: per-copy training sizes, a fresh start, and its headline check."""

from __future__ import annotations

from pathlib import Path

import pytest

from kcfed.sim.demo import _clear_kept_state, headline
from kcfed.sim.generate import plan_factories
from kcfed.sim.tasks import STATES


def test_a_reference_copy_takes_its_own_larger_disjoint_slice() -> None:
    few, ref = plan_factories("P2", runs=25, copies=2, train_runs=(5, 15), test_runs=5,
                              test_pool=5, seed=0)
    plain = plan_factories("P2", runs=25, copies=1, train_runs=5, test_runs=5, test_pool=5,
                           seed=0)[0]
    for s in STATES:
        assert len(few.train[s]) == 5 and len(ref.train[s]) == 15
        assert set(few.train[s]).isdisjoint(ref.train[s])
        assert set(ref.train[s]).isdisjoint(ref.test[s])
        assert few.train[s] == plain.train[s]  # copy 0 is the same client either way
    with pytest.raises(ValueError, match="2 counts for 3 copies"):
        plan_factories("P2", runs=25, copies=3, train_runs=(5, 15), test_runs=5, test_pool=5,
                       seed=0)
    with pytest.raises(ValueError, match=r"train_runs must be in 1\.\.20"):
        plan_factories("P2", runs=25, copies=2, train_runs=(5, 21), test_runs=5, test_pool=5,
                       seed=0)


def test_a_fresh_start_removes_kept_models_but_keeps_the_image_cache(tmp_path: Path) -> None:
    a, b = tmp_path / "P1-a", tmp_path / "G1-a"
    (a / "kcfed-client" / "cache").mkdir(parents=True)
    (a / "kcfed-client" / "cache" / "images.npz").write_bytes(b"x")
    (a / "kcfed-client" / "best_model.npz").write_bytes(b"x")
    (a / "kcfed-client" / "history.jsonl").write_text("{}\n")
    b.mkdir()
    assert _clear_kept_state([a, b]) == ["P1-a"]
    assert sorted(p.name for p in (a / "kcfed-client").iterdir()) == ["cache"]
    assert (a / "kcfed-client" / "cache" / "images.npz").exists()
    assert _clear_kept_state([a, b]) == []  # nothing left to clear


def _row(cid: str, cluster: str, tag: int) -> dict[str, object]:
    return {"client": cid, "cluster": cluster, "tag": tag}


def test_headline_holds_only_for_the_story_the_demo_tells() -> None:
    good = [_row("P1-a", "P2", 1), _row("G1-a", "G2", 1), _row("R1-a", "G2", 0)]
    checks = headline(good, ["kam-R1-a"], ["P2", "G2"])
    assert [ok for ok, _ in checks] == [True, True, True]
    assert "became base model kam-R1-a" in checks[2][1]
    bad = [_row("P1-a", "P2", 1), _row("G1-a", "P2", 1), _row("R1-a", "G2", 1)]
    checks = headline(bad, [], ["P2", "G2"])
    assert [ok for ok, _ in checks] == [True, False, False]
    assert "expected G2, Tag=1" in checks[1][1]
    assert "expected Tag=0 and a new base model kam-R1-a" in checks[2][1]
    # a Tag=0 ring client whose model did not become a base model is not the story either
    assert not headline([_row("R1-a", "P2", 0)], [], ["P2", "G2"])[0][0]
