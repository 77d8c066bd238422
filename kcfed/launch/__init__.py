"""Federations on loopback: a server and its clients as separate OS processes, stopped by PID.

:class:`Federation` starts the same CLIs a user runs (``kcfed-server``, ``kcfed-client``) on
``127.0.0.1`` at a port chosen at run time, with multicast scouting off, and bounds every wait.
:func:`run_federation` runs one on factory folders to its end and returns the metrics log;
:func:`train_base_models` trains and registers base models. The demo (``kcfed-sim demo``), the
experiments, the benchmarks and the tests share this package. It imports the standard library
only: no zenoh, no torch, no pybullet.
"""

from kcfed.launch.federation import (
    FederationResult,
    accuracy_table,
    plot_rounds,
    run_federation,
    train_base_models,
)
from kcfed.launch.launcher import Federation, LaunchError, Proc, free_port

__all__ = [
    "Federation",
    "FederationResult",
    "LaunchError",
    "Proc",
    "accuracy_table",
    "free_port",
    "plot_rounds",
    "run_federation",
    "train_base_models",
]
