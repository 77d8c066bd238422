"""Differential privacy: the mechanism against its formulas (and Flower's), the accountant against
dp-accounting's own example, the client's budget (also after a restart), the strategies with DP.

The maths runs without a network; one slow test runs a 2-client federation over zenoh.
"""

from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import read_metrics

from kcfed.client import NumPyClient, handle_task
from kcfed.client.runtime import HOLD_MIN_BYTES, HeldReplies
from kcfed.errors import StrategyError
from kcfed.privacy import (
    ClientPrivacy,
    DPSettings,
    PrivacyBudgetError,
    add_gaussian_noise,
    attach,
    clip_delta,
    delta_norm,
    noise_std,
    parse_dp,
    privatize_update,
)
from kcfed.protocol import Task, decode
from kcfed.server import FedAvg, MemoryTransport, RoundEngine, ServerState
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.strategy import ClusteredFedAvg, KCFed
from kcfed.server.strategy.dp import DPStrategy

pytest.importorskip("dp_accounting")
from kcfed.privacy import epsilon

ROOT = Path(__file__).resolve().parent.parent


def _random_arrays(rng: np.random.Generator, scale: float = 1.0) -> dict[str, np.ndarray]:
    return {"conv.w": (rng.normal(size=(4, 3, 3)) * scale).astype(np.float32),
            "fc.b": (rng.normal(size=7) * scale).astype(np.float32)}


# ----------------------------------------------------------------------------- settings

def test_parse_dp_reads_the_flag_and_names_what_is_wrong() -> None:
    s = parse_dp("noise_multiplier=1.0,clip_norm=0.5")
    assert s == DPSettings(1.0, 0.5, "client", 1e-5)
    assert parse_dp("clip_norm=2, noise_multiplier=0.3, placement=server, delta=1e-6") == \
        DPSettings(0.3, 2.0, "server", 1e-6)
    for bad, what in [("clip_norm=0.5", "noise_multiplier=... is required"),
                      ("noise_multiplier=1", "clip_norm=... is required"),
                      ("noise_multiplier=1,clip_norm=0", "clip_norm must be > 0"),
                      ("noise_multiplier=-1,clip_norm=1", "noise_multiplier must be > 0"),
                      ("noise_multiplier=0,clip_norm=1", "0 gives no privacy"),
                      ("noise_multiplier=x,clip_norm=1", "noise_multiplier must be a number"),
                      ("noise_multiplier=1,clip_norm=1,placement=edge", "placement must be"),
                      ("noise_multiplier=1,clip_norm=1,sigma=2", "unknown key 'sigma'"),
                      ("noise_multiplier=1,clip_norm=1,clip_norm=2", "clip_norm given twice"),
                      ("noise_multiplier=1,clip_norm", "is not key=value"),
                      ("noise_multiplier=1,clip_norm=1,delta=1", "delta must be in")]:
        with pytest.raises(ValueError, match=what):
            parse_dp(bad)


def test_fit_config_round_trip_and_malformed_requests() -> None:
    s = DPSettings(1.5, 0.25)
    assert DPSettings.from_config({"lr": 0.1, **s.to_config()}) == s
    assert DPSettings.from_config({"lr": 0.1}) is None
    with pytest.raises(ValueError, match="without dp_clip_norm"):
        DPSettings.from_config({"dp_noise_multiplier": 1.0})
    with pytest.raises(ValueError, match="must be a number"):
        DPSettings.from_config({"dp_noise_multiplier": True, "dp_clip_norm": 1.0})


# ---------------------------------------------------------------------------- mechanism

