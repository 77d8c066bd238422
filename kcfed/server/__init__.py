"""The server: the round engine, the Strategy API with its built-ins, the state folder, the CLI.

It imports no torch: models are named numpy arrays, and a client supplies the initial ones when
the strategy has none. Its names are imported on first use: ``import kcfed.server.strategy``
loads the strategies alone, not the engine, zenoh or :func:`run_server`.
"""

from typing import TYPE_CHECKING

from kcfed._lazy import lazy_exports

if TYPE_CHECKING:
    from kcfed.server.app import run_server
    from kcfed.server.engine import NotEnoughClientsError, RoundEngine
    from kcfed.server.memory import MemoryTransport
    from kcfed.server.state import ServerState
    from kcfed.server.strategy import (
        ClientRes,
        Failure,
        FedAvg,
        Strategy,
        TaskIns,
        load_strategy,
    )

__all__ = [
    "ClientRes",
    "Failure",
    "FedAvg",
    "MemoryTransport",
    "NotEnoughClientsError",
    "RoundEngine",
    "ServerState",
    "Strategy",
    "TaskIns",
    "load_strategy",
    "run_server",
]

__getattr__, __dir__ = lazy_exports(__name__, {
    "kcfed.server.app": ("run_server",),
    "kcfed.server.engine": ("NotEnoughClientsError", "RoundEngine"),
    "kcfed.server.memory": ("MemoryTransport",),
    "kcfed.server.state": ("ServerState",),
    "kcfed.server.strategy": (
        "ClientRes", "Failure", "FedAvg", "Strategy", "TaskIns", "load_strategy",
    ),
})
