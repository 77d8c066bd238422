"""Epsilon of composed Gaussian releases, from Google's ``dp-accounting`` RDP accountant.

kcfed writes no accountant of its own: :func:`epsilon` composes one
``dp_accounting.GaussianDpEvent(noise_multiplier)`` per release in a
``dp_accounting.rdp.RdpAccountant`` (add-or-remove-one neighbouring relation, the library's
default orders) and asks it for epsilon at ``delta``.

No sampling amplification is claimed: a client's delta is released in every round it fits
(sampling rate 1: kcfed's strategies send every fit to the clients they choose by name, not by a
Poisson draw), so each release is composed as a plain Gaussian mechanism. ``dp-accounting`` is
imported when :func:`epsilon` is first called (``pip install 'kcfed[privacy]'``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from kcfed.errors import KcfedError

__all__ = ["epsilon"]


def _dp_accounting() -> Any:
    try:
        import dp_accounting
        from dp_accounting.rdp import rdp_privacy_accountant
    except ImportError:
        raise KcfedError("differential privacy needs the dp-accounting package:"
                         " pip install 'kcfed[privacy]'") from None
    return dp_accounting, rdp_privacy_accountant


def epsilon(
    releases: Iterable[tuple[float, int]], delta: float,
    orders: Sequence[float] | None = None,
) -> float:
    """Epsilon at ``delta`` of ``count`` Gaussian releases of each ``(noise_multiplier, count)``
    (noise std over L2 sensitivity), composed; ``inf`` if one has noise multiplier 0, ``0.0``
    when there are none. ``orders``: RDP orders (default: the library's)."""
    dp_accounting, rdp = _dp_accounting()
    releases = [(float(nm), int(count)) for nm, count in releases]
    events = [dp_accounting.SelfComposedDpEvent(dp_accounting.GaussianDpEvent(float(nm)),
                                                int(count))
              for nm, count in releases if count > 0]
    if not events:
        return 0.0
    if any(nm <= 0 for nm, count in releases if count > 0):
        return math.inf
    acc = rdp.RdpAccountant(orders) if orders is not None else rdp.RdpAccountant()
    acc.compose(dp_accounting.ComposedDpEvent(events))
    return float(acc.get_epsilon(delta))
