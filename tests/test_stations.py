"""Tests of the simulator's stations (kcfed.sim.params.Station): the draw, each knob's physical
effect on the recordings, the cache key, the manifests and the experiments' size setting."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet")  # the simulator's tests
from typer.testing import CliRunner

from kcfed.sim import TASKS, SimParams, Simulator, generate, run_seed
from kcfed.sim.cli import app
from kcfed.sim.generate import simulate_keys
from kcfed.sim.params import MOUNTS, SENSORS, Station, draw_station, station_for

QUIET = SimParams(torque_noise=0.0, position_noise=0.0, xy_error=0.0, z_error=0.0,
                  tilt_min=3.0, tilt_max=3.0, mass_jitter=0.0, friction_jitter=0.0,
                  speed_jitter=0.0)
TAU2, TAU3 = 7, 8  # columns of the shoulder and elbow torques (gravity-loaded)


def _missing(station: Station, params: SimParams = QUIET) -> np.ndarray:
    """P2 with an empty gripper: the arm's own motion, no contact (the cheapest run)."""
    with Simulator() as sim:
        return sim.run(TASKS["P2"], "missing", params, run_seed(0, "P2", "missing", 0), station)


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return _missing(Station())


def test_the_draw_is_per_factory_seeded_and_covers_every_kind_of_cell() -> None:
    assert draw_station(3, "P1", 1) == draw_station(3, "P1", 1)
    assert draw_station(3, "P1", 1) != draw_station(3, "P1", 2)
    assert draw_station(3, "P1", 1) != draw_station(3, "P2", 1)
    assert draw_station(3, "P1", 1) != draw_station(4, "P1", 1)
    cells = [draw_station(0, t, k) for t in TASKS for k in range(4)]
    assert set(Counter(c.mount for c in cells)) == set(MOUNTS)
    assert set(Counter(c.sensor for c in cells)) == set(SENSORS)
    for c in cells:
        assert max(abs(v) for v in c.workpiece) <= 0.05 and 0.2 <= c.tool_mass <= 1.0
        if c.sensor == "torque":  # a joint sensor reads the joint: no gain, offset, friction
            assert c.torque_gain == (1.0,) * 6 and c.friction == (0.0,) * 6
        assert Station.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    assert station_for("same", 0, "P1", 3).is_reference
    assert not station_for("distinct", 0, "P1", 3).is_reference
    with pytest.raises(ValueError, match="stations must be one of"):
        station_for("mixed", 0, "P1", 0)
    with pytest.raises(ValueError, match="mount"):
        Station(mount="table")


def test_the_reference_cell_reproduces_the_recordings_without_stations(
        reference: np.ndarray) -> None:
    """Default knobs, P2 missing run 0: channel means as the simulator gave before stations."""
    with Simulator() as sim:
        data = sim.run(TASKS["P2"], "missing", SimParams(), run_seed(0, "P2", "missing", 0))
    pinned = [-0.336959, 0.344136, -0.734787, 2.32663e-05, 0.390656, -0.336977,
              -0.0019503, -14.3898, -7.13209, -0.0132977, -0.73691, 0.234784]
    assert data.shape == (505, 12)
    assert np.allclose(data.mean(0), pinned, rtol=1e-4, atol=1e-5)
    assert _missing(Station()).tobytes() == reference.tobytes()


def test_ceiling_mounting_flips_the_gravity_torque_of_shoulder_and_elbow(
        reference: np.ndarray) -> None:
    ceiling = _missing(Station(mount="ceiling"))
    for col in (TAU2, TAU3):
        assert reference[:, col].mean() < -5.0 and ceiling[:, col].mean() > 5.0


def test_wall_mounting_changes_the_gravity_torques(reference: np.ndarray) -> None:
    wall = _missing(Station(mount="wall"))
    assert abs(wall[:, TAU2].mean()) < abs(reference[:, TAU2].mean()) - 3.0
    assert reference[:, TAU3].mean() < -3.0 and wall[:, TAU3].mean() > 3.0


def test_a_heavier_tool_raises_the_gravity_torques(reference: np.ndarray) -> None:
    heavy = _missing(Station(tool_mass=1.0))
    assert abs(heavy[:, TAU2].mean()) > abs(reference[:, TAU2].mean()) + 2.0
    assert np.array_equal(heavy[:, :6].shape, reference[:, :6].shape)
    assert np.abs(heavy[:, :6] - reference[:, :6]).max() < 0.01  # the same path


def test_a_moved_workpiece_changes_the_joint_trajectories(reference: np.ndarray) -> None:
    moved = _missing(Station(workpiece=(0.04, 0.0, 0.0)))
    n = min(len(moved), len(reference))
    assert np.abs(moved[:n, :6] - reference[:n, :6]).mean() > 0.03


