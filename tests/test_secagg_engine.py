"""The round engine's secure step over the in-memory transport (no network): the group's
weighted mean from masked sums, dropouts recovered through the shares, too few survivors, a
malicious client refused and counted, the refused combinations, and the client's rules."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("cryptography")

from kcfed.client import NumPyClient, handle_task
from kcfed.client.secure import SecureRefusedError, SecureRounds
from kcfed.protocol import encode
from kcfed.protocol.messages import (
    SecAggForward,
    SecAggMasked,
    SecAggSettings,
    SecAggShares,
    Task,
)
from kcfed.server import FedAvg, MemoryTransport, RoundEngine
from kcfed.server.secure import SecureSettings, check_secure, parse_secagg
from kcfed.server.strategy import ClusteredFedAvg
from kcfed.server.strategy.dp import DPStrategy

SIZE = 50


class Walker(NumPyClient):
    """A fixed delta per client (seeded), ``n`` examples."""

    def __init__(self, seed: int, n: int) -> None:
        self.delta = np.random.default_rng(seed).uniform(-0.4, 0.4, SIZE).astype(np.float32)
        self.n = n

    def get_parameters(self, config):
        return {"w": np.zeros(SIZE, np.float32), "b": np.zeros(3, np.float32)}

    def fit(self, parameters, config):
        return ({"w": parameters["w"] + self.delta, "b": parameters["b"] + 0.1}, self.n,
                {"acc": 0.5})

    def evaluate(self, parameters, config):
        return 0.0, self.n, {}


class Member:
    """A client's side as the client loop runs it: plain tasks, secure fits, stage messages.
    ``stop_after`` names the last stage it answers (0: only the fit; None: all); then it is
    gone (its liveliness token goes away, as when it is killed)."""

    def __init__(self, cid: str, seed: int, n: int, stop_after: int | None = None) -> None:
        self.cid, self.app, self.secure = cid, Walker(seed, n), SecureRounds(cid)
        self.stop_after = stop_after
        self.sent: list[Any] = []
        self.transport: MemoryTransport | None = None
        self.leave = True

    def __call__(self, msg: Any) -> Any:
        stage = {"secagg_keyring": 1, "secagg_forward": 2, "secagg_unmask": 3}.get(msg.kind, 0)
        if self.stop_after is not None and stage > self.stop_after:
            if self.transport is not None and self.leave:
                self.transport.remove_client(self.cid)
            return None
        if isinstance(msg, Task):
            reply = handle_task(self.app, msg, self.cid)
            out = self.secure.fit(msg, reply) if msg.secagg is not None else reply
        else:
            out = self.mangle(self.secure.handle(msg))
        self.sent.append(out)
        return out

    def mangle(self, out: Any) -> Any:
        return out


def _engine(t: MemoryTransport, strategy: Any = None, **kw: Any) -> RoundEngine:
    kw.setdefault("num_rounds", 1)
    kw.setdefault("round_timeout", 30.0)
    kw.setdefault("join_timeout", 2.0)
    return RoundEngine(strategy or FedAvg(evaluate_every=0), t,
                       secure=kw.pop("secure", SecureSettings(clip=0.5, bits=20)), **kw)


def _plain_mean(members: list[Member]) -> np.ndarray:
    w = np.array([m.app.n for m in members], np.float64)
    deltas = np.stack([m.app.delta.astype(np.float64) for m in members])
    return (w[:, None] * deltas).sum(0) / w.sum()


def _run(members: list[Member], **kw: Any) -> tuple[RoundEngine, dict, list[dict]]:
    t = MemoryTransport()
    for m in members:
        m.transport = t
        t.add_client(m.cid, m)
    records: list[dict] = []
    eng = _engine(t, min_clients=len(members), on_record=records.append, **kw)
    models = eng.run()
    return eng, models, [r for r in records if r["event"] == "round"]


def test_the_secure_mean_is_the_plain_weighted_mean_within_the_bound() -> None:
    members = [Member(f"c{i}", i, 10 + 7 * i) for i in range(6)]
    _eng, models, rounds = _run(members)
    (group,) = rounds[0]["secagg"]
    assert group["status"] == "ok" and group["summed"] == 6 and group["threshold"] == 4
    bound = group["error_bound"]
    got = models["global"]["w"].astype(np.float64)
    assert np.abs(got - _plain_mean(members)).max() <= bound + 1e-6  # + float32 rounding
    assert 0 < bound < 1e-4
    np.testing.assert_allclose(models["global"]["b"], 0.1, atol=1e-4)
    # the fit replies carried no arrays, and every fit counts as a success
    fits = [o for m in members for o in m.sent if getattr(o, "op", "") == "fit"]
    assert len(fits) == 6 and all(o.secagg_keys is not None for o in fits)
    assert all(not r.arrays for o in fits for r in o.results.values())
    assert set(rounds[0]["fit_clients"]) == {m.cid for m in members}
    assert rounds[0]["fit"]["num_results"] == 6 and not rounds[0]["failures"]


@pytest.mark.parametrize("stage", [1, 2])
def test_two_dropouts_are_recovered_through_the_shares(stage: int) -> None:
    """Gone after stage 1 (shares sent, no masked input): out of the sum, their pairwise masks
    rebuilt from the others' shares of their mask keys. Gone after stage 2 (masked input
    sent, no unmask shares): in the sum, their self masks rebuilt from the others' shares."""
    members = [Member(f"c{i}", i, 10 + i) for i in range(8)]
    for m in members[-2:]:
        m.stop_after = stage  # answers this stage, then is gone
    _eng, models, rounds = _run(members, secure=SecureSettings(clip=0.5, bits=20))
    (group,) = rounds[0]["secagg"]
    summed = members[:6] if stage == 1 else members
    assert group["status"] == "ok" and group["summed"] == len(summed)
    got = models["global"]["w"].astype(np.float64)
    assert np.abs(got - _plain_mean(summed)).max() <= group["error_bound"] + 1e-6
    assert rounds[0]["failures"] == ({"secagg_dropout": 2} if stage == 1 else {})
    assert set(rounds[0]["fit_clients"]) == {m.cid for m in summed}


