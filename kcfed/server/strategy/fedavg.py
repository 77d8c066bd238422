"""FedAvg: federated averaging of client deltas.

McMahan et al., "Communication-Efficient Learning of Deep Networks from Decentralized Data"
(AISTATS 2017), Algorithm 1, in its server-optimiser form (Reddi et al., "Adaptive Federated
Optimization", ICLR 2021, Eq. 1 with SGD)::

    delta_k = w_k^{t+1} - w^t                       (computed by each client k)
    w^{t+1} = w^t + eta_s * sum_k n_k delta_k / sum_k n_k

With ``server_lr = 1`` this is exactly the weighted mean of the clients' new parameters. The KCFed
paper's clients send "gradients" (section 4.2): these deltas. ``share`` federates only some layers,
the paper's Fig. 3 ablation: the rest stay on each client (personalised) and the server's copy of
them is never touched. Aggregation streams
(:class:`~kcfed.server.strategy.fused.FusedMeanAccumulator`), so the server holds one float64 sum
of the shared layers, not one copy per client; the strategy owns the aggregation's threads
(:meth:`FedAvg.close` stops them).
:class:`FitSettings` are the arguments FedAvg, ClusteredFedAvg and KCFed share.

Against valid but harmful updates (:mod:`kcfed.server.strategy.aggregate`): ``aggregator`` =
``median`` or ``trimmed_mean`` replaces the weighted mean by a coordinate-wise robust statistic
(Flower's FedMedian / FedTrimmedAvg), ``max_norm_ratio`` drops deltas whose L2 norm is over that
multiple of the round's median norm, and ``clip_norm`` scales every delta down to an L2 bound.
All but ``clip_norm`` need every delta of the round at once: the strategy then sets
``streaming = False`` and the server holds one copy of the shared layers per client.

``server_opt`` replaces the ``server_lr`` step by a server optimiser fed with the round's mean
delta (:mod:`~kcfed.server.strategy.serveropt`: momentum, Adam, Yogi, Adagrad), and
``proximal_mu`` asks the clients for FedProx's proximal term. The built-in names ``fedavgm``,
``fedadam``, ``fedyogi``, ``fedadagrad`` and ``fedprox`` are FedAvg with those fixed
(:class:`FedAvgM`, :class:`FedAdam`, :class:`FedYogi`, :class:`FedAdagrad`, :class:`FedProx`),
with Flower 1.42's argument names and defaults.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from kcfed.server.strategy.aggregate import (
    clip_by_norm,
    coordinate_median,
    l2_norm,
    select,
    trimmed_mean,
    weighted_mean,
    within_norm_ratio,
)
from kcfed.server.strategy.base import (
    Arrays,
    ClientRes,
    Failure,
    Metrics,
    Scalar,
    Strategy,
    TaskIns,
    weighted_metrics,
)
from kcfed.server.strategy.fused import BlockPool, FusedMeanAccumulator
from kcfed.server.strategy.serveropt import DEFAULTS, ServerOpt, ServerOptName, ServerOptSpec

SHARE_ALIASES: dict[str, tuple[str, ...]] = {
    "all": (),
    # The paper's CNN (kcfed.nn.FaultCNN): conv1..3, fc1..3. "FullK" shares the convolutional
    # layers and the first K fully connected ones (KCFed paper, section 6.2.1 and Fig. 3).
    "conv": ("conv",),
    "full0": ("conv",),
    "full1": ("conv", "fc1."),
    "full2": ("conv", "fc1.", "fc2."),
}

AGGREGATORS = ("mean", "median", "trimmed_mean")

__all__ = [
    "AGGREGATORS",
    "SHARE_ALIASES",
    "FedAdagrad",
    "FedAdam",
    "FedAvg",
    "FedAvgM",
    "FedProx",
    "FedYogi",
    "FitSettings",
    "build_fit_config",
    "parse_share",
    "shared_names",
]


def build_fit_config(
    fit_config: Mapping[str, Scalar] | None,
    *,
    local_epochs: int | None = None,
    lr: float | None = None,
    batch_size: int | None = None,
    proximal_mu: float | None = None,
) -> dict[str, Scalar]:
    """The config sent with every fit: ``fit_config`` plus the shortcuts that were given
    (``proximal_mu``: FedProx's μ, under the key Flower's ``FedProx`` sends)."""
    cfg: dict[str, Scalar] = dict(fit_config or {})
    if proximal_mu is not None:
        if isinstance(proximal_mu, bool) or not proximal_mu >= 0:
            raise ValueError(f"proximal_mu must be >= 0, got {proximal_mu}")
        cfg["proximal_mu"] = float(proximal_mu)
    for key, val in (("local_epochs", local_epochs), ("lr", lr), ("batch_size", batch_size)):
        if val is not None:
            cfg[key] = val
    return cfg


def parse_share(share: str | Sequence[str]) -> tuple[str, ...]:
    """``all`` → () (everything), an alias (``conv``, ``full0..2``), or comma-separated prefixes."""
    if isinstance(share, str):
        key = share.strip().lower()
        if key in SHARE_ALIASES:
            return SHARE_ALIASES[key]
        parts = tuple(p.strip() for p in share.split(",") if p.strip())
    else:
        parts = tuple(share)
    if not parts:
        raise ValueError(f"share must be 'all', an alias or name prefixes, got {share!r}")
    return parts


@dataclass(frozen=True)
class FitSettings:
    """The arguments FedAvg, ClusteredFedAvg and KCFed share, checked and normalised.

    Build them with :meth:`of` from the strategies' own keyword arguments (which stay explicit in
    each constructor, so ``--strategy-arg`` can check them against its signature).

    Attributes:
        server_lr: the server's step on the averaged delta (1.0 = plain FedAvg).
        opt: the server optimiser (:class:`~kcfed.server.strategy.serveropt.ServerOptSpec`,
            from ``server_opt``, ``server_lr``, ``server_momentum``, ``eta``, ``beta_1``,
            ``beta_2``, ``tau``); :meth:`new_opt` builds one model's.
        share: the name prefixes of the federated layers (``()``: all), from :func:`parse_share`.
        evaluate_every: federated evaluation of the global model(s) every k rounds (0: never).
        fit_config: the config sent with every fit (``fit_config`` plus ``local_epochs``,
            ``lr``, ``batch_size``, ``proximal_mu`` where given, by :func:`build_fit_config`).
        seed: seeds the strategy's generators, with the round or the cluster index.
    """

    server_lr: float = 1.0
    opt: ServerOptSpec = field(default_factory=ServerOptSpec)
    share: tuple[str, ...] = ()
    evaluate_every: int = 1
    fit_config: Mapping[str, Scalar] = field(default_factory=dict)
    seed: int = 0

    @classmethod
    def of(
        cls,
        *,
        server_lr: float = 1.0,
        share: str | Sequence[str] = "all",
        evaluate_every: int = 1,
        local_epochs: int | None = None,
        lr: float | None = None,
        batch_size: int | None = None,
        fit_config: Mapping[str, Scalar] | None = None,
        seed: int = 0,
        server_opt: str = "sgd",
        server_momentum: float | None = None,
        eta: float | None = None,
        beta_1: float | None = None,
        beta_2: float | None = None,
        tau: float | None = None,
        proximal_mu: float | None = None,
    ) -> FitSettings:
        """The settings of a strategy's keyword arguments; ``ValueError`` names a bad one."""
        opt = ServerOptSpec.of(server_opt, server_lr=server_lr, server_momentum=server_momentum,
                               eta=eta, beta_1=beta_1, beta_2=beta_2, tau=tau)
        if evaluate_every < 0:
            raise ValueError(f"evaluate_every must be >= 0, got {evaluate_every}")
        return cls(
            server_lr=float(server_lr),
            opt=opt,
            share=parse_share(share),
            evaluate_every=int(evaluate_every),
            fit_config=build_fit_config(
                fit_config, local_epochs=local_epochs, lr=lr, batch_size=batch_size,
                proximal_mu=proximal_mu,
            ),
            seed=int(seed),
        )

    def new_opt(self) -> ServerOpt:
        """A fresh server optimiser for one model (zero moments)."""
        return self.opt.build()

    def evaluates(self, server_round: int) -> bool:
        """Whether ``server_round`` is a federated evaluation round."""
        return self.evaluate_every > 0 and server_round % self.evaluate_every == 0


