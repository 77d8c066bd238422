"""The task channel set: the TCP's pose in the fixture frame and the controller's estimate of the
external wrench in the tool frame, as a cell's controller computes them; the same run at another
mounting gives the same pose, and the format, the cache and the federation's layout carry the
channel set."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from test_duplicate_id import Adder, Spy, _engine

from kcfed.client import handle_task
from kcfed.client.fault import FaultDiagnosisClient
from kcfed.data.format import (
    CHANNEL_SETS,
    JOINT_CHANNELS,
    MANIFEST_NAME,
    TASK_CHANNELS,
    load_factory,
    read_manifest,
    read_run,
    write_manifest,
    write_run_csv,
    write_run_npz,
)
from kcfed.data.pipeline import NUM_CHANNELS, make_dataset
from kcfed.errors import DataError
from kcfed.protocol import encode
from kcfed.protocol.messages import (
    KCFED_LAYOUT,
    KCFED_TASK_LAYOUT,
    LAYOUT_MISMATCH,
    DataLayout,
    ErrorMsg,
    Hello,
)
from kcfed.server.cli import parse_data_layout
from kcfed.sim.generate import cache_root, generate
from kcfed.sim.params import CHANNEL_SETS as SIM_CHANNEL_SETS
from kcfed.sim.params import SimParams, Station
from kcfed.sim.tasks import STATES, get_task

if TYPE_CHECKING:
    from kcfed.sim.physics import Simulator

I1, I2 = "1111aaaa1111aaaa", "2222bbbb2222bbbb"
#: no sensor noise: what the controller's model explains, exactly
QUIET = SimParams(torque_noise=0.0, position_noise=0.0)


@pytest.fixture(scope="module")
def sim() -> Iterator[Simulator]:
    from kcfed.sim.physics import Simulator

    with Simulator() as s:
        yield s


def _run(sim: Simulator, task: str, state: str, station: Station, channels: str,
         params: SimParams | None = None, run: int = 1) -> np.ndarray:
    from kcfed.sim.physics import run_seed

    return sim.run(get_task(task), state, params or SimParams(), run_seed(0, task, state, run),
                   station, channels)


def test_the_sets_agree_everywhere() -> None:
    assert SIM_CHANNEL_SETS == tuple(CHANNEL_SETS)
    assert CHANNEL_SETS["joint"] == JOINT_CHANNELS == KCFED_LAYOUT.channels
    assert CHANNEL_SETS["task"] == TASK_CHANNELS == KCFED_TASK_LAYOUT.channels
    assert not set(JOINT_CHANNELS) & set(TASK_CHANNELS)
    assert {len(c) for c in CHANNEL_SETS.values()} == {NUM_CHANNELS}


def test_a_task_run_is_deterministic_and_leaves_the_joint_run_alone(sim: Simulator) -> None:
    st = Station(mount="ceiling", tool_mass=0.5)
    one, two = (_run(sim, "P2", "normal", st, "task") for _ in range(2))
    assert one.dtype == np.float32 and one.shape[1] == 12
    np.testing.assert_array_equal(one, two)
    assert _run(sim, "P2", "normal", st, "joint").shape == one.shape  # the same run
    with pytest.raises(ValueError, match="channels must be one of joint, task"):
        _run(sim, "P2", "normal", st, "wrist")


def test_the_tcp_in_the_fixture_frame_does_not_see_the_mounting(sim: Simulator) -> None:
    """Floor against ceiling, the same seed: the joints turn other ways (differences > 1 rad),
    the TCP's path in the fixture frame agrees to 3 mm and 0.01 rad. It cannot agree exactly:
    the encoders' noise (2e-4 rad a joint) moves the TCP by a few tenths of a millimetre, and
    the floor's 30 IK iterations stop short of the converged IK off the floor (measured: at most
    1.1 mm, 0.0024 rad)."""
    floor, ceiling = Station(), Station(mount="ceiling", workpiece=(0.03, -0.02, 0.04))
    a, b = _run(sim, "P2", "normal", floor, "task"), _run(sim, "P2", "normal", ceiling, "task")
    qa, qb = (_run(sim, "P2", "normal", st, "joint") for st in (floor, ceiling))
    n = min(len(a), len(b))
    assert np.abs(qa[:n, :6] - qb[:n, :6]).max() > 1.0
    assert np.abs(a[:n, :3] - b[:n, :3]).max() < 3e-3
    assert np.abs(a[:n, 3:6] - b[:n, 3:6]).max() < 0.01
    # the stroke is along the fixture frame's z (down the insertion axis), from above it
    assert a[0, 2] < -0.05 and a[:, 2].max() - a[:, 2].min() > 0.04
    assert np.abs(a[:, :2]).max() < 3e-3


@pytest.mark.parametrize("station", [Station(), Station(mount="ceiling", tool_mass=0.8),
                                     Station(mount="wall", tool_mass=0.3)],
                         ids=["floor", "ceiling", "wall"])
def test_the_wrench_is_the_contact_not_the_weight(sim: Simulator, station: Station) -> None:
    """Without sensor noise: in the hold before the approach the arm, the tool and the part
    weigh tens of newtons and the estimate is below 1 N (only the part's ±20 % mass spread
    is left); at the press the force is along the tool axis, pushing (fz > 0). (Run 0 is one
    whose guard sees the seat; a run whose position error puts the seat below the planned
    bottom ends its stroke without a press, in either channel set.)"""
    run = _run(sim, "P2", "normal", station, "task", QUIET, run=0)
    assert np.isfinite(sim.last_info["contact_height"])  # this run's part meets the seat
    hold = slice(0, 20)
    assert np.abs(run[hold, 6:9]).max() < 1.0 and np.abs(run[hold, 9:]).max() < 0.2
    f = run[:, 6:9]
    peak = int(np.argmax(np.linalg.norm(f, axis=1)))
    assert f[peak, 2] > 50.0 and f[peak, 2] > 3.0 * np.hypot(f[peak, 0], f[peak, 1])
    # an empty gripper reads the missing part's weight (the payload the program set)
    empty = _run(sim, "P2", "missing", station, "task", QUIET)
    weight = get_task("P2").mass * 9.81
    assert abs(empty[hold, 8].mean() - weight) < 0.2 * weight


def test_a_current_sensor_stays_in_the_wrench(sim: Simulator) -> None:
    """Motor current (gain, offset, friction) is what the controller measures: its estimate is
    off by what its model does not know, as a real cell's is."""
    sensor = Station(tool_mass=0.5)
    current = Station(tool_mass=0.5, sensor="current", torque_gain=(1.05,) * 6,
                      torque_offset=(0.5,) * 6, friction=(1.0,) * 6)
    a = _run(sim, "P2", "missing", sensor, "task", QUIET)
    b = _run(sim, "P2", "missing", current, "task", QUIET)
    np.testing.assert_allclose(a[:, :6], b[:, :6])  # the pose is the encoders'
    assert np.abs(a[:20, 6:9] - b[:20, 6:9]).mean() > 1.0