def test_too_many_dropouts_fail_the_round_and_reveal_nothing() -> None:
    members = [Member(f"c{i}", i, 10) for i in range(6)]
    for m in members[2:]:
        m.stop_after = 1  # 4 of 6 never send a masked input: 2 < threshold 4
        m.leave = False  # but stay connected, so that round 2 runs
    eng, models, rounds = _run(members, num_rounds=2,
                               secure=SecureSettings(clip=0.5, bits=20, timeout=1.0))
    assert [r["round"] for r in rounds] == [1, 2]  # the server goes on
    for r in rounds:
        (group,) = r["secagg"]
        assert group["status"] == "failed" and "no sum revealed" in group["reason"]
        assert r["failures"] == {"secagg": 6}
    np.testing.assert_array_equal(models["global"]["w"], 0.0)  # no partial sum applied
    assert eng.fits_ok == 0 and "secagg x12" in eng.no_fit_reason()


class Forger(Member):
    """Sends malformed shares (right sizes, wrong recipients) or a masked vector that is too
    short, or a masked vector naming another client."""

    def __init__(self, *a: Any, how: str, **k: Any) -> None:
        super().__init__(*a, **k)
        self.how = how

    def mangle(self, out: Any) -> Any:
        if isinstance(out, SecAggShares) and self.how == "shares":
            (first, *_rest) = sorted(out.shares)
            return out.model_copy(update={"shares": {f"x{first}": out.shares[first]}})
        if isinstance(out, SecAggMasked) and self.how == "short":
            return encode(out.model_copy(update={"masked": out.masked[:-1]}))
        if isinstance(out, SecAggMasked) and self.how == "claim":
            return out.model_copy(update={"client_id": "c0"})
        return out


