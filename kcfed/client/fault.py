"""The default client: robot fault diagnosis on one factory's data folder (the KCFed paper).

:class:`FaultDiagnosisClient` loads and validates a factory folder once (``docs/DATA_FORMAT.md``),
splits its runs into train/test per state before augmenting (section 4.1.3), builds the 36 × 36
images and the CNN of Table 1, and then answers the server:

- ``fit``: merge the received arrays into the local model (the server may send only some layers;
  the client keeps the others as its own, the paper's Fig. 3), train (with FedProx's proximal
  term towards the received layers when the config has ``proximal_mu`` > 0), then test the
  received model (a copy taken before training) and the fine-tuned one, and keep the fine-tuned
  model if its test accuracy beats the best so far (the A_max rule of Algorithm 1, lines 13-15) in
  ``<state_dir>/best_model.npz``. The test split is read only after local training.
- ``evaluate``: test the given arrays on a copy of the local model, on the split the config
  names (``test`` when it names none, as a Flower-style evaluation expects); local state is not
  touched. The clustering probes (IFCA's assignment, KCFed's SCM) name ``split="train"``, so
  no decision taken before training reads the test split.

Images are always normalised with this client's own training-split statistics, also when it
evaluates a model trained elsewhere (a base model of another task): a model is judged on how it
does on this factory's data as this factory prepares it. The stats are kept with the best model.

Every fit and evaluate appends a JSON line to ``<state_dir>/history.jsonl``. A restarted client
reads its kept model back, so it keeps its A_max (if the data and split are the same).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kcfed.client.api import Arrays, Config, Metrics, NumPyClient
from kcfed.data import CLIENT_DIR_NAME, FactoryData, load_factory
from kcfed.data.cache import CACHE_DIR_NAME, cached_dataset
from kcfed.data.pipeline import pool_datasets
from kcfed.errors import DataError
from kcfed.nn import (
    FaultCNN,
    evaluate,
    get_arrays,
    load_model,
    save_model,
    set_arrays,
    train_epochs,
)

__all__ = ["BEST_MODEL_NAME", "HISTORY_NAME", "FaultDiagnosisClient", "make_client", "warm_up"]

logger = logging.getLogger(__name__)

BEST_MODEL_NAME = "best_model.npz"
HISTORY_NAME = "history.jsonl"


def _config_number(config: Config, key: str, default: float, kind: type) -> Any:
    """``config[key]`` as ``kind`` (int or float), > 0; ``default`` when absent."""
    if key not in config:
        return default
    value = config[key]
    if (not isinstance(value, int | float) or isinstance(value, bool)
            or not math.isfinite(value) or value <= 0
            or (kind is int and not float(value).is_integer())):
        raise ValueError(f"config {key!r} must be a positive {kind.__name__}, got {value!r}")
    return kind(value)


class FaultDiagnosisClient(NumPyClient):
    """Fault-diagnosis client on the factory folder ``data_dir``.

    Args:
        data_dir: the factory data folder (validated when its images are built; :class:`DataError`
            if bad).
        test_fraction, train_runs, seed: the split (:func:`kcfed.data.split_runs`).
        augment: augmented draws per run, train and test (:func:`kcfed.data.make_dataset`).
        lr, batch_size, local_epochs: local training defaults; the fit config may override them.
        state_dir: where the kept model and history go (default ``<data_dir>/kcfed-client``).
        num_threads: ``torch.set_num_threads`` value (``None``: leave torch's setting alone).
        cache: keep the built images in ``<state_dir>/cache/`` and reuse them while the folder's
            files and these arguments are the same (:mod:`kcfed.data.cache`); ``False`` builds
            them every time.
    """

    copy_parameters = False  # fit and evaluate only read them (set_arrays copies into torch)

    def __init__(
        self,
        data_dir: str | os.PathLike[str],
        *,
        test_fraction: float = 0.25,
        train_runs: int | None = None,
        augment: int = 10,
        seed: int = 0,
        lr: float = 1e-3,
        batch_size: int = 32,
        local_epochs: int = 1,
        state_dir: str | os.PathLike[str] | None = None,
        num_threads: int | None = 1,
        cache: bool = True,
    ) -> None:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.data_dir = Path(data_dir)
        self.state_dir = (
            Path(state_dir) if state_dir is not None else self.data_dir / CLIENT_DIR_NAME
        )
        self.seed = seed
        self.defaults: dict[str, Any] = {
            "lr": lr,
            "batch_size": batch_size,
            "local_epochs": local_epochs,
        }
        for key, kind in (("lr", float), ("batch_size", int), ("local_epochs", int)):
            _config_number(self.defaults, key, 0, kind)  # same checks as a fit config
        self.manifest, self.dataset, hit = cached_dataset(
            self.data_dir,
            self.state_dir / CACHE_DIR_NAME if cache else None,
            test_fraction=test_fraction,
            train_runs=train_runs,
            augment=augment,
            seed=seed,
        )
        self.fingerprint = self._fingerprint(augment)
        # kept with the model, so `kcfed-client history` rebuilds the same test set by itself
        self.split = {"test_fraction": test_fraction, "train_runs": train_runs,
                      "augment": augment, "seed": seed}
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.model = FaultCNN()
        self._received = copy.deepcopy(self.model)  # fit's copy of the model it was sent
        self._best: float | None = None
        self._fits = 0
        self._load_best()
        logger.info(
            "%s: %d train runs (%d images), %d test runs (%d images)%s, best so far %s",
            self.data_dir,
            len(self.dataset.train_keys),
            len(self.dataset.y_train),
            len(self.dataset.test_keys),
            len(self.dataset.y_test),
            " (cached)" if hit else "",
            self._best,
        )

    # ------------------------------------------------------------------ state

    @property
    def factory(self) -> FactoryData:
        """The folder's runs, loaded and validated now (the images come from the cache)."""
        return load_factory(self.data_dir)

    @property
    def best_accuracy(self) -> float | None:
        """A_max: the best test accuracy of a kept model, ``None`` before the first fit."""
        return self._best

    @property
    def best_model_path(self) -> Path:
        return self.state_dir / BEST_MODEL_NAME

    @property
    def history_path(self) -> Path:
        return self.state_dir / HISTORY_NAME

    def _fingerprint(self, augment: int) -> str:
        """Identifies the train/test images: a kept A_max is only comparable on the same ones."""
        ds = self.dataset
        blob = json.dumps(
            {
                "train": ds.train_keys,
                "test": ds.test_keys,
                "seed": self.seed,
                "augment": augment,
                "mean": ds.stats.mean.tobytes().hex(),
                "std": ds.stats.std.tobytes().hex(),
            }
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def _load_best(self) -> None:
        path = self.best_model_path
        if not path.exists():
            return
        arrays, _stats, meta = load_model(path)
        if meta.get("fingerprint") != self.fingerprint:
            logger.warning(
                "%s: kept model was measured on other data or another split; starting a new A_max",
                path,
            )
            return
        try:
            set_arrays(self.model, arrays)
        except ValueError as exc:
            raise DataError(f"{path}: kept model does not fit the CNN: {exc}") from exc
        self._best = float(meta["accuracy"])
        logger.info("%s: resumed with A_max = %.4f", path, self._best)

    def _record(self, op: str, round_: int | None, metrics: Metrics) -> None:
        self.state_dir.mkdir(parents=True, exist_ok=True)
        line = {"time": time.time(), "op": op, "round": round_, **metrics}
        with self.history_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")

    def _test(self, model: torch.nn.Module) -> tuple[float, float]:
        return evaluate(model, self.dataset.x_test, self.dataset.y_test)

    # ------------------------------------------------------------------ Client API

    def data_layout(self) -> dict[str, Any]:
        """What one sample of this factory's data is (its manifest's channels and rate): the
        server refuses a client whose layout is not the federation's."""
        return {"channels": list(self.manifest.channels),
                "sample_rate_hz": float(self.manifest.sample_rate_hz)}

    def get_parameters(self, config: Config) -> Arrays:
        """All arrays of the local model (``conv1.weight`` … ``fc3.bias``), float32 copies.

        With ``config["model"] == "best"`` the kept best model (A_max) instead, when there is
        one: what KCFed's knowledge accumulation uploads as a new base model.
        """
        which = config.get("model", "current")
        if which not in ("current", "best"):
            raise ValueError(f"config 'model' must be 'current' or 'best', got {which!r}")
        if which == "best" and self._best is not None and self.best_model_path.exists():
            arrays, _stats, _meta = load_model(self.best_model_path)
            return {k: np.array(v, dtype=np.float32) for k, v in arrays.items()}
        return get_arrays(self.model)

    def fit(self, parameters: Arrays, config: Config) -> tuple[Arrays, int, Metrics]:
        """Merge ``parameters`` into the local model, train, keep it if best; return the same names.

        Config (all optional): ``local_epochs``, ``lr``, ``batch_size``, ``server_round``,
        ``proximal_mu`` (FedProx's μ, as Flower's ``FedProx`` sends it: the local loss gets
        ``μ/2 ‖w − w_received‖²`` over the received layers; 0 or absent: none).
        """
        epochs = _config_number(config, "local_epochs", self.defaults["local_epochs"], int)
        mu = config.get("proximal_mu", 0.0)
        if isinstance(mu, bool) or not isinstance(mu, int | float) or not 0 <= mu < math.inf:
            raise ValueError(f"config 'proximal_mu' must be a number >= 0, got {mu!r}")
        lr = _config_number(config, "lr", self.defaults["lr"], float)
        batch_size = _config_number(config, "batch_size", self.defaults["batch_size"], int)
        round_ = config.get("server_round", self._fits + 1)
        if isinstance(round_, bool) or not isinstance(round_, int) or round_ < 0:
            raise ValueError(f"config 'server_round' must be an int >= 0, got {round_!r}")
        set_arrays(self.model, parameters)
        self._fits += 1
        self._received.load_state_dict(self.model.state_dict())  # tested after training
        ds = self.dataset
        train_seed = int(np.random.SeedSequence([self.seed, round_]).generate_state(1)[0])
        train_epochs(
            self.model,
            ds.x_train,
            ds.y_train,
            epochs=epochs,
            lr=lr,
            batch_size=batch_size,
            seed=train_seed,
            proximal_mu=float(mu),
            anchor=parameters,
        )
        train_loss, train_acc = evaluate(self.model, ds.x_train, ds.y_train)
        _, received_acc = self._test(self._received)
        test_loss, test_acc = self._test(self.model)
        improved = self._best is None or test_acc > self._best
        if improved:
            meta = {
                "round": round_,
                "accuracy": test_acc,
                "test_loss": test_loss,
                "task": self.manifest.task,
                "timestamp": time.time(),
                "fingerprint": self.fingerprint,
                "split": self.split,
            }
            save_model(self.best_model_path, get_arrays(self.model), ds.stats, meta)
            self._best = test_acc
        assert self._best is not None
        metrics: Metrics = {
            "received_test_accuracy": received_acc,
            "train_loss": train_loss,
            "train_accuracy": train_acc,
            "test_loss": test_loss,
            "test_accuracy": test_acc,
            "best_test_accuracy": self._best,
            "improved": improved,
            "local_epochs": epochs,
            **({"proximal_mu": float(mu)} if mu else {}),
        }
        self._record("fit", round_, metrics)
        arrays = get_arrays(self.model)
        return {name: arrays[name] for name in parameters}, len(ds.y_train), metrics

    def evaluate(self, parameters: Arrays, config: Config) -> tuple[float, int, Metrics]:
        """Test ``parameters`` merged onto a copy of the local model; local state is unchanged.

        ``config["split"]``: ``test`` (the default, when the config names none), ``train`` (what
        the strategies' clustering probes ask for) or ``all`` (both). ``config["purpose"]``, if
        given (``assign``, ``scm``), is written to the history line with the split.
        """
        split = config.get("split", "test")
        ds = self.dataset
        if split == "test":
            x, y = ds.x_test, ds.y_test
        elif split == "train":
            x, y = ds.x_train, ds.y_train
        elif split == "all":
            x, y = np.concatenate([ds.x_train, ds.x_test]), np.concatenate([ds.y_train, ds.y_test])
        else:
            raise ValueError(f"config 'split' must be test, train or all, got {split!r}")
        model = copy.deepcopy(self.model)
        set_arrays(model, parameters)
        loss, acc = evaluate(model, x, y)
        metrics: Metrics = {"accuracy": acc, "num_test_runs": len(ds.test_keys), "split": split}
        server_round = config.get("server_round")
        purpose = config.get("purpose")
        self._record("evaluate", server_round if isinstance(server_round, int) else None,
                     {**metrics, "purpose": purpose} if isinstance(purpose, str) else metrics)
        return loss, len(y), metrics


def warm_up(num_threads: int = 1) -> float:
    """One small training step and one evaluation of the paper's CNN on random images.

    torch initialises its kernels and allocator lazily, and the first ``fit`` of a fresh process
    pays for it (about 1 s of CPU here, twice a steady fit). A fleet's parent calls this before
    forking (:mod:`kcfed.client.fleet`), so its clients inherit the work instead of each doing
    it. It sets ``num_threads`` first (with 1, no thread pool exists at fork time) and leaves
    torch's global random state as it found it. Returns the seconds it took.
    """
    t0 = time.perf_counter()
    torch.set_num_threads(num_threads)
    with torch.random.fork_rng(devices=[]):
        model = FaultCNN()
        rng = np.random.default_rng(0)
        x = rng.standard_normal((64, 1, 36, 36)).astype(np.float32)
        y = rng.integers(0, 4, 64).astype(np.int64)
        train_epochs(model, x, y, epochs=1, lr=1e-3, batch_size=32, seed=0)
        evaluate(model, x, y)
    return time.perf_counter() - t0


def make_client(data_dir: str, **kwargs: Any) -> FaultDiagnosisClient:
    """Build the default fault-diagnosis client on ``data_dir`` (keyword arguments as the class)."""
    return FaultDiagnosisClient(data_dir, **kwargs)


def train_base(
    data_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    epochs: int = 30,
    state_dir: str | os.PathLike[str] | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """Train a base model on reference factory folders (local training only).

    How prior knowledge enters KCFed (the paper's base models for P2 and G2): ``epochs`` local
    epochs from a fresh CNN, keeping the best test-accuracy model (A_max), written to ``out`` in
    the kept-model format (arrays, normalisation statistics, metadata with the task and
    accuracy), ready for ``kcfed-server base add``. Returns that metadata.

    Several folders (one task's recordings from several cells) train one model on all their
    runs, each folder's images normalised by its own statistics and its own runs held out for
    the test accuracy; the folders must record the same task and channels. The model keeps the
    first folder's statistics.
    """
    import tempfile

    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    dirs = ([Path(data_dir)] if isinstance(data_dir, (str, os.PathLike))
            else [Path(d) for d in data_dir])
    if not dirs:
        raise DataError("train-base needs at least one data folder")
    with tempfile.TemporaryDirectory(prefix="kcfed-train-base-") as tmp:
        clients = [FaultDiagnosisClient(
            d, state_dir=state_dir if state_dir is not None and i == 0 else Path(tmp) / str(i),
            **kwargs) for i, d in enumerate(dirs)]
        client = clients[0]
        if len(clients) > 1:
            first = client.manifest
            for d, other in zip(dirs[1:], clients[1:], strict=True):
                m = other.manifest
                if (m.task, tuple(m.channels)) != (first.task, tuple(first.channels)):
                    raise DataError(
                        f"{d}: task {m.task!r} with {len(m.channels)} channels, but {dirs[0]}"
                        f" records task {first.task!r} with {len(first.channels)}: a base"
                        " model is trained on one task's recordings in one channel set")
            client.dataset = pool_datasets([c.dataset for c in clients],
                                           [d.name for d in dirs])
            logger.info("base model of %s from %d folders: %d train images, %d test images",
                        first.task, len(dirs), len(client.dataset.y_train),
                        len(client.dataset.y_test))
        params = client.get_parameters({})
        metrics: Metrics = {}
        for epoch in range(1, epochs + 1):
            params, _, metrics = client.fit(params, {"local_epochs": 1, "server_round": epoch})
            logger.info("epoch %d/%d: test accuracy %.4f (best %.4f)", epoch, epochs,
                        metrics["test_accuracy"], metrics["best_test_accuracy"])
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        arrays, stats, meta = load_model(client.best_model_path)
        source: Any = str(dirs[0]) if len(dirs) == 1 else [str(d) for d in dirs]
        meta = {**meta, "origin": "prior", "epochs": epochs, "source": source}
        save_model(out, arrays, stats, meta)
    return {**meta, "last_test_accuracy": metrics.get("test_accuracy")}
