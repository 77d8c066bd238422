"""Flower apps and strategies over kcfed (:mod:`kcfed.flower`), against Flower's own loop.

A deterministic Flower app (written here: linear regression by a few local gradient steps, a
FedProx proximal term from the fit config) runs twice: under Flower's own legacy server loop
(``flwr.server.Server.fit``, its clients called in-process) and over kcfed. The final global
parameters must agree to 1e-12. The default suite drives kcfed's round engine over the in-memory
transport; the slow tests run a ``kcfed-server`` and one ``kcfed-client`` process per client
over zenoh on loopback.
"""

from __future__ import annotations

import importlib
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

flwr = pytest.importorskip("flwr")

from conftest import read_metrics  # noqa: E402
from flwr.common import (  # noqa: E402
    Context,
    FitIns,
    RecordDict,
    ndarrays_to_parameters,
    parameters_to_ndarrays,
)
from flwr.server import Server, SimpleClientManager  # noqa: E402
from flwr.server.client_proxy import ClientProxy  # noqa: E402

from kcfed.client import handle_task  # noqa: E402
from kcfed.errors import StrategyError  # noqa: E402
from kcfed.flower.client import FlowerClient, build_flower_client, flower_context  # noqa: E402
from kcfed.flower.convert import FlowerError, from_scalars, to_scalars  # noqa: E402
from kcfed.flower.server import FlowerStrategy, KcfedClientManager, load_flower_strategy  # noqa: E402
from kcfed.server import MemoryTransport, RoundEngine  # noqa: E402

APP = textwrap.dedent('''
    """A deterministic Flower app: linear regression, local gradient steps, FedProx's term."""
    import numpy as np
    from flwr.client import ClientApp, NumPyClient
    from flwr.common import Context

    DIM = 5


    class LinReg(NumPyClient):
        def __init__(self, pid):
            rng = np.random.default_rng(100 + pid)
            self.x = rng.normal(size=(20 + 7 * pid, DIM))
            w_true = np.arange(DIM, dtype=np.float64) / DIM
            self.y = self.x @ w_true + 0.1 * rng.normal(size=len(self.x)) + 0.3 * pid

        def get_parameters(self, config):
            return [np.zeros(DIM), np.zeros(1)]

        def fit(self, parameters, config):
            w, b = (np.array(p, dtype=np.float64) for p in parameters)
            w0, b0 = w.copy(), b.copy()
            mu = float(config.get("proximal_mu", 0.0))
            for _ in range(3):
                err = self.x @ w + b[0] - self.y
                w = w - 0.05 * (self.x.T @ err / len(self.y) + mu * (w - w0))
                b = b - 0.05 * (np.array([err.mean()]) + mu * (b - b0))
            return [w, b], len(self.y), {"train_loss": float(np.mean(err ** 2))}

        def evaluate(self, parameters, config):
            w, b = parameters
            err = self.x @ w + b[0] - self.y
            return float(np.mean(err ** 2)), len(self.y), {"mse": float(np.mean(err ** 2))}


    class WrongTypes(LinReg):
        def fit(self, parameters, config):
            return {"w": parameters[0]}, len(self.y), {}


    def client_fn(context: Context):
        return LinReg(int(context.node_config["partition-id"])).to_client()


    def folder_fn(context: Context):
        """The partition is the --data folder's last character (p0, p1, ...)."""
        return LinReg(int(context.node_config["data-path"][-1])).to_client()


    def wrong_fn(context: Context):
        return WrongTypes(int(context.node_config["partition-id"])).to_client()


    app = ClientApp(client_fn=client_fn)


    def server_evaluate(server_round, parameters, config):
        """Server-side loss on partition 0's data (QFedAvg needs one)."""
        data = LinReg(0)
        err = data.x @ parameters[0] + parameters[1][0] - data.y
        return float(np.mean(err ** 2)), {}


    def make_dp_adaptive():
        """The adaptive DP wrapper without noise (deterministic) around FedAvg."""
        import flwr.server.strategy as st

        return st.DifferentialPrivacyServerSideAdaptiveClipping(
            st.FedAvg(), noise_multiplier=0.0, num_sampled_clients=3, clipped_count_stddev=0.0,
            initial_clipping_norm=0.02)


    def make_strategy(name):
        """Each server-side legacy strategy of flwr 1.42, starting from zeros; numpy's global
        generator (the DP wrappers' noise) seeded."""
        import flwr.server.strategy as st
        from flwr.common import ndarrays_to_parameters

        np.random.seed(17)

        def initial():
            return ndarrays_to_parameters([np.zeros(DIM), np.zeros(1)])

        return {
            "FedAvg": lambda: st.FedAvg(initial_parameters=initial()),
            "FedAvgM": lambda: st.FedAvgM(initial_parameters=initial(), server_momentum=0.9),
            "FedProx": lambda: st.FedProx(initial_parameters=initial(), proximal_mu=0.1),
            "FedAdam": lambda: st.FedAdam(initial_parameters=initial(), eta=0.05, eta_l=0.05),
            "FedYogi": lambda: st.FedYogi(initial_parameters=initial(), eta=0.05),
            "FedAdagrad": lambda: st.FedAdagrad(initial_parameters=initial(), eta=0.05),
            "FedMedian": lambda: st.FedMedian(initial_parameters=initial()),
            "FedTrimmedAvg": lambda: st.FedTrimmedAvg(initial_parameters=initial(), beta=0.34),
            "Krum": lambda: st.Krum(initial_parameters=initial(), num_clients_to_keep=2),
            "Bulyan": lambda: st.Bulyan(initial_parameters=initial(), min_fit_clients=3,
                                        min_available_clients=3, to_keep=0),
            "QFedAvg": lambda: st.QFedAvg(initial_parameters=initial(),
                                          evaluate_fn=server_evaluate),
            "FaultTolerantFedAvg": lambda: st.FaultTolerantFedAvg(initial_parameters=initial()),
            "DifferentialPrivacyServerSideFixedClipping":
                lambda: st.DifferentialPrivacyServerSideFixedClipping(
                    st.FedAvg(initial_parameters=initial()), noise_multiplier=0.1,
                    clipping_norm=0.5, num_sampled_clients=3),
            "DifferentialPrivacyServerSideAdaptiveClipping":
                lambda: st.DifferentialPrivacyServerSideAdaptiveClipping(
                    st.FedAvg(initial_parameters=initial()), noise_multiplier=0.1,
                    num_sampled_clients=3),
        }[name]()
''')

