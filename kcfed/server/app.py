"""``run_server``: open one zenoh session, run the round engine, close everything."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kcfed import malloc
from kcfed.errors import StateError, StrategyError
from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES
from kcfed.protocol.compress import parse_codec
from kcfed.protocol.keys import DEFAULT_FEDERATION, Keys
from kcfed.protocol.link import NO_SHM, Session, build_config, open_session
from kcfed.protocol.messages import KCFED_LAYOUT, DataLayout
from kcfed.protocol.zenoh_transport import ZenohServerTransport
from kcfed.server.engine import NoFitError, RoundEngine
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.secure import NEEDS_CRYPTOGRAPHY, SecureSettings, check_secure
from kcfed.server.state import ServerState
from kcfed.server.strategy import Strategy, load_strategy
from kcfed.server.strategy.base import Arrays

if TYPE_CHECKING:
    from kcfed.privacy.mechanism import DPSettings

log = logging.getLogger(__name__)

__all__ = ["run_server"]


def private_strategy_args(strategy: Any, args: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The arguments to rebuild ``strategy`` with under DP or secure aggregation: ``kam=false``
    added when it accumulates knowledge (KAM uploads a Tag=0 client's own model, which both
    exist to keep from the server) and ``args`` do not name ``kam``; ``None``: keep it as built
    (an explicit ``kam=true`` is then refused with the reason)."""
    if not getattr(strategy, "kam", False) or "kam" in (args or {}):
        return None
    return {**(args or {}), "kam": False}


