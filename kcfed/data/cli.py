"""``kcfed-data``: bring a robot's recordings into a factory folder, check it, draw a run.

::

    kcfed-data import shift-0612.mcap shift-0613.db3 --labels labels.csv --out ./factory3
    kcfed-data import ur_log.csv --format ur-rtde --labels labels.csv --out ./factory3
    kcfed-data import trace.csv --map columns.toml --labels labels.csv --out ./factory3
    kcfed-data check ./factory3
    kcfed-data show ./factory3 normal/shift-0612_3fa2b1c9_12500-40000ms.npz --out run.png
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from kcfed.cli.common import fail, run_app, setup_logging, user_errors

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  rich_markup_mode=None,  # plain help: rich markup would drop "[default: ...]"
                  help="Import robot recordings into kcfed factory folders; check and draw them.")


def _joints(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(","))
    if any(not n for n in names):
        fail(f"--joints {text!r}: comma-separated joint names, e.g. joint1,joint2,...")
    return names


def _constants(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        fail(f"--torque-constant {text!r}: comma-separated numbers in N·m/A, one per joint")
    if len(values) not in (1, 6) or not all(math.isfinite(v) and v > 0 for v in values):
        fail(f"--torque-constant {text!r}: six positive numbers in N·m/A (q1..q6), or one for all")
    return values


@app.command("import")
def import_command(
    sources: Annotated[list[Path], typer.Argument(
        help="Recordings: ROS 2 bag folders, .mcap/.db3 files, RTDE logs, CSV exports.")],
    labels: Annotated[Path, typer.Option(
        help="labels.csv: source,start,end,label (seconds from the recording's first sample).")],
    out: Annotated[Path, typer.Option(help="The factory folder to write (runs/<state>/).")],
    fmt: Annotated[str, typer.Option(
        "--format", help="auto, rosbag, ur-rtde or columns.")] = "auto",
    column_map: Annotated[Path | None, typer.Option(
        "--map", help="TOML column map for a CSV export (implies --format columns).")] = None,
    joints: Annotated[str | None, typer.Option(
        help="The six joints q1..q6 by name, in order: NAME,NAME,...")] = None,
    topic: Annotated[str, typer.Option(help="The bag's JointState topic.")] = "/joint_states",
    torque_constant: Annotated[str | None, typer.Option(
        help="Efforts in amperes: each joint's torque constant in N·m/A, K1,...,K6.")] = None,
    effort_unit: Annotated[str, typer.Option(
        help="Bag efforts: auto (A for UR joint names, else N·m), Nm or A.")] = "auto",
    max_gap: Annotated[float, typer.Option(
        min=0.0, help="Longest gap between samples allowed inside a span, seconds.")] = 0.1,
    task: Annotated[str | None, typer.Option(
        help="The manifest's task [default: the folder's, else its name].")] = None,
    log_level: Annotated[str, typer.Option(help="DEBUG, INFO, WARNING or ERROR.")] = "WARNING",
) -> None:
    """Cut labelled spans of recordings into runs at 120 Hz and write them into a folder."""
    from kcfed.data.importers import FORMATS, ImportOptions, import_recordings

    setup_logging(log_level)
    if fmt not in FORMATS:
        fail(f"--format {fmt!r}: use one of {', '.join(FORMATS)}")
    if effort_unit.lower() not in ("auto", "nm", "n·m", "a"):
        fail(f"--effort-unit {effort_unit!r}: use auto, Nm or A")
    options = ImportOptions(
        fmt="columns" if column_map is not None and fmt == "auto" else fmt,
        column_map=column_map, joints=_joints(joints), topic=topic,
        torque_constant=_constants(torque_constant),
        effort_unit="auto" if effort_unit.lower() == "auto" else effort_unit,
        max_gap=max_gap,
    )
    with user_errors():
        result = import_recordings(sources, labels, out, options, task=task)
    for rel in result.written:
        typer.echo(f"wrote runs/{rel}")
    for rel in result.replaced:
        typer.echo(f"replaced runs/{rel}")
    typer.echo(result.summary())


@app.command()
def check(
    folder: Annotated[Path, typer.Argument(help="A factory data folder.")],
) -> None:
    """What a client would load: runs per label, rates, lengths, problems (exit 1 on any)."""
    from kcfed.data.importers import check_folder

    report = check_folder(folder)
    for line in report.lines:
        typer.echo(line)
    for note in report.notes:
        typer.echo(f"note: {note}")
    for problem in report.problems:
        typer.echo(f"problem: {problem}")
    typer.echo(f"{len(report.problems)} problem(s)")
    if report.problems:
        raise typer.Exit(1)


@app.command()
def show(
    folder: Annotated[Path, typer.Argument(help="A factory data folder.")],
    run: Annotated[str, typer.Argument(
        help="The run: its key ([split/]state/file, as check lists them) or file name.")],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
) -> None:
    """Draw one run's 12 channels (positions and torques over time) to a PNG."""
    from kcfed.data.format import load_factory

    with user_errors():
        data = load_factory(folder)
    keys = {r.key: r for r in data.runs}
    hits = [keys[run]] if run in keys else [r for r in data.runs if r.path.name == run]
    if len(hits) != 1:
        some = ", ".join(sorted(keys)[:3])
        what = "names several runs" if hits else "is not a run of the folder"
        fail(f"{run!r} {what}; give its key as [split/]state/file, e.g. {some}")
    _plot_run(hits[0].data, data.manifest.sample_rate_hz, out, title=f"{folder}: {hits[0].key}")
    typer.echo(str(out))


def _plot_run(data: object, rate: float, out: Path, *, title: str) -> None:
    import numpy as np

    from kcfed._plot import pyplot
    from kcfed.data.format import CHANNELS

    arr = np.asarray(data)
    plt = pyplot()
    t = np.arange(arr.shape[0]) / rate
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for c, name in enumerate(CHANNELS):
        ax = axes[0] if c < 6 else axes[1]
        ax.plot(t, arr[:, c], label=name, linewidth=0.9)
    axes[0].set_ylabel("position (rad)")
    axes[1].set_ylabel("torque (N·m)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="upper right", ncol=6, fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main() -> None:
    """Entry point of the ``kcfed-data`` script."""
    run_app(app, "kcfed-data")


if __name__ == "__main__":
    main()
