"""kcfed.data.importers: real recordings (ROS 2 bags, MCAP, UR RTDE logs, mapped CSVs) into
factory folders. Every recording here is written by the real library or the way the real tool
writes it: bags by rosbags' Writer (sqlite3 and MCAP storage), RTDE logs as UR's recorder writes
them (``rtde/csv_writer.py``: a space-delimited header of the recipe's fields, vectors expanded
as ``name_0..name_5``, one row per sample).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from kcfed.data import STATES, load_factory, write_synthetic_factory
from kcfed.data.importers import (
    ImportOptions,
    Span,
    check_folder,
    cut_runs,
    import_recordings,
    read_source,
    resample,
    runs_from_joint_states,
    select_joints,
    source_digest,
    uniform_grid,
    write_runs,
)
from kcfed.errors import DataError

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TYPES = get_typestore(Stores.ROS2_HUMBLE)
JOINTS = [f"joint{i}" for i in range(1, 7)]
UR_NAMES = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
            "wrist_2_joint", "wrist_3_joint"]


# ------------------------------------------------------------------------ analytic signals


def q_of(t: np.ndarray, j: int) -> np.ndarray:
    return 0.5 * np.sin(2 * np.pi * 0.4 * t + j)


def tau_of(t: np.ndarray, j: int) -> np.ndarray:
    return 3.0 * np.cos(2 * np.pi * 0.25 * t + 0.5 * j) + j


def expected(t: np.ndarray) -> np.ndarray:
    """The (T, 12) run the signals above give at times ``t`` (from the first sample)."""
    return np.column_stack([q_of(t, j) for j in range(6)] + [tau_of(t, j) for j in range(6)])


def sample_times(rate: float, seconds: float, t0: float = 0.0) -> np.ndarray:
    return t0 + np.arange(round(rate * seconds) + 1) / rate


# ------------------------------------------------------------------------ writers


def _time(ns: int):
    return TYPES.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def write_bag(
    path: Path,
    storage: StoragePlugin = StoragePlugin.SQLITE3,
    *,
    rate: float = 200.0,
    seconds: float = 6.0,
    names: Sequence[str] = JOINTS,
    extra_joints: int = 0,
    topic: str = "/joint_states",
    drop: Callable[[float], bool] | None = None,
    edit: Callable[[int, list[str], np.ndarray, np.ndarray], None] | None = None,
    times: np.ndarray | None = None,
    effort_scale: float = 1.0,
) -> Path:
    """A ROS 2 bag of JointState at ``rate``: each message's names in its own shuffled order,
    with /rosout and /tf beside it. ``names[i]`` carries joint ``i`` of the signals."""
    JointState = TYPES.types["sensor_msgs/msg/JointState"]
    Header = TYPES.types["std_msgs/msg/Header"]
    Log = TYPES.types["rcl_interfaces/msg/Log"]
    TF = TYPES.types["tf2_msgs/msg/TFMessage"]
    t0 = 1_700_000_000.0
    ts = sample_times(rate, seconds) if times is None else times
    rng = np.random.default_rng(7)
    all_names = [*names, *(f"extra{k}" for k in range(extra_joints))]
    with Writer(path, version=9, storage_plugin=storage) as w:
        js = w.add_connection(topic, JointState.__msgtype__, typestore=TYPES)
        log = w.add_connection("/rosout", Log.__msgtype__, typestore=TYPES)
        tf = w.add_connection("/tf", TF.__msgtype__, typestore=TYPES)
        for k, t in enumerate(ts):
            if drop is not None and drop(float(t)):
                continue
            ns = round((t0 + t) * 1e9)
            q = np.array([q_of(np.array(t), j) for j in range(6)] + [0.0] * extra_joints)
            tau = np.array([tau_of(np.array(t), j) for j in range(6)] + [1.0] * extra_joints)
            tau = tau * effort_scale
            order = rng.permutation(len(all_names))
            msg_names = [all_names[i] for i in order]
            pos, eff = q[order].astype(np.float64), tau[order].astype(np.float64)
            if edit is not None:
                edit(k, msg_names, pos, eff)
            msg = JointState(header=Header(stamp=_time(ns), frame_id=""), name=msg_names,
                             position=pos, velocity=np.zeros(0), effort=eff)
            w.write(js, ns, TYPES.serialize_cdr(msg, JointState.__msgtype__))
            if k % 50 == 0:
                w.write(log, ns, TYPES.serialize_cdr(Log(
                    stamp=_time(ns), level=20, name="driver", msg="ok", file="", function="",
                    line=0), Log.__msgtype__))
                w.write(tf, ns, TYPES.serialize_cdr(TF(transforms=[]), TF.__msgtype__))
    return path


def write_rtde(
    path: Path,
    *,
    rate: float = 125.0,
    seconds: float = 6.0,
    torque: str = "target_moment",
    times: np.ndarray | None = None,
    edit: Callable[[int, dict[str, list[float]]], None] | None = None,
) -> Path:
    """An RTDE log as UR's recorder writes one (its csv_writer: space-delimited, vectors as
    name_0..name_5, timestamp in seconds since the controller started)."""
    recipe = [("timestamp", 1), ("target_q", 6), (torque, 6), ("actual_q", 6), ("actual_qd", 6),
              ("runtime_state", 1)]
    ts = sample_times(rate, seconds, 1234.5) if times is None else times
    with path.open("w", newline="") as f:
        writer = csv.writer(f, delimiter=" ")
        writer.writerow([n if size == 1 else f"{n}_{i}" for n, size in recipe
                         for i in range(size)])
        for k, t in enumerate(ts):
            rel = np.array(t - ts[0])
            q = [float(q_of(rel, j)) for j in range(6)]
            values = {"timestamp": [float(t)], "target_q": q, torque:
                      [float(tau_of(rel, j)) for j in range(6)], "actual_q": q,
                      "actual_qd": [0.0] * 6, "runtime_state": [2]}
            if edit is not None:
                edit(k, values)
            row: list[float] = []
            for name, _ in recipe:
                row.extend(values[name])
            writer.writerow(row)
    return path


COLUMNS_TOML = """\
time = "time_ms"
time_unit = "ms"
delimiter = ";"

