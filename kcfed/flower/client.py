"""A Flower client (``client_fn``, ``NumPyClient``, ``Client`` or ``ClientApp``) as a kcfed client.

``kcfed-client --app mod:client_fn`` and ``--app mod:app`` land here
(:func:`build_flower_client`). The Flower code runs unmodified: a ``NumPyClient`` is called
through Flower's own ``to_client()`` wrapper, so a wrong return value gets Flower's own error
(on one line), and a ``ClientApp(client_fn=...)`` is called with the legacy messages a SuperNode
would give it.

A ``ClientApp`` written with Flower's Message API (``@app.train``, ``@app.evaluate``,
``@app.query``) gets the messages Flower's ``flwr.serverapp.strategy`` strategies send: a fit is
a ``train`` message whose content is ``"arrays"`` (an ``ArrayRecord`` of the received arrays)
and ``"config"`` (a ``ConfigRecord`` of the task's config with ``server-round``); its reply's
``"arrays"`` are the new values and its ``"metrics"`` (a ``MetricRecord``) hold the example count
under ``num-examples`` and the fit's metrics. An evaluate is an ``evaluate`` message; its reply's
``"metrics"`` hold ``num-examples`` and the loss (:data:`LOSS_KEYS`). kcfed's server takes its
initial model from a client: that is the ``"arrays"`` of the app's ``@app.query()`` reply, sent
on the wire by position (``0000``, ``0001``, ...) as a legacy Flower app's, and each client gives
its app the arrays under the app's own names again. The ``Context`` is the one a ``client_fn``
gets, kept across rounds (its ``state`` as a SuperNode keeps it per node).
"""

from __future__ import annotations

import os
import time
import tomllib
import uuid
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app.message.message import make_message
from flwr.client import Client, ClientApp, NumPyClient
from flwr.common import (
    DEFAULT_TTL,
    Array,
    ArrayRecord,
    Code,
    ConfigRecord,
    Context,
    EvaluateIns,
    EvaluateRes,
    FitIns,
    FitRes,
    GetParametersIns,
    GetParametersRes,
    Message,
    MessageType,
    MessageTypeLegacy,
    Metadata,
    RecordDict,
    ndarrays_to_parameters,
    parameters_to_ndarrays,
)
from flwr.common.config import flatten_dict
from flwr.compat.common.recorddict_compat import (
    evaluateins_to_recorddict,
    fitins_to_recorddict,
    getparametersins_to_recorddict,
    recorddict_to_evaluateres,
    recorddict_to_fitres,
    recorddict_to_getparametersres,
)

from kcfed.flower.convert import (
    FlowerError,
    from_named,
    from_scalars,
    one_line,
    to_named,
    to_scalars,
)

__all__ = [
    "FlowerClient",
    "build_flower_client",
    "flower_context",
    "flower_run_config",
    "node_id_of",
]

Arrays = dict[str, np.ndarray]


def node_id_of(client_id: str) -> int:
    """A stable Flower ``node_id`` for a kcfed client id."""
    return zlib.crc32(client_id.encode()) + 1


def flower_run_config(
    overrides: Mapping[str, Any], project_dir: str | Path | None = None
) -> dict[str, Any]:
    """A Flower app's ``run_config``: ``[tool.flwr.app.config]`` of ``pyproject.toml`` in
    ``project_dir`` (the current directory), flattened as Flower does (``a.b``), with the
    ``overrides`` that name one of its keys (as ``flwr run --run-config`` would); ``{}`` when
    there is no Flower ``pyproject.toml`` there."""
    path = Path(project_dir or os.getcwd()) / "pyproject.toml"
    if not path.is_file():
        return {}
    try:
        with path.open("rb") as f:
            project = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise FlowerError(f"{path}: {one_line(exc)}") from exc
    app = project.get("tool", {}).get("flwr", {}).get("app")
    if not isinstance(app, dict):
        return {}
    config = dict(flatten_dict(app.get("config", {})))
    config.update({k: v for k, v in overrides.items() if k in config})
    return config