@pytest.mark.parametrize(("how", "reason"), [("shares", "secagg_malformed"),
                                             ("short", "secagg_size"),
                                             ("claim", "client_mismatch")])
def test_a_malicious_client_is_refused_counted_and_reveals_no_one(how: str, reason: str) -> None:
    members: list[Member] = [Member(f"c{i}", i, 10) for i in range(5)]
    members.append(Forger("c5", 5, 10, how=how))
    # (the stage a refused client does not answer closes at its deadline)
    eng, models, rounds = _run(members, secure=SecureSettings(clip=0.5, bits=20, timeout=3.0))
    (group,) = rounds[0]["secagg"]
    assert eng.rejections[reason] >= 1
    assert group["status"] == "ok" and group["summed"] == 5
    got = models["global"]["w"].astype(np.float64)
    assert np.abs(got - _plain_mean(members[:5])).max() <= group["error_bound"] + 1e-6
    # nobody's both secrets were rebuilt: the server saw sums, not a single delta
    for m in members[:5]:
        unmask = [o for o in m.sent if getattr(o, "kind", "") == "secagg_reveal"]
        assert len(unmask) == 1
    assert rounds[0]["failures"] == {"secagg_dropout": 1}


def test_clusters_are_groups_and_a_small_one_is_not_aggregated() -> None:
    assignment = {"a0": 0, "a1": 0, "a2": 0, "b0": 1}
    members = [Member(cid, i, 10 + i) for i, cid in enumerate(assignment)]
    init = {c: {"w": np.zeros(SIZE, np.float32), "b": np.zeros(3, np.float32)}
            for c in ("c0", "c1")}
    strategy = ClusteredFedAvg(initial_models=init, assignment=assignment, evaluate_every=0)
    _eng, models, rounds = _run(members, strategy=strategy,
                               secure=SecureSettings(clip=0.5, bits=20, threshold=2))
    by_model = {g["model"]: g for g in rounds[0]["secagg"]}
    assert by_model["c0"]["status"] == "ok" and by_model["c0"]["summed"] == 3
    assert by_model["c1"]["status"] == "skipped"
    got = models["c0"]["w"].astype(np.float64)
    assert np.abs(got - _plain_mean(members[:3])).max() <= by_model["c0"]["error_bound"] + 1e-6
    np.testing.assert_array_equal(models["c1"]["w"], 0.0)  # a group of one is never summed
    b0 = next(m for m in members if m.cid == "b0")
    (fit,) = [o for o in b0.sent if getattr(o, "op", "") == "fit"]
    assert fit.secagg_keys is None and not fit.results["c1"].arrays


@pytest.mark.parametrize(("strategy", "compress", "what"), [
    (FedAvg(aggregator="median"), "none", "aggregator=median"),
    (FedAvg(aggregator="trimmed_mean"), "none", "aggregator=trimmed_mean"),
    (FedAvg(max_norm_ratio=2.0), "none", "max_norm_ratio"),
    (FedAvg(clip_norm=1.0), "none", "clip_norm"),
    (FedAvg(), "int8", "--compress int8"),
])
def test_combinations_that_need_single_deltas_are_refused(strategy, compress, what) -> None:
    with pytest.raises(ValueError, match=what):
        check_secure(strategy, compress)


def test_dp_server_placement_and_kam_are_refused() -> None:
    from kcfed.privacy.mechanism import parse_dp
    from kcfed.server.strategy import KCFed

    with pytest.raises(ValueError, match="placement=server"):
        check_secure(DPStrategy(FedAvg(), parse_dp("noise_multiplier=1,clip_norm=1,"
                                                   "placement=server")), "none")
    check_secure(DPStrategy(FedAvg(), parse_dp("noise_multiplier=1,clip_norm=1")), "none")
    with pytest.raises(ValueError, match="kam"):
        check_secure(KCFed(), "none")
    check_secure(KCFed(kam=False), "none")


