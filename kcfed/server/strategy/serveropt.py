"""Server optimisers: the step a strategy takes with a round's mean delta.

FedAvg's server applies the weighted mean of the clients' deltas ``Δ`` as ``x + server_lr · Δ``.
A server optimiser takes that mean as a pseudo-gradient instead (Reddi et al., "Adaptive
Federated Optimization", ICLR 2021, Algorithm 2; Hsu et al., "Measuring the Effects of
Non-Identical Data Distribution for Federated Visual Classification", 2019, for momentum):

- ``sgd`` (FedAvgM): ``m = momentum · m + Δ``; ``x += server_lr · m`` (momentum 0: FedAvg);
- ``adam``: ``m = β1 m + (1 − β1) Δ``; ``v = β2 v + (1 − β2) Δ²``;
  ``x += η_t · m / (√v + τ)`` with Flower's bias correction
  ``η_t = η · √(1 − β2^(t+1)) / (1 − β1^(t+1))`` at step ``t`` (1, 2, ...);
- ``yogi``: ``m`` as Adam; ``v = v − (1 − β2) Δ² sign(v − Δ²)``; ``x += η · m / (√v + τ)``;
- ``adagrad``: ``m`` as Adam (``β1`` 0 by default: ``m = Δ``); ``v = v + Δ²``;
  ``x += η · m / (√v + τ)``.

Element-wise, in float64, with the operations in the order of Flower 1.42's ``FedAvgM``,
``FedAdam``, ``FedYogi`` and ``FedAdagrad`` and with their defaults (:data:`DEFAULTS`), so a
Flower user gets the same numbers; ``m`` and ``v`` start at zero, and each new parameter is cast
back to its dtype. The step count ``t`` is the optimiser's own (one per step it takes): it is the
server round, as Flower counts it, whenever every round has results.

:class:`ServerOptSpec` is the checked choice (what strategies' arguments build);
:class:`ServerOpt` is one model's optimiser and its state. A strategy with several models
(ClusteredFedAvg, KCFed) keeps one :class:`ServerOpt` per model, so each cluster has its own
moments. ``sgd`` without momentum holds no state and takes the fused path of
:mod:`~kcfed.server.strategy.fused` (FedAvg's plain step, bit for bit). The state
(:meth:`ServerOpt.state_dict`) is JSON with each array as base64 ``.npy`` bytes, for
``state.json``.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from kcfed.buffers import Arrays
from kcfed.server.strategy.fused import FusedMeanAccumulator, apply_delta

__all__ = ["DEFAULTS", "OPTIMIZERS", "ServerOpt", "ServerOptName", "ServerOptSpec"]

ServerOptName = Literal["sgd", "adam", "yogi", "adagrad"]
OPTIMIZERS: tuple[str, ...] = get_args(ServerOptName)

DEFAULTS: dict[str, dict[str, float]] = {
    # Flower 1.42's defaults (flwr.server.strategy.FedAdam, FedYogi, FedAdagrad)
    "adam": {"eta": 0.1, "beta_1": 0.9, "beta_2": 0.99, "tau": 1e-9},
    "yogi": {"eta": 0.01, "beta_1": 0.9, "beta_2": 0.99, "tau": 1e-3},
    "adagrad": {"eta": 0.1, "beta_1": 0.0, "tau": 1e-9},
}
"""Per adaptive optimiser, the arguments it takes and their defaults."""


@dataclass(frozen=True)
class ServerOptSpec:
    """A checked server optimiser: its name and hyper-parameters (unused ones are 0)."""

    name: str = "sgd"
    server_lr: float = 1.0
    momentum: float = 0.0
    eta: float = 0.0
    beta_1: float = 0.0
    beta_2: float = 0.0
    tau: float = 0.0

    @classmethod
    def of(
        cls,
        server_opt: str = "sgd",
        *,
        server_lr: float = 1.0,
        server_momentum: float | None = None,
        eta: float | None = None,
        beta_1: float | None = None,
        beta_2: float | None = None,
        tau: float | None = None,
    ) -> ServerOptSpec:
        """The spec of a strategy's arguments; ``ValueError`` names a bad or misplaced one."""
        if server_opt not in OPTIMIZERS:
            raise ValueError(
                f"server_opt must be one of {', '.join(OPTIMIZERS)}, got {server_opt!r}")
        if not server_lr > 0:
            raise ValueError(f"server_lr must be > 0, got {server_lr}")
        given = {"eta": eta, "beta_1": beta_1, "beta_2": beta_2, "tau": tau}
        if server_opt == "sgd":
            extra = [k for k, v in given.items() if v is not None]
            if extra:
                verb = "is" if len(extra) == 1 else "are"
                raise ValueError(f"{', '.join(extra)} {verb} for an adaptive server_opt (adam,"
                                 " yogi, adagrad); server_opt=sgd takes server_lr and"
                                 " server_momentum")
            momentum = 0.0 if server_momentum is None else float(server_momentum)
            if not 0 <= momentum < 1:
                raise ValueError(f"server_momentum must be in [0, 1), got {momentum}")
            return cls(name="sgd", server_lr=float(server_lr), momentum=momentum)
        defaults = DEFAULTS[server_opt]
        if server_momentum is not None:
            raise ValueError(f"server_momentum is for server_opt=sgd; {server_opt} has beta_1")
        if server_lr != 1.0:
            raise ValueError(f"server_lr is the step of server_opt=sgd; {server_opt}'s is eta")
        extra = [k for k, v in given.items() if v is not None and k not in defaults]
        if extra:
            raise ValueError(f"server_opt={server_opt} takes no {', '.join(extra)}")
        vals = {k: float(defaults[k] if given[k] is None else given[k])  # type: ignore[arg-type]
                for k in defaults}
        if not vals["eta"] > 0:
            raise ValueError(f"eta must be > 0, got {vals['eta']}")
        if not vals["tau"] > 0:
            raise ValueError(f"tau must be > 0, got {vals['tau']}")
        for k in ("beta_1", "beta_2"):
            if k in vals and not 0 <= vals[k] < 1:
                raise ValueError(f"{k} must be in [0, 1), got {vals[k]}")
        return cls(name=server_opt, **vals)

    @property
    def plain(self) -> bool:
        """Whether this is FedAvg's own step ``x + server_lr · Δ`` (no state)."""
        return self.name == "sgd" and self.momentum == 0.0

    def build(self) -> ServerOpt:
        """A fresh optimiser (zero moments, step 0) of this spec."""
        return ServerOpt(self)


