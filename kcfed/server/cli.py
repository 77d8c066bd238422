"""``kcfed-server``: run a federation (zenoh's own flag names for the network)."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from kcfed.cli import network as net
from kcfed.cli.common import (
    fail,
    parse_pairs,
    run_app,
    setup_logging,
    terminate_as_interrupt,
    user_errors,
)

if TYPE_CHECKING:
    from kcfed.protocol.messages import DataLayout

log = logging.getLogger("kcfed.server")

app = typer.Typer(
    add_completion=False,
    no_args_is_help=False,
    rich_markup_mode=None,  # plain help: rich markup would drop "[default: ...]" from it
    help=(
        "Run a kcfed federation server.\n\n"
        "Example: kcfed-server --strategy fedavg --listen tcp/127.0.0.1:7447 --rounds 30"
        " --min-clients 2 --state ./server-state\n\n"
        "then start clients with: kcfed-client --connect tcp/127.0.0.1:7447 --data ./factory1"
    ),
)

_FMT_KEYS = ("train_loss", "train_accuracy", "test_accuracy", "received_test_accuracy",
             "accuracy", "loss")
NO_STATE_NOTE = ("no --state: the final model, checkpoints and metrics are not saved"
                 " (give --state DIR to keep them and to resume)")


def _fmt(metrics: dict[str, Any]) -> str:
    parts = []
    for k in _FMT_KEYS:
        v = metrics.get(k)
        if isinstance(v, int | float) and not isinstance(v, bool):
            parts.append(f"{k}={v:.4f}")
    return " ".join(parts)


def round_line(record: dict[str, Any]) -> str:
    """The console line of a ``round`` record: clients, the aggregated fit and evaluate
    metrics, failures, duration (plain text: print it with markup off)."""
    fails = sum(record.get("failures", {}).values())
    return (
        f"round {record['round']}: clients={record['num_clients']}"
        f" fit[{_fmt(record.get('fit') or {})}]"
        f" evaluate[{_fmt(record.get('evaluate') or {})}] failures={fails}"
        f" ({record['duration_s']:.2f} s)"
    )


class _Display:
    """The progress bar and the per-round lines; the bar starts with the run's first record,
    so nothing is drawn when the server stops before (a locked or mismatched state)."""

    def __init__(self, num_rounds: int, enabled: bool) -> None:
        self.console = Console(stderr=False)
        self.progress = Progress(
            TextColumn("[bold]rounds"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.description}"),
            console=self.console,
            disable=not enabled,
            transient=False,
        )
        self.task = self.progress.add_task("waiting for clients", total=num_rounds)
        self.started = False

    def stop(self) -> None:
        if self.started:
            self.progress.stop()
            self.started = False

    def __call__(self, record: dict[str, Any]) -> None:
        if not self.started:
            self.started = True
            self.progress.start()
        if record.get("event") == "start":
            done = int(record.get("start_round", 1)) - 1
            self.progress.update(self.task, completed=done)
            return
        if record.get("event") != "round":
            return
        r = record["round"]
        self.progress.console.print(round_line(record), highlight=False, markup=False)
        self.progress.update(self.task, completed=r, description=f"round {r}")


def _flower_strategy(spec: str, args: dict[str, Any], share: str | None) -> Any:
    """``--strategy flwr:...``: a Flower strategy in kcfed's engine (:mod:`kcfed.flower`)."""
    if share is not None:
        fail("--share applies to kcfed's strategies, not to a Flower strategy")
    try:
        from kcfed.flower.server import load_flower_strategy
    except ImportError as exc:
        fail(f"--strategy {spec}: install flwr 1.42 (pip install 'flwr==1.42.*'): {exc}", 1)
    fit_config = args.pop("fit_config", None)
    with user_errors():
        return load_flower_strategy(spec, args, fit_config=fit_config)


