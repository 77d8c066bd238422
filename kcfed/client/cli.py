"""``kcfed-client``: serve one factory's data folder in a federation (zenoh's own flag names)."""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from types import MappingProxyType
from typing import Any

import typer

from kcfed.cli import network as net
from kcfed.cli.common import (
    fail,
    parse_pairs,
    run_app,
    setup_logging,
    terminate_as_interrupt,
    user_errors,
)

log = logging.getLogger("kcfed.client")

app = typer.Typer(
    add_completion=False,
    rich_markup_mode=None,  # plain help: rich markup would drop "[default: ...]" from it
    help=(
        "Join a kcfed federation with one factory's data folder.\n\n"
        "Example: kcfed-client --connect tcp/127.0.0.1:7447 --data ./factory1\n\n"
        "Only model parameters, deltas and metrics leave this process; the recordings stay in"
        " --data. Your own client: --app mypkg.mymodule:make_client (a NumPyClient factory), or a"
        " Flower app unmodified: --app mypkg.client:client_fn or mypkg.client:app (a ClientApp)."
    ),
)


def import_app(spec: str) -> Callable[..., Any]:
    """Import the factory of ``package.module:factory``, from the current directory too.

    As uvicorn and Flower do, the current directory comes first on ``sys.path``: ``--app
    mypkg.mod:make`` finds ``./mypkg/mod.py``.
    """
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        fail(f"--app {spec!r}: use package.module:function")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        fail(f"--app {spec!r}: cannot import it ({exc})")
    if not callable(factory):
        fail(f"--app {spec!r}: {attr} is a {type(factory).__name__}, not a function or class")
    return factory


def build_app_client(
    factory: Callable[..., Any], spec: str, data: Path | None, app_args: dict[str, Any]
) -> Any:
    """Call an ``--app`` factory (with ``data_dir`` if it takes one); check the client's shape."""
    kwargs = dict(app_args)
    if data is not None:
        try:
            params = inspect.signature(factory).parameters
        except (TypeError, ValueError):
            params = MappingProxyType({})
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        if "data_dir" in params or takes_any:
            kwargs["data_dir"] = str(data)
        elif "data" in params:
            kwargs["data"] = str(data)
    try:
        client = factory(**kwargs)
    except TypeError as exc:
        fail(f"--app {spec!r}: cannot build the client ({exc})")
    for hook in ("get_parameters", "fit", "evaluate"):
        if not callable(getattr(client, hook, None)):
            fail(f"--app {spec!r} returned a {type(client).__name__} without {hook}()")
    return client


def is_flower_target(obj: Any) -> bool:
    """Whether an ``--app`` target is a Flower app: an object of ``flwr``'s (a ``ClientApp``) or
    a ``client_fn(context)``; told without importing flwr."""
    if type(obj).__module__.partition(".")[0] == "flwr":
        return True
    if isinstance(obj, type):
        return False
    try:
        return list(inspect.signature(obj).parameters) == ["context"]
    except (TypeError, ValueError):
        return False


def build_flower_app_client(
    target: Any, spec: str, client_id: str, data: Path | None, app_args: dict[str, Any]
) -> Any:
    """A kcfed client around a Flower ``client_fn`` or ``ClientApp`` (:mod:`kcfed.flower`)."""
    try:
        from kcfed.flower.client import build_flower_client
    except ImportError as exc:
        fail(f"--app {spec!r} is a Flower app: install flwr 1.42"
             f" (pip install 'flwr==1.42.*'): {exc}", 1)
    return build_flower_client(target, client_id, data, app_args)


def load_app(spec: str, data: Path | None, app_args: dict[str, Any]) -> Any:
    """Import ``package.module:factory`` and call it (with ``data_dir`` if it takes one)."""
    return build_app_client(import_app(spec), spec, data, app_args)


def _ids(folders: list[Path], given: list[str]) -> list[str]:
    """One distinct, valid client id per folder (or one for an ``--app`` without ``--data``)."""
    from kcfed.client.app import default_client_id
    from kcfed.protocol.messages import check_id

    ids = list(given)
    if not ids:
        ids = [default_client_id(folder=f) for f in folders] or [default_client_id("client")]
    if len(folders) > 1 and len(ids) != len(folders):
        fail(f"--id: give one per --data ({len(folders)}), or none")
    if len(folders) <= 1 and len(ids) > 1:
        fail("--id: one client id per --data folder")
    for cid in ids:
        try:
            check_id(cid)
        except ValueError as exc:
            fail(f"--id: {exc}")
    seen: dict[str, Path] = {}
    for cid, folder in zip(ids, folders, strict=False):
        if cid in seen:
            how = "--data given twice" if seen[cid].resolve() == folder.resolve() else "--id"
            fail(f"client ids must be distinct: {cid!r} for both {seen[cid]} and {folder} ({how})")
        seen[cid] = folder
    return ids