def flower_context(
    client_id: str, data: Path | None, app_args: Mapping[str, Any],
    project_dir: str | Path | None = None,
) -> Context:
    """The ``Context`` a ``client_fn`` gets: ``node_config`` holds ``data-path`` (the ``--data``
    folder) and the ``--app-arg`` pairs, as ``flower-supernode --node-config`` gives them;
    ``run_config`` is :func:`flower_run_config` (an ``--app-arg`` naming one of its keys
    overrides it there too)."""
    node_config: dict[str, bool | int | float | str] = {}
    for k, v in app_args.items():
        if not isinstance(v, bool | int | float | str):
            raise FlowerError(f"--app-arg {k}: a Flower node_config value is bool, int, float or"
                              f" str, got {v!r}")
        node_config[k] = v
    if data is not None:
        node_config["data-path"] = str(data)
    return Context(run_id=0, node_id=node_id_of(client_id), node_config=node_config,
                   state=RecordDict(), run_config=flower_run_config(app_args, project_dir))


def _call(what: str, fn: Callable[[], Any]) -> Any:
    """Run one Flower call; Flower's own errors (its ``TypeError`` on a wrong return) become one
    line, as a :class:`FlowerError` the runtime reports to the server without a traceback."""
    try:
        return fn()
    except FlowerError:
        raise
    except TypeError as exc:
        raise FlowerError(f"{what}: {one_line(exc)}") from exc


def _check_status(what: str, res: Any) -> None:
    status = getattr(res, "status", None)
    if status is not None and status.code != Code.OK:
        raise FlowerError(f"{what} returned status {status.code.name}: {status.message}")