@app.callback(invoke_without_command=True)
def main_command(
    ctx: typer.Context,
    strategy: str = typer.Option(
        "fedavg",
        "--strategy",
        "-s",
        help="A built-in (fedavg, fedavgm, fedadam, fedyogi, fedadagrad, fedprox, clustered,"
        " kcfed) or your own as package.module:ClassName"
        " (imported from the current directory, then the Python path); a Flower strategy:"
        " flwr:FedProx (flwr.server.strategy's) or flwr:package.module:object.",
    ),
    strategy_arg: list[str] = typer.Option(
        None, "--strategy-arg", "-a",
        help="key=value argument of the strategy (repeatable); checked against its signature.",
    ),
    fit_config: list[str] = typer.Option(
        None, "--fit-config", help="key=value sent to clients with every fit (repeatable)."
    ),
    dp: str = typer.Option(
        None, "--dp",
        help="Differential privacy: noise_multiplier=1.0,clip_norm=0.5[,placement=client|server]"
        "[,delta=1e-5] (docs/privacy.md).",
    ),
    secure_aggregation: bool = typer.Option(
        False, "--secure-aggregation",
        help="Secure aggregation (SecAgg/SecAgg+): the server learns each group's sum of"
        " deltas, not one client's (docs/privacy.md; needs kcfed[privacy]).",
    ),
    secagg: str = typer.Option(
        None, "--secagg",
        help="Secure aggregation's settings: threshold=T,clip=1.0,bits=20,mod_bits=32,"
        "neighbours=K,timeout=S (each optional; implies --secure-aggregation).",
    ),
    share: str = typer.Option(
        None,
        "--share",
        help="Layers to federate (FedAvg): all, conv, full0, full1, full2, or name prefixes.",
    ),
    rounds: int = typer.Option(10, "--rounds", "-r", min=1, help="Number of rounds."),
    min_clients: int = typer.Option(
        2, "--min-clients", min=1, help="Clients needed before each round starts."
    ),
    round_timeout: float = typer.Option(
        600.0, "--round-timeout", min=0.001, help="Seconds to wait for the replies of a round."
    ),
    join_timeout: float = typer.Option(
        300.0, "--join-timeout", min=0.001, help="Seconds to wait for --min-clients to connect."
    ),
    state: Path = typer.Option(
        None, "--state",
        help="State folder: checkpoints, final model, metrics.jsonl; resumed, locked while in"
        " use. Without it nothing is saved.",
    ),
    reset: bool = typer.Option(
        False, "--reset",
        help="Start the --state folder afresh: remove its state.json, checkpoints/,"
        " global_model.npz and metrics.jsonl (never base-models/ or other files).",
    ),
    registry: Path = typer.Option(
        None, "--registry", help="Base-model registry folder [default: <state>/base-models]."
    ),
    keep_checkpoints: int = typer.Option(
        3, "--keep-checkpoints", min=0, help="Keep only the last N checkpoints (0: all)."
    ),
    listen: list[str] = net.SERVER_LISTEN,
    connect: list[str] = net.SERVER_CONNECT,
    mode: str = net.SERVER_MODE,
    config: Path = net.CONFIG,
    federation: str = typer.Option("default", "--federation", help="Federation name."),
    tls_ca: Path = net.TLS_CA,
    tls_cert: Path = net.TLS_CERT,
    tls_key: Path = net.TLS_KEY,
    mtls: bool = net.MTLS,
    usrpwd_file: Path = net.USRPWD_FILE,
    acl: Path = net.ACL,
    user: str = net.USER,
    password: str = net.PASSWORD,
    max_message_mb: float = typer.Option(
        512.0, "--max-message-mb", min=0.001, help="Largest message accepted, in MiB."
    ),
    lease_ms: int = net.SERVER_LEASE_MS,
    max_parallel: int = typer.Option(
        0, "--max-parallel", min=0,
        help="At most N tasks out at once (clients take turns; 0: all at once).",
    ),
    max_inflight: str = typer.Option(
        "auto", "--max-inflight-mb",
        help="Replies in flight at once, MiB; past it clients hold their answers until pulled"
        " (auto: 4 models, at least 64; 0: no limit).",
    ),
    shm: bool = typer.Option(
        True, "--shm/--no-shm", help="Zenoh shared memory with peers on this host."
    ),
    data_layout: str = typer.Option(
        "kcfed", "--data-layout",
        help="The clients' data: kcfed (q1..q6,tau1..tau6 at 120 Hz), kcfed-task"
        " (x,y,z,rx,ry,rz,fx,fy,fz,mx,my,mz at 120 Hz), CH,CH,...@HZ, or any (not checked). A"
        " client whose data differs is refused at hello.",
    ),
    compress: str = typer.Option(
        "none", "--compress",
        help="Fit deltas on the wire: none, fp16, int8 (per-array scale, error feedback) or"
        " topk:F (the largest fraction F of each array, error feedback).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    dashboard: str = typer.Option(
        None, "--dashboard", help="Serve a live read-only dashboard on HOST:PORT (e.g."
        " 127.0.0.1:8080; port 0 picks one)."
    ),
    dashboard_token: str = typer.Option(
        None, "--dashboard-token", envvar="KCFED_DASHBOARD_TOKEN",
        help="Token the dashboard's data needs (required off loopback); open ?token=...",
    ),
    dashboard_linger: float = typer.Option(
        0.0, "--dashboard-linger", min=0, help="Seconds the dashboard stays up after the run."
    ),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR."),
) -> None:
    """Run a federation: wait for clients, run rounds, checkpoint into --state."""
    if ctx.invoked_subcommand is not None:
        return
    setup_logging(log_level)
    terminate_as_interrupt()
    network = net.session_args("server", ctx.params)  # the net.* flags above
    from kcfed.server.engine import parse_inflight_mb

    try:
        inflight = parse_inflight_mb(max_inflight)
    except ValueError as exc:
        fail(f"--max-inflight-mb: {exc}")
    try:
        layout = parse_data_layout(data_layout)
    except ValueError as exc:
        fail(f"--data-layout: {exc}")
    from kcfed.protocol.compress import parse_codec

    try:
        codec = parse_codec(compress).spec
    except ValueError as exc:
        fail(f"--compress: {exc}")
    args: dict[str, Any] = dict(parse_pairs(strategy_arg, "--strategy-arg"))
    if share is not None:
        args["share"] = share
    cfg = parse_pairs(fit_config, "--fit-config")
    if cfg:
        args["fit_config"] = cfg
    if reset and state is None:
        fail("--reset needs --state DIR (the folder to start afresh)")
    dp_settings = None
    if dp is not None:
        from kcfed.privacy.mechanism import parse_dp

        try:
            dp_settings = parse_dp(dp)
        except ValueError as exc:
            fail(f"--dp: {exc}")
    secure_settings = None
    if secure_aggregation or secagg is not None:
        from kcfed.server.secure import parse_secagg

        try:
            secure_settings = parse_secagg(secagg or "")
        except ValueError as exc:
            fail(f"--secagg: {exc}")
    run_strategy: Any = strategy
    run_args: dict[str, Any] | None = args
    if strategy.lower().startswith("flwr:"):
        run_strategy, run_args = _flower_strategy(strategy, args, share), None
    from kcfed.server.app import run_server

    display = _Display(rounds, progress)
    on_record: Any = display
    monitor = dash = None
    if dashboard is not None:
        from kcfed.server.dashboard import LiveStatus, start_dashboard

        live = LiveStatus(federation=federation)
        try:
            dash = start_dashboard(dashboard, live, token=dashboard_token)
        except (ValueError, OSError) as exc:
            fail(f"--dashboard {dashboard}: {exc}")
        typer.echo(f"dashboard: {dash.url}" + ("?token=..." if dashboard_token else ""))

        def on_record(record: dict[str, Any]) -> None:
            live.on_record(record)
            display(record)

        monitor = live.on_engine
    if state is None:
        typer.echo(f"note: {NO_STATE_NOTE}", err=True)
    try:
        with user_errors():
            try:
                models = run_server(
                    run_strategy,
                    strategy_args=run_args,
                    num_rounds=rounds,
                    min_clients=min_clients,
                    round_timeout=round_timeout,
                    join_timeout=join_timeout,
                    state_dir=state,
                    registry_dir=registry,
                    keep_checkpoints=keep_checkpoints,
                    federation=federation,
                    max_message_bytes=int(max_message_mb * 1024 * 1024),
                    on_record=on_record,
                    monitor=monitor,
                    max_parallel=max_parallel or None,
                    max_inflight_bytes=inflight,
                    reset=reset,
                    shm=shm,
                    data_layout=layout,
                    dp=dp_settings,
                    compress=codec,
                    secure=secure_settings,
                    **network,
                )
            finally:
                display.stop()
        if dash is not None and dashboard_linger > 0:
            typer.echo(f"dashboard stays up {dashboard_linger:g} s more (Ctrl-C to stop)")
            with user_errors():
                time.sleep(dashboard_linger)
    finally:
        if dash is not None:
            dash.close()
    where = f" in {state}" if state else " not saved (no --state)"
    sizes = ", ".join(
        f"{m}: {sum(a.size for a in arrs.values())} parameters" for m, arrs in models.items()
    )
    typer.echo(f"federation finished; final model{where} ({sizes})")
    if state is None:
        typer.echo(f"note: {NO_STATE_NOTE}", err=True)


