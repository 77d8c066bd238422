"""A Flower strategy (``flwr.server.strategy.Strategy``) as a kcfed strategy.

``kcfed-server --strategy flwr:FedProx --strategy-arg proximal_mu=0.1`` builds one of Flower's
built-ins, ``--strategy flwr:mymod:strategy`` imports a user's (an object, a class or a
factory), and ``--strategy flwr:myapp.server_app:app`` takes the strategy of a Flower
``ServerApp(server_fn=...)`` (or of a ``server_fn(context)``), whose ``run_config`` is the
app's ``pyproject.toml`` config with ``--strategy-arg`` overriding its keys.
:func:`load_flower_strategy` does all of these and checks the arguments first.
:class:`FlowerStrategy` then runs the Flower strategy's hooks as kcfed's engine calls its own:

- ``configure_fit``/``configure_evaluate`` get a :class:`KcfedClientManager` holding a
  :class:`KcfedClientProxy` per connected client; it never blocks (kcfed's engine has already
  waited for ``--min-clients``) and samples as Flower's ``SimpleClientManager`` does.
- Fit replies are deltas on the wire: ``aggregate_fit`` gets each client's ``FitRes`` with
  ``parameters = sent + delta``, and failures as exceptions, as in Flower.
- A Flower strategy takes every result of a round at once, so it cannot stream: the server
  holds one model per replying client. That is said once, at start-up.
- The Flower strategy's metrics (its ``fit_metrics_aggregation_fn``'s, ``aggregate_evaluate``'s
  loss) are the round's metrics, in ``metrics.jsonl``. Its own state (FedAdam's moments, ...)
  is checkpointed with the global model (:mod:`kcfed.flower.state`), so a run resumes where it
  stopped; a resume with another Flower strategy or other arguments is refused.
- A Flower strategy that raises in ``aggregate_fit`` or ``aggregate_evaluate`` makes a failed
  round: its message is logged and recorded (``flower_error`` in the round's metrics) and the
  global model stays as it was; with ``on_error="stop"`` the server stops with that message.
"""

from __future__ import annotations

import importlib
import inspect
import json
import logging
import os
import random
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from flwr.common import (
    Code,
    Context,
    EvaluateRes,
    FitRes,
    Parameters,
    RecordDict,
    Status,
    ndarrays_to_parameters,
    parameters_to_ndarrays,
)
from flwr.server import ServerApp, ServerAppComponents
from flwr.server.client_manager import ClientManager
from flwr.server.client_proxy import ClientProxy
from flwr.server.criterion import Criterion
from flwr.server.strategy import Strategy as FlwrStrategy

from kcfed.errors import StrategyError
from kcfed.flower.client import flower_run_config, node_id_of
from kcfed.flower.convert import from_named, from_scalars, one_line, to_named, to_scalars
from kcfed.flower.state import capture, restore
from kcfed.server.strategy import check_strategy_args
from kcfed.server.strategy.base import (
    Arrays,
    ClientRes,
    Failure,
    Metrics,
    Strategy,
    TaskIns,
)

log = logging.getLogger(__name__)

MODEL = "global"
"""The one model a Flower strategy federates, by kcfed's name."""

ON_ERROR = ("continue", "stop")

__all__ = [
    "MODEL",
    "FlowerStrategy",
    "KcfedClientManager",
    "KcfedClientProxy",
    "load_flower_strategy",
]


class KcfedClientProxy(ClientProxy):
    """A connected kcfed client as Flower's strategies see it (``cid`` is the kcfed client id).

    Flower's legacy strategies only pass proxies around; kcfed's engine sends the tasks, so
    calling one directly is an error."""

    def __init__(self, cid: str) -> None:
        super().__init__(cid)
        self.node_id = node_id_of(cid)

    def _direct(self, *_: Any, **__: Any) -> Any:
        raise RuntimeError("kcfed's engine sends the tasks: a strategy cannot call a client")

    get_properties = get_parameters = fit = evaluate = reconnect = _direct


