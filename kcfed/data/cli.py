"""``kcfed-data``: bring a robot's recordings into a factory folder, check it, draw a run.

::

    kcfed-data import shift-0612.mcap shift-0613.db3 --labels labels.csv --out ./factory3
    kcfed-data import ur_log.csv --format ur-rtde --labels labels.csv --out ./factory3
    kcfed-data import trace.csv --map columns.toml --labels labels.csv --out ./factory3
    kcfed-data check ./factory3
    kcfed-data show ./factory3 normal/shift-0612_3fa2b1c9_12500-40000ms.npz --out run.png
    kcfed-data record --ros2-topic /joint_states --out ./factory3 --label-from keyboard
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated

import typer

from kcfed.cli.common import (
    check_endpoints,
    fail,
    run_app,
    setup_logging,
    terminate_as_interrupt,
    user_errors,
)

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


RMW_ZENOHD = "tcp/127.0.0.1:7447"
"""Where ``rmw_zenohd`` (the ROS 2 zenoh router) listens by default."""


@app.command()
def record(
    out: Annotated[Path, typer.Option(help="The factory folder to write runs into.")],
    ros2_topic: Annotated[str, typer.Option(
        help="The sensor_msgs/msg/JointState topic the robot publishes.")] = "/joint_states",
    label_from: Annotated[str, typer.Option(
        help="keyboard (type a state and Enter to start a run, Enter to end it) or a ROS 2"
        " std_msgs/msg/String topic carrying the state, or 'stop'.")] = "keyboard",
    domain_id: Annotated[int | None, typer.Option(
        min=0, max=232, help="ROS 2 domain id [default: $ROS_DOMAIN_ID, else 0].")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", "-e", help=f"Zenoh endpoint of the robot's router [default: {RMW_ZENOHD},"
        " rmw_zenohd's].")] = None,
    mode: Annotated[str, typer.Option(
        "--mode", "-m", help="Zenoh mode: client or peer.")] = "client",
    config: Annotated[Path | None, typer.Option(
        "--config", "-c", help="A zenoh JSON5 config file (the flags override it).")] = None,
    joints: Annotated[str | None, typer.Option(
        help="The six joints q1..q6 by name, in order: NAME,NAME,...")] = None,
    effort_unit: Annotated[str, typer.Option(
        help="Efforts: auto (A for UR joint names, else N·m), Nm or A.")] = "auto",
    torque_constant: Annotated[str | None, typer.Option(
        help="Efforts in amperes: each joint's torque constant in N·m/A, K1,...,K6.")] = None,
    max_gap: Annotated[float, typer.Option(
        min=0.0, help="Longest gap between samples allowed inside a run, seconds.")] = 0.1,
    log_level: Annotated[str, typer.Option(help="DEBUG, INFO, WARNING or ERROR.")] = "INFO",
) -> None:
    """Record runs live from a ROS 2 robot on zenoh (rmw_zenoh), labelled as they happen."""
    setup_logging(log_level)
    if mode not in ("client", "peer"):
        fail(f"--mode {mode!r}: use client or peer")
    if effort_unit.lower() not in ("auto", "nm", "n·m", "a"):
        fail(f"--effort-unit {effort_unit!r}: use auto, Nm or A")
    if domain_id is None:
        env = os.environ.get("ROS_DOMAIN_ID", "0").strip() or "0"
        if not env.isdigit() or int(env) > 232:
            fail(f"ROS_DOMAIN_ID={env!r}: a domain id is 0-232 (or give --domain-id)")
        domain_id = int(env)
    endpoints = check_endpoints(connect or [RMW_ZENOHD], "--connect")
    unit = "auto" if effort_unit.lower() == "auto" else effort_unit
    with user_errors():
        terminate_as_interrupt()
        _capture(out, topic=ros2_topic, label_from=label_from, domain_id=domain_id,
                 connect=endpoints, mode=mode, config_file=config, joints=_joints(joints),
                 effort_unit=unit, torque_constant=_constants(torque_constant), max_gap=max_gap)


def _capture(
    out: Path, *, topic: str, label_from: str, domain_id: int, connect: list[str], mode: str,
    config_file: Path | None, joints: tuple[str, ...] | None, effort_unit: str,
    torque_constant: tuple[float, ...] | None, max_gap: float,
) -> None:
    """``record``'s loop: zenoh callbacks decode and queue, this thread labels and writes."""
    import queue
    import sys
    import threading
    import time

    from kcfed.data.importers.core import effort_unit as parse_unit
    from kcfed.data.importers.core import is_ur_layout, select_joints
    from kcfed.data.importers.live import LiveRecorder, parse_label
    from kcfed.errors import DataError
    from kcfed.protocol import ros2
    from kcfed.protocol.link import build_config, open_session

    try:
        sample_key = ros2.subscription_key(topic, domain_id=domain_id)
        label_key = (None if label_from == "keyboard"
                     else ros2.subscription_key(label_from, ros2.STRING, domain_id=domain_id))
    except ValueError as exc:
        fail(str(exc))
    events: queue.Queue[tuple[str, object]] = queue.Queue(maxsize=200_000)
    counts = {"bad": 0, "dropped": 0}

    def put(kind: str, item: object) -> None:
        try:
            events.put_nowait((kind, item))
        except queue.Full:  # the writer fell behind by minutes: count, never block zenoh
            counts["dropped"] += 1

    def on_sample(sample: object) -> None:
        try:
            msg = ros2.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        except ValueError:
            counts["bad"] += 1
            return
        ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        put("sample", ((ns * 1e-9) if ns > 0 else time.time(), list(msg.name),
                       msg.position, msg.effort))

    def on_label(sample: object) -> None:
        try:
            msg = ros2.decode(sample.payload.to_bytes(), ros2.STRING)  # type: ignore[attr-defined]
        except ValueError:
            counts["bad"] += 1
            return
        put("label", str(msg.data))

    def keyboard() -> None:
        for line in sys.stdin:
            put("label", line)
        put("eof", None)

    conf = build_config(mode=mode, connect=connect, config_file=config_file,
                        connect_timeout_s=10.0)
    session = open_session(conf, what=f"the robot's zenoh network at {', '.join(connect)}")
    rec: LiveRecorder | None = None
    unit = effort_unit
    try:
        session.declare_subscriber(sample_key, on_sample)
        if label_key is not None:
            session.declare_subscriber(label_key, on_label)
        else:
            threading.Thread(target=keyboard, name="kcfed-keyboard", daemon=True).start()
        how = ("type a state (normal, tilt, repeated, missing) and Enter to start a run, Enter"
               " to end it" if label_key is None else f"labels from {label_from}")
        typer.echo(f"recording {topic} (zenoh key {sample_key}) into {out}; {how}; Ctrl-C to"
                   " stop", err=True)
        while True:
            try:
                kind, item = events.get(timeout=0.5)
            except queue.Empty:
                continue
            if kind == "eof":
                break
            if kind == "sample":
                if rec is None:
                    names = list(item[1])  # type: ignore[index]
                    chosen, _ = select_joints(names, joints, f"{topic} (first message)")
                    if unit == "auto":
                        unit = "A" if is_ur_layout(chosen) else "N·m"
                    unit = parse_unit(unit, "--effort-unit")
                    if unit == "A" and torque_constant is None:
                        raise DataError(
                            f"{topic}: efforts of {', '.join(chosen)} are motor currents (A);"
                            " give --torque-constant K1,...,K6 (N·m/A), or --effort-unit Nm if"
                            " they are torques")
                    rec = LiveRecorder(out, topic=topic, joints=chosen, effort_unit=unit,
                                       torque_constant=torque_constant, max_gap=max_gap)
                    typer.echo(f"first sample: joints {', '.join(chosen)}, effort in {unit}",
                               err=True)
                rec.add(item)  # type: ignore[arg-type]
                continue
            try:
                label = parse_label(str(item))
            except ValueError as exc:
                typer.echo(f"warning: {exc}", err=True)
                continue
            if rec is None:
                typer.echo(f"warning: no sample on {topic} yet; label {str(item).strip()!r}"
                           " ignored", err=True)
                continue
            done = rec.start(label) if label is not None else rec.stop()
            if done is not None:
                typer.echo(f"{done.label}: {done.end - done.start:.2f} s ->"
                           f" runs/{done.path}" if done.path else
                           f"{done.label}: not written: {done.error}")
            if label is not None:
                typer.echo(f"{label}: recording", err=True)
    finally:
        if rec is not None and rec.recording:
            rec.discard()
        session.close()
        written = sum(1 for r in rec.runs if r.path) if rec is not None else 0
        typer.echo(f"{written} run(s) written to {out}"
                   + (f"; {counts['bad']} message(s) not decodable" if counts["bad"] else "")
                   + (f"; {counts['dropped']} dropped" if counts["dropped"] else ""), err=True)


def main() -> None:
    """Entry point of the ``kcfed-data`` script."""
    run_app(app, "kcfed-data")


if __name__ == "__main__":
    main()
