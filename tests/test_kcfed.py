"""SCM maths, ClusteredFedAvg (given and IFCA), KCFed and its registry, without a network."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from kcfed.errors import StateError, StrategyError
from kcfed.protocol import ModelResult, Reply, Task
from kcfed.server import MemoryTransport, RoundEngine, ServerState
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.strategy import ClientRes, ClusteredFedAvg, KCFed, load_strategy
from kcfed.server.strategy.scm import assign_clusters, scm, tag_clients

# -- SCM on hand-made tables ---------------------------------------------------------------


def test_scm_on_a_hand_made_table() -> None:
    acc = {
        "p1": {"P2": 0.90, "G2": 0.40},
        "p2": {"P2": 0.80, "G2": 0.30},
        "g1": {"P2": 0.35, "G2": 0.95},
        "tie": {"P2": 0.70, "G2": 0.70},  # ties go to the first base model in registry order
    }
    res = scm(acc, ["P2", "G2"])
    assert res.cluster == {"p1": "P2", "p2": "P2", "g1": "G2", "tie": "P2"}
    assert res.best == {"p1": 0.9, "p2": 0.8, "g1": 0.95, "tie": 0.7}
    x = np.array([0.9, 0.8, 0.7])
    assert res.mean["P2"] == pytest.approx(x.mean())
    assert res.std["P2"] == pytest.approx(x.std(ddof=0))  # population std
    assert res.threshold["p1"] == pytest.approx(x.mean() - 2 * x.std())
    assert res.tag == {"p1": 1, "p2": 1, "g1": 1, "tie": 1}
    # a cluster of one has std 0: its client is similar (>=), not a new task
    assert res.threshold["g1"] == pytest.approx(0.95) and res.tag["g1"] == 1
    assert scm(acc, ["G2", "P2"]).cluster["tie"] == "G2"


def test_paper_rule_flags_an_outlier_in_a_large_cluster() -> None:
    best = {f"c{i}": 0.95 for i in range(9)} | {"new": 0.40}
    cluster = dict.fromkeys(best, "G2")
    tag, thr, mean, std = tag_clients(best, cluster)
    assert tag["new"] == 0 and all(tag[f"c{i}"] == 1 for i in range(9))
    assert thr["new"] == pytest.approx(mean["G2"] - 2 * std["G2"])


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_paper_rule_never_flags_anyone_in_a_cluster_of_five_or_fewer(n: int) -> None:
    rng = np.random.default_rng(n)
    candidates = [list(v) for v in itertools.product([0.0, 0.25, 1.0], repeat=n)]
    candidates += [rng.uniform(0, 1, n).tolist() for _ in range(500)]
    for values in candidates:
        best = {f"c{i}": v for i, v in enumerate(values)}
        tag, *_ = tag_clients(best, dict.fromkeys(best, "j"))
        assert all(tag.values()), values
    # the bound behind it: max z-score of one client among n is (n-1)/sqrt(n) < 2
    assert (n - 1) / np.sqrt(n) < 2


def test_paper_rule_can_flag_from_six_members() -> None:
    best = {f"c{i}": 1.0 for i in range(5)} | {"new": 0.0}
    tag, *_ = tag_clients(best, dict.fromkeys(best, "j"))
    assert tag["new"] == 0


@pytest.mark.parametrize(("k", "n"), [(1, 10), (2, 12), (3, 16), (2, 10), (3, 10), (4, 8)])
def test_k_identical_newcomers_are_flagged_only_under_a_fifth(k: int, n: int) -> None:
    best = {f"old{i}": 0.95 for i in range(n - k)} | {f"new{i}": 0.30 for i in range(k)}
    tag, *_ = tag_clients(best, dict.fromkeys(best, "j"))
    p = k / n
    x = np.array(list(best.values()))
    z = (x.mean() - 0.30) / x.std()
    assert z == pytest.approx(np.sqrt((1 - p) / p))
    flagged = [c for c, t in tag.items() if t == 0]
    if p < 0.2 - 1e-9:
        assert sorted(flagged) == [f"new{i}" for i in range(k)]
    else:
        assert flagged == []


def test_other_rules_detect_a_new_task_arriving_with_several_clients() -> None:
    best = {f"old{i}": 0.95 + 0.01 * (i % 3) for i in range(5)}
    best |= {f"new{i}": 0.30 for i in range(3)}
    cluster = dict.fromkeys(best, "G2")
    new = sorted(f"new{i}" for i in range(3))
    assert [c for c, t in tag_clients(best, cluster)[0].items() if t == 0] == []  # paper: none
    for kwargs in ({"rule": "mad"}, {"rule": "floor", "accuracy_floor": 0.6},
                   {"rule": "paper", "accuracy_floor": 0.6}):
        tag = tag_clients(best, cluster, **kwargs)[0]
        assert sorted(c for c, t in tag.items() if t == 0) == new, kwargs
    # leave-one-out catches a lone newcomer in a small cluster, where the paper's rule cannot
    small = {"a": 0.95, "b": 0.96, "c": 0.94, "new": 0.3}
    assert tag_clients(small, dict.fromkeys(small, "j"))[0]["new"] == 1
    assert tag_clients(small, dict.fromkeys(small, "j"), rule="loo")[0]["new"] == 0
    with pytest.raises(ValueError):
        tag_clients(small, dict.fromkeys(small, "j"), rule="floor")
    with pytest.raises(ValueError):
        assign_clusters({"a": {}}, ["P2"])


# -- the strategies driven by fake clients over the in-memory transport --------------------

AFFINITY = {  # accuracy a client of each family gets from each kind of base model
    "P": {"P2": 0.92, "G2": 0.35},
    "G": {"P2": 0.30, "G2": 0.94},
    "R": {"P2": 0.30, "G2": 0.50},
}


def _family(cid: str) -> str:
    return cid[0].upper()


def fake_client(cid: str, step: float, seen: dict):
    """A raw peer: accuracies by family, fit moves every array by ``step``."""

    def handler(task: Task) -> Reply:
        seen.setdefault(cid, []).append((task.op, sorted(task.models), dict(task.config)))
        results = {}
        if task.op == "evaluate":
            for name in task.models:
                table = AFFINITY[_family(cid)]
                acc = table.get(name, 0.97 if name == f"kam-{cid}" or (
                    name.startswith("kam-r") and _family(cid) == "R") else 0.2)
                results[name] = ModelResult(num_examples=20, loss=1 - acc,
                                            metrics={"accuracy": acc})
        elif task.op == "fit":
            for name, arrays in task.models.items():
                n = len(seen[cid])
                results[name] = ModelResult(
                    num_examples=10, arrays={k: np.full_like(v, step) for k, v in arrays.items()},
                    arrays_kind="delta",
                    metrics={"test_accuracy": 0.5, "best_test_accuracy": min(0.5 + 0.1 * n, 0.9)})
        else:
            results["global"] = ModelResult(num_examples=0, arrays_kind="parameters",
                                            arrays={"w": np.full(3, 7.0, np.float32)})
        return Reply(task_id=task.task_id, server_round=task.server_round, client_id=cid,
                     op=task.op, results=results)

    return handler


def _registry(tmp_path: Path) -> BaseModelRegistry:
    reg = BaseModelRegistry(tmp_path / "registry")
    for name in ("P2", "G2"):
        reg.add(name, {"w": np.zeros(3, np.float32)}, {"origin": "prior", "task": name})
    return reg


def _run(transport, strategy, *, rounds, registry, state=None, min_clients=1) -> RoundEngine:
    eng = RoundEngine(strategy, transport, num_rounds=rounds, min_clients=min_clients,
                      round_timeout=0.5, join_timeout=1, registry=registry, state=state)
    eng.run()
    return eng


def test_kcfed_clusters_averages_tag1_only_and_accumulates_knowledge(tmp_path: Path) -> None:
    reg = _registry(tmp_path)
    t = MemoryTransport()
    seen: dict = {}
    clients = [f"p{i}" for i in range(3)] + [f"g{i}" for i in range(6)] + ["r1"]
    for cid in clients:
        t.add_client(cid, fake_client(cid, 100.0 if cid == "r1" else 1.0, seen))
    records: list[dict] = []
    strategy = KCFed(patience=10)
    eng = RoundEngine(strategy, t, num_rounds=2, min_clients=len(clients), round_timeout=0.5,
                      join_timeout=1, registry=reg, on_record=records.append)
    models = eng.run()
    assert strategy.assignment == {**dict.fromkeys(clients[:3], "P2"),
                                   **dict.fromkeys(clients[3:], "G2")}
    assert strategy.tags["r1"] == 0 and all(strategy.tags[c] == 1 for c in clients[:-1])
    # r1 received G2 and trained, but its +100 deltas never moved the G2 model
    assert [op for op, *_ in seen["r1"]].count("fit") == 2
    np.testing.assert_allclose(models["G2"]["w"], 2.0)
    np.testing.assert_allclose(models["P2"]["w"], 2.0)
    r1 = next(r for r in records if r.get("round") == 1 and r["event"] == "round")
    assert r1["assign"]["scm/r1/cluster"] == "G2" and r1["assign"]["scm/r1/tag"] == 0
    assert r1["assign"]["scm/g0/acc/P2"] == pytest.approx(0.30)
    assert r1["fit"]["G2/num_contributing"] == 6 and r1["fit"]["G2/num_results"] == 7
    # KAM: r1's best model was fetched after training and is now a base model
    assert seen["r1"][-1] == ("get_parameters", [], {"model": "best", "purpose": "kam",
                                                     "server_round": 2})
    entries = reg.entries()
    assert list(entries) == ["P2", "G2", "kam-r1"]
    assert entries["kam-r1"]["origin"] == "kam" and entries["kam-r1"]["client_id"] == "r1"
    np.testing.assert_array_equal(reg.get("kam-r1")["w"], 7.0)
    final = next(r for r in records if r["event"] == "final")
    assert final["new_base_models"] == ["kam-r1"]

    # the next federation clusters with the enlarged registry: ring clients join kam-r1
    t2 = MemoryTransport()
    seen2: dict = {}
    for cid in ["p0", "g0", "r2", "r3"]:
        t2.add_client(cid, fake_client(cid, 1.0, seen2))
    s2 = KCFed()
    _run(t2, s2, rounds=1, registry=BaseModelRegistry(tmp_path / "registry"), min_clients=4)
    assert s2.assignment == {"p0": "P2", "g0": "G2", "r2": "kam-r1", "r3": "kam-r1"}
    assert seen2["r2"][0][1] == ["G2", "P2", "kam-r1"]


def test_kcfed_clusters_a_client_that_joins_a_running_federation(tmp_path: Path) -> None:
    reg = _registry(tmp_path)
    t = MemoryTransport()
    seen: dict = {}
    for cid in ("p0", "g0"):
        t.add_client(cid, fake_client(cid, 1.0, seen))
    strategy = KCFed(kam=False)
    orig = strategy.configure_fit

    def configure_fit(server_round, clients):
        if server_round == 1:
            t.add_client("g9", fake_client("g9", 1.0, seen))
        return orig(server_round, clients)

    strategy.configure_fit = configure_fit  # type: ignore[method-assign]
    _run(t, strategy, rounds=3, registry=reg, min_clients=2)
    assert strategy.assignment["g9"] == "G2"
    ops = [op for op, *_ in seen["g9"]]
    assert ops[0] == "evaluate" and "fit" in ops  # SCM first, then training in its cluster


def test_kcfed_patience_stops_clusters_and_the_run(tmp_path: Path) -> None:
    reg = _registry(tmp_path)
    t = MemoryTransport()

    def flat(cid):
        inner = fake_client(cid, 1.0, {})

        def handler(task):
            r = inner(task)
            if task.op != "fit":
                return r
            res = {k: v.model_copy(update={"metrics": {"best_test_accuracy": 0.8}})
                   for k, v in r.results.items()}
            return r.model_copy(update={"results": res})
        return handler

    for cid in ("p0", "g0"):
        t.add_client(cid, flat(cid))
    s = KCFed(patience=2, kam=False)
    eng = _run(t, s, rounds=20, registry=reg, min_clients=2)
    # round 1 sets the best, rounds 2 and 3 do not improve: both clusters stop after round 3
    assert s.stopped == {"P2": 3, "G2": 3}
    assert eng.current_round == 3


def test_kcfed_needs_base_models_and_checks_arguments() -> None:
    with pytest.raises(StrategyError, match="base add"):
        KCFed().initialize_parameters()
    for kwargs in ({"threshold_rule": "bogus"}, {"threshold_rule": "floor"}, {"init": "x"},
                   {"patience": 0}, {"scm_split": "x"}):
        with pytest.raises(ValueError):
            KCFed(**kwargs)
    assert isinstance(load_strategy("kcfed", {"threshold_rule": "mad"}), KCFed)
    assert isinstance(load_strategy("clustered", {"num_clusters": 3}), ClusteredFedAvg)


def test_kcfed_state_survives_a_restart(tmp_path: Path) -> None:
    reg = _registry(tmp_path)
    state = ServerState(tmp_path / "state")

    def fed(rounds: int) -> KCFed:
        t = MemoryTransport()
        for cid in ("p0", "p1", "g0"):
            t.add_client(cid, fake_client(cid, 1.0, {}))
        s = KCFed(kam=False, patience=50)
        _run(t, s, rounds=rounds, registry=reg, state=state, min_clients=3)
        return s

    fed(2)
    s = fed(4)  # resumes: no second SCM, models continue from round 2
    assert s.assignment == {"p0": "P2", "p1": "P2", "g0": "G2"}
    np.testing.assert_allclose(s.models["P2"]["w"], 4.0)


def test_ifca_assigns_each_client_to_its_lowest_loss_cluster() -> None:
    s = ClusteredFedAvg(num_clusters=2, initial_models={
        "a": {"w": np.zeros(2, np.float32)}, "b": {"w": np.ones(2, np.float32)}})
    tasks = s.configure_assign(1, ["x", "y", "z"])
    assert tasks[0].op == "evaluate" and set(tasks[0].models) == {"a", "b"}
    res = [ClientRes("x", "evaluate", "a", 5, {}, 0.1), ClientRes("x", "evaluate", "b", 5, {}, 0.9),
           ClientRes("y", "evaluate", "a", 5, {}, 0.7), ClientRes("y", "evaluate", "b", 5, {}, 0.2),
           ClientRes("z", "evaluate", "a", 5, {}, 0.5), ClientRes("z", "evaluate", "b", 5, {}, 0.5)]
    s.aggregate_assign(1, res, [])
    assert s.assignment == {"x": "a", "y": "b", "z": "a"}  # tie -> first cluster
    fit = s.configure_fit(1, ["x", "y", "z"])
    assert {t.client_ids: tuple(t.models) for t in fit} == {("x", "z"): ("a",), ("y",): ("b",)}
    for cid, model, n in (("x", "a", 1), ("z", "a", 3)):
        s.accumulate_fit(1, ClientRes(cid, "fit", model, n, {}, None,
                                      {"w": np.full(2, float(n), np.float32)}, "delta"))
    s.aggregate_fit(1, [], [])
    np.testing.assert_allclose(s.models["a"]["w"], (1 * 1 + 3 * 3) / 4)
    np.testing.assert_allclose(s.models["b"]["w"], 1.0)  # empty this round: kept


def test_clustered_with_a_given_assignment_and_random_init() -> None:
    s = ClusteredFedAvg(num_clusters=2, assignment={"x": 0, "y": "c1"})
    assert s.configure_assign(1, ["x", "y"]) == []
    template = {"conv.weight": np.ones((4, 3, 3), np.float32), "conv.bias": np.ones(4, np.float32)}
    s.set_initial_parameters(template)
    assert np.array_equal(s.models["c0"]["conv.weight"], template["conv.weight"])
    w1 = s.models["c1"]["conv.weight"]
    assert not np.array_equal(w1, template["conv.weight"]) and np.abs(w1).max() <= 1 / 3
    with pytest.raises(ValueError):
        ClusteredFedAvg(num_clusters=2, assignment={"x": "nope"})


def test_registry_add_list_remove_and_integrity(tmp_path: Path) -> None:
    reg = BaseModelRegistry(tmp_path / "r")
    assert reg.entries() == {}
    name = reg.add("P2", {"w": np.arange(3, dtype=np.float32)}, {"task": "P2"})
    assert name == "P2" and reg.add("P2", {"w": np.zeros(1, np.float32)}, {}) == "P2-2"
    again = BaseModelRegistry(tmp_path / "r")  # persisted
    assert list(again.entries()) == ["P2", "P2-2"]
    assert again.entries()["P2"]["origin"] == "prior" and again.entries()["P2"]["task"] == "P2"
    np.testing.assert_array_equal(again.get("P2")["w"], [0, 1, 2])
    again.remove("P2-2")
    assert list(again.entries()) == ["P2"]
    (tmp_path / "r" / "P2.npz").write_bytes(b"half-written")
    with pytest.raises(StateError, match="sha256"):
        again.get("P2")
    with pytest.raises(StateError):
        again.add("bad/name", {"w": np.zeros(1)}, {})
    with pytest.raises(StateError):
        again.remove("nope")


def test_kcfed_tags_do_not_depend_on_the_order_clients_join(tmp_path: Path) -> None:
    """A lone client cannot be flagged; once its cluster fills up, its Tag is recomputed."""
    reg = _registry(tmp_path)
    t = MemoryTransport()
    seen: dict = {}
    t.add_client("r1", fake_client("r1", 1.0, seen))  # first, alone in G2's cluster
    strategy = KCFed(kam=False, patience=50)
    orig = strategy.configure_fit

    def configure_fit(server_round, clients):
        if server_round == 1:
            for i in range(7):
                t.add_client(f"g{i}", fake_client(f"g{i}", 1.0, seen))
        return orig(server_round, clients)

    strategy.configure_fit = configure_fit  # type: ignore[method-assign]
    _run(t, strategy, rounds=3, registry=reg, min_clients=1)
    assert strategy.assignment["r1"] == "G2"
    assert strategy.tags["r1"] == 0 and all(strategy.tags[f"g{i}"] == 1 for i in range(7))