def test_kam_is_off_under_privacy_unless_named() -> None:
    from kcfed.server.app import private_strategy_args
    from kcfed.server.strategy import KCFed

    assert private_strategy_args(KCFed(), None) == {"kam": False}
    assert private_strategy_args(KCFed(), {"patience": 5}) == {"patience": 5, "kam": False}
    assert private_strategy_args(KCFed(kam=True), {"kam": "true"}) is None  # refused later
    assert private_strategy_args(KCFed(kam=False), {"kam": False}) is None
    assert private_strategy_args(FedAvg(), {}) is None


def test_parse_secagg() -> None:
    s = parse_secagg("threshold=3,clip=0.25,bits=16,neighbours=4,timeout=30")
    assert s == SecureSettings(threshold=3, clip=0.25, bits=16, neighbours=4, timeout=30.0)
    assert parse_secagg("") == SecureSettings()
    for bad in ("threshold=1", "clip=0", "bits=40", "neighbours=3", "x=1", "clip", "bits=a",
                "threshold=6,neighbours=4", "mod_bits=48"):
        with pytest.raises(ValueError):
            parse_secagg(bad)


def test_a_client_answers_stage_two_once_per_name() -> None:
    m = Member("c1", 1, 10)
    settings = SecAggSettings(session="run-r1-a1-global", threshold=2, clip=0.5, bits=16,
                              mod_bits=32)
    task = Task(task_id="t1", server_round=1, op="fit", timeout_s=5,
                models={"global": Walker(0, 1).get_parameters({})}, secagg=settings)
    reply = m(task)
    assert reply.secagg_keys is not None and not reply.results["global"].arrays
    fw = SecAggForward(client_id="c1", session=settings.session, shares={}, scale=0.5)
    with pytest.raises(SecureRefusedError) as e:
        m.secure.handle(fw)  # out of order: no key ring yet
    assert e.value.reason == "secagg_refused"
    with pytest.raises(SecureRefusedError) as e:
        m.secure.handle(fw)  # that aggregation is gone
    assert e.value.reason == "secagg_session"
    m(task.model_copy(update={"task_id": "t2"}))  # the same name again
    m.secure._open[settings.session].machine._stage = 2  # as if stage 1 ran
    with pytest.raises(SecureRefusedError) as e:
        m.secure.handle(fw)
    assert e.value.reason == "secagg_repeat"


def test_only_contributing_clients_form_the_group() -> None:
    """KCFed's rule: a cluster's Tag=1 clients are the group, the others send metrics only."""
    from kcfed.server.secure import SecureStep
    from kcfed.server.strategy.base import TaskIns

    arrays = Walker(0, 1).get_parameters({})
    tasks = [TaskIns("fit", ("a", "b", "c", "d"), {"P1": arrays}),
             TaskIns("evaluate", ("a",), {"P1": arrays})]
    step = SecureStep(SecureSettings(threshold=2), "run-r1-a1", 5.0)
    out, how = step.plan(tasks, lambda c: c in ("a", "c", "d"))
    assert [(t.op, t.client_ids) for t in out] == [("fit", ("a", "c", "d")), ("fit", ("b",)),
                                                   ("evaluate", ("a",))]
    assert how[0] is not None and how[0].contribute and how[0].session == "run-r1-a1-P1"
    assert how[1] is not None and not how[1].contribute
    assert how[2] is None
    assert list(step.groups) == ["run-r1-a1-P1"]


def test_a_resumed_run_aggregates_under_new_names(tmp_path) -> None:
    from kcfed.server import ServerState

    members = [Member(f"c{i}", i, 10) for i in range(4)]
    for rounds in (1, 2):  # the second engine resumes after round 1
        t = MemoryTransport()
        for m in members:
            t.add_client(m.cid, m)
        eng = _engine(t, num_rounds=rounds, min_clients=4, state=ServerState(tmp_path))
        models = eng.run()
    sessions = [o.session for m in members for o in m.sent
                if getattr(o, "kind", "") == "secagg_masked"]
    assert len(sessions) == 8 and len(set(sessions)) == 2  # one name per round, never reused
    # two rounds of the same deltas from 0: twice the mean delta
    got = models["global"]["w"].astype(np.float64)
    assert np.abs(got - 2 * _plain_mean(members)).max() < 1e-4


