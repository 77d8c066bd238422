"""The federation report: one self-contained HTML page from a server's state folder."""

from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from kcfed.launch import Federation
from kcfed.protocol import ModelResult, Reply, Task
from kcfed.server import MemoryTransport, RoundEngine, ServerState
from kcfed.server.cli import app
from kcfed.server.records import (
    EndRecord,
    FinalRecord,
    RoundRecord,
    StartRecord,
    clean,
    parse_record,
    per_client,
)
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.report import FederationView, build_report, read_records, round_summary
from kcfed.server.strategy import KCFed

runner = CliRunner()


def toy(cid: str, target: float, *, bad_shape_round: int | None = None):
    """A client of one array ``w`` whose accuracy is exp(-|w - target|)."""

    def handler(task: Task) -> Reply | None:
        results = {}
        if task.op == "get_parameters":  # KAM asks for the best model
            results["best"] = ModelResult(num_examples=0, arrays_kind="parameters",
                                          arrays={"w": np.full(3, target, np.float32)})
        for name, arrays in task.models.items():
            w = float(np.mean(arrays["w"])) if "w" in arrays else 0.0
            acc = float(np.exp(-abs(w - target)))
            if task.op == "evaluate":
                results[name] = ModelResult(num_examples=10, loss=1 - acc,
                                            metrics={"accuracy": acc})
            else:
                shape = (2,) if task.server_round == bad_shape_round else arrays["w"].shape
                new = w + 0.5 * (target - w)
                results[name] = ModelResult(
                    num_examples=10, arrays_kind="delta",
                    arrays={"w": np.full(shape, 0.5 * (target - w), np.float32)},
                    metrics={"test_accuracy": float(np.exp(-abs(new - target))),
                             "best_test_accuracy": float(np.exp(-abs(new - target)))})
        return Reply(task_id=task.task_id, server_round=task.server_round, client_id=cid,
                     op=task.op, results=results)

    return handler


def silent(task: Task) -> None:
    return None


@pytest.fixture
def kcfed_state(tmp_path: Path) -> Path:
    """A state folder written by the real engine: KCFed over the in-memory transport, with a
    newcomer (Tag 0, KAM), a wrong-shape reply, a client that never answers, a garbage frame."""
    state = tmp_path / "state"
    reg = BaseModelRegistry(state / "base-models")
    reg.add("P2", {"w": np.full(3, 2.0, np.float32)}, {"origin": "prior", "task": "P2",
                                                       "accuracy": 0.93, "note": "reference"})
    reg.add("G2", {"w": np.full(3, 4.0, np.float32)}, {"origin": "prior", "task": "G2"})
    t = MemoryTransport()
    for cid, target in (("p1", 2.0), ("p2", 2.2), ("p3", 1.9), ("g1", 4.0), ("g2", 4.1),
                        ("g3", 3.8), ("r1", 2.95)):
        t.add_client(cid, toy(cid, target, bad_shape_round=2 if cid == "g3" else None))
    t.add_client("mute", silent)
    strategy = KCFed(patience=10, threshold_rule="loo", evaluate_every=1)
    eng = RoundEngine(strategy, t, num_rounds=3, min_clients=8, round_timeout=0.3,
                      join_timeout=2, registry=reg, state=ServerState(state))
    t.inject("p1", b"not a kcfed frame")
    eng.run()
    return state


def test_round_summary_and_view_from_a_real_engine(kcfed_state: Path) -> None:
    bases = list(BaseModelRegistry(kcfed_state / "base-models").entries())
    assert bases[:2] == ["P2", "G2"] and "kam-r1" in bases
    view = FederationView(read_records(kcfed_state), bases=bases)
    assert [r["round"] for r in view.rounds] == [1, 2, 3]
    scm = view.scm()
    assert {c: r["cluster"] for c, r in scm.items()} == {
        "p1": "P2", "p2": "P2", "p3": "P2", "r1": "P2", "g1": "G2", "g2": "G2", "g3": "G2"}
    assert scm["r1"]["tag"] == 0 and scm["p1"]["tag"] == 1
    assert set(scm["p1"]["acc"]) == {"P2", "G2"} and view.base_order() == ["P2", "G2"]
    first = view.rounds[0]
    assert first["accuracy_source"] == "evaluate" and set(first["accuracy"]) == {"P2", "G2"}
    assert view.membership()["g1"] == "G2"
    assert view.totals("failures")["timeout"] >= 3  # the mute client, every exchange
    assert view.totals("failures")["shape"] == 1  # g3's wrong-shape reply in round 2
    assert view.totals("rejections")["not_msgpack"] == 1
    # a round without federated evaluation falls back to the clients' test accuracy
    s = round_summary({"round": 1, "fit_clients": {"a": {"model": "global", "num_examples": 1,
                                                         "test_accuracy": 0.5}}})
    assert s["accuracy"] == {"global": 0.5} and s["accuracy_source"] == "fit"


