"""The server: the round engine, the Strategy API with its built-ins, the state folder, the CLI.

It imports no torch: models are named numpy arrays, and a client supplies the initial ones when
the strategy has none.
"""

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
