"""The Client API: the shape of Flower's ``NumPyClient``, with arrays named.

A client is any object with three methods::

    class MyClient(NumPyClient):
        def get_parameters(self, config):            # -> dict[str, np.ndarray]
            return {"w": self.w}

        def fit(self, parameters, config):           # -> (dict[str, np.ndarray], int, dict)
            self.w = parameters["w"] + 1.0
            return {"w": self.w}, 10, {"train_loss": 0.5}

        def evaluate(self, parameters, config):      # -> (float, int, dict)
            return 0.5, 10, {"accuracy": 0.9}

Parameters travel by name (a ``state_dict``'s keys). The server may send only some of a model's
arrays (partial sharing, the KCFed paper's Fig. 3): ``fit`` then returns the same names, and the
client keeps the others as its own. Metrics and config values are scalars (``bool``, ``int``,
``float``, ``str``). The runtime (:mod:`kcfed.client.runtime`) checks every return value with
:func:`check_fit_return` and :func:`check_evaluate_return`; a wrong shape raises ``TypeError``
with a correct example, so a mistake shows up in the client, not as a rejected message on the
server.

``evaluate`` serves two uses. An evaluation round's config has ``server_round`` and no
``split``: evaluate on your test data, as in Flower. A clustering probe (ClusteredFedAvg's IFCA
assignment, KCFed's SCM) chooses clusters before training, and its config adds ``purpose``
(``assign`` or ``scm``) and ``split`` (``train`` unless the strategy's ``probe_split`` or
``scm_split`` says ``test`` or ``all``): a client with a train/test split should evaluate on the
split named, so the test data takes no part in the clustering.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kcfed.buffers import Arrays

Scalar = bool | int | float | str
Config = dict[str, Scalar]
Metrics = dict[str, Scalar]

__all__ = [
    "Arrays",
    "Config",
    "Metrics",
    "NumPyClient",
    "Scalar",
    "check_evaluate_return",
    "check_fit_return",
    "check_parameters",
]

_FIT_EXAMPLE = (
    "fit() must return (parameters, num_examples, metrics), for example:\n"
    "    return {'conv1.weight': w, 'conv1.bias': b}, 120, {'train_loss': 0.31}\n"
    "with parameters a dict of str -> numpy.ndarray, num_examples an int > 0 and metrics a dict"
    " of str -> bool|int|float|str"
)
_EVALUATE_EXAMPLE = (
    "evaluate() must return (loss, num_examples, metrics), for example:\n"
    "    return 0.42, 40, {'accuracy': 0.9}\n"
    "with loss a float, num_examples an int > 0 and metrics a dict of str -> bool|int|float|str"
)
_PARAMS_EXAMPLE = (
    "get_parameters() must return a dict of str -> numpy.ndarray, for example:\n"
    "    return {'fc.weight': np.zeros((4, 64), np.float32), 'fc.bias': np.zeros(4, np.float32)}"
)


class NumPyClient:
    """Base class of a federated client (subclassing it is optional: duck typing works).

    Override :meth:`get_parameters`, :meth:`fit` and :meth:`evaluate`. The runtime calls them on
    one thread, one at a time.

    ``fit`` and ``evaluate`` get writable copies of the received arrays. A client that only
    *reads* them (most do: they load them into a torch model, which copies) can set
    ``copy_parameters = False``: it then gets the received arrays themselves, read-only views
    of the message, and the runtime saves one model-sized copy per task. Writing into one raises
    numpy's ``ValueError: assignment destination is read-only``, never corrupts the delta.
    They are valid for that task only: over a same-host lane (:mod:`kcfed.protocol.lane`) they
    are views of the server's file, which is rewritten two exchanges later, so copy
    (``np.array(a)``) what the client keeps beyond the task.
    """

    copy_parameters: bool = True

    def get_parameters(self, config: Config) -> Arrays:
        """Return the client's current model as named arrays."""
        raise NotImplementedError("get_parameters() is not implemented by this client")

    def fit(self, parameters: Arrays, config: Config) -> tuple[Arrays, int, Metrics]:
        """Train locally from ``parameters``; return the new values of the same names."""
        raise NotImplementedError("fit() is not implemented by this client")

    def evaluate(self, parameters: Arrays, config: Config) -> tuple[float, int, Metrics]:
        """Test ``parameters`` on local data; return (loss, num_examples, metrics)."""
        raise NotImplementedError("evaluate() is not implemented by this client")


def _check_metrics(metrics: Any, example: str) -> Metrics:
    if not isinstance(metrics, Mapping):
        raise TypeError(f"metrics must be a dict, got {type(metrics).__name__}.\n{example}")
    out: Metrics = {}
    for k, v in metrics.items():
        if not isinstance(k, str):
            raise TypeError(f"metric names must be str, got {k!r}.\n{example}")
        if isinstance(v, np.generic):
            v = v.item()
        if not isinstance(v, bool | int | float | str):
            raise TypeError(
                f"metric {k!r} must be bool, int, float or str, got {type(v).__name__}.\n{example}"
            )
        out[k] = v
    return out


def check_parameters(params: Any, example: str = _PARAMS_EXAMPLE) -> Arrays:
    """Check that ``params`` is a dict of str -> ndarray; return it as a plain dict."""
    if not isinstance(params, Mapping):
        raise TypeError(f"parameters must be a dict, got {type(params).__name__}.\n{example}")
    out: Arrays = {}
    for k, v in params.items():
        if not isinstance(k, str):
            raise TypeError(f"parameter names must be str, got {k!r}.\n{example}")
        if not isinstance(v, np.ndarray):
            raise TypeError(
                f"parameter {k!r} must be a numpy.ndarray, got {type(v).__name__}.\n{example}"
            )
        out[k] = v
    return out


def _check_num_examples(n: Any, example: str) -> int:
    if isinstance(n, np.integer):
        n = int(n)
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise TypeError(f"num_examples must be an int > 0, got {n!r}.\n{example}")
    return n


def check_fit_return(ret: Any) -> tuple[Arrays, int, Metrics]:
    """Validate what ``fit`` returned; raise ``TypeError`` with a correct example if it is wrong."""
    if not isinstance(ret, tuple) or len(ret) != 3:
        raise TypeError(f"fit() returned {type(ret).__name__}, not a 3-tuple.\n{_FIT_EXAMPLE}")
    params, n, metrics = ret
    return (
        check_parameters(params, _FIT_EXAMPLE),
        _check_num_examples(n, _FIT_EXAMPLE),
        _check_metrics(metrics, _FIT_EXAMPLE),
    )


def check_evaluate_return(ret: Any) -> tuple[float, int, Metrics]:
    """Validate what ``evaluate`` returned; raise ``TypeError`` with an example if it is wrong."""
    if not isinstance(ret, tuple) or len(ret) != 3:
        raise TypeError(
            f"evaluate() returned {type(ret).__name__}, not a 3-tuple.\n{_EVALUATE_EXAMPLE}"
        )
    loss, n, metrics = ret
    if isinstance(loss, np.generic):
        loss = loss.item()
    if isinstance(loss, bool) or not isinstance(loss, int | float):
        raise TypeError(f"loss must be a float, got {type(loss).__name__}.\n{_EVALUATE_EXAMPLE}")
    return (
        float(loss),
        _check_num_examples(n, _EVALUATE_EXAMPLE),
        _check_metrics(metrics, _EVALUATE_EXAMPLE),
    )
