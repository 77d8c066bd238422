"""Clients: the NumPyClient-shaped API, the zenoh task loop, the default fault-diagnosis client.

``kcfed.client`` itself imports no torch; the default client lives in :mod:`kcfed.client.fault`.
"""

from kcfed.client.api import NumPyClient, check_evaluate_return, check_fit_return
from kcfed.client.app import default_client_id, run_client
from kcfed.client.runtime import ClientLoop, handle_task

__all__ = [
    "ClientLoop",
    "NumPyClient",
    "check_evaluate_return",
    "check_fit_return",
    "default_client_id",
    "handle_task",
    "run_client",
]
