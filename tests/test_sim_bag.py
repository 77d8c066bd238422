"""The simulator's recordings as a robot writes them (``kcfed.sim.bag``), read back with rosbags."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from kcfed.sim.bag import BAG_DIR, JOINT_TOPIC, LABELS_NAME, resample, write_recording
from kcfed.sim.params import SAMPLE_RATE_HZ


def test_resample_is_exact_on_a_linear_signal_and_keeps_the_ends() -> None:
    n = 241  # 2 s at 120 Hz
    src_t = np.arange(n) / SAMPLE_RATE_HZ
    data = np.stack([3.0 * src_t + c for c in range(12)], axis=1)
    t, out = resample(data, SAMPLE_RATE_HZ, 250.0)
    assert t[0] == 0.0 and t[-1] == pytest.approx(2.0)
    assert np.diff(t) == pytest.approx(np.full(t.size - 1, 1 / 250.0))
    assert out[:, 5] == pytest.approx(3.0 * t + 5)


def _messages(bag: Path) -> tuple[dict[str, int], list[tuple[int, object]]]:
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        conns = [c for c in r.connections if c.topic == JOINT_TOPIC]
        msgs = [(ts, r.deserialize(raw, c.msgtype)) for c, ts, raw in r.messages(connections=conns)]
    return counts, msgs


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_recording_holds_every_run_by_joint_name_at_its_labelled_time(
    tmp_path: Path, storage: str
) -> None:
    rng = np.random.default_rng(0)
    runs = [("train", "normal", rng.normal(size=(150, 12)).astype(np.float32)),
            ("test", "missing", rng.normal(size=(130, 12)).astype(np.float32))]
    root = write_recording(tmp_path / "P1-a", runs, rate_hz=SAMPLE_RATE_HZ,
                           storage=storage, seed=3)  # type: ignore[arg-type]
    counts, msgs = _messages(root / BAG_DIR)
    assert set(counts) == {JOINT_TOPIC, "/rosout"}
    names = list(msgs[0][1].name)  # type: ignore[attr-defined]
    assert sorted(names) == [f"joint{i}" for i in range(1, 7)]
    assert names != sorted(names)  # shuffled: a reader must match joints by name
    with (root / LABELS_NAME).open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["label"], r["split"]) for r in rows] == [("normal", "train"),
                                                        ("missing", "test")]
    first_ns = msgs[0][0]
    for row, (_, _, data) in zip(rows, runs, strict=True):
        start, end = float(row["start"]), float(row["end"])
        span = [m for ts, m in msgs if start - 1e-6 <= (ts - first_ns) / 1e9 <= end + 1e-6]
        assert len(span) == data.shape[0]  # at the simulator's own rate: one message a sample
        got = np.array([[m.position[names.index(f"joint{j}")]  # type: ignore[attr-defined]
                         for j in range(1, 7)] for m in span])
        tau = np.array([[m.effort[names.index(f"joint{j}")]  # type: ignore[attr-defined]
                         for j in range(1, 7)] for m in span])
        np.testing.assert_allclose(got, data[:, :6], rtol=1e-6)
        np.testing.assert_allclose(tau, data[:, 6:], rtol=1e-6)


def test_a_folder_it_did_not_write_is_never_overwritten(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("a factory's own notes")
    runs = [("train", "normal", np.zeros((130, 12), np.float32))]
    with pytest.raises(FileExistsError, match="not written by kcfed-sim"):
        write_recording(tmp_path, runs)
    assert (tmp_path / "mine.txt").read_text() == "a factory's own notes"
    again = write_recording(tmp_path / "ours", runs)
    write_recording(again, runs)  # its own folder: rewritten
