"""Differential privacy for kcfed: DP-FedAvg's clipping and Gaussian noise, the accountant, and a
client's privacy budget (``docs/privacy.md``); and secure aggregation's state machines
(:mod:`kcfed.privacy.secagg`, on ``cryptography``; the round engine runs them with
``--secure-aggregation``).

numpy only at import; ``dp-accounting`` (``pip install 'kcfed[privacy]'``) is imported when an
epsilon is first computed.
"""

from typing import TYPE_CHECKING

from kcfed._lazy import lazy_exports

if TYPE_CHECKING:
    from kcfed.privacy.accountant import epsilon
    from kcfed.privacy.ledger import ClientPrivacy, PrivacyBudgetError, attach, privacy_for
    from kcfed.privacy.mechanism import (
        DEFAULT_DELTA,
        DPSettings,
        add_gaussian_noise,
        clip_delta,
        delta_norm,
        noise_std,
        parse_dp,
        privatize_update,
    )

__all__ = [
    "DEFAULT_DELTA",
    "ClientPrivacy",
    "DPSettings",
    "PrivacyBudgetError",
    "add_gaussian_noise",
    "attach",
    "clip_delta",
    "delta_norm",
    "epsilon",
    "noise_std",
    "parse_dp",
    "privacy_for",
    "privatize_update",
]

__getattr__, __dir__ = lazy_exports(__name__, {
    "kcfed.privacy.accountant": ("epsilon",),
    "kcfed.privacy.ledger": ("ClientPrivacy", "PrivacyBudgetError", "attach", "privacy_for"),
    "kcfed.privacy.mechanism": ("DEFAULT_DELTA", "DPSettings", "add_gaussian_noise", "clip_delta",
                                "delta_norm", "noise_std", "parse_dp", "privatize_update"),
})