def _folder(root: Path, channels: tuple[str, ...], fmt: str) -> Path:
    rng = np.random.default_rng(0)
    write_manifest(root, task="T", channels=channels)
    writer = write_run_npz if fmt == "npz" else write_run_csv
    for s in STATES:
        for i in range(2):
            data = rng.normal(size=(150, 12)).astype(np.float32)
            writer(root / "runs" / s / f"run_{i}.{fmt}", data, np.arange(150) / 120.0, channels)
    return root


@pytest.mark.parametrize("fmt", ["npz", "csv"])
@pytest.mark.parametrize("name", ["joint", "task"])
def test_the_format_round_trips_both_sets(tmp_path: Path, name: str, fmt: str) -> None:
    channels = CHANNEL_SETS[name]
    root = _folder(tmp_path / "f", channels, fmt)
    raw = json.loads((root / MANIFEST_NAME).read_text())
    assert raw["channels"] == list(channels) and raw["version"] == (1 if name == "joint" else 2)
    data = load_factory(root)
    assert data.manifest.channels == channels and len(data.runs) == 8
    first = root / "runs" / "normal" / f"run_0.{fmt}"
    np.testing.assert_array_equal(data.by_state()["normal"][0].data, read_run(first, channels))
    if fmt == "csv":
        assert first.read_text().splitlines()[0] == "t," + ",".join(channels)
    ds = make_dataset([r for r in data.runs if r.path.stem == "run_0"],
                      [r for r in data.runs if r.path.stem == "run_1"], augment=1, seed=0)
    assert ds.x_train.shape[1:] == (1, 36, 36)


def test_the_manifest_and_the_files_must_agree(tmp_path: Path) -> None:
    root = _folder(tmp_path / "f", TASK_CHANNELS, "csv")
    manifest = root / MANIFEST_NAME
    raw = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**raw, "channels": list(JOINT_CHANNELS)}))
    with pytest.raises(DataError, match=r"unknown column\(s\) \['x'"):
        load_factory(root)
    manifest.write_text(json.dumps({**raw, "version": 1}))  # version 1 is the joint set only
    with pytest.raises(DataError, match="in format version 1"):
        load_factory(root)
    manifest.write_text(json.dumps({**raw, "channels": ["x", "y"]}))
    with pytest.raises(DataError, match="one of the channel sets"):
        load_factory(root)
    manifest.write_text(json.dumps({**raw, "version": 2, "channels": list(JOINT_CHANNELS)}))
    assert read_manifest(root).channels == JOINT_CHANNELS  # version 2 may hold the joint set


