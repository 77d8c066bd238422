"""``kcfed-sim demo`` and ``kcfed-sim federation``: whole federations on loopback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["register"]


def _print_table(rows: list[dict[str, Any]], title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    cols = [("client", "client"), ("cluster", "cluster"), ("tag", "Tag"),
            ("best_local_accuracy", "best local (A_max)"),
            ("last_local_accuracy", "last fine-tuned"),
            ("global_model_accuracy", "global model")]
    present = [(k, h) for k, h in cols if any(k in r for r in rows)]
    table = Table(*[h for _, h in present], title=title)
    for r in rows:
        cells = []
        for k, _ in present:
            v = r.get(k, "")
            cells.append(f"{v:.4f}" if isinstance(v, float) else str(v))
        table.add_row(*cells)
    Console().print(table)


def _round_line(record: dict[str, Any]) -> str:
    acc = record.get("fit", {}).get("test_accuracy")
    acc_s = f"{acc:.4f}" if isinstance(acc, float) else "-"
    return (f"round {record['round']}: {record['num_clients']} clients,"
            f" mean fine-tuned test accuracy {acc_s} ({record['duration_s']:.1f} s)")


def _on_round(record: dict[str, Any]) -> None:
    typer.echo(_round_line(record))


_STEPS = {"simulate": "simulating factories (runs)",
          "base-models": "training base models (epochs)",
          "federation": "federated rounds"}


def demo(
    out: Annotated[Path, typer.Option(help="Where factories, logs, state and plots go.")] = Path(
        "demo-out"),
    strategy: Annotated[str, typer.Option(help="kcfed (default), clustered or fedavg.")] = "kcfed",
    rounds: Annotated[int, typer.Option(min=1, help="Federated rounds.")] = 10,
    runs: Annotated[int, typer.Option(min=4, help="Simulated runs per task and state.")] = 20,
    workers: Annotated[int, typer.Option(min=1, help="Simulation worker processes.")] = 2,
    quick: Annotated[bool, typer.Option(help="A reduced size (CI): fewer runs and rounds.")]
    = False,
    strategy_arg: Annotated[list[str] | None, typer.Option(
        "--strategy-arg", help="key=value for the strategy (repeatable).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of simulation, splits and training.")] = 0,
    stations: Annotated[str, typer.Option(
        help="distinct: each factory its own cell (workpiece place, arm mounting, tool, torque"
        " sensing; docs/simulator.md#stations); same: every factory the reference cell.")]
    = "distinct",
    channels: Annotated[str, typer.Option(
        help="task (the TCP pose and the wrench at it; docs/simulator.md#channels) or joint"
        " (the paper's joint positions and torques).")] = "task",
    wrench: Annotated[str | None, typer.Option(
        help="--channels task: wrist (a force/torque sensor at every station;"
        " docs/simulator.md#wrist-sensor) or estimate (from the joint torques)."
        "  [default: wrist with --channels task]", show_default=False)] = None,
    reference_cells: Annotated[int, typer.Option(
        min=1, help="Cells each base model's prior knowledge is recorded in (with --stations"
        " distinct, each its own; the reference runs split between them).")] = 3,
) -> None:
    """The whole federation in one command: simulate, train base models, federate, report.

    Its defaults are the set-up whose story holds at the demo's size (docs/simulator.md#demo):
    every factory its own cell, a wrist force/torque sensor, each base model recorded in three
    reference cells."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from kcfed.cli.common import parse_pairs, setup_logging, terminate_as_interrupt, user_errors
    from kcfed.sim.cli import _channels, _stations, _wrench
    from kcfed.sim.demo import run_demo

    stations, channels = _stations(stations), _channels(channels)
    wrench = _wrench(wrench or ("wrist" if channels == "task" else "estimate"), channels)
    setup_logging("WARNING")
    terminate_as_interrupt()
    args = parse_pairs(strategy_arg, "--strategy-arg")
    kw: dict[str, Any] = {"rounds": rounds, "runs": runs}
    if quick:
        kw = {"rounds": 3, "runs": 12, "train_runs": 3, "test_runs": 3, "reference_runs": 6,
              "base_epochs": 5, "augment": 4}
        typer.echo("kcfed demo --quick: a smoke-sized run (3 runs per state, 3 rounds); it may"
                   " be too small to show the clustering and knowledge accumulation the full"
                   " demo shows, and says so at the end")
    typer.echo(f"kcfed demo: factories, logs and results in {out}")
    bars = Progress(TextColumn("{task.description:<32}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), transient=False)
    ids: dict[str, Any] = {}

    def progress(step: str, done: int, total: int) -> None:
        if step not in ids:
            ids[step] = bars.add_task(_STEPS.get(step, step), total=total)
        bars.update(ids[step], completed=done, total=total)

    def on_round(record: dict[str, Any]) -> None:
        bars.console.print(_round_line(record), highlight=False, markup=False)

    with user_errors(), bars:
        res = run_demo(out, strategy=strategy, strategy_args=args or None, workers=workers,
                       seed=seed, stations=stations, channels=channels, wrench=wrench,
                       reference_cells=reference_cells, progress=progress, on_round=on_round, **kw)
    if res.cleared:
        typer.echo(f"started afresh: removed the kept models an earlier demo run left for"
                   f" {', '.join(res.cleared)} (image caches kept)")
    _print_table(res.table, f"{strategy}: per-client accuracy after {len(res.result.rounds)}"
                            " rounds")
    for ok, sentence in res.checks:
        typer.echo(f"  {'ok  ' if ok else 'NOT '} {sentence}")
    if not all(ok for ok, _ in res.checks):
        typer.echo("this run does not show the whole story"
                   + (": --quick is too small for it; run without --quick" if quick else
                      "; docs/simulator.md (how decidable SCM is at demo size) says why"))
    if res.new_base_models:
        typer.echo(f"knowledge accumulation: new base models {', '.join(res.new_base_models)}"
                   f" in {out / 'registry'}")
    typer.echo(f"metrics: {res.result.state_dir / 'metrics.jsonl'}  plot: {res.plot}"
               f"  table: {out / 'accuracy.json'}  ({res.seconds:.0f} s in all)")


def federation(
    factories: Annotated[list[Path], typer.Option(
        "--factories", "-f", help="Factory folders, or a folder of them (repeatable).")],
    out: Annotated[Path, typer.Option(help="Where logs, state and plots go.")] = Path(
        "federation-out"),
    strategy: Annotated[str, typer.Option(help="fedavg, clustered, kcfed or module:Class.")]
    = "fedavg",
    rounds: Annotated[int, typer.Option(min=1, help="Federated rounds.")] = 10,
    strategy_arg: Annotated[list[str] | None, typer.Option(
        "--strategy-arg", help="key=value for the strategy (repeatable).")] = None,
    registry: Annotated[Path | None, typer.Option(help="Base-model registry folder.")] = None,
    client_arg: Annotated[list[str] | None, typer.Option(
        "--client-arg", help="An extra kcfed-client flag, e.g. --client-arg=--augment=5.")]
    = None,
    timeout: Annotated[float, typer.Option(min=0.001, help="Bound on the whole run, seconds.")]
    = 3600.0,
    launch: Annotated[str, typer.Option(
        help="fork: one kcfed-client forks a process per folder; process: one kcfed-client each."
    )] = "fork",
    server_arg: Annotated[list[str] | None, typer.Option(
        "--server-arg", help="An extra kcfed-server flag, e.g. --server-arg=--max-parallel=2.")]
    = None,
) -> None:
    """Run kcfed-server and a client process per factory folder on loopback, to the end."""
    from kcfed.cli.common import parse_pairs, setup_logging, terminate_as_interrupt, user_errors
    from kcfed.launch import accuracy_table, plot_rounds, run_federation

    setup_logging("WARNING")
    terminate_as_interrupt()
    folders: list[Path] = []
    for f in factories:
        if (f / "kcfed-data.json").exists() or (f / "runs").is_dir() or (f / "train").is_dir():
            folders.append(f)
        elif f.is_dir():
            folders += sorted(p for p in f.iterdir() if (p / "kcfed-data.json").exists())
    if not folders:
        from kcfed.cli.common import fail

        fail("no factory folders found in --factories")
    if launch not in ("fork", "process"):
        from kcfed.cli.common import fail

        fail(f"--launch must be fork or process, got {launch!r}")
    server_args = ["--registry", str(registry.resolve())] if registry else []
    server_args += list(server_arg or [])
    with user_errors():
        result = run_federation(folders, out=out, strategy=strategy, rounds=rounds,
                                strategy_args=parse_pairs(strategy_arg, "--strategy-arg"),
                                client_args=list(client_arg or []), server_args=server_args,
                                timeout=timeout, on_round=_on_round, launch=launch)
    table = accuracy_table(result)
    (out / "accuracy.json").write_text(json.dumps(table, indent=1))
    plot = plot_rounds(result, out / "plots" / "accuracy.png", title=f"{strategy}")
    _print_table(table, f"{strategy}: per-client accuracy")
    typer.echo(f"metrics: {result.state_dir / 'metrics.jsonl'}  plot: {plot}")


def register(app: typer.Typer) -> None:
    """Add the commands to the ``kcfed-sim`` app."""
    app.command("demo")(demo)
    app.command("federation")(federation)
