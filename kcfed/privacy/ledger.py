"""A client's side of differential privacy: privatize its fits, count their cost, keep a budget.

:class:`ClientPrivacy` is what the client's task loop consults (:func:`privacy_for`):

- before a fit, :meth:`ClientPrivacy.before_fit` reads the DP parameters the server put in the
  fit config (:data:`~kcfed.privacy.mechanism.CONFIG_KEYS`) and, when this client has a budget,
  raises :class:`PrivacyBudgetError` (the task's error reply names the budget) if the fit would
  take the client's epsilon past it, or if the server asked for a fit without DP;
- after it, :meth:`ClientPrivacy.after_fit` clips and noises the new arrays
  (:func:`~kcfed.privacy.mechanism.privatize_update`), records the release and returns the
  metrics that go into the reply: ``dp_epsilon`` (this client's epsilon after this fit, all its
  DP fits composed, at ``dp_delta``; left out if infinite), ``dp_fits``,
  ``dp_noise_multiplier``, ``dp_clip_norm``, ``dp_clipped`` (whether the delta was scaled
  down);
- :meth:`ClientPrivacy.check_upload` refuses, for a client with a budget, a ``get_parameters``
  that would send its un-noised model (KCFed's ``model="best"`` upload, or any once it has
  trained).

The releases are kept in ``<state_dir>/privacy.json`` (``<data>/kcfed-client/`` for the
command-line client), written atomically before the reply leaves, so a restarted client keeps
what it spent. A fit that is retried (a server restart, a resumed round) is a new release and
is counted again.
"""

from __future__ import annotations

import json
import math
import os
import threading
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.atomic import write_json
from kcfed.buffers import Arrays
from kcfed.errors import KcfedError, StateError
from kcfed.privacy.accountant import epsilon
from kcfed.privacy.mechanism import DEFAULT_DELTA, DPSettings, privatize_update

__all__ = ["LEDGER_NAME", "ClientPrivacy", "PrivacyBudgetError", "attach", "privacy_for"]

LEDGER_NAME = "privacy.json"


class PrivacyBudgetError(KcfedError):
    """This client refuses a task: it would spend more privacy than its budget allows."""


class ClientPrivacy:
    """One client's DP releases, optionally persisted and limited by a budget.

    Args:
        state_dir: where ``privacy.json`` is kept (``None``: in memory only).
        budget: the largest epsilon this client may reach (``None``: no limit; fits then
            follow whatever the server asks, with or without DP).
        delta: the delta epsilon is stated at.
    """

    def __init__(
        self, state_dir: str | os.PathLike[str] | None = None, *, budget: float | None = None,
        delta: float = DEFAULT_DELTA, rng: np.random.Generator | None = None,
    ) -> None:
        if budget is not None and not (math.isfinite(budget) and budget > 0):
            raise ValueError(f"the privacy budget must be a positive number, got {budget!r}")
        if not 0 < delta < 1:
            raise ValueError(f"delta must be in (0, 1), got {delta!r}")
        self.path = None if state_dir is None else Path(state_dir) / LEDGER_NAME
        self.budget = None if budget is None else float(budget)
        self.delta = float(delta)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.releases: dict[float, int] = {}  # noise multiplier -> DP fits sent with it
        self._lock = threading.Lock()
        if self.path is not None and self.path.exists():
            self._load(self.path)

    def _load(self, path: Path) -> None:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            releases = {float(nm): int(n) for nm, n in doc["releases"]}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise StateError(f"{path}: not a kcfed privacy ledger ({exc}); it records the"
                             " privacy this client spent, so it is not replaced") from None
        if any(n < 0 or nm < 0 for nm, n in releases.items()):
            raise StateError(f"{path}: negative entries in the privacy ledger")
        self.releases = releases

    def _save(self) -> None:
        if self.path is not None:
            write_json(self.path, {
                "releases": sorted([nm, n] for nm, n in self.releases.items()),
                "delta": self.delta,
                "epsilon": self.spent(),
            })

    @property
    def fits(self) -> int:
        """The DP fits this client has sent."""
        return sum(self.releases.values())

    def spent(self, extra: float | None = None) -> float:
        """Epsilon at :attr:`delta` of the fits sent (and of one more with noise multiplier
        ``extra``)."""
        releases = dict(self.releases)
        if extra is not None:
            releases[extra] = releases.get(extra, 0) + 1
        return epsilon(releases.items(), self.delta)

    def _budget_text(self) -> str:
        return f"--dp-budget {self.budget:g} at delta {self.delta:g}"

    def before_fit(self, config: Mapping[str, Any]) -> DPSettings | None:
        """The DP a fit with ``config`` asks for (``None``: none); :class:`PrivacyBudgetError`
        if this client's budget does not allow the fit."""
        settings = DPSettings.from_config(config)
        if self.budget is None:
            return settings
        if settings is None:
            raise PrivacyBudgetError(
                f"this client has a privacy budget ({self._budget_text()}) and the server asked"
                " for a fit without differential privacy (start it with --dp ...)")
        after = self.spent(settings.noise_multiplier)
        if after > self.budget:
            raise PrivacyBudgetError(
                f"privacy budget exhausted: one more fit would take this client's epsilon to"
                f" {after:.4g}, past {self._budget_text()} ({self.fits} DP fits spent"
                f" {self.spent():.4g})")
        return settings

    def after_fit(
        self, settings: DPSettings, sent: Mapping[str, np.ndarray],
        new: Mapping[str, np.ndarray],
    ) -> tuple[Arrays, dict[str, Any]]:
        """``new`` privatized against ``sent``, the release recorded (and persisted), and the
        metrics for the reply."""
        with self._lock:
            out, scale = privatize_update(sent, new, settings, self.rng)
            nm = settings.noise_multiplier
            self.releases[nm] = self.releases.get(nm, 0) + 1
            self._save()
            eps = self.spent()
        metrics: dict[str, Any] = {"dp_epsilon": eps} if math.isfinite(eps) else {}
        return out, {
            **metrics,  # an infinite epsilon (negligible noise) is not a metric: left out
            "dp_delta": self.delta,
            "dp_fits": self.fits,
            "dp_noise_multiplier": nm,
            "dp_clip_norm": settings.clip_norm,
            "dp_clipped": scale < 1.0,
        }

    def check_upload(self, op: str, config: Mapping[str, Any]) -> None:
        """:class:`PrivacyBudgetError` if a budgeted client would send its un-noised model."""
        if self.budget is None or op != "get_parameters":
            return
        if config.get("model") == "best" or self.fits > 0:
            raise PrivacyBudgetError(
                f"this client has a privacy budget ({self._budget_text()}) and does not send"
                " its trained model without noise (get_parameters)")


_attached: weakref.WeakKeyDictionary[Any, ClientPrivacy] = weakref.WeakKeyDictionary()
_attached_strong: dict[int, tuple[Any, ClientPrivacy]] = {}


def attach(client: Any, privacy: ClientPrivacy) -> None:
    """Make ``privacy`` the ledger the task loop uses for ``client``."""
    try:
        _attached[client] = privacy
    except TypeError:  # not weak-referenceable
        _attached_strong[id(client)] = (client, privacy)


def privacy_for(client: Any) -> ClientPrivacy:
    """The ledger of ``client``: the one :func:`attach` gave it, else a new in-memory one
    without a budget (kept for the client's lifetime)."""
    try:
        found = _attached.get(client)
    except TypeError:
        kept = _attached_strong.get(id(client))
        found = kept[1] if kept is not None else None
    if found is None:
        found = ClientPrivacy()
        attach(client, found)
    return found