def run_server(
    strategy: str | Strategy = "fedavg",
    *,
    strategy_args: Mapping[str, Any] | None = None,
    num_rounds: int = 10,
    min_clients: int = 2,
    round_timeout: float = 600.0,
    join_timeout: float = 300.0,
    state_dir: str | Path | None = None,
    registry_dir: str | Path | None = None,
    keep_checkpoints: int = 3,
    reset: bool = False,
    listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
    connect: Sequence[str] = (),
    mode: str = "router",
    federation: str = DEFAULT_FEDERATION,
    config_file: str | None = None,
    zenoh_overrides: Mapping[str, Any] | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    lease_ms: int | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    monitor: Callable[[dict[str, Any]], None] | None = None,
    session: Session | None = None,
    max_parallel: int | None = None,
    max_inflight_bytes: int | str | None = "auto",
    shm: bool = True,
    data_layout: DataLayout | None = KCFED_LAYOUT,
    dp: DPSettings | None = None,
    compress: str = "none",
    secure: SecureSettings | None = None,
) -> dict[str, Arrays]:
    """Run a federation and return the final global model(s) by name.

    ``strategy`` is a :class:`~kcfed.server.strategy.Strategy`, a built-in name (``fedavg``) or
    ``package.module:Class`` built with ``strategy_args`` (checked against its signature first).
    With ``state_dir`` every round is checkpointed (the last ``keep_checkpoints`` are kept; 0:
    all) and a folder that already holds completed rounds is resumed from. The folder is locked
    for this process, and a resume with another strategy, other ``strategy_args`` or fewer
    ``num_rounds`` than it completed is refused (:class:`~kcfed.errors.StateError`), all before
    zenoh is opened; ``reset`` starts the folder afresh instead
    (:meth:`~kcfed.server.state.ServerState.reset`). The base-model
    registry (KCFed's knowledge) is ``registry_dir``, by default ``<state_dir>/base-models``.
    ``lease_ms`` is the zenoh lease this server announces: how soon *clients* see a frozen server
    gone (a frozen client is seen gone after the lease the client announces: its ``--lease-ms``).
    ``on_record`` gets every metrics record, ``monitor`` the engine's live snapshots
    (:meth:`RoundEngine.snapshot`; what the dashboard shows). ``max_parallel`` caps the tasks
    out at once and ``max_inflight_bytes`` the replies in flight (:class:`RoundEngine`: past
    it, clients hold their answers until pulled); ``shm=False`` turns off zenoh's shared-memory
    transport and kcfed's shared-memory payloads (many local sessions; see docs/cli.md).
    ``data_layout`` is the federation's: a client whose hello says another one is refused
    (``None``: not checked; the default is kcfed's factory-folder layout). ``compress`` is the
    federation's update compression (``none``, ``fp16``, ``int8``, ``topk:F``;
    :mod:`kcfed.protocol.compress`). The process keeps
    freed model-sized buffers for the next round (:func:`kcfed.malloc.tune`). A run whose rounds
    brought not one successful fit raises :class:`~kcfed.server.engine.NoFitError` at its end
    (the state folder keeps what it recorded). ``dp`` wraps the strategy in differential
    privacy (:class:`~kcfed.server.strategy.dp.DPStrategy`; recorded with the strategy's
    arguments as ``dp``, so a resume must give the same). ``secure`` turns on secure aggregation
    (:mod:`kcfed.server.secure`; recorded as ``secagg``): a strategy, codec or ``dp`` that needs
    single deltas is refused (:class:`~kcfed.errors.StrategyError`) before anything is opened.
    Under ``dp`` or ``secure``, KCFed's knowledge accumulation is off (``kam=false``, recorded
    with the arguments) unless ``strategy_args`` names ``kam``; ``kam=true`` is refused.
    """
    malloc.tune()
    codec = parse_codec(compress)  # a bad spec fails before anything is opened
    strat = load_strategy(strategy, strategy_args)
    private = "--secure-aggregation" if secure is not None else "--dp" if dp is not None else ""
    if private and isinstance(strategy, str):
        kam_off = private_strategy_args(strat, strategy_args)
        if kam_off is not None:
            log.warning("%s: KCFed's knowledge accumulation is off (kam=false): it would upload"
                        " Tag=0 clients' own models to the server", private)
            strategy_args = kam_off
            strat = load_strategy(strategy, strategy_args)
    if dp is not None:
        from kcfed.server.strategy.dp import DPStrategy

        strat = DPStrategy(strat, dp)
    if secure is not None:
        try:
            import cryptography  # noqa: F401  (kcfed[privacy])
        except ImportError:
            raise StrategyError(NEEDS_CRYPTOGRAPHY) from None
        try:
            check_secure(strat, codec.spec)
        except ValueError as exc:
            raise StrategyError(str(exc)) from None
    spec = strategy if isinstance(strategy, str) else type(strategy).__name__
    args = dict(strategy_args or {}) if isinstance(strategy, str) else None
    if args is not None and dp is not None:
        args["dp"] = dataclasses.asdict(dp)
    if args is not None and secure is not None:
        args["secagg"] = dataclasses.asdict(secure)
    state = ServerState(state_dir, keep_checkpoints=keep_checkpoints) if state_dir else None
    if reset and state is None:
        raise StateError("reset needs a state folder (--state)")
    if state is not None:
        state.lock()
    try:
        if state is not None:
            if reset:
                removed = state.reset()
                if removed:
                    log.info("state folder %s reset (removed %s)", state.root, ", ".join(removed))
            state.check_resume(spec, args, num_rounds)
        if registry_dir is None and state_dir is not None:
            registry_dir = Path(state_dir) / "base-models"
        registry = BaseModelRegistry(registry_dir) if registry_dir is not None else None
        own = session is None
        if session is None:
            conf = build_config(
                mode=mode,
                connect=connect,
                listen=listen,
                config_file=config_file,
                lease_ms=lease_ms,
                overrides={**({} if shm else NO_SHM), **(zenoh_overrides or {})},
            )
            session = open_session(conf, what=f"listening on {', '.join(listen)}" if listen else "")
        transport = ZenohServerTransport(
            session, Keys(federation), max_message_bytes=max_message_bytes, shm=shm
        )
        try:
            engine = RoundEngine(
                strat,
                transport,
                num_rounds=num_rounds,
                min_clients=min_clients,
                round_timeout=round_timeout,
                join_timeout=join_timeout,
                state=state,
                strategy_spec=spec,
                strategy_args=args,
                on_record=on_record,
                registry=registry,
                monitor=monitor,
                max_parallel=max_parallel,
                max_inflight_bytes=max_inflight_bytes,
                data_layout=data_layout,
                compress=codec,
                secure=secure,
            )
            models = engine.run()
            why = engine.no_fit_reason()
            if why is not None:
                raise NoFitError(why)
            return models
        finally:
            transport.close()
            if own:
                session.close()
    finally:
        if strat is not strategy and isinstance(strat, Strategy):
            strat.close()  # built here from its spec: the server owns it
        if state is not None:
            state.unlock()
