"""Server optimisers (:mod:`kcfed.server.strategy.serveropt`) and FedProx, without a network.

Each optimiser against its paper's formula, stepped by hand on small inputs; against Flower
1.42's own strategy (its ``aggregate_fit`` on ``FitRes`` built from the same random client
models) to 1e-12 over several rounds; one optimiser state per cluster in ClusteredFedAvg and
KCFed; a run resumed from the server's state folder equals an uninterrupted one, bit for bit.
FedProx: the proximal term's gradient in :func:`kcfed.nn.train_epochs` and the fault client.
One slow test runs a 2-client FedAdam + FedProx federation over zenoh.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import read_metrics

from kcfed.errors import StrategyError
from kcfed.privacy.mechanism import DPSettings
from kcfed.server.state import ServerState
from kcfed.server.strategy import (
    BUILTINS,
    ClientRes,
    ClusteredFedAvg,
    FedAvg,
    KCFed,
    ServerOpt,
    ServerOptSpec,
    load_strategy,
)
from kcfed.server.strategy.dp import with_dp
from kcfed.server.strategy.fused import FusedMeanAccumulator

torch.set_num_threads(1)


def _steps(spec: ServerOptSpec, x0: float, deltas: list[float]) -> list[float]:
    """``x`` after each step of a one-element model under ``spec``."""
    opt, x, out = ServerOpt(spec), {"w": np.array([x0])}, []
    for d in deltas:
        x = opt.step(x, {"w": np.array([d])})
        out.append(float(x["w"][0]))
    return out


# ------------------------------------------------------------------- the papers, by hand

def test_sgd_momentum_is_fedavgm_by_hand() -> None:
    # Hsu et al. 2019: v = beta v + delta; x += lr v (Flower: x -= lr (beta v' + (x - avg)))
    got = _steps(ServerOptSpec.of("sgd", server_lr=2.0, server_momentum=0.5), 1.0,
                 [0.2, -0.4, 0.1])
    # v1 = 0.2, x1 = 1.4; v2 = 0.1 - 0.4 = -0.3, x2 = 0.8; v3 = -0.15 + 0.1 = -0.05, x3 = 0.7
    assert got == pytest.approx([1.4, 0.8, 0.7], abs=1e-12)
    # no momentum: x + lr * delta, FedAvg's own step
    assert _steps(ServerOptSpec.of("sgd", server_lr=0.5), 1.0, [0.2, 0.4]) == pytest.approx(
        [1.1, 1.3], abs=1e-12)


def test_adam_is_reddi_algorithm_2_with_flowers_bias_correction_by_hand() -> None:
    eta, b1, b2, tau = 0.1, 0.5, 0.75, 0.01
    got = _steps(ServerOptSpec.of("adam", eta=eta, beta_1=b1, beta_2=b2, tau=tau), 1.0,
                 [0.4, -0.2, 0.6])
    # step 1: m = 0.5 * 0.4 = 0.2; v = 0.25 * 0.16 = 0.04, sqrt 0.2
    e1 = eta * math.sqrt(1 - b2 ** 2) / (1 - b1 ** 2)
    x1 = 1.0 + e1 * 0.2 / (0.2 + tau)
    # step 2: m = 0.1 - 0.1 = 0.0: x does not move
    x2 = x1
    # step 3: m = 0 + 0.3 = 0.3; v = 0.75 * (0.03 + 0.01) + 0.25 * 0.36 = 0.12
    e3 = eta * math.sqrt(1 - b2 ** 4) / (1 - b1 ** 4)
    x3 = x2 + e3 * 0.3 / (math.sqrt(0.12) + tau)
    assert got == pytest.approx([x1, x2, x3], abs=1e-12)


def test_yogi_is_reddi_algorithm_2_by_hand() -> None:
    eta, tau = 0.1, 0.01
    got = _steps(ServerOptSpec.of("yogi", eta=eta, beta_1=0.5, beta_2=0.75, tau=tau), 1.0,
                 [0.4, 0.1, 0.5])
    # v = v - (1 - b2) d^2 sign(v - d^2)
    # step 1: m = 0.2; v = 0 + 0.25 * 0.16 = 0.04 (sign -1)
    x1 = 1.0 + eta * 0.2 / (0.2 + tau)
    # step 2: m = 0.1 + 0.05 = 0.15; v = 0.04 - 0.25 * 0.01 = 0.0375 (sign +1)
    x2 = x1 + eta * 0.15 / (math.sqrt(0.0375) + tau)
    # step 3: m = 0.075 + 0.25 = 0.325; v = 0.0375 + 0.25 * 0.25 = 0.1 (sign -1)
    x3 = x2 + eta * 0.325 / (math.sqrt(0.1) + tau)
    assert got == pytest.approx([x1, x2, x3], abs=1e-12)


def test_adagrad_is_reddi_algorithm_2_by_hand() -> None:
    eta, tau = 0.1, 0.01
    got = _steps(ServerOptSpec.of("adagrad", eta=eta, tau=tau), 1.0, [0.3, -0.4])
    # beta_1 = 0 (Flower's): m = delta; v = sum of delta^2
    x1 = 1.0 + eta * 0.3 / (0.3 + tau)
    x2 = x1 + eta * -0.4 / (0.5 + tau)  # v = 0.09 + 0.16 = 0.25
    assert got == pytest.approx([x1, x2], abs=1e-12)
    # with beta_1 (the paper allows it): m2 = 0.5 * 0.15 + 0.5 * (-0.4) = -0.125
    got = _steps(ServerOptSpec.of("adagrad", eta=eta, tau=tau, beta_1=0.5), 1.0, [0.3, -0.4])
    y1 = 1.0 + eta * 0.15 / (0.3 + tau)
    assert got == pytest.approx([y1, y1 + eta * -0.125 / (0.5 + tau)], abs=1e-12)


def test_a_step_keeps_dtypes_other_names_and_checks_the_delta() -> None:
    opt = ServerOpt(ServerOptSpec.of("adam"))
    params = {"w": np.ones(3, np.float32), "other": np.arange(2)}
    new = opt.step(params, {"w": np.full(3, 0.5, np.float32)})
    assert new["w"].dtype == np.float32 and new["other"] is params["other"]
    assert opt.t == 1 and set(opt.m) == set(opt.v) == {"w"} and opt.m["w"].dtype == np.float64
    with pytest.raises(ValueError, match="lacks"):
        opt.step(params, {"nope": np.ones(1)})
    with pytest.raises(ValueError, match="shape"):
        opt.step(params, {"w": np.ones(4)})


def test_plain_sgd_is_the_fused_fedavg_step_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    params = {"a": rng.normal(size=(40, 3)).astype(np.float32), "b": rng.normal(size=5)}
    deltas = [{k: rng.normal(size=v.shape).astype(v.dtype) for k, v in params.items()}
              for _ in range(3)]
    opt = ServerOptSpec.of("sgd", server_lr=0.7).build()
    acc, acc2 = FusedMeanAccumulator(), FusedMeanAccumulator()
    for i, d in enumerate(deltas):
        acc.add(d, i + 1)
        acc2.add(d, i + 1)
    got, want = opt.apply_mean(params, acc), acc2.apply_mean(params, 0.7)
    assert all(np.array_equal(got[k], want[k]) for k in params)
    assert opt.state_dict() == {}


# ------------------------------------------------------------------- against Flower 1.42

CASES = [  # (Flower class, its kwargs, kcfed built-in, its kwargs)
    ("FedAvgM", {"server_learning_rate": 0.7, "server_momentum": 0.9},
     "fedavgm", {"server_lr": 0.7, "server_momentum": 0.9}),
    ("FedAvgM", {"server_learning_rate": 1.3}, "fedavgm", {"server_lr": 1.3}),
    ("FedAdam", {}, "fedadam", {}),  # the defaults agree
    ("FedAdam", {"eta": 0.03, "beta_1": 0.8, "beta_2": 0.9, "tau": 1e-3},
     "fedadam", {"eta": 0.03, "beta_1": 0.8, "beta_2": 0.9, "tau": 1e-3}),
    ("FedYogi", {}, "fedyogi", {}),
    ("FedYogi", {"eta": 0.05, "beta_1": 0.5, "beta_2": 0.9, "tau": 1e-2},
     "fedyogi", {"eta": 0.05, "beta_1": 0.5, "beta_2": 0.9, "tau": 1e-2}),
    ("FedAdagrad", {}, "fedadagrad", {}),
    ("FedAdagrad", {"eta": 0.3, "tau": 1e-2}, "fedadagrad", {"eta": 0.3, "tau": 1e-2}),
]


def _fit_res(arrays: list[np.ndarray], n: int) -> Any:
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters

    return FitRes(Status(Code.OK, ""), ndarrays_to_parameters(arrays), n, {})


@pytest.mark.parametrize("streaming", [True, False], ids=["streaming", "all-deltas"])
@pytest.mark.parametrize("case", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_equals_flowers_strategy_on_random_inputs(case: tuple, streaming: bool) -> None:
    flwr = pytest.importorskip("flwr")
    from flwr.common import ndarrays_to_parameters, parameters_to_ndarrays

    flower_name, flower_kwargs, builtin, kwargs = case
    rng = np.random.default_rng(7)
    names, shapes = ["w", "b"], [(6, 4), (4,)]
    start = [rng.normal(size=s) for s in shapes]
    ours = load_strategy(builtin, {**kwargs, **({} if streaming else {"max_norm_ratio": 1e9})})
    assert ours.streaming is streaming
    ours.set_initial_parameters(dict(zip(names, start, strict=True)))
    theirs = getattr(flwr.server.strategy, flower_name)(
        initial_parameters=ndarrays_to_parameters(start), **flower_kwargs)
    flower_params = start
    for rnd in range(1, 5):
        clients = [f"c{i}" for i in range(3)]
        ours.configure_fit(rnd, clients)
        results, fit_res = [], []
        for cid in clients:
            n = int(rng.integers(1, 50))
            delta = {k: rng.normal(scale=0.3, size=s) for k, s in zip(names, shapes, strict=True)}
            res = ClientRes(cid, "fit", "global", n, {}, None, delta, "delta")
            if streaming:
                ours.accumulate_fit(rnd, res)
            else:
                results.append(res)
            new = [p + delta[k] for p, k in zip(flower_params, names, strict=True)]
            fit_res.append((None, _fit_res(new, n)))
        ours.aggregate_fit(rnd, results, [])
        got, _ = theirs.aggregate_fit(rnd, fit_res, [])
        flower_params = parameters_to_ndarrays(got)
        for k, want in zip(names, flower_params, strict=True):
            np.testing.assert_allclose(ours.parameters[k], want, rtol=0, atol=1e-12)
        assert not np.allclose(flower_params[0], start[0])  # the model did move


# ------------------------------------------------------------------- one state per cluster

def _delta(value: float) -> dict[str, np.ndarray]:
    return {"w": np.array([value, -2 * value])}


def _alone(spec: ServerOptSpec, x0: np.ndarray, deltas: list[float]) -> np.ndarray:
    opt, x = spec.build(), {"w": x0}
    for d in deltas:
        x = opt.step(x, _delta(d))
    return x["w"]


def test_clustered_keeps_one_optimiser_state_per_cluster() -> None:
    start = {"a": {"w": np.array([1.0, 1.0])}, "b": {"w": np.array([-1.0, 0.0])}}
    s = ClusteredFedAvg(initial_models=start, assignment={"x": "a", "y": "b"},
                        server_opt="yogi", eta=0.05)
    # round 1: both clusters; round 2: only a (b keeps its model and its moments)
    for rnd, sent in ((1, {"x": 0.4, "y": -0.3}), (2, {"x": 0.1})):
        s.configure_fit(rnd, list(sent))
        for cid, d in sent.items():
            s.accumulate_fit(rnd, ClientRes(cid, "fit", s.assignment[cid], 3, {}, None,
                                            _delta(d), "delta"))
        s.aggregate_fit(rnd, [], [])
    spec = s.settings.opt
    assert s.opts["a"].t == 2 and s.opts["b"].t == 1
    close = {"rtol": 1e-12, "atol": 0}  # the mean of one delta is x * n * (1 / n)
    np.testing.assert_allclose(s.models["a"]["w"], _alone(spec, start["a"]["w"], [0.4, 0.1]),
                               **close)
    np.testing.assert_allclose(s.models["b"]["w"], _alone(spec, start["b"]["w"], [-0.3]), **close)
    assert not np.array_equal(s.opts["a"].m["w"], s.opts["b"].m["w"])


def _kcfed_round1(s: KCFed) -> None:
    """SCM: p0, p1 to P2 and g0, g1 to G2, every Tag 1."""
    table = {"p0": (0.9, 0.2), "p1": (0.8, 0.3), "g0": (0.1, 0.9), "g1": (0.2, 0.85)}
    res = [ClientRes(cid, "evaluate", base, 10, {"accuracy": acc})
           for cid, accs in table.items() for base, acc in zip(("P2", "G2"), accs, strict=True)]
    s.configure_assign(1, list(table))
    s.aggregate_assign(1, res, [])
    assert s.assignment == {"p0": "P2", "p1": "P2", "g0": "G2", "g1": "G2"}
    assert set(s.tags.values()) == {1}


def _kcfed_fit(s: KCFed, rnd: int, deltas: dict[str, float]) -> None:
    s.configure_fit(rnd, list(deltas))
    for cid, d in deltas.items():
        s.accumulate_fit(rnd, ClientRes(cid, "fit", s.assignment[cid], 5, {}, None,
                                        _delta(d), "delta"))
    s.aggregate_fit(rnd, [], [])


BASE = {"P2": {"w": np.array([0.5, 0.5])}, "G2": {"w": np.array([-0.5, 2.0])}}


def test_kcfed_keeps_one_optimiser_state_per_cluster() -> None:
    s = KCFed(base_models=BASE, kam=False, server_opt="adam", eta=0.02, beta_1=0.5)
    _kcfed_round1(s)
    _kcfed_fit(s, 1, {"p0": 0.2, "p1": 0.4, "g0": -0.1, "g1": -0.3})
    _kcfed_fit(s, 2, {"p0": 0.1, "p1": 0.1})
    spec = s.settings.opt
    close = {"rtol": 1e-12, "atol": 0}
    np.testing.assert_allclose(s.models["P2"]["w"], _alone(spec, BASE["P2"]["w"], [0.3, 0.1]),
                               **close)
    np.testing.assert_allclose(s.models["G2"]["w"], _alone(spec, BASE["G2"]["w"], [-0.2]), **close)
    assert (s.opts["P2"].t, s.opts["G2"].t) == (2, 1)


# ------------------------------------------------------------------- checkpoint and resume

def _checkpointed(s: Any, tmp: Path, rnd: int) -> ServerState:
    state = ServerState(tmp)
    state.save_round(rnd, s.global_models(), s.state_dict(), {"strategy": s.name})
    return state


def _fedavg_rounds(s: FedAvg, rounds: range) -> None:
    for rnd in rounds:
        rng = np.random.default_rng(rnd)
        s.configure_fit(rnd, ["a", "b"])
        for cid in ("a", "b"):
            s.accumulate_fit(rnd, ClientRes(cid, "fit", "global", int(rng.integers(1, 9)), {},
                                            None, {"w": rng.normal(size=(3, 2))}, "delta"))
        s.aggregate_fit(rnd, [], [])


@pytest.mark.parametrize("kwargs", [{"server_opt": "adam"}, {"server_opt": "yogi"},
                                    {"server_opt": "adagrad"}, {"server_momentum": 0.9}])
def test_a_resumed_fedavg_equals_an_uninterrupted_one(kwargs: dict, tmp_path: Path) -> None:
    start = {"w": np.ones((3, 2))}
    whole = FedAvg(initial_parameters=start, **kwargs)
    _fedavg_rounds(whole, range(1, 6))
    first = FedAvg(initial_parameters=start, **kwargs)
    _fedavg_rounds(first, range(1, 4))
    resume = _checkpointed(first, tmp_path, 3).load()
    assert resume is not None and "server_opt" in resume.strategy_state
    again = FedAvg(**kwargs)
    again.load_state_dict(resume.strategy_state, resume.models)
    _fedavg_rounds(again, range(4, 6))
    assert np.array_equal(again.parameters["w"], whole.parameters["w"])
    # without the optimiser's state the run would differ (the test can tell)
    fresh = FedAvg(**kwargs)
    fresh.load_state_dict({"model_name": "global"}, resume.models)
    _fedavg_rounds(fresh, range(4, 6))
    assert not np.array_equal(fresh.parameters["w"], whole.parameters["w"])


def test_a_resumed_kcfed_equals_an_uninterrupted_one(tmp_path: Path) -> None:
    rounds = [{"p0": 0.2, "p1": 0.4, "g0": -0.1, "g1": -0.3}, {"p0": 0.1, "g1": 0.5},
              {"p0": -0.2, "p1": 0.3, "g0": 0.2}, {"p1": 0.1, "g0": -0.4, "g1": 0.1}]
    args = {"base_models": BASE, "kam": False, "server_opt": "adam", "patience": 50}
    whole = KCFed(**args)
    _kcfed_round1(whole)
    for rnd, deltas in enumerate(rounds, 1):
        _kcfed_fit(whole, rnd, deltas)
    first = KCFed(**args)
    _kcfed_round1(first)
    for rnd, deltas in enumerate(rounds[:2], 1):
        _kcfed_fit(first, rnd, deltas)
    resume = _checkpointed(first, tmp_path, 2).load()
    assert resume is not None and set(resume.strategy_state["server_opt"]) == {"P2", "G2"}
    again = KCFed(**args)
    again.load_state_dict(json.loads(json.dumps(resume.strategy_state)), resume.models)
    for rnd, deltas in enumerate(rounds[2:], 3):
        _kcfed_fit(again, rnd, deltas)
    for c in ("P2", "G2"):
        assert np.array_equal(again.models[c]["w"], whole.models[c]["w"]), c


def test_a_saved_state_of_another_optimiser_is_refused() -> None:
    adam = ServerOpt(ServerOptSpec.of("adam"))
    adam.step({"w": np.ones(2)}, {"w": np.ones(2)})
    with pytest.raises(ValueError, match="'adam', not 'yogi'"):
        ServerOpt(ServerOptSpec.of("yogi")).load_state_dict(adam.state_dict())


# ------------------------------------------------------------------- arguments

def test_the_builtins_are_fedavg_with_flowers_names_and_defaults() -> None:
    for name in ("fedavgm", "fedadam", "fedyogi", "fedadagrad", "fedprox"):
        assert name in BUILTINS
    assert load_strategy("fedadam").settings.opt == ServerOptSpec("adam", eta=0.1, beta_1=0.9,
                                                                  beta_2=0.99, tau=1e-9)
    assert load_strategy("fedyogi").settings.opt == ServerOptSpec("yogi", eta=0.01, beta_1=0.9,
                                                                  beta_2=0.99, tau=1e-3)
    assert load_strategy("fedadagrad").settings.opt == ServerOptSpec("adagrad", eta=0.1,
                                                                     tau=1e-9)
    avgm = load_strategy("fedavgm", {"server_momentum": 0.9, "server_lr": 0.5})
    assert (avgm.server_opt, avgm.server_momentum, avgm.server_lr) == ("sgd", 0.9, 0.5)
    prox = load_strategy("fedprox", {"proximal_mu": 0.1, "server_opt": "adam"})
    assert prox.name == "fedprox" and prox.server_opt == "adam"
    prox.set_initial_parameters({"w": np.zeros(2)})
    (task,) = prox.configure_fit(1, ["a"])
    assert task.config["proximal_mu"] == 0.1
    # on the clustered strategies as arguments
    k = load_strategy("kcfed", {"server_opt": "yogi", "eta": 0.02, "proximal_mu": 0.5})
    assert k.settings.opt.eta == 0.02 and k.fit_config["proximal_mu"] == 0.5
    c = load_strategy("clustered", {"server_momentum": 0.5})
    assert c.settings.opt == ServerOptSpec("sgd", momentum=0.5)
    assert "proximal_mu" not in load_strategy("fedavg").fit_config


@pytest.mark.parametrize("spec,args,message", [
    ("fedavg", {"server_opt": "nag"}, "server_opt must be one of 'sgd', 'adam'"),
    ("fedavg", {"eta": 0.1}, "eta is for an adaptive server_opt"),
    ("kcfed", {"server_opt": "adam", "server_lr": 0.5}, "adam's is eta"),
    ("clustered", {"server_opt": "yogi", "server_momentum": 0.9}, "yogi has beta_1"),
    ("fedavg", {"server_opt": "adagrad", "beta_2": 0.9}, "adagrad takes no beta_2"),
    ("fedadam", {"server_opt": "yogi"}, "has no argument server_opt"),
    ("fedadagrad", {"beta_2": 0.9}, "has no argument beta_2"),
    ("fedadam", {"beta_1": 1.0}, "beta_1 must be in [0, 1)"),
    ("fedyogi", {"tau": 0}, "tau must be > 0"),
    ("fedadam", {"eta": "fast"}, "argument eta must be float"),
    ("fedavgm", {"server_momentum": -0.1}, "server_momentum must be in [0, 1)"),
    ("fedprox", {}, "missing a required argument: 'proximal_mu'"),
    ("fedprox", {"proximal_mu": -1}, "proximal_mu must be >= 0"),
    ("kcfed", {"proximal_mu": "x"}, "argument proximal_mu must be float or None"),
])
def test_bad_arguments_are_one_line_strategy_errors(spec: str, args: dict, message: str) -> None:
    with pytest.raises(StrategyError) as exc:
        load_strategy(spec, args)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_server_placed_dp_refuses_a_stateful_server_optimiser() -> None:
    dp = DPSettings(noise_multiplier=1.0, clip_norm=0.5, placement="server")
    for kwargs in ({"server_opt": "adam"}, {"server_momentum": 0.9}):
        with pytest.raises(StrategyError, match="placement=client"):
            with_dp(FedAvg(**kwargs), dp)
    with_dp(FedAvg(server_opt="adam"), DPSettings(noise_multiplier=1.0, clip_norm=0.5))
    with_dp(FedAvg(server_lr=0.5), dp)


# ------------------------------------------------------------------- FedProx on the client

def _tiny() -> tuple[torch.nn.Linear, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = torch.nn.Linear(3, 2)
    x = rng.normal(size=(8, 3)).astype(np.float32)
    y = rng.integers(0, 2, 8).astype(np.int64)
    return model, x, y


def _params(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().astype(np.float64) for k, v in model.named_parameters()}


def test_the_proximal_gradient_is_mu_times_w_minus_w_global() -> None:
    from kcfed.nn import train_epochs

    model, x, y = _tiny()
    p0 = _params(model)
    anchor = {"weight": np.full((2, 3), 0.5, np.float32), "bias": np.array([1.0, -1.0],
                                                                           np.float32)}
    lr, mu = 0.1, 0.7
    # one SGD step over the whole batch (the first step of momentum SGD is lr * gradient)
    train_epochs(model, x, y, epochs=1, lr=lr, batch_size=len(x), seed=0, optimizer="sgd",
                 proximal_mu=mu, anchor=anchor)
    # the cross-entropy's gradient of a linear softmax classifier, by hand
    z = x.astype(np.float64) @ p0["weight"].T + p0["bias"]
    prob = np.exp(z - z.max(1, keepdims=True))
    prob /= prob.sum(1, keepdims=True)
    dz = (prob - np.eye(2)[y]) / len(x)
    grad = {"weight": dz.T @ x, "bias": dz.sum(0)}
    for k, p in _params(model).items():
        want = p0[k] - lr * (grad[k] + mu * (p0[k] - anchor[k]))
        np.testing.assert_allclose(p, want, rtol=0, atol=1e-6)
        # the proximal part is far larger than the tolerance: the test tells mu from no mu
        assert np.abs(lr * mu * (p0[k] - anchor[k])).min() > 1e-3


def test_mu_zero_trains_bit_for_bit_as_without_fedprox() -> None:
    from kcfed.nn import train_epochs

    models = []
    for kw in ({}, {"proximal_mu": 0.0, "anchor": {"weight": np.zeros((2, 3), np.float32)}},
               {"proximal_mu": 0.5}):
        model, x, y = _tiny()
        train_epochs(model, x, y, epochs=3, lr=0.05, batch_size=3, seed=4, **kw)
        models.append(_params(model))
    assert all(np.array_equal(models[0][k], models[1][k]) for k in models[0])
    assert not all(np.array_equal(models[0][k], models[2][k]) for k in models[0])
    model, x, y = _tiny()
    with pytest.raises(ValueError, match="proximal_mu"):
        train_epochs(model, x, y, epochs=1, lr=0.1, batch_size=3, seed=0, proximal_mu=-1.0)
    with pytest.raises(ValueError, match="anchor weight"):
        train_epochs(model, x, y, epochs=1, lr=0.1, batch_size=3, seed=0, proximal_mu=1.0,
                     anchor={"weight": np.zeros(3, np.float32)})


def test_the_fault_client_honours_proximal_mu_from_the_fit_config(folder: Path,
                                                                  tmp_path: Path) -> None:
    from kcfed.client.fault import make_client

    def fit(config: dict, name: str) -> tuple[dict, dict]:
        c = make_client(str(folder), augment=4, state_dir=tmp_path / name)
        arrays, _, metrics = c.fit(c.get_parameters({}), config)
        return arrays, metrics

    plain, m_plain = fit({"server_round": 1}, "plain")
    zero, m_zero = fit({"server_round": 1, "proximal_mu": 0.0}, "zero")
    prox, m_prox = fit({"server_round": 1, "proximal_mu": 5.0}, "prox")
    assert all(np.array_equal(plain[k], zero[k]) for k in plain)
    assert not all(np.array_equal(plain[k], prox[k]) for k in plain)
    assert "proximal_mu" not in m_plain and "proximal_mu" not in m_zero
    assert m_prox["proximal_mu"] == 5.0
    c = make_client(str(folder), augment=4, state_dir=tmp_path / "bad")
    for bad in (-0.1, "x", True, math.inf):
        with pytest.raises(ValueError, match="config 'proximal_mu'"):
            c.fit(c.get_parameters({}), {"proximal_mu": bad})


# ------------------------------------------------------------------- over zenoh (slow)

@pytest.mark.slow
def test_two_fault_clients_with_fedadam_and_fedprox_over_zenoh(fed, factory: Path,
                                                               tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(strategy="fedadam", rounds=3, min_clients=2, state=state,
                     round_timeout=120, join_timeout=120,
                     extra=["--strategy-arg", "eta=0.003", "--strategy-arg", "proximal_mu=0.01"])
    for name in ("a", "b"):
        folder = shutil.copytree(factory, tmp_path / name)
        fed.start_client(name, data=folder, extra=["--augment", "4"])
    fed.wait_server(timeout=300)
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3]
    assert all(r["failures"] == {} and r["num_clients"] == 2 for r in rounds)
    assert all(r["fit"]["proximal_mu"] == pytest.approx(0.01) for r in rounds)
    saved = json.loads((state / "state.json").read_text())["strategy_state"]["server_opt"]
    assert saved["opt"] == "adam" and saved["t"] == 3
