"""Reuse of finished experiment runs (``kcfed.experiments.common``), without a network."""

from __future__ import annotations

import json
from pathlib import Path

from kcfed.experiments.common import RUN_FILE, find_run, found_result, run_fingerprint


def _factory(root: Path, name: str, payload: bytes = b"x" * 10) -> Path:
    f = root / name
    (f / "train" / "normal").mkdir(parents=True)
    (f / "train" / "normal" / "run-000.npz").write_bytes(payload)
    (f / "kcfed-data.json").write_text(json.dumps({"task": name[:2]}))
    return f


def _fp(folders: list[Path], **over: object) -> str:
    kw: dict = {"strategy": "fedavg", "rounds": 3, "strategy_args": {"share": "all"},
                "client_args": ["--seed", "0"], "server_args": []}
    kw.update(over)
    return run_fingerprint(folders, **kw)


def test_fingerprint_is_stable_and_sees_every_input(tmp_path: Path) -> None:
    a, b = _factory(tmp_path, "P1-a"), _factory(tmp_path, "G1-a")
    base = _fp([a, b])
    assert base == _fp([b, a])  # folder order does not matter
    assert base == _fp([a, b], strategy_args={"share": "all"})
    assert base != _fp([a, b], strategy_args={"share": "full0"})
    assert base != _fp([a, b], rounds=4)
    assert base != _fp([a, b], strategy="clustered")
    assert base != _fp([a, b], client_args=["--seed", "1"])
    assert base != _fp([a])
    # the client's own kept state does not count; a changed recording does
    (a / "kcfed-client").mkdir()
    (a / "kcfed-client" / "best.npz").write_bytes(b"model")
    assert base == _fp([a, b])
    (a / "train" / "normal" / "run-000.npz").write_bytes(b"y" * 11)
    assert base != _fp([a, b])


def test_find_run_needs_a_finished_run_with_metrics(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    assert find_run(runs, "k") is None
    run = runs / "fig3-ALL"
    (run / "server-state").mkdir(parents=True)
    (run / RUN_FILE).write_text(json.dumps({"fingerprint": "k", "seconds": 12.5}))
    assert find_run(runs, "k") is None  # no metrics log: not reused
    (run / "server-state" / "metrics.jsonl").write_text(
        json.dumps({"event": "round", "round": 1}) + "\n" + json.dumps({"event": "end"}) + "\n")
    found = find_run(runs, "k")
    assert found == run / RUN_FILE
    assert find_run(runs, "other") is None
    res = found_result(found)
    assert [r["round"] for r in res.rounds] == [1]
    assert res.seconds == 12.5
    (runs / "broken").mkdir()
    (runs / "broken" / RUN_FILE).write_text("{not json")
    assert find_run(runs, "k") == run / RUN_FILE
