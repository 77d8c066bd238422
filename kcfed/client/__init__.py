"""Clients: the NumPyClient-shaped API, the zenoh task loop, the default fault-diagnosis client.

``kcfed.client`` itself imports no torch; the default client lives in :mod:`kcfed.client.fault`.
Its names are imported on first use, and zenoh only when a network is: :class:`NumPyClient` and
:class:`ClientLoop` load no zenoh, :func:`run_client` loads it when called.
"""

from typing import TYPE_CHECKING

from kcfed._lazy import lazy_exports

if TYPE_CHECKING:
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

__getattr__, __dir__ = lazy_exports(__name__, {
    "kcfed.client.api": ("NumPyClient", "check_evaluate_return", "check_fit_return"),
    "kcfed.client.app": ("default_client_id", "run_client"),
    "kcfed.client.runtime": ("ClientLoop", "handle_task"),
})