def test_generate_writes_the_set_and_caches_it_apart(tmp_path: Path) -> None:
    params = SimParams()
    assert cache_root(tmp_path, params, 0) != cache_root(tmp_path, params, 0, "task")
    with pytest.raises(ValueError, match="channels must be one of"):
        cache_root(tmp_path, params, 0, "wrist")
    kw = dict(runs=3, train_runs=1, test_runs=1, test_pool=1, seed=0)
    with pytest.raises(ValueError, match="joint channels only"):
        generate(tmp_path, ["P2"], fmt="rosbag", channels="task", **kw)  # type: ignore[arg-type]
    (folder,) = generate(tmp_path / "a", ["P2"], channels="task", fmt="csv",
                         **kw)  # type: ignore[arg-type]
    m = read_manifest(folder)
    assert m.channels == TASK_CHANNELS and m.meta["channels"] == "task"
    assert (cache_root(tmp_path / "a", params, 0, "task") / "P2").is_dir()
    assert not cache_root(tmp_path / "a", params, 0).exists()
    # the layout the client says at hello is its folder's
    said = DataLayout(**FaultDiagnosisClient.data_layout(SimpleNamespace(manifest=m)))  # type: ignore[arg-type]
    assert said == KCFED_TASK_LAYOUT


def test_the_server_names_the_task_layout() -> None:
    assert parse_data_layout("kcfed-task") == KCFED_TASK_LAYOUT
    assert parse_data_layout("KCFED") == KCFED_LAYOUT
    assert KCFED_LAYOUT.difference(KCFED_TASK_LAYOUT) == (
        "channel 1 is 'x', the federation's is 'q1'")


def test_a_federation_of_one_set_refuses_a_client_of_the_other(
        caplog: pytest.LogCaptureFixture) -> None:
    t = Spy()
    t.add_client("task", lambda task: handle_task(Adder(), task, "task"), instance=I1)
    t.inject("task", encode(Hello(client_id="task", instance=I1, layout=KCFED_TASK_LAYOUT)))
    t.add_client("joint", lambda task: handle_task(Adder(), task, "joint"))
    for _ in range(2):
        t.inject("joint", encode(Hello(client_id="joint", instance=I2, layout=KCFED_LAYOUT)))
    eng = _engine(t, data_layout=KCFED_TASK_LAYOUT)
    with caplog.at_level(logging.WARNING, logger="kcfed.server.engine"):
        eng.run()
    errors = [e for e in t.of(ErrorMsg) if e.code == LAYOUT_MISMATCH]
    assert {e.client_id for e in errors} == {"joint"}
    assert "channel 1 is 'q1', the federation's is 'x'" in errors[0].message
    assert eng.rejections[LAYOUT_MISMATCH] == 1


# -- a wrist force/torque sensor ------------------------------------------------------------------
WRIST = Station(wrench="wrist")  # noise-free, no bias


@pytest.mark.parametrize("mount", ["floor", "ceiling"])
def test_a_wrist_sensor_reads_the_contact_not_the_weight(sim: Simulator, mount: str) -> None:
    """The sensor holds the part: in the hold its reading less the payload is the part's mass
    spread only, the press is along the tool axis, an empty gripper reads the part's weight,
    and it sees the contact the joint-torque estimate sees."""
    st = dataclasses.replace(WRIST, mount=mount, tool_mass=0.6)
    run = _run(sim, "P2", "normal", st, "task", QUIET, run=0)
    est = _run(sim, "P2", "normal", dataclasses.replace(st, wrench="estimate"), "task", QUIET,
               run=0)
    np.testing.assert_allclose(run[:, :6], est[:, :6])  # the pose does not come from the sensor
    hold = slice(0, 20)
    weight = get_task("P2").mass * 9.81
    assert np.abs(run[hold, 6:9]).max() < 0.3 * weight and np.abs(run[hold, 9:]).max() < 0.05
    f = run[:, 6:9]
    peak = int(np.argmax(np.linalg.norm(f, axis=1)))
    assert f[peak, 2] > 50.0 and f[peak, 2] > 3.0 * np.hypot(f[peak, 0], f[peak, 1])
    assert 0.9 < f[peak, 2] / est[:, 8].max() < 1.1  # measured: within 0.1 %
    empty = _run(sim, "P2", "missing", st, "task", QUIET)
    np.testing.assert_allclose(empty[:, 8], weight, rtol=1e-3)
    np.testing.assert_allclose(empty[:, [6, 7, 9, 10, 11]], 0.0, atol=1e-3)


