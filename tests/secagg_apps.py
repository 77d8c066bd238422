"""A cheap client for the secure-aggregation tests over zenoh: its delta is a seeded pattern, not
a constant, so a spy's capture can be correlated with it."""

from __future__ import annotations

import numpy as np

from kcfed.client import NumPyClient

SIZE = 2000


def target(seed: int) -> np.ndarray:
    """Client ``seed``'s target: the first round's delta is half of it (w starts at 0)."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, SIZE).astype(np.float32)


class PatternClient(NumPyClient):
    """Pulls ``w`` halfway towards its own target; ``n`` examples."""

    def __init__(self, seed: int, n: int) -> None:
        self.target, self.n = target(seed), int(n)

    def get_parameters(self, config):
        return {"w": np.zeros(SIZE, np.float32)}

    def fit(self, parameters, config):
        w = parameters["w"]
        return {"w": w + 0.5 * (self.target - w)}, self.n, {"seed_n": float(self.n)}

    def evaluate(self, parameters, config):
        return float(np.abs(parameters["w"] - self.target).mean()), self.n, {}


def make_client(seed: int = 0, n: int = 10) -> PatternClient:
    return PatternClient(int(seed), int(n))