@pytest.mark.parametrize("seed", range(5))
def test_clipping_scales_the_whole_delta_to_the_bound(seed: int) -> None:
    rng = np.random.default_rng(seed)
    big = _random_arrays(rng, scale=3.0)
    norm = math.sqrt(sum(float(np.sum(a.astype(np.float64) ** 2)) for a in big.values()))
    assert delta_norm(big) == pytest.approx(norm, rel=1e-12)
    clipped, scale = clip_delta(big, 0.5)
    assert scale == pytest.approx(0.5 / norm, rel=1e-12)
    assert delta_norm(clipped) == pytest.approx(0.5, rel=1e-6)
    for k, a in big.items():  # one factor for every array: the direction is kept
        assert clipped[k].dtype == a.dtype
        np.testing.assert_allclose(clipped[k], a * (0.5 / norm), rtol=1e-6)
    small, scale = clip_delta(big, 2 * norm)
    assert scale == 1.0
    assert all(np.array_equal(small[k], a) for k, a in big.items())
    zero, scale = clip_delta({k: np.zeros_like(a) for k, a in big.items()}, 0.5)
    assert scale == 1.0 and delta_norm(zero) == 0.0


def test_noise_has_the_stated_standard_deviation() -> None:
    # 1e6 draws: the sample std's relative standard error is 1/sqrt(2e6) = 0.07 %; 1 % is 14 of them
    rng = np.random.default_rng(1234)
    zeros = {"a": np.zeros(600_000, np.float64), "b": np.zeros((400, 1000), np.float32)}
    std = noise_std(1.3, 0.5)
    assert std == pytest.approx(0.65)
    noisy = add_gaussian_noise(zeros, std, rng)
    assert noisy["b"].dtype == np.float32 and noisy["b"].shape == (400, 1000)
    draws = np.concatenate([v.ravel().astype(np.float64) for v in noisy.values()])
    assert draws.size == 1_000_000
    assert abs(draws.std() / std - 1) < 0.01
    assert abs(draws.mean()) < 5 * std / 1000  # 5 standard errors of the mean
    assert not np.array_equal(zeros["a"], noisy["a"])  # the inputs are not touched...
    assert not zeros["a"].any()  # ...and the output is new
    # the server placement divides by the number of deltas averaged
    assert noise_std(1.0, 0.5, 4) == pytest.approx(0.125)
    with pytest.raises(ValueError):
        noise_std(1.0, 0.5, 0)


def test_privatize_update_clips_the_delta_then_adds_noise_of_std_nm_times_clip() -> None:
    rng = np.random.default_rng(7)
    sent = {"w": rng.normal(size=1_000_000).astype(np.float32)}
    new = {"w": sent["w"] + np.float32(0.01)}  # delta norm 10: clipped to 0.5
    exact, scale = privatize_update(sent, new, DPSettings(1e-9, 0.5), rng)
    assert scale == pytest.approx(0.05, rel=1e-4)
    d = exact["w"].astype(np.float64) - sent["w"]
    assert math.sqrt(float(d @ d)) == pytest.approx(0.5, rel=1e-3)  # float32 rounding only
    noisy, _ = privatize_update(sent, new, DPSettings(2.0, 0.5), rng)
    assert noisy["w"].dtype == np.float32
    noise = noisy["w"].astype(np.float64) - exact["w"]  # exact's own noise: std 5e-10
    assert abs(noise.std() / 1.0 - 1) < 0.01  # std = 2.0 * 0.5


def _flower_dp():
    for name in ("flwr.supercore.differential_privacy", "flwr.common.differential_privacy"):
        try:
            return importlib.import_module(name)
        except ImportError:
            continue
    pytest.skip("flwr is not installed")