CLIENTS = 3
ROUNDS = 4
STRATEGIES: dict[str, dict[str, Any]] = {
    "FedAvg": {},
    "FedProx": {"proximal_mu": 0.1},
    "FedAdam": {"eta": 0.05, "eta_l": 0.05, "beta_1": 0.9, "beta_2": 0.99, "tau": 1e-3},
    "FedMedian": {},
}


@pytest.fixture
def app_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """The Flower app above, importable as ``flowerapp`` (here and in child processes)."""
    (tmp_path / "flowerapp.py").write_text(APP)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("flowerapp", None)
    return importlib.import_module("flowerapp")


def _context(pid: int) -> Context:
    return Context(run_id=0, node_id=pid + 1, node_config={"partition-id": pid},
                   state=RecordDict(), run_config={})


class InProcessProxy(ClientProxy):
    """A Flower client called directly by Flower's legacy server loop."""

    def __init__(self, cid: str, client: Any) -> None:
        super().__init__(cid)
        self.client = client

    def get_properties(self, ins, timeout, group_id):
        return self.client.get_properties(ins)

    def get_parameters(self, ins, timeout, group_id):
        return self.client.get_parameters(ins)

    def fit(self, ins, timeout, group_id):
        return self.client.fit(ins)

    def evaluate(self, ins, timeout, group_id):
        return self.client.evaluate(ins)

    def reconnect(self, ins, timeout, group_id):
        raise NotImplementedError


def flower_strategy(name: str, initial: list[np.ndarray] | None = None) -> Any:
    cls = getattr(flwr.server.strategy, name)
    kwargs = dict(STRATEGIES[name])
    if initial is not None:
        kwargs["initial_parameters"] = ndarrays_to_parameters(initial)
    return cls(**kwargs)


def flower_run(app: Any, name: str, rounds: int = ROUNDS) -> list[np.ndarray]:
    """The final parameters after ``rounds`` of Flower's own legacy loop."""
    manager = SimpleClientManager()
    for pid in range(CLIENTS):
        manager.register(InProcessProxy(f"c{pid}", app.client_fn(_context(pid))))
    initial = [np.zeros(app.DIM), np.zeros(1)] if name == "FedAdam" else None
    server = Server(client_manager=manager, strategy=flower_strategy(name, initial))
    server.fit(num_rounds=rounds, timeout=None)
    return parameters_to_ndarrays(server.parameters)