class FlowerClient:
    """A kcfed client (``get_parameters``/``fit``/``evaluate`` on named arrays) around a Flower
    ``Client`` (a ``NumPyClient`` is converted with Flower's ``to_client()``) or ``ClientApp``
    (``ClientApp(client_fn=...)`` or one of Flower's Message API)."""

    copy_parameters = False  # the arrays are serialised into Flower's Parameters (a copy)

    def __init__(self, target: Client | NumPyClient | ClientApp, context: Context) -> None:
        self.context = context
        self.app: ClientApp | None = target if isinstance(target, ClientApp) else None
        self.message_api = self.app is not None and getattr(self.app, "_call", None) is None
        self._app_names: list[str] | None = None  # a Message-API app's own array names
        self.client: Client | None = None
        if isinstance(target, NumPyClient):
            self.client = target.to_client()
        elif isinstance(target, Client):
            self.client = target
        elif self.app is None:
            raise FlowerError(
                f"client_fn returned a {type(target).__name__}; Flower expects a Client or a"
                " NumPyClient (return FlowerClient().to_client())"
            )

    # -- a ClientApp gets the legacy messages a SuperNode gives it ----------------------------
    def _message(self, message_type: str, content: RecordDict, config: Mapping[str, Any]) -> Any:
        app = self.app
        assert app is not None
        meta = Metadata(
            run_id=0, message_id=uuid.uuid4().hex, src_node_id=0,
            dst_node_id=self.context.node_id, reply_to_message_id="",
            group_id=str(config.get("server_round", "")), created_at=time.time(),
            ttl=DEFAULT_TTL, message_type=message_type,
        )
        reply = _call(f"ClientApp ({message_type})",
                      lambda: app(make_message(meta, content), self.context))
        if not isinstance(reply, Message):
            raise FlowerError(f"ClientApp returned a {type(reply).__name__}, not a Message")
        if reply.has_error():
            raise FlowerError(f"ClientApp ({message_type}) failed: {reply.error.reason}")
        return reply.content

    # -- a Message-API ClientApp (@app.train/@app.evaluate/@app.query) -----------------------
    def _query_model(self, config: Mapping[str, Any]) -> Arrays:
        """The app's model by its own names, from its ``@app.query()`` (kcfed's server takes the
        initial model from a client; in Flower the ``ServerApp`` gives it)."""
        assert self.app is not None
        if f"{MessageType.QUERY}.default" not in self.app._registered_funcs:
            raise FlowerError(
                "this ClientApp has no @app.query(): kcfed's server takes the initial model from"
                ' a client, so add one returning the model as {"arrays": ArrayRecord(...)}'
            )
        content = self._message(MessageType.QUERY, RecordDict({"config": _config_record(config)}),
                                config)
        arrays = _numpy(_one_record(content, "arrays", content.array_records, "query",
                                    "ArrayRecord"))
        self._app_names = list(arrays)
        return arrays

    def _as_app_names(self, parameters: Arrays) -> tuple[Arrays, dict[str, str]]:
        """The received arrays by the app's own names when they are Flower's positional ones
        (``0000``, ``0001``, ...) and the app's ``@app.query()`` names as many; the renaming."""
        names = list(parameters)
        if names != [f"{i:04d}" for i in range(len(names))]:
            return parameters, {}
        if self._app_names is None and self.app is not None and \
                f"{MessageType.QUERY}.default" in self.app._registered_funcs:
            self._query_model({})
        if self._app_names is None or len(self._app_names) != len(names):
            return parameters, {}
        renamed = dict(zip(self._app_names, names, strict=True))
        return {a: parameters[k] for a, k in renamed.items()}, renamed

    def _content(self, parameters: Arrays, config: Mapping[str, Any]) -> RecordDict:
        return RecordDict({
            "arrays": ArrayRecord({k: Array(np.asarray(v)) for k, v in parameters.items()}),
            "config": _config_record(config),
        })

    def _train(self, parameters: Arrays, config: Mapping[str, Any]) -> tuple[Arrays, int, Any]:
        given, renamed = self._as_app_names(parameters)
        content = self._message(MessageType.TRAIN, self._content(given, config), config)
        got = _numpy(_one_record(content, "arrays", content.array_records, "train",
                                 "ArrayRecord"))
        if set(got) != set(given):
            raise FlowerError(
                f'ClientApp (train) replied with "arrays" named {_names(got)}, it was given'
                f" {_names(given)}"
            )
        for k, old in given.items():
            if got[k].shape != old.shape:
                raise FlowerError(f"ClientApp (train) replied with array {k!r} of shape"
                                  f" {got[k].shape}, it was given {old.shape}")
        n, metrics = _metrics(content, "train")
        return ({renamed.get(k, k): got[k] for k in given}, n,
                to_scalars(metrics, "train metric"))

    def _evaluate(self, parameters: Arrays, config: Mapping[str, Any]
                  ) -> tuple[float, int, Any]:
        given, _ = self._as_app_names(parameters)
        content = self._message(MessageType.EVALUATE, self._content(given, config), config)
        n, metrics = _metrics(content, "evaluate")
        key = next((k for k in LOSS_KEYS if k in metrics), None)
        if key is None:
            raise FlowerError(
                f'ClientApp (evaluate) replied with "metrics" without a loss (one of'
                f" {', '.join(LOSS_KEYS)}); it has {sorted(metrics)}"
            )
        loss = metrics.pop(key)
        return float(loss), n, to_scalars(metrics, "evaluate metric")

    # -- the kcfed client API -----------------------------------------------------------------
    def get_parameters(self, config: Mapping[str, Any]) -> Arrays:
        if self.message_api:
            return to_named(list(self._query_model(config).values()))
        ins = GetParametersIns(config=from_scalars(config))
        res: GetParametersRes
        if self.client is not None:
            client = self.client
            res = _call("get_parameters", lambda: client.get_parameters(ins))
        else:
            content = self._message(MessageTypeLegacy.GET_PARAMETERS,
                                    getparametersins_to_recorddict(ins), config)
            res = recorddict_to_getparametersres(content, keep_input=False)
        _check_status("get_parameters", res)
        return to_named(parameters_to_ndarrays(res.parameters))

    def fit(self, parameters: Arrays, config: Mapping[str, Any]) -> tuple[Arrays, int, Any]:
        if self.message_api:
            return self._train(parameters, config)
        sent = from_named(parameters)
        ins = FitIns(ndarrays_to_parameters(sent), from_scalars(config))
        res: FitRes
        if self.client is not None:
            client = self.client
            res = _call("fit", lambda: client.fit(ins))
        else:
            content = self._message(MessageType.TRAIN, fitins_to_recorddict(ins, keep_input=True),
                                    config)
            res = recorddict_to_fitres(content, keep_input=False)
        _check_status("fit", res)
        new = parameters_to_ndarrays(res.parameters)
        if len(new) != len(sent):
            raise FlowerError(f"fit returned {len(new)} arrays, it was given {len(sent)}")
        return to_named(new), res.num_examples, to_scalars(res.metrics, "fit metric")

    def evaluate(self, parameters: Arrays, config: Mapping[str, Any]) -> tuple[float, int, Any]:
        if self.message_api:
            return self._evaluate(parameters, config)
        ins = EvaluateIns(ndarrays_to_parameters(from_named(parameters)), from_scalars(config))
        res: EvaluateRes
        if self.client is not None:
            client = self.client
            res = _call("evaluate", lambda: client.evaluate(ins))
        else:
            content = self._message(MessageType.EVALUATE, evaluateins_to_recorddict(ins, True),
                                    config)
            res = recorddict_to_evaluateres(content)
        _check_status("evaluate", res)
        return res.loss, res.num_examples, to_scalars(res.metrics, "evaluate metric")