@app.command("report")
def report_command(
    state: Path = typer.Option(..., "--state", help="The server's state folder."),
    out: Path = typer.Option(Path("report.html"), "--out", "-o", help="The HTML file to write."),
    registry: Path = typer.Option(
        None, "--registry", help="Base-model registry folder [default: <state>/base-models]."
    ),
    title: str = typer.Option(None, "--title", help="Page title."),
) -> None:
    """Write one self-contained HTML report of a federation from its state folder."""
    from kcfed.server.report import build_report

    with user_errors():
        path = build_report(state, out, registry_dir=registry, title=title)
    typer.echo(f"report written to {path}")


base_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Manage the base-model registry (KCFed's prior and accumulated knowledge).",
)
app.add_typer(base_app, name="base")


def _registry(state: Path | None, registry: Path | None) -> Any:
    from kcfed.server.registry import BaseModelRegistry

    if registry is not None:
        return BaseModelRegistry(registry)
    if state is None:
        fail("give --state DIR (registry in DIR/base-models) or --registry DIR")
    return BaseModelRegistry(state / "base-models")


_STATE = typer.Option(None, "--state", help="The server's state folder.")
_REGISTRY = typer.Option(None, "--registry", help="The registry folder itself.")


@base_app.command("add")
def base_add(
    name: str = typer.Argument(..., help="Name of the base model (e.g. the task, P2)."),
    model: Path = typer.Argument(..., help="Model file: train-base output or a plain .npz."),
    task: str = typer.Option(None, "--task", help="The prior-knowledge task it was trained on."),
    note: str = typer.Option(None, "--note", help="Free text kept with the entry."),
    state: Path = _STATE,
    registry: Path = _REGISTRY,
) -> None:
    """Add a base model (prior knowledge) to the registry."""
    from kcfed.server.registry import read_model_file

    with user_errors():
        reg = _registry(state, registry)
        arrays, meta = read_model_file(model)
        used = reg.add(name, arrays, {"origin": "prior", "task": task or meta.get("task"),
                                      "accuracy": meta.get("accuracy"), "note": note,
                                      "source_file": str(model)})
    typer.echo(f"added base model {used} ({sum(a.size for a in arrays.values())} parameters)"
               f" to {reg.root}")