class KcfedClientManager(ClientManager):
    """The clients kcfed's engine says are connected now; it never blocks."""

    def __init__(self) -> None:
        self.clients: dict[str, ClientProxy] = {}
        self._proxies: dict[str, ClientProxy] = {}

    def set_clients(self, cids: Sequence[str]) -> None:
        """The connected clients of this phase (a proxy is kept per id across rounds)."""
        self.clients = {cid: self.proxy(cid) for cid in sorted(cids)}

    def proxy(self, cid: str) -> ClientProxy:
        """The proxy of client ``cid`` (the same object every round)."""
        return self._proxies.setdefault(cid, KcfedClientProxy(cid))

    def num_available(self) -> int:
        return len(self.clients)

    def register(self, client: ClientProxy) -> bool:
        if client.cid in self.clients:
            return False
        self.clients[client.cid] = client
        return True

    def unregister(self, client: ClientProxy) -> None:
        self.clients.pop(client.cid, None)

    def all(self) -> dict[str, ClientProxy]:
        return self.clients

    def wait_for(self, num_clients: int, timeout: int = 0) -> bool:
        return len(self.clients) >= num_clients

    def sample(
        self,
        num_clients: int,
        min_num_clients: int | None = None,
        criterion: Criterion | None = None,
    ) -> list[ClientProxy]:
        """As ``SimpleClientManager.sample``, without waiting: too few clients is no client."""
        cids = [c for c in self.clients
                if criterion is None or criterion.select(self.clients[c])]
        if len(self.clients) < (num_clients if min_num_clients is None else min_num_clients) \
                or num_clients > len(cids):
            log.info("Flower strategy asked for %d clients, %d available", num_clients, len(cids))
            return []
        return [self.clients[c] for c in random.sample(cids, num_clients)]


def _as_exceptions(failures: Sequence[Failure]) -> list[BaseException]:
    """kcfed's failures as Flower's strategies get them: exceptions."""
    return [RuntimeError(f"client {f.client_id}: {f.reason} {f.detail}".strip())
            for f in failures]


def _metrics(values: Mapping[str, Any], what: str) -> Metrics:
    try:
        return to_scalars(values, what)
    except StrategyError:
        raise
    except Exception as exc:
        raise StrategyError(one_line(exc)) from exc