def test_motor_current_adds_gain_offset_and_noise(reference: np.ndarray) -> None:
    offset = (0.5, -0.5, 0.3, 0.2, -0.2, 0.1)
    cur = _missing(Station(sensor="current", torque_gain=(1.05,) * 6, torque_offset=offset,
                           current_noise=1.0))
    assert cur[:, :6].tobytes() == reference[:, :6].tobytes()  # encoders read the same
    diff = (cur[:, 6:] - reference[:, 6:]).astype(np.float64)
    expected = np.asarray(offset) + 0.05 * reference[:, 6:].mean(0)
    assert np.allclose(diff.mean(0), expected, atol=0.25)  # noise σ 1 over ~540 samples
    assert (diff.std(0) > 0.7).all() and (np.diff(reference[:, 6:], axis=0).std(0) < 0.2).all()


def test_motor_current_carries_the_gearbox_friction_against_the_motion() -> None:
    from kcfed.sim.params import SAMPLE_RATE_HZ
    from kcfed.sim.physics import _current_torque

    t = np.arange(240) / SAMPLE_RATE_HZ
    raw = np.zeros((240, 12))
    raw[:, :6] = 0.3 * np.sin(2 * np.pi * t)[:, None]  # joints swing back and forth
    got = _current_torque(raw, Station(sensor="current", friction=(2.0,) * 6))
    moving_up = np.gradient(raw[:, 0]) > 1e-3
    moving_down = np.gradient(raw[:, 0]) < -1e-3
    assert np.allclose(got[moving_up], 2.0, atol=0.1)
    assert np.allclose(got[moving_down], -2.0, atol=0.1)


def test_off_the_floor_a_normal_part_still_seats_and_a_tilted_one_jams() -> None:
    task = TASKS["G2"]
    with Simulator() as sim:
        for mount in ("wall", "ceiling"):
            st = Station(workpiece=(0.05, -0.05, 0.05), mount=mount, tool_mass=1.0)
            sim.run(task, "normal", QUIET, run_seed(0, "G2", "normal", 0), st)
            assert abs(sim.last_info["contact_height"]) < 3e-3, mount
            sim.run(task, "tilt", QUIET, run_seed(0, "G2", "tilt", 0), st)
            assert sim.last_info["contact_height"] > task.height / 2, mount


def test_worker_count_does_not_change_station_recordings(tmp_path: Path) -> None:
    keys = [("P2", draw_station(0, "P2", k), s, 0) for k in (0, 1) for s in ("tilt", "missing")]
    one = simulate_keys(keys, SimParams(), 5, workers=1)
    two = simulate_keys(keys, SimParams(), 5, workers=2, cache=tmp_path)
    assert all(one[k].tobytes() == two[k].tobytes() for k in keys)
    again = simulate_keys(keys, SimParams(), 5, cache=tmp_path)  # from the cache
    assert all(one[k].tobytes() == again[k].tobytes() for k in keys)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        {f"P2@{draw_station(0, 'P2', k).digest()}" for k in (0, 1)})