def kcfed_memory_run(app: Any, strategy: FlowerStrategy, rounds: int = ROUNDS,
                     target: Any = None, records: list | None = None) -> dict[str, Any]:
    """Over kcfed's round engine and in-memory transport, Flower clients made by ``target``."""
    t = MemoryTransport()
    for pid in range(CLIENTS):
        cid = f"c{pid}"
        client = build_flower_client(target or app.client_fn, cid, None, {"partition-id": pid})
        t.add_client(cid, lambda task, c=client, cid=cid: handle_task(c, task, cid))
    engine = RoundEngine(strategy, t, num_rounds=rounds, min_clients=CLIENTS, round_timeout=10,
                         join_timeout=10, on_record=None if records is None else records.append)
    return engine.run()


BUILTINS = ["FedAvg", "FedAvgM", "FedProx", "FedAdam", "FedYogi", "FedAdagrad", "FedMedian",
            "FedTrimmedAvg", "Krum", "Bulyan", "QFedAvg", "FaultTolerantFedAvg",
            "DifferentialPrivacyServerSideFixedClipping",
            "DifferentialPrivacyServerSideAdaptiveClipping"]


def flower_object_run(app: Any, strategy: Any, rounds: int = ROUNDS) -> list[np.ndarray]:
    manager = SimpleClientManager()
    for pid in range(CLIENTS):
        manager.register(InProcessProxy(f"c{pid}", app.client_fn(_context(pid))))
    server = Server(client_manager=manager, strategy=strategy)
    server.fit(num_rounds=rounds, timeout=None)
    return parameters_to_ndarrays(server.parameters)


def final(models: dict[str, Any]) -> list[np.ndarray]:
    arrays = models["global"]
    return [arrays[k] for k in sorted(arrays)]


