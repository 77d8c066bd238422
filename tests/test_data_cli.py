"""``kcfed-data``: import, check and show, with one-line errors and the documented exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kcfed.data import load_factory, write_manifest, write_synthetic_factory

pytest.importorskip("rosbags")
from test_import import COLUMNS_TOML, four_spans, labels, write_bag, write_columns, write_rtde

from kcfed.data.cli import app

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


def _import(*args: str | Path) -> object:
    return runner.invoke(app, ["import", *map(str, args)])


def test_import_check_and_show_a_bag_and_an_rtde_log(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "shift-0612")
    log = write_rtde(tmp_path / "ur_log.csv")
    lab = labels(tmp_path / "labels.csv", four_spans("shift-0612") + four_spans("ur_log.csv"))
    out = tmp_path / "factory3"
    r = _import(bag, log, "--labels", lab, "--out", out)
    assert r.exit_code == 0, r.output
    assert r.output.count("wrote runs/") == 8
    assert r.output.strip().endswith("8 run(s) written, 0 replaced, 0 unchanged")
    r = _import(bag, log, "--labels", lab, "--out", out)
    assert r.exit_code == 0 and "0 run(s) written, 0 replaced, 8 unchanged" in r.output
    r = runner.invoke(app, ["check", str(out)])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert lines[0].startswith(f"{out}: 8 runs in runs/ (the client splits)")
    assert "120 Hz, source kcfed-data" in lines[0]
    normal = next(line for line in lines if line.startswith("normal"))
    assert normal.split()[1] == "2" and "1.5/1.5/1.5" in normal  # two runs of 181 samples
    assert "imported from 2 source(s): shift-0612, ur_log.csv" in r.output
    assert lines[-1] == "0 problem(s)"
    key = load_factory(out).runs[0].key
    png = tmp_path / "run.png"
    r = runner.invoke(app, ["show", str(out), key, "--out", str(png)])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_import_a_csv_export_with_a_map(tmp_path: Path) -> None:
    trace = write_columns(tmp_path / "trace.csv")
    cmap = tmp_path / "columns.toml"
    cmap.write_text(COLUMNS_TOML)
    lab = labels(tmp_path / "labels.csv", four_spans("trace.csv"))
    r = _import(trace, "--map", cmap, "--labels", lab, "--out", tmp_path / "f", "--task", "P9")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "f" / "kcfed-data.json").read_text())["task"] == "P9"


def test_import_errors_are_one_line(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv", torque="actual_current", seconds=3.0)
    lab = labels(tmp_path / "labels.csv", [("ur.csv", 0.0, 2.0, "normal")])
    r = _import(log, "--labels", lab, "--out", tmp_path / "f")
    assert r.exit_code == 1
    (line,) = r.output.strip().splitlines()
    assert line.startswith("error: ") and "--torque-constant K1,...,K6" in line
    r = _import(log, "--labels", lab, "--out", tmp_path / "f", "--torque-constant", "0.1,x")
    assert r.exit_code == 2 and "error: --torque-constant '0.1,x'" in r.output
    r = _import(log, "--labels", lab, "--out", tmp_path / "f", "--torque-constant", "1,2")
    assert r.exit_code == 2 and "six positive numbers" in r.output
    r = _import(log, "--labels", lab, "--out", tmp_path / "f", "--format", "kuka")
    assert r.exit_code == 2 and "error: --format 'kuka': use one of auto, rosbag" in r.output
    r = _import(log, "--labels", lab, "--out", tmp_path / "f", "--torque-constant", "0.1")
    assert r.exit_code == 0, r.output


def test_a_bag_without_the_topic_through_the_script(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "b", topic="/robot/joint_states", seconds=2.0)
    lab = labels(tmp_path / "labels.csv", [("b", 0.0, 1.5, "normal")])
    out = subprocess.run(
        [sys.executable, "-m", "kcfed.data.cli", "import", str(bag), "--labels", str(lab),
         "--out", str(tmp_path / "f")],
        capture_output=True, text=True, timeout=120, cwd=ROOT, stdin=subprocess.DEVNULL)
    assert out.returncode == 1
    assert "Traceback" not in out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("error: ") and "no topic /joint_states; the bag has: " in line
    assert "/robot/joint_states (sensor_msgs/msg/JointState)" in line and "--topic" in line


def test_usage_errors_exit_2() -> None:
    out = subprocess.run([sys.executable, "-m", "kcfed.data.cli", "import", "x.mcap"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT,
                         stdin=subprocess.DEVNULL)
    assert out.returncode == 2
    assert out.stderr.strip().startswith("error: Missing option '--labels'")


def test_check_reports_problems_and_exits_1(tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    (bad / "runs" / "broken").mkdir(parents=True)
    r = runner.invoke(app, ["check", str(bad)])
    assert r.exit_code == 1
    assert "problem: " in r.output and "unknown label folder 'broken'" in r.output
    # a folder at another rate than the pipeline's
    sim = write_synthetic_factory(tmp_path / "sim", runs_per_state=2)
    write_manifest(sim, task="x", sample_rate_hz=500.0)
    r = runner.invoke(app, ["check", str(sim)])
    assert r.exit_code == 1 and "sample_rate_hz 500, the pipeline expects about 120 Hz" in r.output


def test_check_a_good_hand_made_folder(tmp_path: Path) -> None:
    sim = write_synthetic_factory(tmp_path / "sim", runs_per_state=3)
    r = runner.invoke(app, ["check", str(sim)])
    assert r.exit_code == 0, r.output
    assert r.output.splitlines()[-1] == "0 problem(s)"
    assert "12 runs" in r.output.splitlines()[0]


def test_show_names_the_runs_it_knows(tmp_path: Path) -> None:
    sim = write_synthetic_factory(tmp_path / "sim", runs_per_state=2)
    r = runner.invoke(app, ["show", str(sim), "nope.npz", "--out", str(tmp_path / "x.png")])
    assert r.exit_code == 2
    assert "error: 'nope.npz' is not a run of the folder; give its key" in r.output
    assert not (tmp_path / "x.png").exists()
    run = load_factory(sim).runs[0]
    r = runner.invoke(app, ["show", str(sim), run.key, "--out", str(tmp_path / "x.png")])
    assert r.exit_code == 0 and (tmp_path / "x.png").read_bytes()[:4] == b"\x89PNG"