@pytest.mark.parametrize("seed", range(5))
def test_clipping_and_noise_scale_equal_flowers(seed: int) -> None:
    fdp = _flower_dp()
    rng = np.random.default_rng(seed)
    old = _random_arrays(rng)
    new = {k: v + _random_arrays(rng, scale=0.5)[k] for k, v in old.items()}
    clip = float(rng.uniform(0.1, 2.0))
    delta = {k: new[k] - old[k] for k in old}
    assert delta_norm(delta) == pytest.approx(fdp.get_norm(list(delta.values())), rel=1e-6)
    theirs = [a.copy() for a in delta.values()]
    fdp.clip_inputs_inplace(theirs, clip)
    ours, _ = clip_delta(delta, clip)
    for a, b in zip(ours.values(), theirs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    # the client placement: Flower's compute_clip_model_update, then negligible noise
    param1 = [a.copy() for a in new.values()]
    fdp.compute_clip_model_update(param1, list(old.values()), clip)
    mine, _ = privatize_update(old, new, DPSettings(1e-12, clip))
    for a, b in zip(mine.values(), param1, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for nm, n in ((1.0, 1), (0.7, 5), (2.5, 12)):
        assert noise_std(nm, clip, n) == pytest.approx(fdp.compute_stdv(nm, clip, n), rel=1e-12)


# ---------------------------------------------------------------------------- accountant

def test_epsilon_matches_dp_accountings_own_example() -> None:
    # dp-accounting's rdp_privacy_accountant_test.test_compute_epsilon_delta_gaussian:
    # "noise multiplier is chosen to obtain exactly (1, 1e-6)-DP" on these orders
    orders = [0.001 * i for i in range(1000, 100000)]
    assert epsilon([(4.530877117, 1)], 1e-6, orders=orders) == pytest.approx(1.0, abs=1e-4)
    # with the library's default orders the bound is looser, never tighter
    assert 1.0 <= epsilon([(4.530877117, 1)], 1e-6) < 1.1


def test_epsilon_composes_releases() -> None:
    assert epsilon([], 1e-5) == 0.0
    assert epsilon([(1.0, 0)], 1e-5) == 0.0
    assert epsilon([(0.0, 1)], 1e-5) == math.inf  # a release without noise
    # k Gaussian releases of noise multiplier s have the RDP of one of s / sqrt(k)
    assert epsilon([(2.0, 4)], 1e-5) == pytest.approx(epsilon([(1.0, 1)], 1e-5), rel=1e-9)
    assert epsilon([(1.0, 2), (2.0, 8)], 1e-5) == pytest.approx(
        epsilon([(1.0, 4)], 1e-5), rel=1e-9)  # 2/1² + 8/2² = 4/1²
    more = [epsilon([(1.0, t)], 1e-5) for t in (1, 2, 10, 30)]
    assert more == sorted(more) and more[0] < more[-1]
    assert epsilon([(1.0, 10)], 1e-3) < epsilon([(1.0, 10)], 1e-6)


def test_the_privacy_package_loads_no_dp_accounting_until_asked() -> None:
    code = ("import sys, kcfed.privacy.ledger, kcfed.server.strategy.dp;"
            " print('dp_accounting' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------- client ledger

class Mover(NumPyClient):
    """Moves every parameter by ``step`` in fit."""

    def __init__(self, step: float = 1.0, size: int = 100, n: int = 10) -> None:
        self.step, self.size, self.n = step, size, n

    def get_parameters(self, config):
        return {"w": np.zeros(self.size, np.float32)}

    def fit(self, parameters, config):
        return {k: v + self.step for k, v in parameters.items()}, self.n, {"acc": 0.5}

    def evaluate(self, parameters, config):
        return 0.0, 10, {"accuracy": 0.5}


DP = DPSettings(1.0, 0.5)


def _fit(n: int, dp: DPSettings | None = DP, size: int = 100,
         **kw) -> Task:
    return Task(task_id=f"t{n}", server_round=n, op="fit", timeout_s=60,
                models={"global": {"w": np.zeros(size, np.float32)}},
                config={"server_round": n, **(dp.to_config() if dp else {})}, **kw)


def _budget_between(fits: int) -> float:
    """A budget that allows ``fits`` DP fits of noise multiplier 1 and not one more."""
    lo, hi = epsilon([(1.0, fits)], 1e-5), epsilon([(1.0, fits + 1)], 1e-5)
    return (lo + hi) / 2


def test_the_task_loop_clips_and_noises_a_requested_fit_and_reports_epsilon() -> None:
    client = Mover(step=1.0, size=100)  # delta norm 10
    reply = handle_task(client, _fit(1, DPSettings(1e-6, 0.5)), "c")  # noise std 5e-7
    res = reply.results["global"]
    assert reply.status == "ok" and res.arrays_kind == "delta"
    assert delta_norm(res.arrays) == pytest.approx(0.5, rel=1e-4)
    assert res.metrics["dp_clipped"] is True and res.metrics["acc"] == 0.5
    assert res.metrics["dp_epsilon"] > 1e9  # negligible noise: no privacy to speak of
    zero = handle_task(client, _fit(2, DPSettings(1.0, 0.5)).model_copy(
        update={"config": {"dp_noise_multiplier": 0.0, "dp_clip_norm": 0.5}}), "c")
    assert zero.status == "error" and "noise_multiplier must be > 0" in zero.error
    client2 = Mover(step=1.0, size=100_000)
    reply = handle_task(client2, _fit(1, DPSettings(1.0, 0.5), size=100_000), "c")
    res = reply.results["global"]
    d = res.arrays["w"].astype(np.float64)
    # the clipped delta is 0.5/sqrt(1e5) per coordinate; the noise std 0.5 swamps it
    assert abs(d.std() / 0.5 - 1) < 0.02
    assert res.metrics["dp_epsilon"] == pytest.approx(epsilon([(1.0, 1)], 1e-5))
    assert res.metrics["dp_fits"] == 1 and res.metrics["dp_delta"] == 1e-5
    again = handle_task(client2, _fit(2, DPSettings(1.0, 0.5), size=100_000), "c")
    assert again.results["global"].metrics["dp_epsilon"] == pytest.approx(
        epsilon([(1.0, 2)], 1e-5))
    plain = handle_task(Mover(), _fit(1, None), "c")  # no DP asked, no budget: a plain delta
    np.testing.assert_array_equal(plain.results["global"].arrays["w"], 1.0)
    assert "dp_epsilon" not in plain.results["global"].metrics


def test_budget_refusal_names_the_budget_and_survives_a_restart(tmp_path: Path) -> None:
    state = tmp_path / "kcfed-client"
    budget = _budget_between(2)
    client = Mover()
    attach(client, ClientPrivacy(state, budget=budget))
    for n in (1, 2):
        assert handle_task(client, _fit(n), "c").status == "ok"
    refused = handle_task(client, _fit(3), "c")
    assert refused.status == "error" and not refused.results
    assert "PrivacyBudgetError: privacy budget exhausted" in refused.error
    assert f"--dp-budget {budget:g}" in refused.error
    ledger = json.loads((state / "privacy.json").read_text())
    assert ledger["releases"] == [[1.0, 2]]
    assert ledger["epsilon"] == pytest.approx(epsilon([(1.0, 2)], 1e-5))
    # a restarted client (a new process: a new client and ledger on the same folder)
    restarted = Mover()
    attach(restarted, ClientPrivacy(state, budget=budget))
    again = handle_task(restarted, _fit(3), "c")
    assert again.status == "error" and "--dp-budget" in again.error
    # a larger budget on restart allows the next fit, and counts from what was spent
    bigger = Mover()
    attach(bigger, ClientPrivacy(state, budget=_budget_between(3)))
    ok = handle_task(bigger, _fit(3), "c")
    assert ok.results["global"].metrics["dp_fits"] == 3
    assert json.loads((state / "privacy.json").read_text())["releases"] == [[1.0, 3]]


def test_a_budgeted_client_refuses_fits_and_uploads_without_noise(tmp_path: Path) -> None:
    client = Mover()
    attach(client, ClientPrivacy(tmp_path, budget=100.0))
    plain = handle_task(client, _fit(1, None), "c")
    assert plain.status == "error" and "without differential privacy" in plain.error
    kam = Task(task_id="k", server_round=1, op="get_parameters", timeout_s=5,
               config={"model": "best"})
    assert "--dp-budget 100" in handle_task(client, kam, "c").error
    initial = Task(task_id="i", server_round=0, op="get_parameters", timeout_s=5)
    assert handle_task(client, initial, "c").status == "ok"  # nothing trained yet
    assert handle_task(client, _fit(1), "c").status == "ok"
    assert handle_task(client, initial, "c").status == "error"  # now its model holds its data
    with pytest.raises(ValueError, match="positive"):
        ClientPrivacy(tmp_path, budget=0.0)
    tight = ClientPrivacy(None, budget=_budget_between(0))  # not even one fit
    with pytest.raises(PrivacyBudgetError, match="one more fit would take"):
        tight.before_fit(DP.to_config())
    assert tight.fits == 0


def test_a_damaged_ledger_is_an_error_not_a_fresh_budget(tmp_path: Path) -> None:
    (tmp_path / "privacy.json").write_text("{not json")
    with pytest.raises(Exception, match="not a kcfed privacy ledger"):
        ClientPrivacy(tmp_path, budget=8.0)


def test_a_held_reply_is_noised_and_counted_once(tmp_path: Path) -> None:
    size = HOLD_MIN_BYTES  # float32: 4x the hold threshold
    client = Mover(size=size)
    privacy = ClientPrivacy(tmp_path)
    attach(client, privacy)
    held = HeldReplies()
    task = _fit(1, size=size, hold_reply=True)
    short = decode(held.answer(client, task, "c"))
    assert short.status == "held" and privacy.fits == 1
    upload = task.model_copy(update={"upload": True, "hold_reply": False})
    full = decode(held.answer(client, upload, "c"))
    assert full.status == "ok" and privacy.fits == 1  # the kept answer, not a second fit
    d = full.results["global"].arrays["w"].astype(np.float64)
    assert abs(d.std() / 0.5 - 1) < 0.05
    assert full.results["global"].metrics["dp_fits"] == 1


# ---------------------------------------------------------------------------- strategies

def _handler(client: NumPyClient, cid: str):
    return lambda task: handle_task(client, task, cid)


def _run(strategy, clients: dict[str, NumPyClient], rounds: int = 2, **kw) -> tuple:
    t = MemoryTransport()
    for cid, c in clients.items():
        t.add_client(cid, _handler(c, cid))
    records: list[dict] = []
    also = kw.pop("on_record", None)

    def record(r: dict) -> None:
        records.append(r)
        if also is not None:
            also(r)

    eng = RoundEngine(strategy, t, num_rounds=rounds, min_clients=len(clients),
                      round_timeout=5, join_timeout=5, on_record=record, **kw)
    models = eng.run()
    return models, [r for r in records if r["event"] == "round"]


def test_fedavg_with_client_placement_sends_the_parameters_and_gets_epsilon() -> None:
    strategy = DPStrategy(FedAvg(evaluate_every=0), DPSettings(1.0, 0.5))
    strategy.inner.set_initial_parameters({"w": np.zeros(10, np.float32)})
    tasks = strategy.configure_fit(1, ["a", "b"])
    assert tasks[0].config["dp_noise_multiplier"] == 1.0
    assert tasks[0].config["dp_clip_norm"] == 0.5
    _, rounds = _run(DPStrategy(FedAvg(evaluate_every=0), DPSettings(1.0, 0.5)),
                     {"a": Mover(1.0), "b": Mover(2.0)}, rounds=3)
    for n, r in enumerate(rounds, 1):
        for cid in ("a", "b"):
            assert r["fit_clients"][cid]["dp_epsilon"] == pytest.approx(
                epsilon([(1.0, n)], 1e-5))


def test_fedavg_with_server_placement_is_the_unweighted_mean_of_clipped_deltas() -> None:
    # no noise: the exact aggregate; the clients' weights (10 and 30 examples) are ignored
    big = Mover(1.0, size=4, n=10)  # norm 2: clipped to 0.5
    small = Mover(0.05, size=4, n=30)  # norm 0.1
    models, rounds = _run(DPStrategy(FedAvg(evaluate_every=0, server_lr=1.0),
                                     DPSettings(1e-9, 0.5, "server")),
                          {"a": big, "b": small}, rounds=1)
    np.testing.assert_allclose(models["global"]["w"], (0.25 + 0.05) / 2, rtol=1e-6)
    assert rounds[0]["fit"]["dp/num_clipped"] == 1
    assert rounds[0]["fit"]["dp/global/noise_std"] == pytest.approx(0.25e-9)
    # with noise: std nm * clip / n on the mean, times server_lr
    models, rounds = _run(DPStrategy(FedAvg(evaluate_every=0, server_lr=0.5),
                                     DPSettings(2.0, 0.5, "server"), np.random.default_rng(3)),
                          {"a": Mover(0.0, size=1_000_000), "b": Mover(0.0, size=1_000_000)},
                          rounds=1)
    w = models["global"]["w"].astype(np.float64)
    assert abs(w.std() / (0.5 * 2.0 * 0.5 / 2) - 1) < 0.01
    fit = rounds[0]["fit"]
    assert fit["dp/global/noise_std"] == pytest.approx(0.5)
    assert fit["dp/epsilon"] == pytest.approx(epsilon([(2.0, 1)], 1e-5))
    assert fit["dp/rounds"] == 1


def test_server_placement_refuses_robust_aggregators_and_kam() -> None:
    for kwargs in ({"aggregator": "median"}, {"aggregator": "trimmed_mean"},
                   {"max_norm_ratio": 3.0}):
        with pytest.raises(StrategyError, match="placement=server needs the weighted-mean"):
            DPStrategy(FedAvg(**kwargs), DPSettings(1.0, 0.5, "server"))
        DPStrategy(FedAvg(**kwargs), DPSettings(1.0, 0.5, "client"))  # post-processing: fine
    for placement in ("client", "server"):
        with pytest.raises(StrategyError, match="kam=false"):
            DPStrategy(KCFed(), DPSettings(1.0, 0.5, placement))
    DPStrategy(KCFed(kam=False), DPSettings(1.0, 0.5, "server"))


def test_clustered_server_placement_noises_each_cluster_by_its_contributors() -> None:
    init = {"A": {"w": np.zeros(50_000, np.float32)}, "B": {"w": np.zeros(50_000, np.float32)}}
    inner = ClusteredFedAvg(initial_models=init, evaluate_every=0,
                            assignment={"a1": "A", "a2": "A", "a3": "A", "b1": "B"})
    models, rounds = _run(DPStrategy(inner, DPSettings(1.0, 0.6, "server"),
                                     np.random.default_rng(5)),
                          {c: Mover(0.0, size=50_000) for c in ("a1", "a2", "a3", "b1")},
                          rounds=1)
    fit = rounds[0]["fit"]
    assert fit["dp/A/noise_std"] == pytest.approx(0.2)
    assert fit["dp/B/noise_std"] == pytest.approx(0.6)
    assert abs(models["A"]["w"].std() / 0.2 - 1) < 0.03
    assert abs(models["B"]["w"].std() / 0.6 - 1) < 0.03


def _kcfed_clients() -> dict[str, NumPyClient]:
    class Toward(Mover):
        def __init__(self, target: float) -> None:
            super().__init__(size=3)
            self.target = target

        def fit(self, parameters, config):
            w = parameters["w"]
            return {"w": w + 0.5 * (self.target - w)}, 10, {"test_accuracy": 0.5}

        def evaluate(self, parameters, config):
            acc = float(np.exp(-abs(float(np.mean(parameters["w"])) - self.target)))
            return 1 - acc, 10, {"accuracy": acc}

    return {cid: Toward(t) for cid, t in (("p1", 2.0), ("p2", 2.2), ("p3", 1.9),
                                          ("g1", 4.0), ("g2", 4.1), ("g3", 3.8))}


@pytest.mark.parametrize("placement", ["client", "server"])
def test_kcfed_with_dp_clusters_trains_and_resumes(tmp_path: Path, placement: str) -> None:
    reg = BaseModelRegistry(tmp_path / "base-models")
    reg.add("P2", {"w": np.full(3, 2.0, np.float32)}, {"origin": "prior", "task": "P2"})
    reg.add("G2", {"w": np.full(3, 4.0, np.float32)}, {"origin": "prior", "task": "G2"})

    def run(rounds: int) -> list[dict]:
        strategy = DPStrategy(KCFed(kam=False, patience=10, evaluate_every=0),
                              DPSettings(1.0, 0.5, placement))
        return _run(strategy, clients, rounds=rounds, registry=reg,
                    state=ServerState(tmp_path / "state"))[1]

    clients = _kcfed_clients()
    first = run(2)
    assert first[0]["assign"]["scm/p1/cluster"] == "P2"
    assert first[0]["assign"]["scm/g1/cluster"] == "G2"
    resumed = run(3)  # the same clients (their ledgers in memory), a new server process
    assert [r["round"] for r in resumed] == [3]
    last = resumed[-1]
    if placement == "client":
        for cid in clients:
            assert last["fit_clients"][cid]["dp_epsilon"] == pytest.approx(
                epsilon([(1.0, 3)], 1e-5))
    else:
        assert last["fit"]["dp/rounds"] == 3  # the count survived the resume
        tag1 = {c: [k for k in clients if last["fit_clients"][k]["model"] == c
                    and last["fit"][f"tag/{k}"] == 1] for c in ("P2", "G2")}
        for c, members in tag1.items():
            assert last["fit"][f"dp/{c}/noise_std"] == pytest.approx(0.5 / len(members))


def test_the_report_shows_each_clients_spent_epsilon(tmp_path: Path) -> None:
    from kcfed.server.report import FederationView, build_report, read_records

    state = tmp_path / "state"
    _run(DPStrategy(FedAvg(evaluate_every=0), DP), {"a": Mover(1.0), "b": Mover(2.0)},
         rounds=2, state=ServerState(state))
    view = FederationView(read_records(state))
    assert [r["client_epsilon"]["a"] for r in view.rounds] == pytest.approx(
        [epsilon([(1.0, n)], 1e-5) for n in (1, 2)])
    assert view.rounds[0]["dp_epsilon"] is None  # the client placement: the server has none
    page = build_report(state, tmp_path / "report.html").read_text()
    assert "epsilon (DP, spent)" in page and "epsilon (DP)" in page
    assert f"{epsilon([(1.0, 2)], 1e-5):.3f}" in page
    plain = tmp_path / "plain"
    _run(FedAvg(evaluate_every=0), {"a": Mover(1.0)}, rounds=1, state=ServerState(plain))
    assert "epsilon" not in build_report(plain, tmp_path / "plain.html").read_text()


def test_the_dashboard_shows_each_clients_and_the_servers_epsilon() -> None:
    from kcfed.server.dashboard import LiveStatus

    live = LiveStatus()
    _run(DPStrategy(FedAvg(evaluate_every=0), DP), {"a": Mover(1.0), "b": Mover(2.0)},
         rounds=2, on_record=live.on_record)
    status = live.to_json()
    eps = {c["id"]: c["epsilon"] for c in status["clients"]}
    assert eps == pytest.approx({"a": epsilon([(1.0, 2)], 1e-5), "b": epsilon([(1.0, 2)], 1e-5)})
    assert status["dp_epsilon"] is None  # the client placement: only the clients' ledgers
    central = LiveStatus()
    _run(DPStrategy(FedAvg(evaluate_every=0), DPSettings(1.0, 0.5, "server")),
         {"a": Mover(1.0), "b": Mover(2.0)}, rounds=3, on_record=central.on_record)
    status = central.to_json()
    assert status["dp_epsilon"] == pytest.approx(epsilon([(1.0, 3)], 1e-5))
    assert [r["dp_epsilon"] for r in status["rounds"]] == pytest.approx(
        [epsilon([(1.0, n)], 1e-5) for n in (1, 2, 3)])
    assert all("epsilon" not in c for c in status["clients"])
    plain = LiveStatus()
    _run(FedAvg(evaluate_every=0), {"a": Mover(1.0)}, rounds=1, on_record=plain.on_record)
    assert plain.to_json()["dp_epsilon"] is None
    assert all("epsilon" not in c for c in plain.to_json()["clients"])


# ----------------------------------------------------------------------------- command line

def _cli(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


def test_cli_flags_say_one_line_errors(tmp_path: Path) -> None:
    out = _cli("kcfed.server.cli", "--dp", "noise_multiplier=1.0", "--rounds", "1")
    assert out.returncode != 0
    assert out.stderr.strip() == "error: --dp: clip_norm=... is required"
    out = _cli("kcfed.server.cli", "--strategy", "kcfed", "--strategy-arg", "kam=true",
               "--rounds", "1", "--dp", "noise_multiplier=1.0,clip_norm=0.5")  # before zenoh
    assert out.returncode != 0
    assert out.stderr.strip().splitlines()[-1] == (
        "error: --dp: KCFed's knowledge accumulation uploads a client's un-noised best model;"
        " give --strategy-arg kam=false")
    out = _cli("kcfed.client.cli", "--app", "apps:make_client", "--dp-budget", "8")
    assert out.returncode != 0
    assert out.stderr.strip().startswith("error: --dp-budget needs --data FOLDER")


# ----------------------------------------------------------------------- over zenoh (slow)

@pytest.mark.slow
def test_two_client_fedavg_with_client_dp_over_zenoh(fed, tmp_path: Path) -> None:
    state = tmp_path / "state"
    folders = {name: tmp_path / name for name in ("a", "b")}
    for f in folders.values():
        f.mkdir()
    fed.start_server(strategy="fedavg", rounds=3, min_clients=2, state=state,
                     round_timeout=60, join_timeout=60,
                     extra=["--dp", "noise_multiplier=1.0,clip_norm=0.5"])
    # one fleet (a parent forking a client per folder): each child keeps its own ledger
    fed.start_fleet(list(folders.values()),
                    extra=["--app", "apps:make_client", "--dp-budget", "50"])
    fed.wait_server(timeout=180)
    assert fed.wait_clients(timeout=30) == {"fleet": 0}
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3]
    for n, r in enumerate(rounds, 1):
        assert r["failures"] == {}
        for name in folders:
            m = r["fit_clients"][name]
            assert m["dp_epsilon"] == pytest.approx(epsilon([(1.0, n)], 1e-5))
            assert m["dp_fits"] == n
    for folder in folders.values():
        assert json.loads((folder / "kcfed-client" / "privacy.json").read_text())[
            "releases"] == [[1.0, 3]]
    start = next(r for r in read_metrics(state) if r["event"] == "start")
    assert start["strategy_args"]["dp"]["noise_multiplier"] == 1.0


def _budget_federation(fed, state: Path, folders: dict[str, Path], rounds: int,
                       budget: float, name: str = "server") -> list[dict]:
    """FedAvg with client DP over zenoh: ``a`` without a budget, ``b`` with ``budget``; the
    round records."""
    fed.start_server(strategy="fedavg", rounds=rounds, min_clients=2, state=state,
                     round_timeout=60, join_timeout=60,
                     extra=["--dp", "noise_multiplier=1.0,clip_norm=0.5"], name=name)
    fed.start_client("a", app="apps:make_client", data=folders["a"])
    fed.start_client("b", app="apps:make_client", data=folders["b"],
                     extra=["--dp-budget", f"{budget:.6f}"])
    fed.wait_server(timeout=180)
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}
    return [r for r in read_metrics(state) if r["event"] == "round"]


@pytest.mark.slow
def test_a_client_over_its_budget_refuses_over_zenoh_also_after_a_restart(
        fed, tmp_path: Path) -> None:
    folders = {name: tmp_path / name for name in ("a", "b")}
    for f in folders.values():
        f.mkdir()
    budget = _budget_between(1)  # b may fit once
    rounds = _budget_federation(fed, tmp_path / "state", folders, 3, budget)
    assert set(rounds[0]["fit_clients"]) == {"a", "b"} and rounds[0]["failures"] == {}
    for r in rounds[1:]:
        assert set(r["fit_clients"]) == {"a"}
        assert r["failures"] == {"client_error": 1}
    assert "privacy budget exhausted" in fed.procs["b"].output()
    assert "Traceback" not in fed.procs["b"].output()  # an expected refusal: one log line
    # b restarted in a new federation: its ledger says it has spent its budget
    rounds = _budget_federation(fed, tmp_path / "state2", folders, 1, budget, name="server2")
    assert set(rounds[0]["fit_clients"]) == {"a"}
    assert rounds[0]["failures"] == {"client_error": 1}
    assert json.loads((folders["b"] / "kcfed-client" / "privacy.json").read_text())[
        "releases"] == [[1.0, 1]]