def test_kcfed_sums_each_clusters_tag1_clients_and_tag0_sends_no_delta(tmp_path) -> None:
    from test_kcfed import _registry, fake_client

    from kcfed.server.strategy import KCFed

    t = MemoryTransport()
    seen: dict = {}
    sent: dict[str, list[Any]] = {}
    clients = [f"p{i}" for i in range(3)] + [f"g{i}" for i in range(6)] + ["r1"]

    def secure_client(cid: str, step: float) -> Any:
        plain, secure = fake_client(cid, step, seen), SecureRounds(cid)

        def handler(msg: Any) -> Any:
            if isinstance(msg, Task):
                out = plain(msg)
                out = secure.fit(msg, out) if msg.secagg is not None else out
            else:
                out = secure.handle(msg)
            sent.setdefault(cid, []).append(out)
            return out
        return handler

    for cid in clients:
        t.add_client(cid, secure_client(cid, 0.9 if cid != "r1" else 100.0))
    records: list[dict] = []
    strategy = KCFed(patience=10, kam=False)
    eng = RoundEngine(strategy, t, num_rounds=2, min_clients=len(clients), round_timeout=30,
                      join_timeout=2, registry=_registry(tmp_path), on_record=records.append,
                      secure=SecureSettings(clip=1.0, bits=20))
    models = eng.run()
    assert strategy.tags["r1"] == 0
    rounds = [r for r in records if r["event"] == "round"]
    for r in rounds:
        groups = {g["model"]: g for g in r["secagg"]}
        assert groups["G2"]["status"] == "ok" and groups["G2"]["summed"] == 6
        assert groups["P2"]["status"] == "ok" and groups["P2"]["summed"] == 3
    # r1's +100 never reached the server: it sent metrics only, and G2 moved by 2 x 0.9
    fits = [o for o in sent["r1"] if getattr(o, "op", "") == "fit"]
    assert len(fits) == 2 and all(o.secagg_keys is None and not o.results["G2"].arrays
                                  for o in fits)
    bound = sum(g["error_bound"] for r in rounds for g in r["secagg"] if g["model"] == "G2")
    assert np.abs(models["G2"]["w"].astype(np.float64) - 1.8).max() <= bound + 1e-6
    np.testing.assert_allclose(models["P2"]["w"], 1.8, atol=1e-4)


def test_a_client_without_cryptography_answers_with_an_error_saying_so(monkeypatch) -> None:
    import sys

    import kcfed.privacy
    from kcfed.client.secure import NEEDS_CRYPTOGRAPHY

    monkeypatch.setitem(sys.modules, "kcfed.privacy.secagg", None)  # the import fails
    monkeypatch.delattr(kcfed.privacy, "secagg", raising=False)
    m = Member("c1", 1, 10)
    task = Task(task_id="t1", server_round=1, op="fit", timeout_s=5,
                models={"global": Walker(0, 1).get_parameters({})},
                secagg=SecAggSettings(session="s", threshold=2, clip=0.5, bits=16, mod_bits=32))
    reply = m(task)
    assert reply.status == "error" and reply.error == NEEDS_CRYPTOGRAPHY
    assert not reply.results and reply.secagg_keys is None


def test_the_server_refuses_a_combination_before_opening_anything(tmp_path) -> None:
    from kcfed.errors import StrategyError
    from kcfed.server.app import run_server

    with pytest.raises(StrategyError, match="aggregator=median needs every client's delta"):
        run_server("fedavg", strategy_args={"aggregator": "median"}, num_rounds=1,
                   state_dir=tmp_path / "st", secure=SecureSettings())
    assert not (tmp_path / "st").exists()