def assert_same(a: list[np.ndarray], b: list[np.ndarray]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ pure conversions

def test_scalars_with_bytes_travel_as_kcfed_scalars_and_back() -> None:
    cfg = {"lr": 0.1, "epochs": 2, "name": "x", "on": True, "blob": b"\x00\xff"}
    wire = to_scalars(cfg)
    assert all(isinstance(v, bool | int | float | str) for v in wire.values())
    assert from_scalars(wire) == cfg
    with pytest.raises(FlowerError, match="Flower's Scalar"):
        to_scalars({"bad": [1, 2]})


def test_client_fn_gets_a_context_with_data_path_and_app_args(tmp_path: Path) -> None:
    ctx = flower_context("c0", tmp_path, {"partition-id": 3, "lr": 0.5})
    assert ctx.node_config == {"partition-id": 3, "lr": 0.5, "data-path": str(tmp_path)}
    assert ctx.node_id == flower_context("c0", None, {}).node_id != flower_context("c1", None,
                                                                                  {}).node_id
    with pytest.raises(FlowerError, match="node_config"):
        flower_context("c0", None, {"k": [1]})


def test_the_client_manager_never_blocks_and_samples_like_flowers() -> None:
    m = KcfedClientManager()
    m.set_clients(["b", "a", "c"])
    assert m.num_available() == 3 and sorted(m.all()) == ["a", "b", "c"]
    assert sorted(p.cid for p in m.sample(3)) == ["a", "b", "c"]
    assert len(m.sample(2)) == 2
    assert m.sample(4) == [] and m.sample(2, min_num_clients=5) == []
    first = m.all()["a"]
    m.set_clients(["a"])
    assert m.all()["a"] is first  # one proxy per client id across rounds


def test_a_flower_client_returning_wrong_types_gets_flowers_error_on_one_line(
        app_module: Any) -> None:
    client = build_flower_client(app_module.wrong_fn, "c0", None, {"partition-id": 0})
    params = {"0000": np.zeros(5), "0001": np.zeros(1)}
    with pytest.raises(FlowerError) as err:
        client.fit(params, {})
    assert "NumPyClient.fit did not return a tuple with 3 elements" in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(FlowerError, match="Client or a NumPyClient"):
        build_flower_client(lambda context: object(), "c0", None, {})


def test_the_runtime_reports_a_flower_error_to_the_server_as_that_line(app_module) -> None:
    records: list[dict] = []
    strategy = load_flower_strategy("flwr:FedAvg", {"min_fit_clients": 1,
                                                    "min_available_clients": 1,
                                                    "fraction_evaluate": 0.0})
    t = MemoryTransport()
    client = build_flower_client(app_module.wrong_fn, "c0", None, {"partition-id": 0})
    t.add_client("c0", lambda task: handle_task(client, task, "c0"))
    eng = RoundEngine(strategy, t, num_rounds=1, min_clients=1, round_timeout=10, join_timeout=10,
                 on_record=records.append)
    eng.run()
    assert eng.no_fit_reason() is not None
    assert "NumPyClient.fit did not return a tuple" in eng.no_fit_reason()


# --------------------------------------------------------------- strategy loading at start-up

def test_flwr_specs_build_flowers_strategies_and_bad_ones_are_one_line() -> None:
    for name, args in [("FedProx", {"proximal_mu": 0.1}), ("FedAdam", {"eta": 0.1})]:
        s = load_flower_strategy(f"flwr:{name}", args)
        assert s.flwr is None  # built once the first client's parameters are known
        s.set_initial_parameters({"0000": np.full(2, 3.0), "0001": np.zeros(1)})
        assert type(s.flwr).__name__ == name
        assert all(getattr(s.flwr, k) == v for k, v in args.items())
        assert s.initialize_parameters()["global"]["0000"].tolist() == [3.0, 3.0]
    with pytest.raises(StrategyError, match="cannot build strategy 'flwr:FedTrimmedAvg'"):
        load_flower_strategy("flwr:FedTrimmedAvg", {"beta": 0.9})  # at start-up
    with pytest.raises(StrategyError, match=r"unknown Flower strategy 'FedNope'.*FedProx"):
        load_flower_strategy("flwr:FedNope")
    with pytest.raises(StrategyError, match="no argument proximal_nu"):
        load_flower_strategy("flwr:FedProx", {"proximal_nu": 0.1})
    with pytest.raises(StrategyError, match="proximal_mu must be float"):
        load_flower_strategy("flwr:FedProx", {"proximal_mu": "x"})


def test_fit_config_must_be_scalars_at_start_up() -> None:
    assert load_flower_strategy("flwr:FedAvg", fit_config={"lr": 0.1}).fit_config == {"lr": 0.1}
    with pytest.raises(FlowerError, match="--fit-config value 'lr' is a list"):
        load_flower_strategy("flwr:FedAvg", fit_config={"lr": [0.1]})


def test_on_error_is_an_argument_of_the_adapter_and_the_cli_tells_flower_apps(app_module):
    assert load_flower_strategy("flwr:FedAvg", {"on_error": "stop"}).on_error == "stop"
    with pytest.raises(StrategyError, match="on_error must be one of continue, stop"):
        load_flower_strategy("flwr:FedAvg", {"on_error": "later"})
    from kcfed.client.cli import is_flower_target

    assert is_flower_target(app_module.client_fn) and is_flower_target(app_module.app)
    assert not is_flower_target(app_module.LinReg) and not is_flower_target(lambda data_dir: 0)


def test_a_flower_strategy_says_at_start_up_that_it_does_not_stream(caplog) -> None:
    with caplog.at_level("INFO", logger="kcfed.flower.server"):
        s = load_flower_strategy("flwr:FedMedian")
    assert s.streaming is False
    assert "no streaming" in caplog.text and "flwr:FedMedian" in caplog.text


def test_a_user_object_spec_is_used_as_it_is(app_module, tmp_path) -> None:
    (tmp_path / "flowerserver.py").write_text(
        "from flwr.server.strategy import FedTrimmedAvg\nstrategy = FedTrimmedAvg(beta=0.1)\n")
    s = load_flower_strategy("flwr:flowerserver:strategy")
    assert type(s.flwr).__name__ == "FedTrimmedAvg" and s.flwr.beta == 0.1
    with pytest.raises(StrategyError, match="takes no --strategy-arg"):
        load_flower_strategy("flwr:flowerserver:strategy", {"beta": 0.2})


# ------------------------------------------------------------- equality with Flower's own loop

@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_kcfed_engine_equals_flowers_own_loop(app_module: Any, name: str) -> None:
    want = flower_run(app_module, name)
    got = final(kcfed_memory_run(app_module, load_flower_strategy(f"flwr:{name}",
                                                                  STRATEGIES[name])))
    assert_same(got, want)
    # and the rounds did something: the model moved from its zeros
    assert np.abs(want[0]).max() > 0.05


def test_a_client_app_equals_its_client_fn(app_module: Any) -> None:
    want = flower_run(app_module, "FedProx")
    got = final(kcfed_memory_run(app_module, load_flower_strategy("flwr:FedProx",
                                                                  STRATEGIES["FedProx"]),
                                 target=app_module.app))
    assert_same(got, want)


def test_a_flower_strategy_raising_in_aggregate_fit_is_a_failed_round(app_module) -> None:
    class Boom(flwr.server.strategy.FedAvg):
        def aggregate_fit(self, server_round, results, failures):
            if server_round == 2:
                raise ValueError("aggregation exploded")
            return super().aggregate_fit(server_round, results, failures)

    records: list[dict] = []
    models = kcfed_memory_run(app_module, FlowerStrategy(Boom(), name="flwr:Boom"), rounds=3,
                              records=records)
    rounds = [r for r in records if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3]  # the server went on
    assert "aggregation exploded" in rounds[1]["fit"]["flower_error"]
    assert "flower_error" not in rounds[0]["fit"] and "flower_error" not in rounds[2]["fit"]
    assert np.abs(final(models)[0]).max() > 0
    with pytest.raises(StrategyError, match=r"flwr:Boom\.aggregate_fit failed in round 2: "
                                            r"aggregation exploded"):
        kcfed_memory_run(app_module, FlowerStrategy(Boom(), name="flwr:Boom", on_error="stop"),
                         rounds=3)


def test_fit_ins_reach_the_client_as_flower_sent_them(app_module) -> None:
    seen: list[dict] = []

    class Spy(app_module.LinReg):
        def fit(self, parameters, config):
            seen.append(dict(config))
            return super().fit(parameters, config)

    client = FlowerClient(Spy(0), flower_context("c0", None, {}))
    ins = FitIns(ndarrays_to_parameters([np.ones(5), np.ones(1)]),
                 {"blob": b"\x01", "proximal_mu": 0.5})
    wire = to_scalars(ins.config)
    new, n, metrics = client.fit({"0000": np.ones(5), "0001": np.ones(1)}, wire)
    assert seen == [{"blob": b"\x01", "proximal_mu": 0.5}]
    assert sorted(new) == ["0000", "0001"] and n == 20 and "train_loss" in metrics


def test_the_strategies_compared_give_different_models(app_module: Any) -> None:
    """The equality above is no accident of the app: each strategy ends somewhere else."""
    ends = {name: np.concatenate(flower_run(app_module, name)) for name in STRATEGIES}
    names = sorted(ends)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.abs(ends[a] - ends[b]).max() > 1e-6, (a, b)


def test_the_builtins_list_is_flowers() -> None:
    """Every server-side legacy strategy of flwr 1.42 is in BUILTINS (the client-side DP ones,
    the XGBoost and Android ones and the deprecated DPFedAvg ones need their own clients)."""
    others = {"Strategy", "FedOpt", "FedAvgAndroid", "FedXgbBagging", "FedXgbCyclic",
              "FedXgbNnAvg", "DPFedAvgAdaptive", "DPFedAvgFixed",
              "DifferentialPrivacyClientSideAdaptiveClipping",
              "DifferentialPrivacyClientSideFixedClipping"}
    assert set(flwr.server.strategy.__all__) - others == set(BUILTINS)


@pytest.mark.parametrize("name", BUILTINS)
def test_every_builtin_strategy_equals_flowers_own_loop(app_module: Any, name: str) -> None:
    want = flower_object_run(app_module, app_module.make_strategy(name))
    got = final(kcfed_memory_run(app_module, FlowerStrategy(app_module.make_strategy(name),
                                                            name=f"flwr:{name}")))
    assert_same(got, want)
    assert np.abs(want[0]).max() > 1e-3  # the model moved from its zeros


# ---------------------------------------------------------- over zenoh, one process per client

def zenoh_run(fed: Any, spec: str, args: list[str], app: str = "flowerapp:client_fn",
              rounds: int = ROUNDS) -> list[np.ndarray]:
    """``kcfed-server --strategy spec`` and one ``kcfed-client --app app`` per partition."""
    state = fed.workdir / "state"
    extra = [x for a in args for x in ("--strategy-arg", a)]
    fed.start_server(strategy=spec, rounds=rounds, min_clients=CLIENTS, state=state,
                     round_timeout=60, join_timeout=60, extra=extra)
    for pid in range(CLIENTS):
        fed.start_client(f"c{pid}", app=app, extra=["--app-arg", f"partition-id={pid}"])
    fed.wait_server(timeout=180)
    assert all(code == 0 for code in fed.wait_clients(timeout=60).values())
    with np.load(state / "global_model.npz") as z:
        return [z[k] for k in sorted(z.files) if k.startswith("global/")]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "app"), [
    ("FedAvg", "flowerapp:client_fn"),
    ("FedProx", "flowerapp:app"),  # a ClientApp
    ("FedAdam", "flowerapp:client_fn"),
    ("FedMedian", "flowerapp:client_fn"),
])
def test_over_zenoh_a_flwr_builtin_equals_flowers_own_loop(fed, app_module, name, app) -> None:
    args = [f"{k}={v}" for k, v in STRATEGIES[name].items()]
    got = zenoh_run(fed, f"flwr:{name}", args, app)
    assert_same(got, flower_run(app_module, name))
    assert "no streaming" in fed.server.output()


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in BUILTINS
                                  if n not in ("FedAvg", "FedProx", "FedAdam", "FedMedian")])