@pytest.fixture(scope="module")
def distinct(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    out = tmp_path_factory.mktemp("distinct")
    return out, generate(out, ["P2"], runs=2, copies=2, train_runs=1, test_runs=1, test_pool=1,
                         seed=1, stations="distinct")


def _meta(folder: Path) -> dict[str, Any]:
    meta: dict[str, Any] = json.loads((folder / "kcfed-data.json").read_text())["meta"]
    return meta


def test_manifests_record_each_factorys_own_station(
        distinct: tuple[Path, list[Path]]) -> None:
    out, folders = distinct
    for k, folder in enumerate(folders):
        meta = _meta(folder)
        assert meta["stations"] == "distinct"
        assert Station.from_dict(meta["station"]) == draw_station(1, "P2", k)
    a, b = (np.load(next((f / "test" / "missing").iterdir()))["data"] for f in folders)
    assert not np.array_equal(a[: len(b)], b[: len(a)])  # one test run, two cells
    same = generate(out / "same", ["P2"], runs=2, train_runs=1, test_runs=1, test_pool=1, seed=1)
    assert _meta(same[0])["stations"] == "same" and Station.from_dict(
        _meta(same[0])["station"]).is_reference


def test_a_recording_records_its_station(distinct: tuple[Path, list[Path]]) -> None:
    pytest.importorskip("rosbags")
    from kcfed.sim.bag import MARKER_NAME

    out, _ = distinct
    (out / "bags").mkdir()
    (out / "bags" / ".cache").symlink_to(out / ".cache")  # the runs come from the cache
    bags = generate(out / "bags", ["P2"], runs=2, copies=2, train_runs=1, test_runs=1,
                    test_pool=1, seed=1, stations="distinct", fmt="rosbag")
    for k, folder in enumerate(bags):
        marker = json.loads((folder / MARKER_NAME).read_text())
        assert marker["stations"] == "distinct"
        assert Station.from_dict(marker["station"]) == draw_station(1, "P2", k)


def test_cli_takes_the_stations_setting(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["generate", "--tasks", "P2", "--out", str(tmp_path),
                              "--stations", "mixed"])
    assert res.exit_code != 0 and "distinct or same" in res.output
    res = runner.invoke(app, ["generate", "--help"])
    assert "--stations" in res.output and "distinct" in res.output


def test_experiments_carry_the_stations_setting(monkeypatch: pytest.MonkeyPatch,
                                                tmp_path: Path) -> None:
    import importlib

    from kcfed.experiments.common import Context, factories
    from kcfed.experiments.runner import EXPERIMENTS, sizes

    for name in EXPERIMENTS:
        for preset in sizes(name).values():
            assert preset["stations"] == "distinct", name
            assert preset["channels"] == "joint" and preset["wrench"] == "estimate", name
    seen: dict[str, Any] = {}

    def fake(out: Path, tasks: list[str], **kw: Any) -> list[Path]:
        seen.update(kw)
        return [Path(out) / f"{t}-a" for t in tasks]

    monkeypatch.setattr(importlib.import_module("kcfed.sim.generate"), "generate", fake)
    size = {**sizes("fig5")["quick"], "stations": "same"}
    factories(Context("fig5", tmp_path, size), "x", ["P1"])
    assert seen["stations"] == "same"
    assert seen["channels"] == "joint" and seen["wrench"] == "estimate"
    size = {**size, "channels": "task", "wrench": "wrist"}
    factories(Context("fig5", tmp_path, size), "y", ["P1"])
    assert seen["channels"] == "task" and seen["wrench"] == "wrist"


def test_experiments_pool_base_models_from_their_reference_cells(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib

    from kcfed.experiments import fig5
    from kcfed.experiments.common import Context
    from kcfed.experiments.runner import sizes
    from kcfed.sim.generate import factory_name

    for name in ("fig5", "baselines", "kam"):
        assert all(p["reference_cells"] == 1 for p in sizes(name).values()), name

    def fake(out: Path, tasks: list[str], **kw: Any) -> list[Path]:
        return [Path(out) / factory_name(t, k) for t in tasks for k in range(kw["copies"])]

    monkeypatch.setattr(importlib.import_module("kcfed.sim.generate"), "generate", fake)
    size = {**sizes("fig5")["default"], "copies": 2}
    _, refs = fig5.setup(Context("fig5", tmp_path, size))
    assert refs == {t: tmp_path / "data" / "refs" / f"{t}-c" for t in ("P2", "G2")}
    _, refs = fig5.setup(Context("fig5", tmp_path, {**size, "reference_cells": 3}))
    assert refs == {t: [tmp_path / "data" / "refs" / f"{t}-{x}" for x in "cde"]
                    for t in ("P2", "G2")}


def test_the_demo_takes_the_stations_setting(monkeypatch: pytest.MonkeyPatch,
                                             tmp_path: Path) -> None:
    import importlib

    from kcfed.sim.demo import run_demo

    gen = importlib.import_module("kcfed.sim.generate")  # the module, not the function

    seen: list[str] = []

    class _StopError(Exception):
        pass

    def fake_generate(*args: object, **kw: object) -> list[Path]:
        seen.append(f"{kw['stations']} {kw['channels']} {kw['wrench']}")
        raise _StopError

    monkeypatch.setattr(gen, "generate", fake_generate)
    for mode in ("distinct", "same"):
        with pytest.raises(_StopError):
            run_demo(tmp_path / mode, stations=mode)
    with pytest.raises(_StopError):
        run_demo(tmp_path / "task", stations="distinct", channels="task", wrench="wrist")
    assert seen == ["distinct joint estimate", "same joint estimate", "distinct task wrist"]
    res = CliRunner().invoke(app, ["demo", "--stations", "mixed", "--out", str(tmp_path)])
    assert res.exit_code != 0 and "--stations" in res.output
    res = CliRunner().invoke(app, ["demo", "--channels", "joint", "--wrench", "wrist",
                                   "--out", str(tmp_path)])
    assert res.exit_code != 0 and "use it with channels 'task'" in res.output
    # the command's defaults: distinct cells, the task channels with a wrist sensor
    from kcfed.sim import demo as demo_module

    got: dict[str, object] = {}

    def fake_run_demo(out: Path, **kw: object) -> object:
        got.update(kw)
        raise _StopError

    monkeypatch.setattr(demo_module, "run_demo", fake_run_demo)
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path)])
    assert isinstance(res.exception, _StopError)
    assert {k: got[k] for k in ("stations", "channels", "wrench", "reference_cells")} == {
        "stations": "distinct", "channels": "task", "wrench": "wrist", "reference_cells": 3}
    CliRunner().invoke(app, ["demo", "--channels", "joint", "--out", str(tmp_path)])
    assert (got["channels"], got["wrench"]) == ("joint", "estimate")


