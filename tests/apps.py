"""A user's own client and strategy, as a user would write them (loaded by --app and --strategy)."""

from __future__ import annotations

import time

import numpy as np

from kcfed.client import NumPyClient
from kcfed.server.strategy import FedAvg


class ToyClient(NumPyClient):
    """Pulls its parameters towards ``target``; optionally slow, to be killed mid-round."""

    def __init__(self, target: float = 1.0, delay: float = 0.0, size: int = 1000) -> None:
        self.target, self.delay, self.size = float(target), float(delay), int(size)

    def get_parameters(self, config):
        return {"w": np.zeros(self.size, np.float32)}

    def fit(self, parameters, config):
        if self.delay:
            time.sleep(self.delay)
        w = parameters["w"]
        return {"w": w + 0.5 * (self.target - w)}, 10, {"train_loss": float(np.abs(w).mean())}

    def evaluate(self, parameters, config):
        loss = float(np.abs(parameters["w"] - self.target).mean())
        return loss, 10, {"accuracy": float(np.exp(-loss))}


def make_client(target: float = 1.0, delay: float = 0.0, size: int = 1000) -> ToyClient:
    return ToyClient(target, delay, size)


class HalfStepFedAvg(FedAvg):
    """A user's strategy: FedAvg with a fixed server learning rate and its own metric."""

    name = "half-step"

    def __init__(self, *, tag: str = "custom", **kwargs) -> None:
        super().__init__(server_lr=0.5, **kwargs)
        self.tag = tag

    def aggregate_fit(self, server_round, results, failures):
        metrics = super().aggregate_fit(server_round, results, failures)
        metrics["tag"] = self.tag
        return metrics