@base_app.command("list")
def base_list(state: Path = _STATE, registry: Path = _REGISTRY,
              as_json: bool = typer.Option(False, "--json", help="JSON lines.")) -> None:
    """List the base models and where each came from."""
    import json

    with user_errors():
        entries = _registry(state, registry).entries()
    if as_json:
        for name, e in entries.items():
            typer.echo(json.dumps({"name": name, **e}, sort_keys=True))
        return
    if not entries:
        typer.echo("no base models")
        return
    from rich.table import Table

    table = Table("name", "origin", "task / client", "accuracy", "created")
    for name, e in entries.items():
        acc = e.get("accuracy")
        table.add_row(name, e.get("origin", "?"),
                      str(e.get("task") or e.get("client_id") or ""),
                      f"{acc:.4f}" if isinstance(acc, int | float) else "",
                      str(e.get("created", "")))
    Console().print(table)


@base_app.command("remove")
def base_remove(name: str = typer.Argument(..., help="The base model to remove."),
                state: Path = _STATE, registry: Path = _REGISTRY) -> None:
    """Remove a base model from the registry."""
    with user_errors():
        _registry(state, registry).remove(name)
    typer.echo(f"removed base model {name}")


def parse_data_layout(text: str) -> DataLayout | None:
    """A ``--data-layout`` value: ``kcfed`` (the joint channel set), ``kcfed-task`` (the task
    channel set), ``any`` (``None``: not checked) or ``CH,CH,...@HZ``. ``ValueError`` with a
    one-line reason otherwise."""
    from kcfed.protocol.messages import KCFED_LAYOUT, KCFED_TASK_LAYOUT, DataLayout

    word = text.strip()
    if word.lower() == "kcfed":
        return KCFED_LAYOUT
    if word.lower() == "kcfed-task":
        return KCFED_TASK_LAYOUT
    if word.lower() == "any":
        return None
    names, at, rate = word.rpartition("@")
    try:
        hz = float(rate)
    except ValueError:
        hz = -1.0
    if not at or not names or not 0 < hz < float("inf"):
        raise ValueError(f"expected kcfed, kcfed-task, any or CH,CH,...@HZ (e.g."
                         f" q1,q2,tau1,tau2@250),"
                         f" got {text!r}")
    try:
        return DataLayout(channels=tuple(n.strip() for n in names.split(",")), sample_rate_hz=hz)
    except ValueError as exc:
        raise ValueError(f"{text!r}: {' '.join(str(exc).split())[:200]}") from None


def main() -> None:
    """Console-script entry point."""
    run_app(app, "kcfed-server")


if __name__ == "__main__":
    main()