def test_the_demo_pools_a_base_model_from_several_reference_cells(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib

    from kcfed.sim import demo
    from kcfed.sim.demo import run_demo
    from kcfed.sim.generate import factory_name

    gen = importlib.import_module("kcfed.sim.generate")
    calls: list[dict] = []
    trained: dict = {}

    class _StopError(Exception):
        pass

    def fake_generate(out: Path, tasks: list[str], **kw: object) -> list[Path]:
        calls.append({"tasks": list(tasks), **kw})
        return [Path(out) / factory_name(t, k) for t in tasks for k in range(kw["copies"])]

    def fake_train(references: dict, *args: object, **kw: object) -> None:
        trained.update(references)
        raise _StopError

    monkeypatch.setattr(gen, "generate", fake_generate)
    monkeypatch.setattr(demo, "train_base_models", fake_train)
    with pytest.raises(_StopError):
        run_demo(tmp_path, stations="distinct", reference_cells=3, runs=20, train_runs=5,
                 reference_runs=25)
    refs = calls[0]
    assert refs["tasks"] == ["P2", "G2"] and refs["copies"] == 4
    assert refs["train_runs"] == (5, 9, 9, 9)  # ceil(25 / 3) a cell
    assert refs["runs"] == 6 + 5 + 27  # the test pool, the client's, the cells'
    fdir = tmp_path / "factories"
    assert trained == {t: [fdir / factory_name(t, k) for k in (1, 2, 3)] for t in ("P2", "G2")}
    with pytest.raises(ValueError, match="reference_cells"):
        run_demo(tmp_path, reference_cells=0)


def test_calibration_trains_cross_models_in_other_reference_cells(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib

    from kcfed.data.synthetic import synthetic_run
    from kcfed.sim import calibrate
    from kcfed.sim.calibrate import CalibrationConfig, run_calibration
    from kcfed.sim.tasks import STATES

    def fake_run(task: str, station: Station, state: str, run: int) -> np.ndarray:
        rng = np.random.default_rng([run, STATES.index(state), len(task),
                                     int(station.digest()[:8], 16)])
        return synthetic_run(state, rng, num_samples=200)

    asked: list[tuple] = []

    def fake_runs(tasks, runs, params, seed, *, stations, **kw):  # type: ignore[no-untyped-def]
        return {(t, s): [fake_run(t, stations[t], s, r) for r in range(runs)]
                for t in tasks for s in STATES}

    def fake_keys(keys, params, seed, **kw):  # type: ignore[no-untyped-def]
        asked.extend(keys)
        return {k: fake_run(*k) for k in keys}

    gen = importlib.import_module("kcfed.sim.generate")  # the module, not the function
    monkeypatch.setattr(calibrate, "simulate_runs", fake_runs)
    monkeypatch.setattr(gen, "simulate_keys", fake_keys)
    config = CalibrationConfig(tasks=("P2",), sizes=(2,), splits=1, runs=4, test_runs=1,
                               epochs=1, min_steps=1, augment=2, cross_tasks=("P2", "G2"),
                               cross_size=3, stations="distinct", reference_cells=2)
    report = run_calibration(config, SimParams(), workers=1)
    assert report["config"]["reference_cells"] == 2
    for task in ("P2", "G2"):
        cells = [station_for("distinct", 0, task, k) for k in (1, 2)]
        assert report["reference_stations"][task] == [c.to_dict() for c in cells]
        mine = [(st, r) for t, st, s, r in asked if t == task and s == "normal"]
        # ceil(3 / 2) = 2 runs a cell, run indices after the target's 4 and disjoint
        assert mine == [(cells[0], 4), (cells[0], 5), (cells[1], 6), (cells[1], 7)]
    assert set(report["cross"]) == {"P2", "G2"}
    assert all(0.0 <= a <= 1.0 for row in report["cross"].values() for a in row.values())
    with pytest.raises(ValueError, match="reference_cells"):
        CalibrationConfig(reference_cells=0)
