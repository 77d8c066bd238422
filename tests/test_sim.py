"""Tests of the pybullet assembly simulator (kcfed.sim). Fast ones by default; ``-m slow`` for
the calibration smoke test."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")  # the simulator's tests
from typer.testing import CliRunner

from kcfed.data import CHANNELS, load_factory, split_runs
from kcfed.data import STATES as DATA_STATES
from kcfed.sim import (
    STATES,
    TASKS,
    SimParams,
    Simulator,
    generate,
    parse_tasks,
    plan_factories,
    run_seed,
    simulate_runs,
)
from kcfed.sim.cli import app

QUIET = SimParams(torque_noise=0.0, position_noise=0.0, xy_error=0.0, z_error=0.0,
                  tilt_min=3.0, tilt_max=3.0, mass_jitter=0.0, friction_jitter=0.0,
                  speed_jitter=0.0)


def test_states_match_the_data_format() -> None:
    assert tuple(STATES) == tuple(DATA_STATES)
    assert len(TASKS) == 12 and {t.family for t in TASKS.values()} == {"peg", "gear", "ring"}


def test_same_seed_same_run_in_one_process() -> None:
    with Simulator() as sim:
        a = sim.run(TASKS["G2"], "repeated", SimParams(), run_seed(3, "G2", "repeated", 1))
        sim.run(TASKS["P1"], "tilt", SimParams(), run_seed(3, "P1", "tilt", 0))
        b = sim.run(TASKS["G2"], "repeated", SimParams(), run_seed(3, "G2", "repeated", 1))
        c = sim.run(TASKS["G2"], "repeated", SimParams(), run_seed(3, "G2", "repeated", 2))
    assert a.dtype == np.float32 and a.shape[1] == 12
    assert np.array_equal(a, b)
    assert not np.array_equal(a[: len(c)], c[: len(a)])


def test_worker_count_does_not_change_recordings() -> None:
    tasks = ["P2", "R3"]
    one = simulate_runs(tasks, 2, SimParams(), seed=5, workers=1, states=("tilt", "missing"))
    two = simulate_runs(tasks, 2, SimParams(), seed=5, workers=2, states=("tilt", "missing"))
    assert one.keys() == two.keys()
    for key, runs in one.items():
        for a, b in zip(runs, two[key], strict=True):
            assert a.tobytes() == b.tobytes(), key
    # Even missing runs differ from each other (the robot's error moves the whole path).
    a, b = one[("P2", "missing")]
    assert not np.array_equal(a[: len(b)], b[: len(a)])


def test_four_states_differ_physically() -> None:
    """Noise-free P1: where the part meets resistance and how hard the arm pushes."""
    task = TASKS["P1"]
    contact, peak, spread = {}, {}, {}
    with Simulator() as sim:
        for s in STATES:
            data = sim.run(task, s, QUIET, run_seed(0, "P1", s, 0))
            contact[s] = sim.last_info["contact_height"]
            peak[s] = float(np.abs(data[:, 7]).max())  # tau2, the shoulder
            spread[s] = float(data[:, 7].std())
    assert abs(contact["normal"]) < 3e-3  # seated
    assert abs(contact["tilt"] - task.depth) < 5e-3  # jammed at the hole's edge
    assert abs(contact["repeated"] - task.height) < 6e-3  # on top of the seated peg
    assert math.isnan(contact["missing"])  # never touched anything
    assert peak["normal"] > peak["missing"] + 10  # seating spike
    assert peak["tilt"] > peak["missing"] + 10 and peak["repeated"] > peak["missing"] + 10
    assert spread["missing"] < min(spread["normal"], spread["tilt"], spread["repeated"])


@pytest.fixture(scope="module")
def factories(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path], float]:
    out = tmp_path_factory.mktemp("factories")
    t0 = time.perf_counter()
    folders = generate(out, list(TASKS), runs=2, train_runs=1, test_runs=1, test_pool=1,
                       seed=1, workers=2)
    return out, folders, time.perf_counter() - t0


def test_every_task_and_state_gives_a_loadable_folder(
        factories: tuple[Path, list[Path], float]) -> None:
    _, folders, _ = factories
    assert sorted(f.name for f in folders) == sorted(f"{t}-a" for t in TASKS)
    for folder in folders:
        data = load_factory(folder)
        assert data.manifest.task == folder.name.split("-")[0]
        assert data.manifest.source.startswith("kcfed-sim")
        assert data.has_split
        counts = {(r.split, r.state) for r in data.runs}
        assert counts == {(sp, s) for sp in ("train", "test") for s in STATES}
        for r in data.runs:
            assert r.data.shape[1] == len(CHANNELS) and np.isfinite(r.data).all()
        train, test = split_runs(data.runs)
        assert len(train) == 4 and len(test) == 4


def test_copies_draw_disjoint_train_runs(tmp_path: Path) -> None:
    folders = generate(tmp_path, ["P2"], runs=3, copies=2, train_runs=1, test_runs=1,
                       test_pool=1, seed=1)
    a, b = (json.loads((f / "kcfed-data.json").read_text())["meta"]["runs"] for f in folders)
    for s in STATES:
        assert set(a["train"][s]).isdisjoint(b["train"][s])
        assert set(a["train"][s]).isdisjoint(a["test"][s])
        assert a["test"][s] == b["test"][s]  # a test pool of one run
    plans = plan_factories("P1", runs=30, copies=4, train_runs=5, test_runs=5, test_pool=10,
                           seed=0)
    for s in STATES:
        seen = [i for p in plans for i in p.train[s]]
        assert len(seen) == len(set(seen)) == 20  # 4 disjoint copies fit a pool of 20
        assert all(set(p.test[s]) <= set(plans[0].test[s]) | set(plans[1].test[s])
                   for p in plans)


def test_copies_that_wrap_round_the_train_pool_are_warned_about(
        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="kcfed.sim.generate"):
        plan_factories("P2", runs=30, copies=4, train_runs=5, test_runs=5, test_pool=10, seed=0)
    assert not caplog.records  # 4 x 5 runs fit the pool of 20
    with caplog.at_level(logging.WARNING, logger="kcfed.sim.generate"):
        plans = plan_factories("P2", runs=30, copies=7, train_runs=5, test_runs=5,
                               test_pool=10, seed=0)
    (rec,) = caplog.records
    msg = rec.getMessage()
    assert "share training runs" in msg and "copies a=e, b=f, c=g take the same runs" in msg
    assert "raise runs to at least 45" in msg
    assert plans[4].train == plans[0].train and plans[4].test == plans[0].test  # as it says
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="kcfed.sim.generate"):
        plan_factories("P2", runs=45, copies=7, train_runs=5, test_runs=5, test_pool=10, seed=0)
    assert not caplog.records


def test_second_call_hits_the_cache(factories: tuple[Path, list[Path], float]) -> None:
    out, folders, first = factories
    before = {f: (f / "train" / "tilt").iterdir().__next__().read_bytes() for f in folders[:3]}
    t0 = time.perf_counter()
    again = generate(out, list(TASKS), runs=2, train_runs=1, test_runs=1, test_pool=1,
                     seed=1, workers=2)
    assert time.perf_counter() - t0 < max(3.0, first / 4)
    assert again == folders
    for f, blob in before.items():
        assert next((f / "train" / "tilt").iterdir()).read_bytes() == blob
    assert len(list((out / ".cache").iterdir())) == 1


def test_csv_output_loads_like_npz(tmp_path: Path) -> None:
    kw = dict(runs=2, train_runs=1, test_runs=1, test_pool=1, seed=2)
    (npz,) = generate(tmp_path / "n", ["R2"], **kw)
    (csv,) = generate(tmp_path / "c", ["R2"], fmt="csv", **kw)
    a, b = load_factory(npz), load_factory(csv)
    for ra, rb in zip(sorted(a.runs, key=lambda r: r.key), sorted(b.runs, key=lambda r: r.key),
                      strict=True):
        assert rb.path.suffix == ".csv" and np.array_equal(ra.data, rb.data)


def test_refuses_to_overwrite_a_foreign_folder(tmp_path: Path) -> None:
    (tmp_path / "P2-a").mkdir()
    (tmp_path / "P2-a" / "mine.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        generate(tmp_path, ["P2"], runs=2, train_runs=1, test_runs=1, test_pool=1)
    assert (tmp_path / "P2-a" / "mine.txt").read_text() == "keep me"


def test_params_and_task_names_are_checked() -> None:
    with pytest.raises(ValueError, match="torque_noise"):
        SimParams(torque_noise=-1)
    with pytest.raises(ValueError, match="tilt_max"):
        SimParams(tilt_min=5, tilt_max=2)
    assert SimParams().replace(z_error=0.0).z_error == 0.0
    assert parse_tasks("P1, g2,R") == ["P1", "G2", "R1", "R2", "R3", "R4"]
    assert len(parse_tasks("all")) == 12
    with pytest.raises(ValueError, match="unknown task"):
        parse_tasks("X9")


def test_cli_generate_and_show(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["generate", "--tasks", "P2", "--runs", "2", "--train-runs", "1",
                              "--test-runs", "1", "--test-pool", "1", "--out", str(tmp_path),
                              "-p", "torque_noise=0.5", "--format", "csv"])
    assert res.exit_code == 0, res.output
    data = load_factory(tmp_path / "P2-a")
    assert data.manifest.meta["sim_params"]["torque_noise"] == 0.5
    assert all(r.path.suffix == ".csv" for r in data.runs)
    png = tmp_path / "p2.png"
    res = runner.invoke(app, ["show", "--task", "P2", "--out", str(png)])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(app, ["generate", "--tasks", "P2", "--out", str(tmp_path),
                              "-p", "nonsense=1"])
    assert res.exit_code != 0 and "KNOB=VALUE" in res.output
    res = runner.invoke(app, ["generate", "--tasks", "Z1", "--out", str(tmp_path)])
    assert res.exit_code != 0 and "unknown task" in res.output


@pytest.mark.slow
def test_calibration_smoke(tmp_path: Path) -> None:
    """A small calibration run: the CNN learns the states well above chance."""
    from kcfed.sim.calibrate import CalibrationConfig, format_report, run_calibration

    config = CalibrationConfig(tasks=("P2",), sizes=(5, 25), splits=1, epochs=10,
                               cross_tasks=("P2", "G2"))
    report = run_calibration(config, SimParams(), cache=tmp_path, workers=2,
                             out=tmp_path / "cal.json")
    assert 0.5 < report["baseline_mean"]["25"] <= 1.0
    assert report["cross"]["P2"]["P2"] > report["cross"]["P2"]["G2"]
    assert "n=25" in format_report(report)
    assert json.loads((tmp_path / "cal.json").read_text())["baseline"]["P2"]