def _b64(a: np.ndarray) -> str:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _unb64(text: str) -> np.ndarray:
    return np.array(np.load(io.BytesIO(base64.b64decode(text)), allow_pickle=False))


class ServerOpt:
    """One model's server optimiser: :meth:`step` from its parameters and a round's mean delta.

    ``m`` and ``v`` are float64 arrays by name, created (as zeros) at the first step that
    names them; ``t`` counts the steps taken.
    """

    def __init__(self, spec: ServerOptSpec | None = None) -> None:
        self.spec = spec if spec is not None else ServerOptSpec()
        self.t = 0
        self.m: dict[str, np.ndarray] = {}
        self.v: dict[str, np.ndarray] = {}

    def step(self, params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray]) -> Arrays:
        """The new parameters: ``params`` moved by the optimiser on ``delta`` (names in
        ``delta`` only; other names are passed through). Updates the state."""
        s = self.spec
        if s.plain:
            return apply_delta(params, delta, s.server_lr)
        unknown = set(delta) - set(params)
        if unknown:
            raise ValueError(f"delta has names the model lacks: {sorted(unknown)}")
        for name, d in delta.items():
            if np.shape(d) != params[name].shape:
                raise ValueError(
                    f"{name}: delta shape {np.shape(d)} differs from {params[name].shape}")
        self.t += 1
        if s.name == "adam":
            eta = (s.eta * np.sqrt(1 - np.power(s.beta_2, self.t + 1.0))
                   / (1 - np.power(s.beta_1, self.t + 1.0)))
        else:
            eta = s.eta
        out = dict(params)
        for name, dd in delta.items():
            p = params[name]
            x = p.astype(np.float64)
            d = np.asarray(dd).astype(np.float64)
            m = self.m.get(name)
            if m is None:
                m = np.zeros_like(d)
            if s.name == "sgd":  # Flower's FedAvgM: x - lr * (momentum * (-m) + (x - avg))
                self.m[name] = m = s.momentum * m + d
                out[name] = (x + s.server_lr * m).astype(p.dtype)
                continue
            self.m[name] = m = np.multiply(s.beta_1, m) + (1 - s.beta_1) * d
            v = self.v.get(name)
            if v is None:
                v = np.zeros_like(d)
            d2 = np.multiply(d, d)
            if s.name == "adam":
                v = s.beta_2 * v + (1 - s.beta_2) * d2
            elif s.name == "yogi":
                v = v - (1.0 - s.beta_2) * d2 * np.sign(v - d2)
            else:  # adagrad
                v = v + d2
            self.v[name] = v
            out[name] = (x + eta * m / (np.sqrt(v) + s.tau)).astype(p.dtype)
        return out

    def apply_mean(self, params: Mapping[str, np.ndarray], acc: FusedMeanAccumulator) -> Arrays:
        """:meth:`step` with the mean of ``acc`` (FedAvg's plain step in one fused pass)."""
        if self.spec.plain:
            return acc.apply_mean(params, self.spec.server_lr)
        return self.step(params, acc.mean())

    def state_dict(self) -> dict[str, Any]:
        """The state as JSON values (``{}`` for a stateless optimiser)."""
        if self.spec.plain:
            return {}
        return {
            "opt": self.spec.name,
            "t": self.t,
            "m": {k: _b64(a) for k, a in self.m.items()},
            "v": {k: _b64(a) for k, a in self.v.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`state_dict` (``{}``: from the start)."""
        if not state:
            self.t, self.m, self.v = 0, {}, {}
            return
        if state.get("opt") != self.spec.name:
            raise ValueError(f"the saved server optimiser is {state.get('opt')!r},"
                             f" not {self.spec.name!r}")
        self.t = int(state.get("t", 0))
        self.m = {k: _unb64(a) for k, a in state.get("m", {}).items()}
        self.v = {k: _unb64(a) for k, a in state.get("v", {}).items()}
