"""A client for the compression tests (loaded with --app): pulls each parameter halfway to a
target that differs per parameter, so int8 and top-k have something to lose."""

from __future__ import annotations

import numpy as np

from kcfed.client import NumPyClient


class RampClient(NumPyClient):
    """``w`` moves halfway to ``scale * linspace(-1, 2, size)`` each fit."""

    def __init__(self, scale: float = 1.0, size: int = 1000) -> None:
        self.target = (scale * np.linspace(-1.0, 2.0, int(size))).astype(np.float32)

    def get_parameters(self, config):
        return {"w": np.zeros(self.target.size, np.float32)}

    def fit(self, parameters, config):
        w = parameters["w"]
        return {"w": w + 0.5 * (self.target - w)}, 10, {}

    def evaluate(self, parameters, config):
        return float(np.abs(parameters["w"] - self.target).mean()), 10, {}


def make_client(scale: float = 1.0, size: int = 1000) -> RampClient:
    return RampClient(scale, size)