LOSS_KEYS = ("eval_loss", "loss", "eval-loss", "val_loss", "test_loss")
"""The metric of a Message-API app's evaluate reply that is kcfed's loss (the first present)."""

NUM_EXAMPLES = "num-examples"
"""The example count in a Message-API reply's metrics: the weighting key of Flower's strategies."""


def _config_record(config: Mapping[str, Any]) -> ConfigRecord:
    """A task's config as the ``ConfigRecord`` Flower's strategies send (with ``server-round``)."""
    values = from_scalars(config)
    if "server_round" in values:
        values["server-round"] = values["server_round"]
    return ConfigRecord(values)


def _names(arrays: Mapping[str, Any]) -> str:
    names = list(arrays)
    return str(names[:5])[:-1] + (", ...]" if len(names) > 5 else "]")


def _one_record(content: RecordDict, key: str, records: Mapping[str, Any], what: str,
                kind: str) -> Any:
    """The reply's record ``key``, or its only record of that kind (as Flower's strategies
    take it); a one-line error naming what the reply holds otherwise."""
    if key in records:
        return records[key]
    if len(records) == 1:
        return next(iter(records.values()))
    held = ", ".join(f"{k!r} ({type(v).__name__})" for k, v in content.items()) or "nothing"
    raise FlowerError(f'ClientApp ({what}) replied without "{key}" (an {kind}); its content holds'
                      f" {held}")


def _numpy(record: ArrayRecord) -> Arrays:
    return {k: a.numpy() for k, a in record.items()}


def _metrics(content: RecordDict, what: str) -> tuple[int, dict[str, Any]]:
    """A reply's example count (``num-examples``) and its other metrics."""
    metrics = dict(_one_record(content, "metrics", content.metric_records, what, "MetricRecord"))
    n = metrics.pop(NUM_EXAMPLES, None)
    if n is None:
        raise FlowerError(
            f'ClientApp ({what}) replied with "metrics" without "{NUM_EXAMPLES}" (the example'
            f" count Flower's strategies weight by); it has {sorted(metrics)}"
        )
    if isinstance(n, bool) or not isinstance(n, int | float) or n <= 0 or n != int(n):
        raise FlowerError(f'ClientApp ({what}) replied with "{NUM_EXAMPLES}" {n!r}; it is a'
                          " whole number > 0")
    return int(n), metrics


def build_flower_client(
    target: Any, client_id: str, data: Path | None, app_args: Mapping[str, Any]
) -> FlowerClient:
    """A kcfed client from an ``--app`` target that :func:`is_flower_app`: a ``ClientApp`` is
    called as it is, a ``client_fn`` is called with its ``Context`` first."""
    context = flower_context(client_id, data, app_args)
    if isinstance(target, ClientApp | NumPyClient | Client):
        return FlowerClient(target, context)
    made = _call("client_fn", lambda: target(context))
    return FlowerClient(made, context)