class SettingsAttributes:
    """A strategy's :class:`FitSettings` (``self.settings``) as read-only attributes:
    ``strategy.server_lr`` and so on."""

    settings: FitSettings

    @property
    def server_lr(self) -> float:
        return self.settings.server_lr

    @property
    def server_opt(self) -> str:
        return self.settings.opt.name

    @property
    def server_momentum(self) -> float:
        return self.settings.opt.momentum

    @property
    def share(self) -> tuple[str, ...]:
        return self.settings.share

    @property
    def evaluate_every(self) -> int:
        return self.settings.evaluate_every

    @property
    def fit_config(self) -> Mapping[str, Scalar]:
        return self.settings.fit_config

    @property
    def seed(self) -> int:
        return self.settings.seed


def shared_names(names: Sequence[str], prefixes: tuple[str, ...]) -> list[str]:
    """The names that start with one of ``prefixes`` (all names when ``prefixes`` is empty)."""
    if not prefixes:
        return list(names)
    return [n for n in names if any(n.startswith(p) for p in prefixes)]


class FedAvg(SettingsAttributes, Strategy):
    """Weighted federated averaging of deltas with a server learning rate or optimiser.

    Args:
        initial_parameters: the starting model; ``None`` takes the first client's.
        server_lr: the server's step on the averaged delta (1.0 = plain FedAvg).
        server_opt: the server optimiser the averaged delta feeds
            (:mod:`~kcfed.server.strategy.serveropt`): ``sgd`` (``server_lr``, with
            ``server_momentum``: FedAvgM), ``adam``, ``yogi`` or ``adagrad`` (``eta``,
            ``beta_1``, ``beta_2``, ``tau``; Flower's defaults where not given).
        proximal_mu: FedProx's μ, sent in every fit config as ``proximal_mu`` (``None``: not
            sent); kcfed's fault-diagnosis client adds ``μ/2 ‖w − w_global‖²`` to its loss.
        share: which layers to federate: ``all``, ``conv``/``full0``, ``full1``, ``full2`` or
            comma-separated name prefixes.
        fraction_fit: the fraction of connected clients sampled each round (at least
            ``min_fit_clients``), drawn from a generator seeded with ``(seed, round)``.
        evaluate_every: federated evaluation of the global model every k rounds (0: never).
        local_epochs, lr, batch_size: passed to clients in the fit config when given.
        fit_config: more config values sent with every fit.
        (``server_lr``, the server optimiser's arguments, ``share``, ``evaluate_every``,
        ``local_epochs``, ``lr``, ``batch_size``, ``proximal_mu``, ``fit_config`` and ``seed``
        become :attr:`settings`, a :class:`FitSettings`.)
        aggregator: ``mean`` (weighted by ``num_examples``, streaming), ``median`` or
            ``trimmed_mean`` (coordinate-wise, unweighted, not streaming).
        trim_fraction: for ``trimmed_mean``, the fraction cut at each end per coordinate.
        clip_norm: scale each delta down to this L2 norm (``None``: no clipping).
        max_norm_ratio: drop a delta whose L2 norm is over this multiple of the round's median
            norm (``None``: keep all; not streaming).
    """

    name = "fedavg"
    streaming = True

    def __init__(
        self,
        *,
        initial_parameters: Mapping[str, np.ndarray] | None = None,
        server_lr: float = 1.0,
        share: str | Sequence[str] = "all",
        fraction_fit: float = 1.0,
        min_fit_clients: int = 1,
        fraction_evaluate: float = 1.0,
        evaluate_every: int = 1,
        local_epochs: int | None = None,
        lr: float | None = None,
        batch_size: int | None = None,
        fit_config: Mapping[str, Scalar] | None = None,
        seed: int = 0,
        model_name: str = "global",
        aggregator: str = "mean",
        trim_fraction: float = 0.2,
        clip_norm: float | None = None,
        max_norm_ratio: float | None = None,
        server_opt: ServerOptName = "sgd",
        server_momentum: float | None = None,
        eta: float | None = None,
        beta_1: float | None = None,
        beta_2: float | None = None,
        tau: float | None = None,
        proximal_mu: float | None = None,
    ) -> None:
        self.settings = FitSettings.of(
            server_lr=server_lr, share=share, evaluate_every=evaluate_every,
            local_epochs=local_epochs, lr=lr, batch_size=batch_size, fit_config=fit_config,
            seed=seed, server_opt=server_opt, server_momentum=server_momentum, eta=eta,
            beta_1=beta_1, beta_2=beta_2, tau=tau, proximal_mu=proximal_mu,
        )
        if not 0 < fraction_fit <= 1:
            raise ValueError(f"fraction_fit must be in (0, 1], got {fraction_fit}")
        if not 0 < fraction_evaluate <= 1:
            raise ValueError(f"fraction_evaluate must be in (0, 1], got {fraction_evaluate}")
        if min_fit_clients < 1:
            raise ValueError(f"min_fit_clients must be >= 1, got {min_fit_clients}")
        if aggregator not in AGGREGATORS:
            raise ValueError(
                f"aggregator must be one of {', '.join(AGGREGATORS)}, got {aggregator!r}"
            )
        if not 0 <= trim_fraction < 0.5:
            raise ValueError(f"trim_fraction must be in [0, 0.5), got {trim_fraction}")
        if clip_norm is not None and not clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0, got {clip_norm}")
        if max_norm_ratio is not None and not max_norm_ratio >= 1:
            raise ValueError(f"max_norm_ratio must be >= 1, got {max_norm_ratio}")
        self.aggregator = aggregator
        self.trim_fraction = float(trim_fraction)
        self.clip_norm = None if clip_norm is None else float(clip_norm)
        self.max_norm_ratio = None if max_norm_ratio is None else float(max_norm_ratio)
        # the weighted mean of (clipped) deltas streams; the robust rules need every delta
        self.streaming = aggregator == "mean" and max_norm_ratio is None
        self._clipped = 0
        self.fraction_fit = float(fraction_fit)
        self.fraction_evaluate = float(fraction_evaluate)
        self.min_fit_clients = int(min_fit_clients)
        self.model_name = model_name
        self.parameters: Arrays | None = (
            {k: np.array(v) for k, v in initial_parameters.items()}
            if initial_parameters is not None
            else None
        )
        self._pool = BlockPool()  # the aggregation's threads, started on first use
        self._acc = self._accumulator()
        self.opt = self.settings.new_opt()

    def close(self) -> None:
        """Stop the aggregation's threads."""
        self._pool.close()

    # -- helpers ---------------------------------------------------------------------------
    def _accumulator(self) -> FusedMeanAccumulator:
        """A round's accumulator (alone in its round: a kept-bytes budget of its own)."""
        return FusedMeanAccumulator(self._pool)

    def _shared(self) -> Arrays:
        assert self.parameters is not None, "parameters not initialised"
        return select(self.parameters, shared_names(list(self.parameters), self.share))

    def _sample(self, server_round: int, clients: Sequence[str], fraction: float) -> list[str]:
        clients = sorted(clients)
        k = max(min(self.min_fit_clients, len(clients)), int(np.ceil(fraction * len(clients))))
        if k >= len(clients):
            return clients
        rng = np.random.default_rng([self.seed, server_round])
        return sorted(rng.choice(clients, size=k, replace=False).tolist())

    # -- Strategy API ----------------------------------------------------------------------
    def initialize_parameters(self) -> dict[str, Arrays] | None:
        return None if self.parameters is None else {self.model_name: self.parameters}

    def set_initial_parameters(self, parameters: Arrays) -> None:
        self.parameters = {k: np.array(v) for k, v in parameters.items()}
        if not shared_names(list(self.parameters), self.share):
            raise ValueError(f"share={self.share!r} matches none of the model's arrays")

    def configure_fit(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        chosen = self._sample(server_round, clients, self.fraction_fit)
        if not chosen:
            return []
        self._acc = self._accumulator()
        self._clipped = 0
        cfg = {**self.fit_config, "server_round": server_round}
        return [TaskIns("fit", tuple(chosen), {self.model_name: self._shared()}, cfg)]

    def _clip(self, arrays: Arrays) -> Arrays:
        if self.clip_norm is None or l2_norm(arrays) <= self.clip_norm:
            return arrays
        self._clipped += 1
        return clip_by_norm(arrays, self.clip_norm)

    def accumulate_fit(self, server_round: int, res: ClientRes) -> None:
        self._acc.add(self._clip(res.arrays), res.num_examples)

    def _robust_delta(self, results: Sequence[ClientRes], metrics: Metrics) -> Arrays | None:
        """The round's delta from all of its results (the non-streaming aggregators)."""
        deltas = [(r.arrays, r.num_examples) for r in results if r.arrays]
        if self.max_norm_ratio is not None and deltas:
            keep = within_norm_ratio([l2_norm(d) for d, _ in deltas], self.max_norm_ratio)
            metrics["num_norm_rejected"] = keep.count(False)
            deltas = [d for d, k in zip(deltas, keep, strict=True) if k]
        deltas = [(self._clip(d), n) for d, n in deltas]
        if not deltas:
            return None
        if self.aggregator == "median":
            return coordinate_median([d for d, _ in deltas])
        if self.aggregator == "trimmed_mean":
            return trimmed_mean([d for d, _ in deltas], self.trim_fraction)
        return weighted_mean(deltas)

    def aggregate_fit(
        self, server_round: int, results: Sequence[ClientRes], failures: Sequence[Failure]
    ) -> Metrics:
        metrics = weighted_metrics(results)
        metrics["num_results"] = len(results)
        metrics["num_failures"] = len(failures)
        new: Arrays | None = None
        if self.streaming:
            acc, self._acc = self._acc, self._accumulator()
            if acc.count:  # plain: mean and update in one pass (apply_delta(p, mean, lr))
                assert self.parameters is not None
                new = self.opt.apply_mean(self.parameters, acc)
        else:
            delta = self._robust_delta(results, metrics)
            if delta is not None:
                assert self.parameters is not None
                new = self.opt.step(self.parameters, delta)
        if self.clip_norm is not None:
            metrics["num_clipped"] = self._clipped
        self._clipped = 0
        if new is not None:  # else nothing arrived: the global model stays as it was
            self.parameters = new
        return metrics

    def configure_evaluate(self, server_round: int, clients: Sequence[str]) -> list[TaskIns]:
        if not self.settings.evaluates(server_round) or self.parameters is None:
            return []
        chosen = self._sample(server_round, clients, self.fraction_evaluate)
        if not chosen:
            return []
        cfg = {"server_round": server_round}
        return [TaskIns("evaluate", tuple(chosen), {self.model_name: self._shared()}, cfg)]

    def global_models(self) -> dict[str, Arrays]:
        return {} if self.parameters is None else {self.model_name: self.parameters}

    def state_dict(self) -> dict[str, Any]:
        opt = self.opt.state_dict()
        return {"model_name": self.model_name, **({"server_opt": opt} if opt else {})}

    def load_state_dict(self, state: Mapping[str, Any], models: Mapping[str, Arrays]) -> None:
        self.opt.load_state_dict(state.get("server_opt", {}))
        if self.model_name in models:
            self.parameters = {k: np.array(v) for k, v in models[self.model_name].items()}


def _signature(drop: Sequence[str] = (), **defaults: Any) -> inspect.Signature:
    """FedAvg's signature without ``drop``, with ``defaults`` (``...``: required, a float)."""
    params = []
    for p in inspect.signature(FedAvg, eval_str=True).parameters.values():
        if p.name in drop:
            continue
        if p.name in defaults:
            value = defaults[p.name]
            if value is ...:
                p = p.replace(default=inspect.Parameter.empty, annotation=float)
            else:
                p = p.replace(default=value, annotation=type(value))
        params.append(p)
    return inspect.Signature(params)


class _Preset(FedAvg):
    """FedAvg with its server optimiser fixed (:attr:`fixed_opt`, if given) and some defaults
    changed: the signature (``__signature__``, which ``--strategy-arg`` is checked against)
    says which arguments it takes."""

    fixed_opt: ClassVar[str] = ""
    __signature__: ClassVar[inspect.Signature]

    def __init__(self, **kwargs: Any) -> None:
        bound = self.__signature__.bind(**kwargs)
        bound.apply_defaults()
        fixed: dict[str, Any] = {"server_opt": self.fixed_opt} if self.fixed_opt else {}
        super().__init__(**fixed, **bound.arguments)


_ADAPTIVE = ("server_opt", "server_lr", "server_momentum")


class FedAvgM(_Preset):
    """FedAvg with server momentum (Hsu et al. 2019; Flower's ``FedAvgM``):
    ``server_opt=sgd`` with ``server_momentum`` (0.0 by default, as Flower) and ``server_lr``
    (Flower's ``server_learning_rate``)."""

    name = "fedavgm"
    fixed_opt = "sgd"
    __signature__ = _signature(("server_opt", "eta", "beta_1", "beta_2", "tau"),
                               server_momentum=0.0)


class FedAdam(_Preset):
    """FedAvg with the Adam server optimiser (Reddi et al. 2021; Flower's ``FedAdam``)."""

    name = "fedadam"
    fixed_opt = "adam"
    __signature__ = _signature(_ADAPTIVE, **DEFAULTS["adam"])


class FedYogi(_Preset):
    """FedAvg with the Yogi server optimiser (Reddi et al. 2021; Flower's ``FedYogi``)."""

    name = "fedyogi"
    fixed_opt = "yogi"
    __signature__ = _signature(_ADAPTIVE, **DEFAULTS["yogi"])


class FedAdagrad(_Preset):
    """FedAvg with the Adagrad server optimiser (Reddi et al. 2021; Flower's ``FedAdagrad``)."""

    name = "fedadagrad"
    fixed_opt = "adagrad"
    __signature__ = _signature((*_ADAPTIVE, "beta_2"), **DEFAULTS["adagrad"])


class FedProx(_Preset):
    """FedAvg whose fit config carries FedProx's ``proximal_mu`` (Li et al., MLSys 2020;
    Flower's ``FedProx``), which is required as in Flower."""

    name = "fedprox"
    __signature__ = _signature(proximal_mu=...)