class FlowerStrategy(Strategy):
    """Runs a ``flwr.server.strategy.Strategy`` in kcfed's engine (see the module's doc).

    Args:
        strategy: the Flower strategy; or ``None`` with ``factory``: a class (or function)
            taking ``initial_parameters``, built with ``kwargs`` when they are known (from the
            first client, as Flower's server asks one).
        name: how logs and records name it (``flwr:FedProx``).
        args: the arguments it was built with, as given (a resume must give the same).
        fit_config: extra config sent with every fit (kcfed's ``--fit-config``).
        on_error: ``continue`` (a failed round, the model unchanged) or ``stop`` when the Flower
            strategy raises in an aggregation.
    """

    streaming = False

    def __init__(
        self,
        strategy: FlwrStrategy | None = None,
        *,
        factory: Callable[..., FlwrStrategy] | None = None,
        kwargs: Mapping[str, Any] | None = None,
        name: str = "",
        args: Mapping[str, Any] | None = None,
        fit_config: Mapping[str, Any] | None = None,
        on_error: str = "continue",
    ) -> None:
        if (strategy is None) == (factory is None):
            raise StrategyError("give a Flower strategy, or a factory that needs its parameters")
        if on_error not in ON_ERROR:
            raise StrategyError(f"on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}")
        self.flwr = strategy
        self._factory = factory
        self._kwargs = dict(kwargs or {})
        self.name = name or f"flwr:{type(strategy or factory).__name__}"
        self.args = json.loads(json.dumps(dict(args or {}), sort_keys=True, default=repr))
        self.fit_config = to_scalars(fit_config or {}, "--fit-config")
        self.on_error = on_error
        self.manager = KcfedClientManager()
        self.parameters: list[np.ndarray] | None = None
        self._sent: dict[str, list[np.ndarray]] = {}
        self._initialised = False
        log.info("%s: a Flower strategy aggregates all of a round's results at once, so the"
                 " server holds one model per replying client (no streaming)", self.name)

    # -- parameters ----------------------------------------------------------------------------
    def _strategy(self) -> FlwrStrategy:
        if self.flwr is None:
            assert self._factory is not None and self.parameters is not None
            self.flwr = self._factory(**self._kwargs,
                                      initial_parameters=ndarrays_to_parameters(self.parameters))
            self._initialised = True
            self.flwr.initialize_parameters(self.manager)  # as Flower's server: FedAvg drops them
        return self.flwr

    def _params(self) -> Parameters:
        assert self.parameters is not None, "parameters not initialised"
        return ndarrays_to_parameters(self.parameters)

    def initialize_parameters(self) -> dict[str, Arrays] | None:
        if not self._initialised and self.flwr is not None:
            self._initialised = True
            got = self.flwr.initialize_parameters(self.manager)
            if got is not None:
                self.parameters = parameters_to_ndarrays(got)
        return None if self.parameters is None else {MODEL: to_named(self.parameters)}

    def set_initial_parameters(self, parameters: Arrays) -> None:
        self.parameters = [np.array(a) for a in from_named(parameters)]
        self._strategy()

    def global_models(self) -> dict[str, Arrays]:
        return {} if self.parameters is None else {MODEL: to_named(self.parameters)}

    def state_dict(self) -> dict[str, Any]:
        """The Flower strategy's own state (:mod:`kcfed.flower.state`), with its spec and
        arguments, so that a resume continues the same strategy."""
        return {"flower": self.name, "args": self.args,
                "state": None if self.flwr is None else capture(self.flwr)}

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        if "flower" not in state or "state" not in state:
            raise StrategyError(f"{self.name}: the state folder was not written by a Flower"
                                " strategy; give another --state or start it afresh with --reset")
        if (state["flower"], state.get("args")) != (self.name, self.args):
            raise StrategyError(
                f"the state folder was written by {state['flower']} with {state.get('args')},"
                f" not {self.name} with {self.args}; give another --state or start it afresh"
                " with --reset"
            )
        if MODEL in models:
            self.parameters = [np.array(a) for a in from_named(models[MODEL])]
        self._initialised = True
        if state["state"] is not None and self.parameters is not None:
            restore(self._strategy(), state["state"])

    # -- rounds --------------------------------------------------------------------------------
    def _tasks(self, op: str, pairs: Sequence[tuple[ClientProxy, Any]],
               extra: Mapping[str, Any]) -> list[TaskIns]:
        """One kcfed task per distinct Flower instruction (FedAvg's is one for all clients)."""
        groups: dict[int, tuple[Any, list[str]]] = {}
        for proxy, ins in pairs:
            groups.setdefault(id(ins), (ins, []))[1].append(proxy.cid)
        tasks = []
        for ins, cids in groups.values():
            arrays = parameters_to_ndarrays(ins.parameters)
            if op == "fit":
                for cid in cids:
                    self._sent[cid] = arrays
            config = {**extra, **to_scalars(ins.config)}
            tasks.append(TaskIns(op, tuple(cids), {MODEL: to_named(arrays)}, config))  # type: ignore[arg-type]
        return tasks

    def configure_fit(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        self.manager.set_clients(clients)
        self._sent = {}
        pairs = self._strategy().configure_fit(server_round, self._params(), self.manager)
        return self._tasks("fit", pairs, {**self.fit_config, "server_round": server_round})

    def _aggregate(self, server_round: int, where: str, results: list[Any],
                   failures: Sequence[Failure], metrics: Metrics) -> tuple[Any, Any] | None:
        """Call the Flower strategy's ``aggregate_fit`` or ``aggregate_evaluate``; if it raises,
        the round has failed (``None``, its message in ``metrics``) or the run stops."""
        hook = getattr(self._strategy(), where)
        try:
            got: tuple[Any, Any] = hook(server_round, results, _as_exceptions(failures))
            return got
        except Exception as exc:
            message = f"{self.name}.{where} failed in round {server_round}: {one_line(exc)}"
            if self.on_error == "stop":
                raise StrategyError(message) from exc
            log.error("%s; the global model stays as it was", message)
            metrics["flower_error"] = message
            return None

    def aggregate_fit(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        fit_results: list[tuple[ClientProxy, FitRes]] = []
        for r in results:
            sent = self._sent.get(r.client_id)
            if sent is None or r.model != MODEL:
                continue
            delta = from_named(r.arrays)
            new = [np.add(s, d, dtype=s.dtype) for s, d in zip(sent, delta, strict=True)]
            fit_results.append((
                self.manager.proxy(r.client_id),
                FitRes(Status(Code.OK, "Success"), ndarrays_to_parameters(new), r.num_examples,
                       from_scalars(r.metrics)),
            ))
        self._sent = {}
        metrics: Metrics = {"num_results": len(fit_results), "num_failures": len(failures)}
        got = self._aggregate(server_round, "aggregate_fit", fit_results, failures, metrics)
        if got is None:
            return metrics
        params, flwr_metrics = got
        if params is not None:
            self.parameters = parameters_to_ndarrays(params)
        return {**_metrics(flwr_metrics or {}, "fit metric"), **metrics}

    def configure_evaluate(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        self.manager.set_clients(clients)
        pairs = self._strategy().configure_evaluate(server_round, self._params(), self.manager)
        return self._tasks("evaluate", pairs, {"server_round": server_round})

    def aggregate_evaluate(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        eval_results: list[tuple[ClientProxy, EvaluateRes]] = [
            (self.manager.proxy(r.client_id),
             EvaluateRes(Status(Code.OK, "Success"), float(r.loss or 0.0), r.num_examples,
                         from_scalars(r.metrics)))
            for r in results
        ]
        metrics: Metrics = {}
        got = self._aggregate(server_round, "aggregate_evaluate", eval_results, failures,
                              metrics)
        if got is None:
            return metrics
        loss, flwr_metrics = got
        if loss is not None:
            metrics["loss"] = float(loss)
        return {**_metrics(flwr_metrics or {}, "evaluate metric"), **metrics}

    def evaluate(self, server_round: int) -> Metrics | None:
        if self.parameters is None:
            return None
        got = self._strategy().evaluate(server_round, self._params())
        if got is None:
            return None
        loss, flwr_metrics = got
        return {**_metrics(flwr_metrics or {}, "evaluate metric"), "loss": float(loss)}


def _takes_parameters(factory: Callable[..., Any]) -> bool:
    """Whether ``factory`` takes ``initial_parameters`` (Flower's strategy classes do)."""
    try:
        return "initial_parameters" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False


def _takes_context(obj: Any) -> bool:
    """Whether ``obj`` is a ``server_fn(context)`` (a function whose one parameter is it)."""
    if isinstance(obj, type) or not callable(obj):
        return False
    try:
        return list(inspect.signature(obj).parameters) == ["context"]
    except (TypeError, ValueError):
        return False


def _from_server_fn(spec: str, obj: Any, args: Mapping[str, Any]) -> FlwrStrategy:
    """The strategy of a ``ServerApp(server_fn=...)`` or of a ``server_fn(context)``: called
    with a ``Context`` whose ``run_config`` is the app's ``pyproject.toml`` config, ``args``
    overriding its keys (as ``flwr run --run-config``)."""
    server_fn = getattr(obj, "_server_fn", None) if isinstance(obj, ServerApp) else obj
    if server_fn is None:
        raise StrategyError(f"strategy {spec!r}: this ServerApp uses @app.main (Flower's Message"
                            " API); kcfed runs ServerApp(server_fn=...) and its strategy")
    run_config = flower_run_config(args)
    unknown = sorted(set(args) - set(run_config))
    if unknown:
        known = ", ".join(sorted(run_config)) or "none (no [tool.flwr.app.config] here)"
        raise StrategyError(f"strategy {spec!r}: --strategy-arg {', '.join(unknown)} is not in"
                            f" the app's run config; its keys: {known}")
    context = Context(run_id=0, node_id=0, node_config={}, state=RecordDict(),
                      run_config=run_config)
    try:
        made = server_fn(context)
    except Exception as exc:
        raise StrategyError(f"strategy {spec!r}: server_fn failed: {one_line(exc)}") from exc
    strategy = made.strategy if isinstance(made, ServerAppComponents) else made
    if not isinstance(strategy, FlwrStrategy):
        raise StrategyError(f"strategy {spec!r}: server_fn gave a {type(strategy).__name__},"
                            " not a flwr.server.strategy.Strategy")
    config = getattr(made, "config", None)
    if config is not None:
        log.info("%s: its ServerConfig(num_rounds=%s) is not used; kcfed-server --rounds and"
                 " --round-timeout set the rounds", spec, config.num_rounds)
    return strategy


def load_flower_strategy(
    spec: str, args: Mapping[str, Any] | None = None, *, fit_config: Mapping[str, Any] | None = None
) -> FlowerStrategy:
    """``flwr:FedProx`` (a built-in of ``flwr.server.strategy``) or ``flwr:module:obj`` (an
    object, a class or a factory) with keyword ``args``; :class:`StrategyError` on one line."""
    args = dict(args or {})
    on_error = str(args.pop("on_error", "continue"))
    target = spec[len("flwr:"):] if spec.lower().startswith("flwr:") else spec
    module_name, _, attr = target.rpartition(":")
    cwd = os.getcwd()  # a user's module is looked for here first, as for kcfed's own specs
    if module_name and "" not in sys.path and cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name or "flwr.server.strategy")
        obj = getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        if not module_name:
            import flwr.server.strategy as builtins

            known = ", ".join(n for n in builtins.__all__ if n != "Strategy")
            raise StrategyError(f"unknown Flower strategy {attr!r}: flwr.server.strategy has"
                                f" {known}; or give flwr:module:object") from exc
        raise StrategyError(f"strategy {spec!r}: cannot import it ({one_line(exc)})") from exc
    if isinstance(obj, ServerApp) or _takes_context(obj):
        return FlowerStrategy(_from_server_fn(spec, obj, args), name=spec, args=args,
                              fit_config=fit_config, on_error=on_error)
    if isinstance(obj, FlwrStrategy):
        if args:
            raise StrategyError(f"strategy {spec!r} is a built object: it takes no --strategy-arg")
        return FlowerStrategy(obj, name=spec, fit_config=fit_config, on_error=on_error)
    if not callable(obj):
        raise StrategyError(f"strategy {spec!r} is a {type(obj).__name__}, not a Flower strategy")
    # without initial_parameters, a strategy is built on the first client's parameters (what
    # Flower's server would fetch), which FedAdam, FedYogi, FedAdagrad and FedAvgM's momentum
    # need; it is built once now, on none, so that a bad argument is said at start-up
    deferred = _takes_parameters(obj) and "initial_parameters" not in args
    none = {"initial_parameters": Parameters([], "")} if deferred else {}
    checked = dict(check_strategy_args(obj, {**args, **none}, spec))
    try:
        built = obj(**checked)
    except (TypeError, ValueError) as exc:
        raise StrategyError(f"cannot build strategy {spec!r}: {one_line(exc)}") from exc
    if not isinstance(built, FlwrStrategy):
        raise StrategyError(f"strategy {spec!r} built a {type(built).__name__}, not a"
                            " flwr.server.strategy.Strategy")
    if deferred:
        checked.pop("initial_parameters")
        return FlowerStrategy(factory=obj, kwargs=checked, name=spec, args=args,
                              fit_config=fit_config, on_error=on_error)
    return FlowerStrategy(built, name=spec, args=args, fit_config=fit_config, on_error=on_error)