[channels]
q1 = { column = "mp1", unit = "deg" }
q2 = { column = "mp2", unit = "deg" }
q3 = { column = "mp3", unit = "deg" }
q4 = { column = "mp5", unit = "deg" }
q5 = { column = "mp6", unit = "deg" }
q6 = { column = "mp7", unit = "deg" }
tau1 = { column = "mt1", unit = "N·m", scale = 0.01 }
tau2 = { column = "mt2", unit = "Nm", scale = 0.01 }
tau3 = { column = "mt3", scale = 0.01 }
tau4 = { column = "mt5", scale = 0.01 }
tau5 = { column = "mt6", scale = 0.01 }
tau6 = { column = "mt7", scale = 0.01 }
"""
"""A 7-axis arm's export (KUKA FRI-like: mp1..7 in degrees, mt1..7 in cN·m, ms): joint 4 is
left out, the six others map to q1..q6."""


def write_columns(path: Path, *, rate: float = 250.0, seconds: float = 6.0) -> Path:
    ts = sample_times(rate, seconds)
    src = {0: 0, 1: 1, 2: 2, 4: 3, 5: 4, 6: 5}  # source joint -> kcfed joint
    with path.open("w", newline="") as f:
        writer = csv.writer(f, delimiter=";")
        writer.writerow(["time_ms", *(f"mp{i}" for i in range(1, 8)),
                         *(f"mt{i}" for i in range(1, 8))])
        for t in ts:
            rel = np.array(t)
            mp = [math.degrees(float(q_of(rel, src[i]))) if i in src else 9.0 for i in range(7)]
            mt = [100 * float(tau_of(rel, src[i])) if i in src else 9.0 for i in range(7)]
            writer.writerow([f"{t * 1000:.3f}", *mp, *mt])
    return path


def labels(path: Path, rows: Sequence[tuple[str, float, float, str]]) -> Path:
    lines = ["source,start,end,label", *(f"{s},{a},{b},{lab}" for s, a, b, lab in rows)]
    path.write_text("\n".join(lines) + "\n")
    return path


def four_spans(source: str) -> list[tuple[str, float, float, str]]:
    return [(source, 0.0, 1.5, "normal"), (source, 1.5, 3.0, "tilt"),
            (source, 3.2, 4.5, "repeated"), (source, 4.5, 6.0, "missing")]


def assert_matches_signals(folder: Path, n_runs: int = 4, atol: float = 2e-3) -> None:
    """Every run of ``folder`` is the analytic signal at its own grid times."""
    data = load_factory(folder)
    assert len(data.runs) == n_runs
    for run in data.runs:
        with np.load(run.path) as npz:
            t = npz["t"]
        assert np.allclose(np.diff(t), 1 / 120)
        np.testing.assert_allclose(run.data, expected(t), atol=atol)


# ------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_a_ros2_bag_round_trips(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = write_bag(tmp_path / "shift-0612", storage)
    lab = labels(tmp_path / "labels.csv", four_spans("shift-0612"))
    result = import_recordings([bag], lab, tmp_path / "factory")
    assert len(result.written) == 4 and not result.unchanged
    assert_matches_signals(tmp_path / "factory")
    data = load_factory(tmp_path / "factory")
    assert sorted(r.state for r in data.runs) == sorted(STATES)
    manifest = json.loads((tmp_path / "factory" / "kcfed-data.json").read_text())
    assert manifest["source"].startswith("kcfed-data")
    entries = {e["label"]: e for e in manifest["meta"]["imports"]}
    assert entries["repeated"]["source"] == "shift-0612"
    assert entries["repeated"]["sha256"] == source_digest(bag)
    assert (entries["repeated"]["start"], entries["repeated"]["end"]) == (3.2, 4.5)
    settings = entries["repeated"]["settings"]
    assert settings["topic"] == "/joint_states" and settings["joints"] == JOINTS
    assert settings["time"] == "header.stamp"
    assert settings["source_rate_hz"] == pytest.approx(200.0, rel=1e-3)
    assert settings["first_sample_time"] == pytest.approx(1_700_000_000.0)


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_a_bare_mcap_or_db3_file_is_read_as_a_bag(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = write_bag(tmp_path / "bag", storage)
    (inner,) = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    bare = shutil.copy(inner, tmp_path / f"shift{inner.suffix}")
    lab = labels(tmp_path / "labels.csv", four_spans(Path(bare).name))
    import_recordings([bare], lab, tmp_path / "factory")
    assert_matches_signals(tmp_path / "factory")


def test_bag_time_is_used_when_messages_have_no_stamp(tmp_path: Path) -> None:
    assert read_source(write_bag(tmp_path / "b"), ImportOptions()).info["time"] == "header.stamp"
    JointState = TYPES.types["sensor_msgs/msg/JointState"]
    Header = TYPES.types["std_msgs/msg/Header"]
    path = tmp_path / "nostamp"
    with Writer(path, version=9) as w:
        c = w.add_connection("/joint_states", JointState.__msgtype__, typestore=TYPES)
        for t in sample_times(200, 2.0):
            q = np.array([q_of(np.array(t), j) for j in range(6)])
            msg = JointState(header=Header(stamp=_time(0), frame_id=""), name=JOINTS,
                             position=q, velocity=np.zeros(0), effort=q)
            w.write(c, round((5 + t) * 1e9),
                    TYPES.serialize_cdr(msg, JointState.__msgtype__))
    rec = read_source(path, ImportOptions())
    assert rec.info["time"] == "bag time"
    assert rec.duration == pytest.approx(2.0)


def test_other_publishers_on_the_topic_are_skipped(tmp_path: Path) -> None:
    """A gripper's JointState on /joint_states (none of the arm's joints) is not an error."""
    def gripper(k: int, names: list[str], pos: np.ndarray, eff: np.ndarray) -> None:
        if k % 10 == 5:
            names[:] = [f"finger_{c}" for c in "abcdef"]

    bag = write_bag(tmp_path / "b", edit=gripper, rate=240)
    rec = read_source(bag, ImportOptions())
    assert rec.info["skipped_samples"] > 0 and rec.joints == tuple(JOINTS)


def test_an_rtde_log_round_trips(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur_log.csv")
    lab = labels(tmp_path / "labels.csv", four_spans("ur_log.csv"))
    import_recordings([log], lab, tmp_path / "factory", ImportOptions(fmt="ur-rtde"))
    assert_matches_signals(tmp_path / "factory")
    # and found without --format, from its header
    import_recordings([log], lab, tmp_path / "auto")
    entry = json.loads((tmp_path / "auto" / "kcfed-data.json").read_text())["meta"]["imports"][0]
    assert entry["settings"]["importer"] == "ur-rtde"
    assert entry["settings"]["torque_field"] == "target_moment"
    assert entry["settings"]["source_rate_hz"] == pytest.approx(125.0)
    with pytest.raises(DataError, match="--effort-unit is for bags"):  # never silently ignored
        import_recordings([log], lab, tmp_path / "unit", ImportOptions(effort_unit="A"))


def test_rtde_prefers_measured_torque(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv", torque="actual_current_as_torque")
    rec = read_source(log, ImportOptions(fmt="ur-rtde"))
    assert rec.info["torque_field"] == "actual_current_as_torque" and rec.effort_unit == "N·m"


def test_rtde_currents_need_a_torque_constant(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv", torque="actual_current")
    lab = labels(tmp_path / "labels.csv", four_spans("ur.csv"))
    with pytest.raises(DataError, match=r"motor currents \(A\).*--torque-constant") as err:
        import_recordings([log], lab, tmp_path / "factory")
    assert "\n" not in str(err.value) and str(log) in str(err.value)
    assert not (tmp_path / "factory").exists()
    k = (0.5, 0.5, 0.5, 0.25, 0.25, 0.25)
    import_recordings([log], lab, tmp_path / "factory", ImportOptions(torque_constant=k))
    for run in load_factory(tmp_path / "factory").runs:
        with np.load(run.path) as npz:
            t = npz["t"]
        want = expected(t)
        want[:, 6:] *= np.array(k)
        np.testing.assert_allclose(run.data, want, atol=2e-3)


def test_a_csv_export_round_trips_through_a_column_map(tmp_path: Path) -> None:
    trace = write_columns(tmp_path / "trace.csv")
    cmap = tmp_path / "columns.toml"
    cmap.write_text(COLUMNS_TOML)
    lab = labels(tmp_path / "labels.csv", four_spans("trace.csv"))
    import_recordings([trace], lab, tmp_path / "factory", ImportOptions(column_map=cmap))
    assert_matches_signals(tmp_path / "factory")


def test_the_import_feeds_the_pipeline(tmp_path: Path) -> None:
    from kcfed.data import make_dataset

    bag = write_bag(tmp_path / "b", seconds=12.0)
    rows = [("b", 1.5 * i, 1.5 * i + 1.4, STATES[i % 4]) for i in range(8)]
    import_recordings([bag], labels(tmp_path / "l.csv", rows), tmp_path / "factory")
    runs = load_factory(tmp_path / "factory").runs
    ds = make_dataset(runs[::2], runs[1::2], augment=2, seed=0)
    assert ds.x_train.shape[1:] == (1, 36, 36) and np.isfinite(ds.x_train).all()


# ------------------------------------------------------------------------ resampling


def test_the_resampler_interpolates_an_analytic_signal() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.002, 0.006, size=3000))  # jittery ~250 Hz
    f = 1.5  # Hz
    values = np.column_stack([np.sin(2 * np.pi * f * t), 2.0 * t + 1.0])
    grid = uniform_grid(t[0] + 0.01, t[-1] - 0.01)
    assert np.allclose(np.diff(grid), 1 / 120) and grid[-1] <= t[-1]
    out = resample(t, values, grid)
    # linear interpolation: error <= h^2/8 * max|f''| with h the largest interval
    bound = 0.006**2 / 8 * (2 * np.pi * f) ** 2
    assert np.abs(out[:, 0] - np.sin(2 * np.pi * f * grid)).max() <= bound
    np.testing.assert_allclose(out[:, 1], 2.0 * grid + 1.0, rtol=0, atol=1e-12)


def test_the_grid_covers_the_span_at_120_hz() -> None:
    grid = uniform_grid(2.0, 3.0)
    assert len(grid) == 121 and grid[0] == 2.0 and grid[-1] == pytest.approx(3.0)


# ------------------------------------------------------------------------ joints


def test_joints_are_matched_by_name() -> None:
    assert select_joints(["joint3", "joint1", "joint2", "joint6", "joint5", "joint4"], None,
                         "x") == (tuple(JOINTS), "numbered")
    assert select_joints(["a_6", "a_5", "a_4", "a_3", "a_2", "a_1", "gripper"], None,
                         "x")[0] == ("a_1", "a_2", "a_3", "a_4", "a_5", "a_6")
    ur = [f"left/{n}" for n in reversed(UR_NAMES)]
    assert select_joints(ur, None, "x") == (tuple(f"left/{n}" for n in UR_NAMES), "ur")
    bare = ["wrist_3", "elbow", "shoulder_pan", "wrist_1", "shoulder_lift", "wrist_2"]
    assert select_joints(bare, None, "x")[0] == ("shoulder_pan", "shoulder_lift", "elbow",
                                                  "wrist_1", "wrist_2", "wrist_3")
    assert select_joints(["b", "a", "f", "c", "d", "e"], ["a", "b", "c", "d", "e", "f"],
                         "x") == (("a", "b", "c", "d", "e", "f"), "--joints")


@pytest.mark.parametrize(("found", "joints", "message"), [
    (["base", "arm", "elbow", "wrist", "hand", "tool"], None,
     r"x: cannot tell which joints are q1..q6 .*--joints.*joints found: base, arm, elbow"),
    ([f"panda_joint{i}" for i in range(1, 8)], None,
     r"x: 7 numbered joints, the format takes 6 .*--joints.*panda_joint7"),
    ([f"l_{n}" for n in UR_NAMES] + [f"r_{n}" for n in UR_NAMES], None,
     r"x: the Universal Robots joints appear more than once"),
    (JOINTS, ["joint1", "joint2", "joint3", "joint4", "joint5", "joint9"],
     r"x: joint\(s\) joint9 of --joints not found; joints found: joint1, joint2"),
    (JOINTS, ["joint1", "joint2"], r"--joints names 2 joint\(s\); the format takes exactly 6"),
    (JOINTS, ["joint1"] * 6, r"--joints: joint name 'joint1' appears twice"),
])
def test_joints_that_cannot_be_matched_are_refused(found: list[str], joints: list[str] | None,
                                                   message: str) -> None:
    with pytest.raises(DataError, match=message):
        select_joints(found, joints, "x")


def test_a_seven_axis_bag_maps_six_joints_with_joints(tmp_path: Path) -> None:
    names = [f"panda_joint{i}" for i in range(1, 7)]
    bag = write_bag(tmp_path / "panda", names=names, extra_joints=1)
    # the extra joint is named extra0, so only six are numbered with one prefix: it works;
    # a seventh numbered joint needs --joints
    assert read_source(bag, ImportOptions()).joints == tuple(names)
    bag7 = write_bag(tmp_path / "panda7", names=[*names[:5], "panda_joint7"], extra_joints=0)
    rec = read_source(bag7, ImportOptions(joints=(*names[:5], "panda_joint7")))
    assert rec.joints[-1] == "panda_joint7" and rec.info["joint_rule"] == "--joints"


def test_duplicated_joint_names_in_a_message_are_refused(tmp_path: Path) -> None:
    def dup(k: int, names: list[str], pos: np.ndarray, eff: np.ndarray) -> None:
        if k == 30:
            names[1] = names[0]

    bag = write_bag(tmp_path / "b", edit=dup)
    with pytest.raises(DataError, match=r"b: message 31: joint name '\w+' appears twice"):
        read_source(bag, ImportOptions())


def test_a_message_missing_a_joint_is_refused(tmp_path: Path) -> None:
    def lose(k: int, names: list[str], pos: np.ndarray, eff: np.ndarray) -> None:
        if k == 12:
            names[names.index("joint4")] = "joint_other"

    bag = write_bag(tmp_path / "b", edit=lose)
    with pytest.raises(DataError, match=r"message 13: lacks joint\(s\) joint4"):
        read_source(bag, ImportOptions())


def test_messages_without_efforts_are_refused() -> None:
    samples = [(i / 200, JOINTS, [0.0] * 6, []) for i in range(400)]
    with pytest.raises(DataError, match=r"src: message 1: 0 efforts for 6 joint names; kcfed "
                                        "needs joint torques"):
        runs_from_joint_states(samples, [Span(0, 1.5, "normal")], source="src", source_hash="h")


# ------------------------------------------------------------------------ UR bags: amperes


def test_a_ur_bag_publishes_currents_and_needs_a_torque_constant(tmp_path: Path) -> None:
    names = [f"ur5e_{n}" for n in UR_NAMES]
    bag = write_bag(tmp_path / "ur", names=names, effort_scale=1 / 0.125)
    lab = labels(tmp_path / "labels.csv", four_spans("ur"))
    with pytest.raises(DataError, match=r"motor currents \(A\).*--torque-constant K1,...,K6 "
                                        r"\(the UR ROS 2 driver.*--effort-unit Nm\)"):
        import_recordings([bag], lab, tmp_path / "f")
    import_recordings([bag], lab, tmp_path / "f", ImportOptions(torque_constant=(0.125,)))
    assert_matches_signals(tmp_path / "f")
    with pytest.raises(DataError, match="already; --torque-constant is only for efforts in "):
        import_recordings([bag], lab, tmp_path / "g",
                          ImportOptions(effort_unit="Nm", torque_constant=(0.125,)))


# ------------------------------------------------------------------------ bad inputs


def _import_bag(tmp_path: Path, rows: Sequence[tuple[str, float, float, str]] | None = None,
                **bag: object) -> None:
    path = write_bag(tmp_path / "b", **bag)  # type: ignore[arg-type]
    import_recordings([path], labels(tmp_path / "l.csv", rows or four_spans("b")),
                      tmp_path / "out")


def test_a_bag_without_the_topic_lists_its_topics(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"b: no topic /joint_states; the bag has: "
                                        r"/arm/joint_states \(sensor_msgs/msg/JointState\), "
                                        r"/rosout \(rcl_interfaces/msg/Log\), "
                                        r"/tf \(tf2_msgs/msg/TFMessage\) \(choose one with "
                                        "--topic"):
        _import_bag(tmp_path, topic="/arm/joint_states")
    rec = read_source(tmp_path / "b", ImportOptions(topic="/arm/joint_states"))
    assert rec.info["topic"] == "/arm/joint_states"
    with pytest.raises(DataError, match="topic /rosout carries rcl_interfaces/msg/Log, not"):
        read_source(tmp_path / "b", ImportOptions(topic="/rosout"))


def test_repeated_and_backward_timestamps_are_refused(tmp_path: Path) -> None:
    t = sample_times(200, 6.0)
    rep = t.copy()
    rep[101] = rep[100]
    with pytest.raises(DataError, match=r"message 102 \(t=0.500 s\): timestamp repeats the one "
                                        r"before \(message 101\)"):
        read_source(write_bag(tmp_path / "rep", times=rep), ImportOptions())
    back = t.copy()
    back[300], back[301] = t[301], t[300]
    log = write_rtde(tmp_path / "ur.csv", times=back + 10)
    with pytest.raises(DataError, match=r"ur.csv: line 303 \(t=1.500 s\): timestamp goes back "
                                        r"from the one before \(line 302\)"):
        read_source(log, ImportOptions())


def test_a_gap_inside_a_span_is_refused_unless_max_gap_allows_it(tmp_path: Path) -> None:
    def drop(t: float) -> bool:
        return 2.0 < t < 2.3

    with pytest.raises(DataError, match=r"b: gap of 0.3\d\d s after message \d+ \(t=2.000 s\), "
                                        r"inside the span of .*l.csv row 3; longer than "
                                        r"--max-gap 0.1 s"):
        _import_bag(tmp_path, drop=drop)
    path = tmp_path / "b"
    import_recordings([path], tmp_path / "l.csv", tmp_path / "ok",
                      ImportOptions(max_gap=0.5))
    # a gap outside every span is no problem
    rows = [("b", 0.0, 1.9, "normal"), ("b", 2.4, 6.0, "tilt")]
    import_recordings([path], labels(tmp_path / "l2.csv", rows), tmp_path / "ok2")


@pytest.mark.parametrize(("rows", "message"), [
    ([("b", 4.0, 7.5, "normal")], r"l.csv row 2: span 4–7.5 s is outside the recording .*b "
                                   r"\(0–6.000 s from its first sample\)"),
    ([("b", 0.0, 2.0, "normal"), ("b", 1.5, 3.0, "tilt")],
     r"l.csv row 3: span 1.5–3 s of b overlaps row 2 \(0–2 s\)"),
    ([("b", 0.0, 2.0, "broken")], r"l.csv row 2: unknown label 'broken'; use one of normal, "
                                   "tilt, repeated, missing"),
    ([("b", 2.0, 1.0, "normal")], r"l.csv row 2: start 2 s is not before end 1 s"),
    ([("b", 0.0, 0.5, "normal")], r"l.csv row 2: span 0–0.5 s gives 61 samples at 120 Hz; a run "
                                   r"needs at least 120"),
    ([("other", 0.0, 2.0, "normal")], r"l.csv: no row for source b"),
])
def test_bad_label_spans_are_refused(tmp_path: Path, rows: list, message: str) -> None:
    with pytest.raises(DataError, match=message) as err:
        _import_bag(tmp_path, rows=rows)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_a_bad_labels_file_is_refused(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "b")
    bad = tmp_path / "l.csv"
    bad.write_text("source,begin,end,label\nb,0,2,normal\n")
    with pytest.raises(DataError, match=r"l.csv: header source,begin,end,label lacks column\(s\) "
                                        "start"):
        import_recordings([bag], bad, tmp_path / "out")
    bad.write_text("source,start,end,label\nb,zero,2,normal\n")
    with pytest.raises(DataError, match=r"l.csv row 2: start 'zero' is not a number of seconds"):
        import_recordings([bag], bad, tmp_path / "out")


def test_nan_inside_a_span_is_refused(tmp_path: Path) -> None:
    def nan(k: int, values: dict[str, list[float]]) -> None:
        if k == 400:
            values["target_moment"][2] = float("nan")

    log = write_rtde(tmp_path / "ur.csv", edit=nan)
    with pytest.raises(DataError, match=r"ur.csv: line 402 \(t=3.200 s\): tau3 \(elbow\) is nan "
                                        r"\(inside the span of .*l.csv row 4\)"):
        import_recordings([log], labels(tmp_path / "l.csv", four_spans("ur.csv")),
                          tmp_path / "out")


def test_a_rate_too_low_for_the_pipeline_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"b: sampled at 30.0 Hz \(median interval 33.3 ms\); "
                                        r"kcfed needs at least 60 Hz"):
        _import_bag(tmp_path, rate=30.0)


def test_a_file_of_unknown_format_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "trace.csv"
    f.write_text("a,b\n1,2\n")
    with pytest.raises(DataError, match=r"trace.csv: cannot tell its format .*--map columns.toml"):
        read_source(f, ImportOptions())
    with pytest.raises(DataError, match="no such file or folder"):
        read_source(tmp_path / "nope.mcap", ImportOptions())


def test_a_bad_column_map_is_refused(tmp_path: Path) -> None:
    trace = write_columns(tmp_path / "trace.csv", seconds=2.0)
    cmap = tmp_path / "columns.toml"
    cmap.write_text(COLUMNS_TOML.replace('q6 = { column = "mp7", unit = "deg" }\n', ""))
    with pytest.raises(DataError, match=r"columns.toml: \[channels\] lacks q6; map all 12"):
        read_source(trace, ImportOptions(column_map=cmap))
    cmap.write_text(COLUMNS_TOML.replace('"mp7"', '"mp9"'))
    with pytest.raises(DataError, match=r"trace.csv: no column\(s\) mp9 for the map .*columns "
                                        "found: time_ms, mp1"):
        read_source(trace, ImportOptions(column_map=cmap))
    cmap.write_text(COLUMNS_TOML.replace('unit = "deg" }\nq2', 'unit = "grad" }\nq2'))
    with pytest.raises(DataError, match=r"channels.q1: unit 'grad': positions are rad or deg"):
        read_source(trace, ImportOptions(column_map=cmap))
    cmap.write_text(COLUMNS_TOML.replace('unit = "Nm"', 'unit = "A"'))
    with pytest.raises(DataError, match=r"the torque channels mix units"):
        read_source(trace, ImportOptions(column_map=cmap))


# ------------------------------------------------------------------------ the folder


def test_reimporting_is_a_no_op_and_a_changed_source_is_new_runs(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv")
    lab = labels(tmp_path / "l.csv", four_spans("ur.csv"))
    out = tmp_path / "factory"
    import_recordings([log], lab, out)
    manifest = (out / "kcfed-data.json").read_bytes()
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")}
    again = import_recordings([log], lab, out)
    assert len(again.unchanged) == 4 and not again.written and not again.replaced
    assert (out / "kcfed-data.json").read_bytes() == manifest
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npz")} == stamps
    # a relabelled span replaces its run
    rows = four_spans("ur.csv")
    rows[0] = ("ur.csv", 0.0, 1.5, "tilt")
    relabel = import_recordings([log], labels(tmp_path / "l2.csv", rows), out)
    assert len(relabel.replaced) == 1 and len(relabel.unchanged) == 3
    assert [r.state for r in load_factory(out).runs].count("tilt") == 2
    assert len(list(out.rglob("*.npz"))) == 4
    # a changed source (other bytes, same name) gives new runs beside the old ones
    write_rtde(log, seconds=6.5)
    changed = import_recordings([log], lab, out)
    assert len(changed.written) == 4
    assert len(load_factory(out).runs) == 8
    assert len({e["sha256"] for e in json.loads((out / "kcfed-data.json").read_text())
                ["meta"]["imports"]}) == 2


def test_an_interrupted_import_is_completed_by_the_next(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv")
    lab = labels(tmp_path / "l.csv", four_spans("ur.csv"))
    out = tmp_path / "factory"
    import_recordings([log], lab, out)
    lost = next(out.rglob("*.npz"))
    lost.unlink()  # as if the import had stopped after the manifest, before this run
    assert check_folder(out).problems
    again = import_recordings([log], lab, out)
    assert len(again.written) == 1 and lost.is_file() and not check_folder(out).problems


def test_a_folder_the_importer_did_not_write_is_refused(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv")
    lab = labels(tmp_path / "l.csv", four_spans("ur.csv"))
    sim = write_synthetic_factory(tmp_path / "sim", runs_per_state=2)
    before = sorted(p.relative_to(sim) for p in sim.rglob("*"))
    with pytest.raises(DataError, match=r"sim: not a folder kcfed-data import wrote"):
        import_recordings([log], lab, sim)
    assert sorted(p.relative_to(sim) for p in sim.rglob("*")) == before
    # one of ours with a run someone else put in it
    out = tmp_path / "factory"
    import_recordings([log], lab, out)
    shutil.copy(next(out.rglob("*.npz")), out / "runs" / "normal" / "mine.npz")
    with pytest.raises(DataError, match=r"factory: holds runs kcfed-data did not write "
                                        r"\(runs/normal/mine.npz\)"):
        import_recordings([log], lab, out)
    # files and no manifest
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(DataError, match=r"other: not a folder kcfed-data import wrote \(it has "
                                        r"files and no kcfed-data.json\)"):
        import_recordings([log], lab, other)


def test_writers_can_reuse_the_core_with_their_own_samples(tmp_path: Path) -> None:
    """What a simulator writing bags or a live capture does: samples in, runs out."""
    ts = sample_times(250, 3.0)
    rng = np.random.default_rng(1)
    samples = []
    for t in ts:
        order = rng.permutation(6)
        vals = expected(np.array([t]))[0]
        samples.append((100.0 + t, [JOINTS[i] for i in order], vals[:6][order],
                        vals[6:][order]))
    runs = runs_from_joint_states(samples, [Span(0.0, 1.4, "normal"), Span(1.5, 3.0, "tilt")],
                                  source=tmp_path / "live-0001", source_hash="ab" * 32,
                                  info={"importer": "live"})
    result = write_runs(tmp_path / "factory", runs)
    assert len(result.written) == 2
    assert_matches_signals(tmp_path / "factory", n_runs=2)


def test_cut_runs_names_the_span_of_a_bad_value() -> None:
    samples = [(i / 200, JOINTS, [0.0] * 6, [float("inf") if i == 250 else 0.0] * 6)
               for i in range(800)]
    from kcfed.data.importers import recording_from_samples

    rec = recording_from_samples(samples, source="s")
    with pytest.raises(DataError, match=r"s: message 251 \(t=1.250 s\): tau1 \(joint1\) is inf"):
        cut_runs(rec, [Span(1.0, 3.0, "normal", "labels row 2")], source_hash="x")


# ------------------------------------------------------------------------ rosbags is optional


def test_the_importers_load_rosbags_only_to_read_a_bag(tmp_path: Path) -> None:
    log = write_rtde(tmp_path / "ur.csv", seconds=2.0)
    code = ("import sys; from kcfed.data.importers import read_source, ImportOptions; "
            f"read_source({str(log)!r}, ImportOptions()); "
            "print(any(m.partition('.')[0] == 'rosbags' for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_without_rosbags_a_bag_is_a_one_line_error(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    bag = write_bag(tmp_path / "b", seconds=1.0)
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(DataError, match=r"^reading ROS 2 bags needs the rosbags package: pip "
                                        r"install 'kcfed\[ros\]'$"):
        read_source(bag, ImportOptions())