# Lines of a metrics.jsonl as the engine writes them (a KCFed run, shortened to two clients).
LINES = [
    '{"event": "start", "num_rounds": 2, "resumes": null, "run_id": "r0", "server_id": "s0",'
    ' "start_round": 1, "strategy": "kcfed", "time": 1797529721.9947987}',
    '{"event": "start", "num_rounds": 4, "resumes": "r0", "run_id": "r1", "server_id": "s1",'
    ' "start_round": 3, "strategy": "fedavg", "strategy_args": {"evaluate_every": 0},'
    ' "time": 1797529730.5}',
    '{"assign": {"scm/g1/acc/G2": 1.0, "scm/g1/acc/P2": 0.1353352832366127, "scm/g1/cluster":'
    ' "G2", "scm/g1/tag": 1, "scm/g1/threshold": 0.7187307530779817}, "duration_s": 0.3067,'
    ' "evaluate": {"G2/accuracy": 0.909365376538991, "loss": 0.1908333641220709},'
    ' "evaluate_clients": {"g1": {"accuracy": 1.0, "loss": 0.0, "model": "G2",'
    ' "num_examples": 10}}, "event": "round", "failures": {"shape": 1, "timeout": 1},'
    ' "fit": {"G2/num_results": 1, "num_failures": 1, "tag/g1": 1, "test_accuracy": null},'
    ' "fit_clients": {"g1": {"best_test_accuracy": 1.0, "loss": null, "model": "G2",'
    ' "num_examples": 10, "test_accuracy": 1.0}, "p1/P2": {"loss": null, "model": "P2",'
    ' "num_examples": 10}}, "held_replies": 3, "lane_replies": 2, "new_base_models": [],'
    ' "num_clients": 6, "rejections": {}, "rejections_total": {"not_msgpack": 1}, "round": 2,'
    ' "run_id": "r0", "server_evaluate": {}, "time": 1797529722.6198664}',
    '{"event": "final", "failures": {}, "final": {"kam/g3": "kam-g3", "kam/new_base_models":'
    ' 2}, "new_base_models": ["kam-g3", "kam-r1"], "round": 2, "run_id": "r0",'
    ' "time": 1797529722.627311}',
    '{"event": "end", "failures": {"shape": 1, "timeout": 2}, "rejections": {"not_msgpack": 1},'
    ' "round": 2, "run_id": "r0", "time": 1797529723.230779}',
]


def test_records_read_and_write_the_metrics_lines_unchanged() -> None:
    kinds = [StartRecord, StartRecord, RoundRecord, FinalRecord, EndRecord]
    for line, kind in zip(LINES, kinds, strict=True):
        data = json.loads(line)
        rec = parse_record(data)
        assert type(rec) is kind
        assert rec.to_json() == data  # the same keys and values, strategy_args only if given
    r = RoundRecord.from_json(json.loads(LINES[2]))
    assert (r.round, r.held_replies, r.failures, r.fit_clients["p1/P2"]["model"]) == (
        2, 3, {"shape": 1, "timeout": 1}, "P2")
    assert parse_record({"event": "other"}) is None


def test_records_of_older_or_damaged_lines_take_defaults() -> None:
    old = RoundRecord.from_json({"event": "round", "round": 1, "failures": None,
                                 "fit_clients": [], "unknown": 1})
    assert (old.failures, old.fit_clients, old.held_replies, old.rejections_total) == (
        {}, {}, 0, {})
    assert "unknown" not in old.to_json() and old.to_json()["held_replies"] == 0


def test_the_engines_records_round_trip(kcfed_state: Path) -> None:
    records = read_records(kcfed_state)
    assert [r["event"] for r in records] == ["start", "round", "round", "round", "final", "end"]
    for data in records:
        rec = parse_record(data)
        assert rec is not None and rec.to_json() == data and rec.run_id == data["run_id"]


