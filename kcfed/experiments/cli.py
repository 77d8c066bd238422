"""``kcfed-experiment``: the KCFed paper's experiments, one command each.

::

    kcfed-experiment table2 --quick            # about a minute: tiny data, 2 epochs
    kcfed-experiment fig3 --out exp --workers 2
    kcfed-experiment kam --set rings='["R1"]' --set rounds=30
    kcfed-experiment list                      # names and size knobs

Each writes ``<out>/<name>.json``, ``<out>/<name>.md`` (printed too) and ``<out>/<name>*.png``.
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import typer

from kcfed.cli.common import (
    fail,
    parse_pairs,
    run_app,
    setup_logging,
    terminate_as_interrupt,
    user_errors,
)

app = typer.Typer(add_completion=False, help=__doc__,
                  rich_markup_mode=None)  # plain help: rich markup would drop "[default: ...]"


@app.command()
def main_command(
    name: str = typer.Argument(
        ..., help="table2, fig3, fig4, fig5, kam, baselines, privacy, all or list."),
    quick: bool = typer.Option(False, "--quick", help="The tiny CI size (about a minute)."),
    out: Path = typer.Option(Path("experiments-out"), "--out", "-o", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulation, splits and training."),
    workers: int = typer.Option(1, "--workers", min=1, help="Simulation worker processes."),
    set_: list[str] = typer.Option(None, "--set", help="Size knob key=value (JSON), repeatable."),
    cache: Path = typer.Option(
        None, "--cache", help="Simulated-run cache [default: <out>/sim-cache]."),
    timeout: float = typer.Option(
        7200.0, "--timeout", min=0.001, help="Seconds allowed per federation."),
    log_level: str = typer.Option("WARNING", "--log-level", help="DEBUG, INFO, WARNING, ERROR."),
) -> None:
    """Run one experiment (or ``all``) and print its tables beside the paper's."""
    setup_logging(log_level)
    terminate_as_interrupt()
    from kcfed.experiments.runner import EXPERIMENTS, run_experiment, sizes

    if name == "list":
        for n, (_, desc) in EXPERIMENTS.items():
            typer.echo(f"{n:10s} {desc}")
            for which, knobs in sizes(n).items():
                typer.echo(f"    {which:8s} {json.dumps(knobs)}")
        return
    names = list(EXPERIMENTS) if name == "all" else [name]
    if any(n not in EXPERIMENTS for n in names):
        fail(f"unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}, all, list")
    overrides = parse_pairs(set_, "--set")
    command = "kcfed-experiment " + " ".join(shlex.quote(a) for a in sys.argv[1:])

    def progress(msg: str) -> None:
        typer.echo(msg, err=True)

    for n in names:
        with user_errors():
            try:
                report = run_experiment(n, out=out, quick=quick, seed=seed, workers=workers,
                                        overrides=overrides, cache=cache, timeout=timeout,
                                        progress=progress, command=command)
            except ValueError as exc:
                fail(str(exc))
        typer.echo(report.markdown)
        typer.echo(f"{n}: {out / (n + '.json')}, {out / (n + '.md')}, "
                   + ", ".join(str(p) for p in report.figures)
                   + f" ({report.results['seconds']:.0f} s)")


def main() -> None:
    """Console-script entry point."""
    run_app(app, "kcfed-experiment")


if __name__ == "__main__":
    main()