def test_a_wrist_sensor_does_not_read_the_joint_torques(sim: Simulator) -> None:
    """A motor-current cell's gain, offset and friction go into its joint-torque estimate but
    not into a wrist sensor's reading."""
    current = dict(sensor="current", torque_gain=(1.05,) * 6, torque_offset=(0.5,) * 6,
                   friction=(1.0,) * 6)
    a = _run(sim, "P2", "normal", WRIST, "task", QUIET)
    b = _run(sim, "P2", "normal", dataclasses.replace(WRIST, **current), "task", QUIET)
    np.testing.assert_array_equal(a[:, 6:], b[:, 6:])


def test_the_wrist_sensor_noise_and_bias(sim: Simulator) -> None:
    """An empty gripper reads the payload, the sensor's bias and its noise: σ on the forces,
    σ × the lever on the moments."""
    from kcfed.sim.params import WRIST_MOMENT_LEVER

    bias = (0.4, -0.3, 0.2, 0.01, -0.02, 0.005)
    st = dataclasses.replace(WRIST, wrist_noise=1.5, wrist_bias=bias)
    run = _run(sim, "P2", "missing", st, "task", QUIET).astype(np.float64)
    quiet = _run(sim, "P2", "missing", WRIST, "task", QUIET).astype(np.float64)
    err = run[:, 6:] - quiet[:, 6:]
    sigma = 1.5 * np.array([1.0] * 3 + [WRIST_MOMENT_LEVER] * 3)
    n = len(err)
    assert n > 200
    assert np.all(np.abs(err.mean(0) - bias) < 5.0 * sigma / np.sqrt(n))
    assert np.all(np.abs(err.std(0) / sigma - 1.0) < 0.25)


def test_a_wrist_station_is_drawn_beside_the_rest() -> None:
    """``wrench="wrist"`` adds the sensor's draws and changes nothing else of the station; a
    station without one keeps the fields it had before the sensor existed (its digest)."""
    from kcfed.sim.params import draw_station, station_for

    for copy in range(6):
        est, wrist = draw_station(0, "G2", copy), draw_station(0, "G2", copy, "wrist")
        assert dataclasses.replace(wrist, wrench="estimate", wrist_noise=0.0,
                                   wrist_bias=(0.0,) * 6) == est
        assert 0.06 <= wrist.wrist_noise <= 3.5 and max(map(abs, wrist.wrist_bias)) < 2.0
        assert "wrench" not in est.to_dict() and wrist.to_dict()["wrench"] == "wrist"
        assert Station.from_dict(wrist.to_dict()) == wrist
        assert Station.from_dict(est.to_dict()) == est
    assert station_for("same", 0, "P2", 3) == Station()
    same = station_for("same", 0, "P2", 3, "wrist")
    assert same.wrench == "wrist" and same.wrist_noise > 0 and not any(same.wrist_bias)
    with pytest.raises(ValueError, match="wrench must be one of estimate, wrist"):
        Station(wrench="ati")
    with pytest.raises(ValueError, match="wrench must be one of"):
        station_for("distinct", 0, "P2", 0, "ati")


def test_a_wrist_sensor_goes_with_the_task_channels(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from kcfed.sim.cli import app

    kw = dict(runs=3, train_runs=1, test_runs=1, test_pool=1, seed=0)
    with pytest.raises(ValueError, match="use it with channels 'task'"):
        generate(tmp_path / "j", ["P2"], wrench="wrist", **kw)  # type: ignore[arg-type]
    res = CliRunner().invoke(app, ["generate", "--out", str(tmp_path / "c"), "--tasks", "P2",
                                   "--runs", "3", "--wrench", "wrist"])
    assert res.exit_code == 2 and "use it with channels 'task'" in res.output
    (folder,) = generate(tmp_path / "w", ["P2"], channels="task", wrench="wrist",
                         stations="distinct", **kw)  # type: ignore[arg-type]
    station = read_manifest(folder).meta["station"]
    assert station["wrench"] == "wrist" and station["wrist_noise"] > 0
    (other,) = generate(tmp_path / "w2", ["P2"], channels="task", stations="distinct",
                        **kw)  # type: ignore[arg-type]
    assert "wrench" not in read_manifest(other).meta["station"]
    run = "train/normal/" + next((folder / "train" / "normal").iterdir()).name
    assert not np.array_equal(read_run(folder / run, TASK_CHANNELS),
                              read_run(other / run, TASK_CHANNELS))
