"""Run unmodified Flower (``flwr`` 1.42) clients and strategies over kcfed.

Both ends are adapters; nothing of Flower's transport is used:

- :mod:`kcfed.flower.client`: ``kcfed-client --app mod:client_fn`` (a Flower ``client_fn(context)``
  returning a ``NumPyClient`` or ``Client``) or ``--app mod:app`` (a ``flwr.clientapp.ClientApp``)
  becomes a kcfed client. The ``client_fn`` gets a real ``flwr.common.Context`` whose
  ``node_config`` holds ``data-path`` (the ``--data`` folder) and every ``--app-arg key=value``.
- :mod:`kcfed.flower.server`: ``kcfed-server --strategy flwr:FedProx --strategy-arg
  proximal_mu=0.1`` (a built-in of ``flwr.server.strategy``) or ``--strategy flwr:mod:obj`` (a
  ``flwr.server.strategy.Strategy`` object, class or factory) becomes a kcfed strategy.

Flower's positional arrays travel as kcfed's named arrays ``0000``, ``0001``, ... (their order
is their name); a Flower ``bytes`` config or metric value travels base64-encoded under a
``flwr-bytes:`` key (:mod:`kcfed.flower.convert`). Fit replies are deltas on the wire; the
strategy adapter adds each back to what it sent, so the Flower strategy sees parameters.
Importing this package imports ``flwr`` (1.42; ``pip install 'flwr==1.42.*'``).
"""

from kcfed.flower.convert import FlowerError

__all__ = ["FlowerError"]