def test_clean_and_per_client_make_json_values() -> None:
    from kcfed.server.strategy.base import ClientRes

    assert clean({"a": np.float32(0.5), "b": float("nan"), "c": np.int64(3), "d": "x"}) == {
        "a": 0.5, "b": None, "c": 3, "d": "x"}
    one = ClientRes("a", "fit", "global", 10, {"acc": np.float64(0.25)}, None)
    two = [ClientRes("b", "fit", m, 5, {}, 1.5) for m in ("P", "G")]
    assert per_client([one, *two]) == {
        "a": {"acc": 0.25, "model": "global", "loss": None, "num_examples": 10},
        "b/P": {"model": "P", "loss": 1.5, "num_examples": 5},
        "b/G": {"model": "G", "loss": 1.5, "num_examples": 5},
    }


def _check_page(page: str) -> None:
    assert page.startswith("<!doctype html>")
    # self-contained: no script, no outside resource; plots are inline PNGs
    assert "<script" not in page and not re.search(r'(src|href)="(https?:)?//', page)
    assert len(re.findall(r'src="data:image/png;base64,[A-Za-z0-9+/=]+"', page)) >= 2


def test_report_builds_from_the_state_folder(kcfed_state: Path, tmp_path: Path) -> None:
    out = build_report(kcfed_state, tmp_path / "r" / "report.html")
    page = out.read_text()
    _check_page(page)
    for text in ("acc on P2", "acc on G2", "0 (new)", "kam-r1", "reference", "prior",
                 "timeout", "no reply before the round", "shape", "not_msgpack",
                 "the paper&#x27;s Fig. 6 view", "rounds completed"):
        assert text in page, text
    assert page.count("<img") == 3  # accuracy, SCM scatter (Fig. 6), failures per round
    assert "<td>r1</td><td>P2</td><td class=\"tag0\">" in page.replace("'", '"')
    res = runner.invoke(app, ["report", "--state", str(kcfed_state), "--out",
                              str(tmp_path / "cli.html"), "--title", "<b>x</b>"])
    assert res.exit_code == 0, res.output
    assert "&lt;b&gt;x&lt;/b&gt;" in (tmp_path / "cli.html").read_text()  # escaped
    res = runner.invoke(app, ["report", "--state", str(tmp_path / "nope")])
    assert res.exit_code == 1 and "state folder does not exist" in res.output
    (tmp_path / "empty").mkdir()
    res = runner.invoke(app, ["report", "--state", str(tmp_path / "empty")])
    assert res.exit_code == 1 and "no metrics log" in res.output


@pytest.mark.slow
def test_report_of_a_real_kcfed_federation_over_zenoh(fed: Federation, tmp_path: Path) -> None:
    """Server and six toy clients as processes over zenoh; one SIGKILLed mid-run."""
    state = tmp_path / "state"
    reg = BaseModelRegistry(state / "base-models")
    reg.add("A", {"w": np.full(1000, 2.0, np.float32)}, {"origin": "prior", "task": "A"})
    reg.add("B", {"w": np.full(1000, 4.0, np.float32)}, {"origin": "prior", "task": "B"})
    fed.start_server(strategy="kcfed", rounds=4, min_clients=5, state=state, round_timeout=30,
                     join_timeout=60, extra=["--strategy-arg", "threshold_rule=loo",
                                             "--strategy-arg", "evaluate_every=1"])
    for name, target in (("a1", 2.0), ("a2", 2.3), ("a3", 1.8), ("b1", 4.0), ("b2", 3.7),
                         ("n1", 2.9)):
        fed.start_client(name, app="apps:make_client",
                         extra=["--app-arg", f"target={target}", "--app-arg", "delay=0.3"])
    victim = fed.procs["a3"]
    deadline = time.monotonic() + 60
    while "round 2: fit" not in victim.output() and time.monotonic() < deadline:
        time.sleep(0.1)
    victim.signal(signal.SIGKILL)
    fed.wait_server(timeout=120)
    page = build_report(state, tmp_path / "report.html").read_text()
    _check_page(page)
    for text in ("acc on A", "acc on B", "a1", "n1", "kam", "disconnected"):
        assert text in page, text
    view = FederationView(read_records(state))
    assert view.scm()["a1"]["cluster"] == "A" and view.scm()["b1"]["cluster"] == "B"
    assert view.totals("failures")["disconnected"] >= 1
