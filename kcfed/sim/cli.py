"""``kcfed-sim``: generate simulated factory data folders, draw runs, calibrate difficulty.

::

    kcfed-sim generate --tasks P1,P2,G1,G2 --runs 30 --out ./factories --workers 2
    kcfed-sim show --task P1 --out p1.png
    kcfed-sim calibrate --tasks P1,G1 --out calibration.json
    kcfed-sim generate --tasks P1,G1 --channels task --out ./factories-task
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from kcfed.sim.params import SimParams

if TYPE_CHECKING:
    from rich.progress import Progress

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  rich_markup_mode=None,  # plain help: rich markup would drop "[default: ...]"
                  help="pybullet simulator of robotic assembly faults for kcfed.")

_KNOBS = ", ".join(f.name for f in dataclasses.fields(SimParams))
ParamOpt = Annotated[list[str] | None, typer.Option(
    "--param", "-p", metavar="KNOB=VALUE",
    help=f"Override a difficulty knob (repeatable). Knobs: {_KNOBS}.")]
SeedOpt = Annotated[int, typer.Option(help="Master seed; every run's seed derives from it.")]
WorkersOpt = Annotated[int, typer.Option(min=1, help="Simulation worker processes.")]
StationsOpt = Annotated[str, typer.Option(
    help="distinct: every factory folder its own assembly cell (workpiece place, arm mounting,"
    " tool mass, torque measurement; docs/simulator.md#stations); same: every folder the"
    " reference cell.")]


ChannelsOpt = Annotated[str, typer.Option(
    help="joint: joint positions and torques q1..q6,tau1..tau6 (the paper's); task: the TCP's"
    " pose in the fixture frame x,y,z,rx,ry,rz and the estimated external wrench at it in the"
    " tool frame fx,fy,fz,mx,my,mz (docs/simulator.md#channels).")]


WrenchOpt = Annotated[str, typer.Option(
    help="--channels task: estimate: the wrench estimated from the joint torques through the"
    " arm's model; wrist: measured by a six-axis force/torque sensor between flange and tool at"
    " every station, each with its own noise and bias (docs/simulator.md#wrist-sensor).")]


def _wrench(wrench: str, channels: str) -> str:
    from kcfed.sim.params import check_wrench

    try:
        check_wrench(wrench, channels)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--wrench") from exc
    return wrench


def _channels(name: str) -> str:
    from kcfed.sim.params import CHANNEL_SETS

    if name not in CHANNEL_SETS:
        raise typer.BadParameter(f"must be {' or '.join(CHANNEL_SETS)}", param_hint="--channels")
    return name


def _stations(mode: str) -> str:
    from kcfed.sim.params import STATION_MODES

    if mode not in STATION_MODES:
        raise typer.BadParameter(f"must be {' or '.join(STATION_MODES)}", param_hint="--stations")
    return mode


def parse_params(items: list[str] | None) -> SimParams:
    """``["torque_noise=2", …]`` → :class:`SimParams` with those knobs changed."""
    names = {f.name for f in dataclasses.fields(SimParams)}
    changes: dict[str, float] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in names:
            raise typer.BadParameter(f"expected KNOB=VALUE with KNOB one of {_KNOBS}; got {item!r}",
                                     param_hint="--param")
        try:
            changes[key] = float(value)
        except ValueError:
            raise typer.BadParameter(f"{key}: not a number: {value!r}",
                                     param_hint="--param") from None
    try:
        return SimParams(**changes)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--param") from exc


def _tasks(text: str) -> list[str]:
    from kcfed.sim.tasks import parse_tasks

    try:
        return parse_tasks(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--tasks") from exc


def _progress_bar() -> Progress:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress("[progress.description]{task.description}", BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), transient=False)


@app.command()
def generate(
    out: Annotated[Path, typer.Option(help="Folder to write the factory folders into.")],
    tasks: Annotated[str, typer.Option(help="Tasks: P1,G2,… or 'all' or a family letter.")]
    = "all",
    runs: Annotated[int, typer.Option(min=2, help="Runs per task and state.")] = 30,
    copies: Annotated[int, typer.Option(min=1, max=26, help="Factory folders per task.")] = 1,
    train_runs: Annotated[int, typer.Option(min=1, help="Train runs per state per factory.")]
    = 5,
    test_runs: Annotated[int, typer.Option(min=1, help="Test runs per state per factory.")] = 5,
    test_pool: Annotated[int | None, typer.Option(
        help="Runs per state held out as the task's test pool [default: runs // 3].")] = None,
    seed: SeedOpt = 0,
    fmt: Annotated[str, typer.Option(
        "--format", help="npz or csv (factory folders), or rosbag (a ROS 2 bag of /joint_states"
        " and a labels.csv per factory, for kcfed-data import).")] = "npz",
    bag_rate: Annotated[float, typer.Option(
        min=1.0, help="--format rosbag: the rate /joint_states is recorded at, Hz.")] = 250.0,
    bag_storage: Annotated[str, typer.Option(
        help="--format rosbag: the bag's storage, mcap or sqlite3.")] = "mcap",
    workers: WorkersOpt = 1,
    param: ParamOpt = None,
    stations: StationsOpt = "distinct",
    channels: ChannelsOpt = "joint",
    wrench: WrenchOpt = "estimate",
    cache: Annotated[bool, typer.Option(
        "--cache/--no-cache", help="Read and write the simulated-run cache (<out>/.cache/).")]
    = True,
    plot: Annotated[bool, typer.Option(help="Also draw each task's runs to <out>/<task>.png.")]
    = False,
) -> None:
    """Simulate runs and write one factory data folder per (task, copy)."""
    from kcfed.errors import KcfedError
    from kcfed.sim.generate import generate as run_generate
    from kcfed.sim.plot import plot_states

    params = parse_params(param)
    names = _tasks(tasks)
    mode = _stations(stations)
    chans = _channels(channels)
    wrench = _wrench(wrench, chans)
    if fmt not in ("npz", "csv", "rosbag"):
        raise typer.BadParameter("must be npz, csv or rosbag", param_hint="--format")
    if bag_storage not in ("mcap", "sqlite3"):
        raise typer.BadParameter("must be mcap or sqlite3", param_hint="--bag-storage")
    with _progress_bar() as bar:
        job = bar.add_task("simulating", total=None)
        try:
            folders = run_generate(
                out, names, runs=runs, copies=copies, train_runs=train_runs,
                test_runs=test_runs, test_pool=test_pool, seed=seed, params=params,
                fmt=fmt,  # type: ignore[arg-type]
                workers=workers, use_cache=cache, bag_rate_hz=bag_rate,
                bag_storage=bag_storage,  # type: ignore[arg-type]
                stations=mode, channels=chans, wrench=wrench,
                progress=lambda done, total: bar.update(job, completed=done, total=total))
        except (ValueError, FileExistsError, KcfedError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    for folder in folders:
        typer.echo(str(folder))
    if plot:
        from kcfed.sim.generate import cache_root, simulate_runs
        from kcfed.sim.params import station_for

        run_cache = cache_root(out, params, seed, chans) if cache else None
        for name in names:
            at = {name: station_for(mode, seed, name, 0, wrench)}
            store = simulate_runs([name], 1, params, seed, cache=run_cache, stations=at,
                                  channels=chans)
            png = plot_states({s: v[0] for (_, s), v in store.items()}, Path(out) / f"{name}.png",
                              title=f"{name}-a run 0 (seed {seed}, {at[name].mount} mount)",
                              channels=chans)
            typer.echo(str(png))


@app.command()
def show(
    task: Annotated[str, typer.Option(help="The task to draw, e.g. P1.")],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    run: Annotated[int, typer.Option(min=0, help="Which run of each state.")] = 0,
    seed: SeedOpt = 0,
    param: ParamOpt = None,
    stations: StationsOpt = "distinct",
    copy: Annotated[int, typer.Option(min=0, max=25, help="--stations distinct: whose station"
                                      " (factory copy 0 = <task>-a).")] = 0,
    channels: ChannelsOpt = "joint",
    wrench: WrenchOpt = "estimate",
) -> None:
    """Draw one run of each state of a task (12 channels and the 36×36 images) to a PNG."""
    from kcfed.sim.generate import factory_name
    from kcfed.sim.params import station_for
    from kcfed.sim.physics import Simulator, run_seed
    from kcfed.sim.plot import plot_states
    from kcfed.sim.tasks import STATES, get_task

    params = parse_params(param)
    names = _tasks(task)
    if len(names) != 1:
        raise typer.BadParameter("name one task", param_hint="--task")
    t = get_task(names[0])
    chans = _channels(channels)
    st = station_for(_stations(stations), seed, t.name, copy, _wrench(wrench, chans))
    with Simulator() as sim:
        runs = {s: sim.run(t, s, params, run_seed(seed, t.name, s, run), st, chans)
                for s in STATES}
    where = f"{factory_name(t.name, copy)}, {st.mount} mount" if stations == "distinct" else t.name
    typer.echo(str(plot_states(runs, out, title=f"{where} run {run} (seed {seed})",
                               channels=chans)))


@app.command()
def calibrate(
    out: Annotated[Path, typer.Option(help="JSON file for the results.")] = Path(
        "calibration.json"),
    tasks: Annotated[str, typer.Option(help="Tasks for the 5/15/25-run baseline.")] = "P1,G1,R1",
    sizes: Annotated[str, typer.Option(help="Train runs per state to compare.")] = "5,25",
    splits: Annotated[int, typer.Option(min=1, help="Random splits per size.")] = 2,
    epochs: Annotated[int, typer.Option(min=1, help="Training epochs per model (at least).")]
    = 20,
    cross: Annotated[bool, typer.Option(help="Also the cross-task matrix.")] = True,
    full: Annotated[bool, typer.Option(
        help="All 12 tasks, sizes 5,15,25, 3 splits, a 12-task cross matrix.")] = False,
    cache: Annotated[Path, typer.Option(help="Where simulated runs are cached.")] = Path(
        "factories"),
    seed: SeedOpt = 0,
    workers: WorkersOpt = 1,
    param: ParamOpt = None,
    stations: StationsOpt = "distinct",
    channels: ChannelsOpt = "joint",
    wrench: WrenchOpt = "estimate",
    reference_cells: Annotated[int, typer.Option(
        min=1, help="Train each cross-matrix model in this many other cells (their runs"
        " split between them), as a base model pooled from several reference cells.")] = 1,
) -> None:
    """Train the paper's CNN on 5 vs 15 vs 25 runs per state, and across tasks; print a table."""
    from kcfed.sim.calibrate import CalibrationConfig, format_report, run_calibration

    params = parse_params(param)
    try:
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError as exc:
        raise typer.BadParameter("comma-separated integers", param_hint="--sizes") from exc
    config = CalibrationConfig(
        tasks=tuple(_tasks("all" if full else tasks)),
        sizes=(5, 15, 25) if full else tuple(size_list),
        splits=3 if full else splits, epochs=epochs, cross=cross,
        cross_tasks=tuple(_tasks("all")) if full else ("P1", "P2", "G1", "G2", "R1"),
        seed=seed, stations=_stations(stations), channels=_channels(channels),
        wrench=_wrench(wrench, channels), reference_cells=reference_cells)
    with _progress_bar() as bar:
        job = bar.add_task("calibrating", total=None)
        report = run_calibration(
            config, params, cache=cache, workers=workers, out=out,
            progress=lambda done, total: bar.update(job, completed=done, total=total))
    typer.echo(format_report(report))
    typer.echo(f"wrote {out}")


from kcfed.sim.cli_run import register as _register_run_commands  # noqa: E402

_register_run_commands(app)


def main() -> None:
    """Entry point of the ``kcfed-sim`` script."""
    from kcfed.cli.common import run_app

    run_app(app, "kcfed-sim")


if __name__ == "__main__":
    main()
