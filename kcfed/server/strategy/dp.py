"""Differential privacy around any strategy: :class:`DPStrategy` (``kcfed-server --dp ...``).

Two placements of DP-FedAvg's Gaussian mechanism (McMahan et al., ICLR 2018;
:mod:`kcfed.privacy.mechanism`; ``docs/privacy.md``):

- ``client`` (default, local DP as Flower's ``LocalDpMod``): every fit's config carries
  ``dp_noise_multiplier`` and ``dp_clip_norm``; each client clips its own delta to
  ``clip_norm`` and adds ``N(0, (noise_multiplier * clip_norm)²)`` per coordinate before it
  sends it, counts the release in its own ledger and reports ``dp_epsilon`` in its fit metrics.
  The server needs no trust: it only ever sees noised deltas. Any aggregator works (median,
  trimmed mean, Krum-style filters operate on already private deltas: post-processing).
- ``server`` (as Flower's ``DifferentialPrivacyServerSideFixedClipping``): the server clips
  every received delta to ``clip_norm``, averages them *unweighted* (each client's weight is
  1, so one client moves the mean by at most ``clip_norm / n``), and adds
  ``N(0, (noise_multiplier * clip_norm / n)²)`` to each averaged array, scaled by the
  strategy's ``server_lr`` (noise on the mean delta, then the server's step). ``n`` is the
  number of deltas that entered that mean (a cluster's contributing members for
  ClusteredFedAvg and KCFed's Tag=1 clients): Flower divides by the number sampled and warns
  when fewer answer; kcfed's noise is then larger, never smaller. This protects the clients
  from whoever sees the global models (other clients, the final model's users), not from the
  server. Only the weighted-mean aggregator is accepted: a coordinate-wise median or trimmed
  mean of clipped deltas does not have the ``clip_norm / n`` sensitivity the noise is scaled
  to, and a norm-ratio filter makes one client's presence change which others are kept; those
  combinations are refused when the strategy is built. The round metrics carry
  ``dp/epsilon`` (every round's release composed, at ``delta``) and ``dp/num_clipped``.

Either way KCFed's knowledge accumulation (``kam``, the upload of a Tag=0 client's un-noised
best model) is refused: give ``--strategy-arg kam=false``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kcfed.errors import StrategyError
from kcfed.privacy.mechanism import DPSettings, clip_delta, noise_std
from kcfed.server.strategy.base import (
    Arrays,
    ClientRes,
    Failure,
    Metrics,
    Strategy,
    TaskIns,
    weighted_metrics,
)

__all__ = ["DPStrategy", "with_dp"]


class DPStrategy(Strategy):
    """``inner`` with differential privacy of ``settings`` (see the module's text)."""

    def __init__(self, inner: Any, settings: DPSettings,
                 rng: np.random.Generator | None = None) -> None:
        if getattr(inner, "kam", False):
            raise StrategyError(
                "--dp: KCFed's knowledge accumulation uploads a client's un-noised best model;"
                " give --strategy-arg kam=false")
        if settings.placement == "server":
            opt = getattr(inner, "server_opt", "sgd")
            momentum = getattr(inner, "server_momentum", 0.0)
            if (isinstance(opt, str) and opt != "sgd") or momentum:
                what = "server_momentum" if opt == "sgd" else f"server_opt={opt}"
                raise StrategyError(
                    f"--dp placement=server noises the updated model, so {what} would keep"
                    " state of un-noised deltas: use placement=client")
            aggregator = getattr(inner, "aggregator", "mean")
            if aggregator != "mean" or getattr(inner, "max_norm_ratio", None) is not None:
                what = (f"aggregator={aggregator}" if aggregator != "mean"
                        else "max_norm_ratio")
                raise StrategyError(
                    f"--dp placement=server needs the weighted-mean aggregator, not {what}:"
                    " its noise is scaled to a mean's sensitivity (use placement=client with"
                    " robust aggregation)")
        self.inner = inner
        self.dp = settings
        self.name = getattr(inner, "name", type(inner).__name__)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.dp_rounds = 0  # server placement: rounds whose aggregate was noised
        self._sent: dict[str, list[str]] = {}  # model -> names of the arrays sent for fit
        self._clipped = 0

    @property
    def streaming(self) -> bool:  # type: ignore[override]
        return bool(getattr(self.inner, "streaming", False))

    def _call(self, hook: str, *args: Any) -> Any:
        """``inner.hook(*args)``, or the base class's default for a duck-typed strategy."""
        fn = getattr(self.inner, hook, None)
        if fn is None:
            return getattr(Strategy, hook)(self, *args)
        return fn(*args)

    # -- delegated unchanged ----------------------------------------------------------------
    def initialize_parameters(self) -> dict[str, Arrays] | None:
        return self._call("initialize_parameters")

    def set_initial_parameters(self, parameters: Arrays) -> None:
        self._call("set_initial_parameters", parameters)

    def set_base_models(self, models: Mapping[str, Arrays],
                        meta: Mapping[str, Mapping[str, Any]]) -> None:
        self._call("set_base_models", models, meta)

    def configure_assign(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        return self._call("configure_assign", server_round, clients)

    def aggregate_assign(self, server_round: int, results: Sequence[ClientRes],
                         failures: Sequence[Failure]) -> Metrics:
        return self._call("aggregate_assign", server_round, results, failures)

    def configure_evaluate(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        return self._call("configure_evaluate", server_round, clients)

    def aggregate_evaluate(self, server_round: int, results: Sequence[ClientRes],
                           failures: Sequence[Failure]) -> Metrics:
        fn = getattr(self.inner, "aggregate_evaluate", None)
        return weighted_metrics(results) if fn is None else fn(server_round, results, failures)

    def evaluate(self, server_round: int) -> Metrics | None:
        return self._call("evaluate", server_round)

    def should_stop(self, server_round: int) -> bool:
        return bool(self._call("should_stop", server_round))

    def configure_final(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        return self._call("configure_final", server_round, clients)

    def aggregate_final(self, server_round: int, results: Sequence[ClientRes],
                        failures: Sequence[Failure]) -> Metrics:
        return self._call("aggregate_final", server_round, results, failures)

    def pop_base_models(self) -> dict[str, tuple[Arrays, dict[str, Any]]]:
        return self._call("pop_base_models")

    def global_models(self) -> dict[str, Arrays]:
        return self._call("global_models")

    def close(self) -> None:
        self._call("close")

    # -- state: the inner strategy's, plus the server placement's round count ---------------
    def state_dict(self) -> dict[str, Any]:
        return {**self._call("state_dict"), "dp_rounds": self.dp_rounds}

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        self.dp_rounds = int(state.get("dp_rounds", 0))
        self._call("load_state_dict", {k: v for k, v in state.items() if k != "dp_rounds"},
                   models)

    # -- fit --------------------------------------------------------------------------------
    def configure_fit(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        tasks: list[TaskIns] = self._call("configure_fit", server_round, clients)
        self._clipped = 0
        if self.dp.placement == "client":
            extra = self.dp.to_config()
            return [dataclasses.replace(t, config={**t.config, **extra}) if t.op == "fit" else t
                    for t in tasks]
        self._sent = {m: list(arrays) for t in tasks if t.op == "fit"
                      for m, arrays in t.models.items()}
        return tasks

    def _clip(self, res: ClientRes) -> ClientRes:
        if self.dp.placement != "server":
            return res
        if not res.arrays:
            return dataclasses.replace(res, num_examples=1)
        clipped, scale = clip_delta(res.arrays, self.dp.clip_norm)
        self._clipped += scale < 1.0
        return dataclasses.replace(res, arrays=clipped, num_examples=1)

    def accumulate_fit(self, server_round: int, res: ClientRes) -> None:
        self._call("accumulate_fit", server_round, self._clip(res))

    def contributes(self, client_id: str) -> bool:
        return bool(self._call("contributes", client_id))

    def accumulate_group(self, server_round: int, res: ClientRes) -> None:
        self._call("accumulate_group", server_round, res)  # placement=client only

    def aggregate_fit(self, server_round: int, results: Sequence[ClientRes],
                      failures: Sequence[Failure]) -> Metrics:
        if self.dp.placement == "client":
            return self._call("aggregate_fit", server_round, results, failures)
        results = [self._clip(r) for r in results]
        metrics: Metrics = dict(self._call("aggregate_fit", server_round, results, failures))
        if self._add_noise(results, metrics):
            self.dp_rounds += 1
        metrics["dp/num_clipped"] = self._clipped
        metrics["dp/rounds"] = self.dp_rounds
        if self.dp_rounds:
            from kcfed.privacy.accountant import epsilon

            metrics["dp/epsilon"] = epsilon([(self.dp.noise_multiplier, self.dp_rounds)],
                                            self.dp.delta)
            metrics["dp/delta"] = self.dp.delta
        return metrics

    def _add_noise(self, results: Sequence[ClientRes], metrics: Metrics) -> bool:
        """Noise every mean the inner strategy just applied; whether there was one."""
        contributes = getattr(self.inner, "contributes", None)
        lr = float(getattr(self.inner, "server_lr", 1.0))
        models = self.global_models()
        noised = False
        for model, names in self._sent.items():
            n = sum(1 for r in results if r.model == model
                    and (contributes is None or contributes(r.client_id)))
            if n == 0 or model not in models:
                continue  # nothing averaged: the model did not move
            std = noise_std(self.dp.noise_multiplier, self.dp.clip_norm, n)
            live = models[model]
            for name in names:
                a = np.asarray(live[name])
                live[name] = (a.astype(np.float64)
                              + lr * self.rng.normal(0.0, std, a.shape)).astype(a.dtype)
            if self.global_models()[model] is not live:
                raise StrategyError(
                    "--dp placement=server needs the strategy's global_models() to return its"
                    " own model dicts (the noise is added to them)")
            metrics[f"dp/{model}/noise_std"] = std
            noised = True
        self._sent = {}
        return noised


def with_dp(strategy: Any, settings: DPSettings | None) -> Any:
    """``strategy`` wrapped in :class:`DPStrategy` (unchanged when ``settings`` is ``None``)."""
    return strategy if settings is None else DPStrategy(strategy, settings)
