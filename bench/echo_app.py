"""Echo clients for the overhead benchmarks: they return what they receive, without training.

``--app bench.echo_app:make_client --app-arg hidden=256`` (the paper's CNN shapes),
``hidden=2560`` (22 MB), or ``size=N`` (one flat array of N float32). ``jitter=0.001`` adds a
seeded normal change of that scale to what it returns (a delta that is not zero, for compression).
No torch: the time measured is the framework's, not a model's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.common import cnn_arrays
from kcfed.client import NumPyClient

__all__ = ["EchoClient", "make_client"]


class EchoClient(NumPyClient):
    """``fit`` returns the received parameters unchanged; ``evaluate`` returns a fixed loss.

    It only reads them, so it takes them without the runtime's copy (``copy_parameters``), as
    kcfed's default client does.
    """

    copy_parameters = False

    def __init__(self, hidden: int = 256, seed: int = 0, size: int = 0,
                 jitter: float = 0.0) -> None:
        self.hidden = int(hidden)
        self.seed = int(seed)
        self.size = int(size)
        self.jitter = float(jitter)
        self._rng = np.random.default_rng(self.seed)

    def get_parameters(self, config: dict[str, Any]) -> dict[str, np.ndarray]:
        if self.size > 0:  # one flat array of ``size`` float32 (the swarm's light model)
            return {"w": np.zeros(self.size, np.float32)}
        return cnn_arrays(self.hidden, self.seed)

    def fit(
        self, parameters: dict[str, np.ndarray], config: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], int, dict[str, Any]]:
        if self.jitter > 0:
            return {k: v + self._rng.normal(0.0, self.jitter, v.shape).astype(v.dtype)
                    for k, v in parameters.items()}, 10, {}
        return parameters, 10, {}

    def evaluate(
        self, parameters: dict[str, np.ndarray], config: dict[str, Any]
    ) -> tuple[float, int, dict[str, Any]]:
        return 0.0, 10, {}


def make_client(hidden: int = 256, seed: int = 0, size: int = 0,
                jitter: float = 0.0) -> EchoClient:
    """The ``--app`` factory (``size > 0``: one flat array of that many float32 instead)."""
    return EchoClient(int(hidden), int(seed), int(size), float(jitter))
