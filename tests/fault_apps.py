"""Toy clients for the fault tests (loaded with ``--app fault_apps:...``)."""

from __future__ import annotations

import time

from apps import ToyClient


class SlowInOneRound(ToyClient):
    """The toy client, but it takes ``slow_delay`` seconds over the fit of round ``slow_round``."""

    def __init__(self, slow_round: int, slow_delay: float, **kwargs) -> None:
        super().__init__(**kwargs)
        self.slow_round, self.slow_delay = int(slow_round), float(slow_delay)

    def fit(self, parameters, config):
        if config.get("server_round") == self.slow_round:
            time.sleep(self.slow_delay)
        return super().fit(parameters, config)


def make_slow_in_one_round(slow_round: int = 2, slow_delay: float = 6.0, target: float = 1.0,
                           delay: float = 0.0, size: int = 1000) -> SlowInOneRound:
    return SlowInOneRound(slow_round, slow_delay, target=target, delay=delay, size=size)