def test_over_zenoh_every_builtin_equals_flowers_own_loop(fed, app_module, name) -> None:
    got = zenoh_run(fed, "flwr:flowerapp:make_strategy", [f"name={name}"])
    assert_same(got, flower_object_run(app_module, app_module.make_strategy(name)))


@pytest.mark.slow
def test_over_zenoh_a_client_with_wrong_types_is_one_flower_line_and_a_failure(fed, app_module):
    state = fed.workdir / "state"
    fed.start_server(strategy="flwr:FedAvg", rounds=2, min_clients=CLIENTS, state=state,
                     round_timeout=60, join_timeout=60)
    for pid in range(CLIENTS):
        fed.start_client(f"c{pid}", app="flowerapp:wrong_fn" if pid == 0 else
                         "flowerapp:client_fn", extra=["--app-arg", f"partition-id={pid}"])
    fed.wait_server(timeout=120)
    fed.wait_clients(timeout=60)
    out = fed.procs["c0"].output()
    assert "NumPyClient.fit did not return a tuple with 3 elements" in out
    assert "Traceback" not in out
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["fit"]["num_results"] for r in rounds] == [2, 2]
    assert all(sum(r["failures"].values()) == 1 for r in rounds)


@pytest.mark.parametrize(("args", "message"), [
    (["--strategy", "flwr:FedNope"], "error: unknown Flower strategy 'FedNope'"),
    (["--strategy", "flwr:FedProx"], "missing a required argument: 'proximal_mu'"),
    (["--strategy", "flwr:FedProx", "--strategy-arg", "proximal_mu=x"],
     "error: strategy 'flwr:FedProx': argument proximal_mu must be float, got 'x'"),
    (["--strategy", "flwr:FedAvg", "--share", "conv"], "error: --share applies to kcfed's"),
])
def test_a_bad_flwr_strategy_is_a_one_line_error_before_any_network(tmp_path, args, message):
    import subprocess

    out = subprocess.run([sys.executable, "-m", "kcfed.server.cli", *args, "--no-progress"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode != 0
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


# ----------------------------------------- a Flower app as `flwr new` lays it out: ServerApp too

PYPROJECT = textwrap.dedent('''
    [project]
    name = "linapp"
    version = "1.0.0"

    [tool.flwr.app]
    publisher = "kcfed-tests"

    [tool.flwr.app.components]
    serverapp = "linapp_server:app"
    clientapp = "linapp_client:app"

    [tool.flwr.app.config]
    num-server-rounds = 3
    proximal-mu = 0.05
    fraction-fit = 1.0
    train.local-steps = 3
''')

LINAPP_CLIENT = textwrap.dedent('''
    from flwr.client import ClientApp
    from flowerapp import LinReg


    def client_fn(context):
        assert context.run_config["train.local-steps"] == 3
        return LinReg(int(context.node_config["partition-id"])).to_client()


    app = ClientApp(client_fn=client_fn)
''')

LINAPP_SERVER = textwrap.dedent('''
    from flwr.server import ServerApp, ServerAppComponents, ServerConfig
    from flwr.server.strategy import FedProx


    def server_fn(context):
        cfg = context.run_config
        strategy = FedProx(proximal_mu=cfg["proximal-mu"], fraction_fit=cfg["fraction-fit"],
                           min_available_clients=3)
        return ServerAppComponents(strategy=strategy,
                                   config=ServerConfig(num_rounds=cfg["num-server-rounds"]))


    app = ServerApp(server_fn=server_fn)
''')


@pytest.fixture
def linapp(app_module: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A Flower app folder (pyproject.toml, a ClientApp, a ServerApp), the current directory."""
    (tmp_path / "pyproject.toml").write_text(PYPROJECT)
    (tmp_path / "linapp_client.py").write_text(LINAPP_CLIENT)
    (tmp_path / "linapp_server.py").write_text(LINAPP_SERVER)
    for m in ("linapp_client", "linapp_server"):
        sys.modules.pop(m, None)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _linapp_flower_run(proximal_mu: float) -> list[np.ndarray]:
    """The app under Flower's own loop, its ServerApp's strategy and rounds."""
    server = importlib.import_module("linapp_server")
    client = importlib.import_module("linapp_client")
    from kcfed.flower.client import flower_run_config

    run_config = flower_run_config({"proximal-mu": proximal_mu})
    comps = server.server_fn(Context(run_id=0, node_id=0, node_config={}, state=RecordDict(),
                                     run_config=run_config))
    manager = SimpleClientManager()
    for pid in range(CLIENTS):
        ctx = Context(run_id=0, node_id=pid + 1, node_config={"partition-id": pid},
                      state=RecordDict(), run_config=run_config)
        manager.register(InProcessProxy(f"c{pid}", client.client_fn(ctx)))
    flower = Server(client_manager=manager, strategy=comps.strategy)
    flower.fit(num_rounds=comps.config.num_rounds, timeout=None)
    return parameters_to_ndarrays(flower.parameters)


def test_run_config_is_the_apps_pyproject_config_flattened(linapp: Path) -> None:
    ctx = flower_context("c0", None, {"partition-id": 1, "proximal-mu": 0.2})
    assert ctx.run_config == {"num-server-rounds": 3, "proximal-mu": 0.2, "fraction-fit": 1.0,
                              "train.local-steps": 3}
    assert ctx.node_config == {"partition-id": 1, "proximal-mu": 0.2}
    assert flower_context("c0", None, {}, project_dir=linapp / "nowhere").run_config == {}


def test_a_server_app_gives_its_strategy_with_run_config_overrides(linapp: Path, caplog) -> None:
    with caplog.at_level("INFO", logger="kcfed.flower.server"):
        s = load_flower_strategy("flwr:linapp_server:app", {"proximal-mu": 0.2})
    assert type(s.flwr).__name__ == "FedProx" and s.flwr.proximal_mu == 0.2
    assert "ServerConfig(num_rounds=3) is not used" in caplog.text
    with pytest.raises(StrategyError, match="proximal_mu is not in the app's run config"):
        load_flower_strategy("flwr:linapp_server:app", {"proximal_mu": 0.2})
    assert load_flower_strategy("flwr:linapp_server:server_fn").flwr.proximal_mu == 0.05


def test_a_flower_app_folder_over_kcfed_equals_flowers_own_loop(linapp, app_module) -> None:
    want = _linapp_flower_run(0.2)
    client_app = importlib.import_module("linapp_client").app
    got = final(kcfed_memory_run(
        app_module, load_flower_strategy("flwr:linapp_server:app", {"proximal-mu": 0.2}),
        rounds=3, target=client_app))
    assert_same(got, want)


@pytest.mark.slow
def test_over_zenoh_a_flower_app_folder_equals_flowers_own_loop(fed, linapp, app_module):
    got = zenoh_run(fed, "flwr:linapp_server:app", ["proximal-mu=0.2"], "linapp_client:app",
                    rounds=3)
    assert_same(got, _linapp_flower_run(0.2))


def _memory(app_module: Any) -> MemoryTransport:
    t = MemoryTransport()
    for pid in range(CLIENTS):
        client = build_flower_client(app_module.client_fn, f"c{pid}", None, {"partition-id": pid})
        t.add_client(f"c{pid}", lambda task, c=client, cid=f"c{pid}": handle_task(c, task, cid))
    return t


def _engine(strategy: FlowerStrategy, t: MemoryTransport, rounds: int, state: Path | None,
            records: list | None = None) -> RoundEngine:
    from kcfed.server import ServerState

    return RoundEngine(strategy, t, num_rounds=rounds, min_clients=CLIENTS, round_timeout=10,
                       join_timeout=10, state=None if state is None else ServerState(state),
                       on_record=None if records is None else records.append)


def test_flower_metrics_are_the_rounds_metrics(app_module, tmp_path) -> None:
    def mean_loss(fit_metrics):
        n = sum(k for k, _ in fit_metrics)
        return {"train_loss": sum(k * m["train_loss"] for k, m in fit_metrics) / n}

    records: list[dict] = []
    strategy = FlowerStrategy(flwr.server.strategy.FedAvg(fit_metrics_aggregation_fn=mean_loss))
    _engine(strategy, _memory(app_module), 2, tmp_path / "st", records).run()
    rounds = [r for r in records if r["event"] == "round"]
    assert all(r["fit"]["train_loss"] > 0 and r["evaluate"]["loss"] > 0 for r in rounds)
    assert [r["fit"]["num_results"] for r in rounds] == [CLIENTS, CLIENTS]
    logged = [r for r in read_metrics(tmp_path / "st") if r["event"] == "round"]
    assert [r["fit"]["train_loss"] for r in logged] == [r["fit"]["train_loss"] for r in rounds]


RESUMED = {
    "flwr:FedAdam": {"eta": 0.05, "eta_l": 0.05},  # built on the first parameters: m_t, v_t
    "flwr:FedAvgM": {"server_momentum": 0.9},  # momentum_vector
    "flwr:flowerapp:make_dp_adaptive": {},  # a wrapper: clipping_norm and the inner FedAvg
}


@pytest.mark.parametrize("spec", sorted(RESUMED))
def test_a_resumed_flower_run_equals_an_uninterrupted_one(app_module, tmp_path, spec) -> None:
    def run(rounds: int, state: Path | None) -> FlowerStrategy:
        strategy = load_flower_strategy(spec, RESUMED[spec])
        _engine(strategy, _memory(app_module), rounds, state).run()
        return strategy

    whole = run(4, None)
    assert run(2, tmp_path / "st").state_dict()["state"]  # the strategy had state to save
    resumed = run(4, tmp_path / "st")
    assert_same(resumed.parameters, whole.parameters)  # (Flower samples in a random order)
    two = run(2, None)
    assert np.abs(np.concatenate(two.parameters)
                  - np.concatenate(whole.parameters)).max() > 1e-6  # rounds 3, 4 moved it


def test_a_resume_with_another_flower_strategy_or_arguments_is_refused(app_module, tmp_path):
    _engine(load_flower_strategy("flwr:FedAvgM", {"server_momentum": 0.9}), _memory(app_module),
            1, tmp_path / "st").run()
    with pytest.raises(StrategyError, match=r"written by flwr:FedAvgM .* not flwr:FedAdam"):
        _engine(load_flower_strategy("flwr:FedAdam"), _memory(app_module), 2,
                tmp_path / "st").run()
    with pytest.raises(StrategyError, match=r"with \{'server_momentum': 0\.9\}, not "
                                            r"flwr:FedAvgM with \{'server_momentum': 0\.5\}"):
        _engine(load_flower_strategy("flwr:FedAvgM", {"server_momentum": 0.5}),
                _memory(app_module), 2, tmp_path / "st").run()


@pytest.mark.slow
def test_over_zenoh_a_fleet_of_flower_clients_equals_flowers_own_loop(fed, app_module):
    """One kcfed-client --data p0 --data p1 --data p2: a parent forks one Flower client each."""
    folders = []
    for pid in range(CLIENTS):
        folders.append(fed.workdir / f"p{pid}")
        folders[-1].mkdir()
    state = fed.workdir / "state"
    fed.start_server(strategy="flwr:FedProx", rounds=ROUNDS, min_clients=CLIENTS, state=state,
                     round_timeout=60, join_timeout=60,
                     extra=["--strategy-arg", "proximal_mu=0.1"])
    fed.start_fleet(folders, ids=[f"c{pid}" for pid in range(CLIENTS)],
                    extra=["--app", "flowerapp:folder_fn"])
    fed.wait_server(timeout=180)
    assert all(code == 0 for code in fed.wait_clients(timeout=60).values())
    with np.load(state / "global_model.npz") as z:
        got = [z[k] for k in sorted(z.files) if k.startswith("global/")]
    assert_same(got, flower_run(app_module, "FedProx"))