@app.callback(invoke_without_command=True)
def main_command(
    ctx: typer.Context,
    data: list[Path] = typer.Option(
        None, "--data", "-d",
        help="This factory's data folder; repeat it to fork one client process per folder.",
    ),
    connect: list[str] = net.CLIENT_CONNECT,
    listen: list[str] = net.CLIENT_LISTEN,
    mode: str = net.CLIENT_MODE,
    config: Path = net.CONFIG,
    client_id: list[str] = typer.Option(
        None, "--id",
        help="This client's id (stable across restarts; one per --data) [default:"
        " <host>-<folder>-<6 hex digits of the folder's path>].",
    ),
    federation: str = typer.Option("default", "--federation", help="Federation name."),
    tls_ca: Path = net.TLS_CA,
    tls_cert: Path = net.TLS_CERT,
    tls_key: Path = net.TLS_KEY,
    mtls: bool = net.MTLS,
    user: str = net.USER,
    password: str = net.PASSWORD,
    app_spec: str = typer.Option(
        None, "--app",
        help="Your own client: package.module:factory, or a Flower client_fn or ClientApp.",
    ),
    app_arg: list[str] = typer.Option(None, "--app-arg", help="key=value for --app (repeatable)."),
    join_timeout: float = typer.Option(
        60.0, "--join-timeout", min=0, help="Seconds to wait for the server (0: forever)."
    ),
    lease_ms: int = net.CLIENT_LEASE_MS,
    stay: bool = typer.Option(False, "--stay", help="Keep serving after the federation ends."),
    slots: int = typer.Option(
        None, "--slots", min=0,
        help="With several --data: at most N of them train or evaluate at once"
        " [default: the CPU cores; 0: no limit].",
    ),
    shm: bool = typer.Option(
        True, "--shm/--no-shm", help="Zenoh shared memory with peers on this host."
    ),
    test_fraction: float = typer.Option(0.25, "--test-fraction", help="Runs held out per state."),
    train_runs: int = typer.Option(
        None, "--train-runs", help="Use at most N train runs/state [default: all]."),
    augment: int = typer.Option(10, "--augment", min=1, help="Augmented images per run."),
    local_epochs: int = typer.Option(1, "--local-epochs", min=1, help="Local epochs per round."),
    lr: float = typer.Option(1e-3, "--lr", help="Local learning rate (Adam)."),
    batch_size: int = typer.Option(32, "--batch-size", min=1, help="Local batch size."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, augmentation and training."),
    cache: bool = typer.Option(
        True, "--cache/--no-cache",
        help="Keep the built images in <state>/cache/ and reuse them while the data is unchanged.",
    ),
    dp_budget: float = typer.Option(
        None, "--dp-budget",
        help="Refuse fits once this client's epsilon (delta 1e-5) would pass this; spent"
        " privacy is kept in <data>/kcfed-client/privacy.json (docs/privacy.md).",
    ),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR."),
) -> None:
    """Serve this factory's model in the federation until the server finishes."""
    if ctx.invoked_subcommand is not None:
        return
    setup_logging(log_level)
    folders = list(data or [])
    if app_spec is None and not folders:
        fail("give --data FOLDER (the factory's recordings), or --app for your own client")
    ids = _ids(folders, list(client_id or []))
    if dp_budget is not None and not folders:
        fail("--dp-budget needs --data FOLDER (the spent privacy is kept in <data>/kcfed-client/)")
    if dp_budget is not None and not dp_budget > 0:
        fail(f"--dp-budget must be > 0, got {dp_budget:g}")
    network = net.session_args("client", ctx.params)  # the net.* flags above
    terminate_as_interrupt()
    from kcfed.client.app import run_client

    # an --app's module (and torch, if it uses it) is imported once, before any fork
    factory = import_app(app_spec) if app_spec is not None else None
    app_args = parse_pairs(app_arg, "--app-arg")

    flower = factory is not None and is_flower_target(factory)
    id_of: dict[Path | None, str] = dict(zip(folders, ids, strict=False))

    def make_client(folder: Path | None) -> Any:
        client = _make_client(folder)
        if folder is not None:  # the DP fits' ledger, kept across restarts
            from kcfed.data import CLIENT_DIR_NAME
            from kcfed.privacy.ledger import ClientPrivacy, attach

            attach(client, ClientPrivacy(folder / CLIENT_DIR_NAME, budget=dp_budget))
        return client

    def _make_client(folder: Path | None) -> Any:
        if factory is not None and flower:
            return build_flower_app_client(factory, str(app_spec), id_of.get(folder, ids[0]),
                                           folder, app_args)
        if factory is not None:
            return build_app_client(factory, str(app_spec), folder, app_args)
        from kcfed.client.fault import FaultDiagnosisClient

        return FaultDiagnosisClient(
            folder,
            test_fraction=test_fraction,
            train_runs=train_runs,
            augment=augment,
            seed=seed,
            lr=lr,
            batch_size=batch_size,
            local_epochs=local_epochs,
            cache=cache,
        )

    with user_errors():
        run_kwargs: dict[str, Any] = dict(
            federation=federation,
            join_timeout=None if join_timeout <= 0 else join_timeout,
            exit_on_finish=not stay,
            shm=shm,
            **network,
        )
        connect, listen = network["connect"], network["listen"]
        where = (f"connecting to {', '.join(connect)}" if connect
                 else f"listening on {', '.join(listen)}")
        if len(folders) > 1:
            from kcfed.client.fleet import run_fleet

            if app_spec is None:  # torch, the model and its first-step set-up, done once
                from kcfed.client.fleet import Prefetch
                from kcfed.data.cache import prepare_cache

                def prefetch(folder: Path) -> None:  # the same arguments as make_client's
                    prepare_cache(folder, test_fraction=test_fraction, train_runs=train_runs,
                                  augment=augment, seed=seed)

                # the other core builds the folders' image caches meanwhile
                with Prefetch(folders if cache else [], prefetch):
                    from kcfed.client.fault import warm_up

                    log.info("warm-up in the parent: %.2f s", warm_up())

            log.info("forking %d clients (%s); %s", len(ids), ", ".join(ids), where)
            status = run_fleet(folders, ids, make_client, run_kwargs=run_kwargs, slots=slots)
            bad = {cid: code for cid, code in status.items() if code != 0}
            if bad:
                fail(f"{len(bad)} of {len(ids)} clients failed: "
                     + ", ".join(f"{c} (exit {code})" for c, code in sorted(bad.items())), 1)
            typer.echo(f"{len(ids)} clients: federation finished")
            return
        client = make_client(folders[0] if folders else None)
        log.info("client %s ready; %s", ids[0], where)
        n = run_client(client, client_id=ids[0], **run_kwargs)
    typer.echo(f"client {ids[0]}: federation finished after {n} tasks")


@app.command("train-base")
def train_base_command(
    data: list[Path] = typer.Option(
        ..., "--data", "-d",
        help="The reference factory's data folder; repeat it to pool one task's recordings"
             " from several cells (each folder normalised by its own statistics)."),
    out: Path = typer.Option(..., "--out", "-o", help="Where to write the base model (.npz)."),
    epochs: int = typer.Option(30, "--epochs", min=1, help="Local training epochs."),
    test_fraction: float = typer.Option(0.25, "--test-fraction", help="Runs held out per state."),
    augment: int = typer.Option(10, "--augment", min=1, help="Augmented images per run."),
    lr: float = typer.Option(1e-3, "--lr", help="Learning rate (Adam)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, augmentation and training."),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR."),
) -> None:
    """Train a base model on this factory's data, for the server's registry (KCFed prior)."""
    setup_logging(log_level)
    from kcfed.client.fault import train_base

    with user_errors():
        meta = train_base(list(data), out, epochs=epochs, test_fraction=test_fraction,
                          augment=augment, lr=lr, seed=seed)
    typer.echo(f"base model of task {meta.get('task')} written to {out}"
               f" (test accuracy {meta['accuracy']:.4f});"
               f" add it with: kcfed-server base add {meta.get('task')} {out} --state DIR")


def _model_path(model: Path | None, data: Path | None) -> Path:
    if model is not None:
        return model
    if data is not None:
        from kcfed.client.fault import BEST_MODEL_NAME
        from kcfed.data import CLIENT_DIR_NAME

        return data / CLIENT_DIR_NAME / BEST_MODEL_NAME
    fail("give --model FILE (a kept best_model.npz or train-base output) or --data FOLDER")


@app.command("diagnose")
def diagnose_command(
    recordings: list[Path] = typer.Argument(..., help="Recordings (.npz, .csv) or folders."),
    model: Path = typer.Option(None, "--model", help="Kept model [default: <data>/kcfed-client/"
                               "best_model.npz]."),
    data: Path = typer.Option(None, "--data", "-d", help="Use this factory folder's kept model."),
    draws: int = typer.Option(16, "--draws", min=1, help="Augmented draws averaged per run."),
    seed: int = typer.Option(0, "--seed", help="Seed of the draws."),
    as_json: bool = typer.Option(False, "--json", help="JSON lines instead of a table."),
) -> None:
    """Predict the assembly state of recordings with a kept model (offline)."""
    from kcfed.client.diagnose import diagnose

    with user_errors():
        results = diagnose(_model_path(model, data), recordings, draws=draws, seed=seed,
                           errors="report")
    if as_json:
        for d in results:
            typer.echo(d.json_line())
    else:
        from rich.console import Console
        from rich.table import Table

        labelled = any(d.expected for d in results)
        table = Table("recording", "state", "probability", *(["expected"] if labelled else []))
        for d in results:
            if d.error is None:
                row = [d.path, f"{d.state} ({d.state_name})", f"{d.probability:.3f}"]
            else:
                row = [d.path, "[red]error[/red]", ""]
            if labelled:
                mark = {True: " ✓", False: " ✗", None: ""}[d.correct]
                row.append(f"{d.expected or ''}{mark}")
            table.add_row(*row)
        Console(width=200).print(table)
        scored = [d for d in results if d.correct is not None]
        if scored:
            right = sum(bool(d.correct) for d in scored)
            typer.echo(f"{right}/{len(scored)} labelled recordings diagnosed as their folder's"
                       f" state ({right / len(scored):.3f})")
    bad = [d for d in results if d.error is not None]
    for d in bad:
        typer.echo(f"error: {d.error}", err=True)
    if bad:
        raise typer.Exit(1)


@app.command("export")
def export_command(
    out: Path = typer.Option(..., "--out", "-o", help="The exported file (.onnx or .pt)."),
    model: Path = typer.Option(None, "--model", help="Kept model [default: <data>/kcfed-client/"
                               "best_model.npz]."),
    data: Path = typer.Option(None, "--data", "-d", help="Use this factory folder's kept model."),
    fmt: str = typer.Option("onnx", "--format", "-f", help="onnx or torchscript."),
    input_kind: str = typer.Option(
        "recording", "--input",
        help="recording: raw (T,12) run in; window: raw (N,1296,12) windows; image: (N,1,36,36).",
    ),
    draws: int = typer.Option(8, "--draws", min=1, help="Windows per run (--input recording)."),
) -> None:
    """Export a kept model for a controller runtime, with its input spec in <out>.json."""
    from kcfed.client.export import EXPORT_FORMATS, EXPORT_INPUTS, export_model

    if fmt not in EXPORT_FORMATS:
        fail(f"--format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    if input_kind not in EXPORT_INPUTS:
        fail(f"--input must be one of {', '.join(EXPORT_INPUTS)}, got {input_kind!r}")
    with user_errors():
        path, spec = export_model(_model_path(model, data), out, format=fmt,  # type: ignore[arg-type]
                                  input=input_kind, draws=draws)  # type: ignore[arg-type]
    typer.echo(f"exported {path} ({fmt}, input {input_kind}); input spec and normalisation in"
               f" {spec}")


@app.command("history")
def history_command(
    data: Path = typer.Option(..., "--data", "-d", help="This factory's data folder."),
    plot: Path = typer.Option(None, "--plot", help="Write accuracy and confusion plots (PNG)."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object instead of tables."),
    test_fraction: float = typer.Option(
        None, "--test-fraction", help="As the client was run [default: kept with its model]."),
    train_runs: int = typer.Option(
        None, "--train-runs", help="As the client was run [default: kept with its model]."),
    augment: int = typer.Option(
        None, "--augment", min=1, help="As the client was run [default: kept with its model]."),
    seed: int = typer.Option(
        None, "--seed", help="As the client was run [default: kept with its model]."),
) -> None:
    """This client's accuracy per round and its kept model's confusion matrix on its test runs."""
    import json

    from kcfed.client.history import client_history, plot_history
    from kcfed.data import STATES

    with user_errors():
        h = client_history(data, test_fraction=test_fraction, train_runs=train_runs,
                           augment=augment, seed=seed)
        if plot is not None:
            plot_history(h, plot)
    if as_json:
        typer.echo(json.dumps(h.to_json(), sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(width=120)
    table = Table("round", "received", "after training", "best (A_max)", "kept",
                  title=f"{data}: fits")

    def f(v: float | None) -> str:
        return "" if v is None else f"{v:.4f}"

    for r in h.rounds:
        table.add_row(str(r.round), f(r.received), f(r.test), f(r.best), "✓" if r.improved else "")
    console.print(table)
    typer.echo(f"{len(h.rounds)} fits, {h.evaluations} evaluations")
    if h.confusion is not None:
        cm = Table("true \\ predicted", *STATES,
                   title=f"kept model (round {h.model_meta.get('round')}) on {h.test_runs} test"
                         f" runs: accuracy {h.accuracy:.4f}")
        for s, row in zip(STATES, h.confusion, strict=True):
            cm.add_row(s, *(str(int(v)) for v in row))
        console.print(cm)
        if h.fingerprint_matches is False:
            typer.echo("note: the kept model was measured on another split or augmentation;"
                       " give the client's --seed/--test-fraction/--augment/--train-runs")
    else:
        typer.echo("no kept model yet")
    if plot is not None:
        typer.echo(f"plot written to {plot}")


def main() -> None:
    """Console-script entry point."""
    run_app(app, "kcfed-client")


if __name__ == "__main__":
    main()
