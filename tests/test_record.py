"""Live capture: ``kcfed-data record`` from a ROS 2 JointState topic on zenoh, as rmw_zenoh puts it.

The recorder logic (:class:`~kcfed.data.importers.live.LiveRecorder`) is tested without a network;
the command is tested as its own process against a publisher this test runs: a real zenoh
session on 127.0.0.1, rmw_zenoh's key layout, CDR bytes written by rosbags.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from kcfed.data.format import load_factory
from kcfed.data.importers import check_folder
from kcfed.data.importers.live import LiveRecorder, parse_label
from kcfed.launch.launcher import Federation, free_port
from kcfed.protocol import ros2

NAMES = ["joint4", "joint2", "joint6", "joint1", "joint5", "joint3"]  # not in joint order
RATE = 250.0


def _values(k: int) -> tuple[list[float], list[float]]:
    """Sample ``k``'s positions and torques in NAMES order: joint j's q is j + k/1000."""
    q = [int(n[-1]) + k / 1000 for n in NAMES]
    tau = [10 * int(n[-1]) + 0.5 for n in NAMES]
    return q, tau


def _sample(k: int, rate: float = RATE) -> tuple[float, list[str], list[float], list[float]]:
    q, tau = _values(k)
    return 100.0 + k / rate, list(NAMES), q, tau


# ----------------------------------------------------------------------------- no network


@pytest.mark.parametrize(("text", "want"), [
    ("normal", "normal"), ("T\n", "tilt"), (" repeated ", "repeated"), ("m", "missing"),
    ("", None), ("\n", None), ("stop", None), ("IDLE", None)])
def test_a_label_line_starts_a_state_or_ends_the_run(text: str, want: str | None) -> None:
    assert parse_label(text) == want


def test_an_unknown_label_names_the_choices() -> None:
    with pytest.raises(ValueError, match=r"unknown label 'jammed'.*normal, tilt"):
        parse_label("jammed")


def test_runs_are_written_as_they_end_with_spans_from_the_capture_start(tmp_path: Path) -> None:
    rec = LiveRecorder(tmp_path / "f", topic="/joint_states")
    k = 0
    for _ in range(50):  # idle before the first run: not recorded
        rec.add(_sample(k))
        k += 1
    assert rec.start("normal") is None
    for _ in range(400):
        rec.add(_sample(k))
        k += 1
    first = rec.start("tilt")  # a new label ends the run in progress
    assert first is not None and first.path and first.label == "normal"
    assert first.start == pytest.approx(50 / RATE) and first.end == pytest.approx(449 / RATE)
    for _ in range(300):
        rec.add(_sample(k))
        k += 1
    second = rec.stop()
    assert second is not None and second.path.startswith("tilt/")
    assert rec.stop() is None  # nothing running
    data = load_factory(tmp_path / "f")
    assert sorted(r.state for r in data.runs) == ["normal", "tilt"]
    normal = next(r for r in data.runs if r.state == "normal")
    # joints matched by name: q1 is joint1's, whatever slot the message gave it
    np.testing.assert_allclose(normal.data[0, :6], [1 + 50 / 1000 + j for j in range(6)],
                               atol=1e-5)
    np.testing.assert_allclose(normal.data[:, 6], 10.5, atol=1e-5)
    assert not check_folder(tmp_path / "f").problems


def test_a_run_too_short_is_refused_and_the_capture_goes_on(tmp_path: Path) -> None:
    rec = LiveRecorder(tmp_path / "f", topic="/joint_states")
    rec.start("missing")
    for k in range(30):  # 0.12 s: a run needs 1 s
        rec.add(_sample(k))
    short = rec.stop()
    assert short is not None and not short.path and "at least 120" in short.error
    rec.start("normal")
    for k in range(30, 400):
        rec.add(_sample(k))
    assert rec.stop().path  # type: ignore[union-attr]
    assert rec.discard() is None
    rec.start("tilt")
    rec.add(_sample(400))
    dropped = rec.discard()
    assert dropped is not None and "stopped before" in dropped.error
    assert [r.state for r in load_factory(tmp_path / "f").runs] == ["normal"]


def test_a_gap_inside_a_run_is_refused(tmp_path: Path) -> None:
    rec = LiveRecorder(tmp_path / "f", topic="/joint_states", max_gap=0.1)
    rec.start("normal")
    for k in [*range(200), *range(260, 500)]:  # 0.24 s without a message
        rec.add(_sample(k))
    run = rec.stop()
    assert run is not None and not run.path and "gap of 0.24" in run.error


# --------------------------------------------------------------------- over zenoh, a process


class Robot:
    """A ROS 2 robot as rmw_zenoh shows it on zenoh: a peer session that the recorder
    connects to, putting CDR JointState and String messages on rmw_zenoh's keys."""

    def __init__(self, port: int, domain_id: int = 0) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.types = ros2.message_types()
        self.joints = self.session.declare_publisher(
            ros2.topic_key("/joint_states", domain_id=domain_id))
        self.labels = self.session.declare_publisher(
            ros2.topic_key("/assembly_state", ros2.STRING, domain_id=domain_id))
        self.k = 0
        self._stop = threading.Event()
        self._idle: threading.Thread | None = None

    def joint_state(self, k: int) -> bytes:
        t, names, q, tau = _sample(k)
        ns = round(t * 1e9)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        msg = self.types[ros2.JOINT_STATE](
            header=self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=""), name=names,
            position=np.array(q), velocity=np.zeros(0), effort=np.array(tau))
        return ros2.encode(msg)

    def publish(self, n: int) -> None:
        for _ in range(n):
            # rmw_zenoh attaches sequence number, source timestamp and gid; readers ignore it
            self.joints.put(self.joint_state(self.k), attachment=self.k.to_bytes(8, "little"))
            self.k += 1
            time.sleep(0.001)

    def label(self, text: str) -> None:
        self.labels.put(ros2.encode(self.types[ros2.STRING](data=text), ros2.STRING))

    @contextlib.contextmanager
    def idling(self) -> Iterator[None]:
        """Publish in the background until the block ends (the recorder's first sample)."""
        self._stop.clear()
        self._idle = threading.Thread(target=self._idle_loop, daemon=True)
        self._idle.start()
        try:
            yield
        finally:
            self._stop.set()
            self._idle.join(10)

    def _idle_loop(self) -> None:
        while not self._stop.is_set():
            self.publish(1)

    def close(self) -> None:
        self.session.close()


def _wait_for(read: object, text: str, timeout: float = 60.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = read()  # type: ignore[operator]
        if text in out:
            return str(out)
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not seen within {timeout:g} s; output:\n{read()}")  # type: ignore[operator]


def _record(fed: Federation, port: int, out: Path, *flags: str) -> Any:
    """``kcfed-data record`` into ``out``, connected to the robot's session."""
    return fed.spawn("record", ["-m", "kcfed.data.cli", "record", "--out", str(out),
                                "--connect", f"tcp/127.0.0.1:{port}", *flags])


@pytest.fixture
def robot() -> Iterator[tuple[Robot, int]]:
    port = free_port()
    r = Robot(port)
    try:
        yield r, port
    finally:
        r.close()


def test_record_from_a_label_topic_writes_each_run_and_stops_on_sigint(
    robot: tuple[Robot, int], tmp_path: Path, sigint_default: None
) -> None:
    bot, port = robot
    fed = Federation(tmp_path)
    proc = _record(fed, port, tmp_path / "f", "--label-from", "/assembly_state")
    try:
        with bot.idling():
            _wait_for(proc.output, "first sample: joints joint1, joint2")
        for label in ("normal", "tilt"):
            bot.label(label)
            bot.publish(400)  # 1.6 s of the robot's clock
            bot.label("stop")
        bot.publish(20)
        out = _wait_for(proc.output, "tilt: ", timeout=60)
        assert "normal: " in out
        bot.label("repeated")
        bot.publish(50)
        proc.signal(signal.SIGINT)  # mid-run: that run is dropped, the others stay
        assert proc.wait(30) == 130
    finally:
        fed.stop()
    out = proc.output()
    assert "2 run(s) written" in out, out
    data = load_factory(tmp_path / "f")
    assert sorted(r.state for r in data.runs) == ["normal", "tilt"]
    assert all(r.data.shape[0] >= 120 for r in data.runs)
    entries = data.manifest.meta["imports"]
    assert {e["source"].split("-")[0] for e in entries} == {"live"}
    assert not check_folder(tmp_path / "f").problems


def test_record_from_the_keyboard_ends_at_end_of_input(
    robot: tuple[Robot, int], tmp_path: Path
) -> None:
    bot, port = robot
    log = tmp_path / "record.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "kcfed.data.cli", "record", "--out", str(tmp_path / "f"),
             "--connect", f"tcp/127.0.0.1:{port}", "--domain-id", "0"],
            stdin=subprocess.PIPE, stdout=fh, stderr=subprocess.STDOUT)
        assert proc.stdin is not None
        try:
            with bot.idling():
                _wait_for(log.read_text, "first sample")
            proc.stdin.write(b"missing\n")
            proc.stdin.flush()
            _wait_for(log.read_text, "missing: recording")
            bot.publish(400)
            proc.stdin.write(b"\n")
            proc.stdin.close()
            assert proc.wait(30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    assert "1 run(s) written" in log.read_text(), log.read_text()
    assert [r.state for r in load_factory(tmp_path / "f").runs] == ["missing"]


def test_record_refuses_amperes_without_torque_constants(
    robot: tuple[Robot, int], tmp_path: Path
) -> None:
    bot, port = robot
    fed = Federation(tmp_path)
    proc = _record(fed, port, tmp_path / "f", "--effort-unit", "A",
                        "--label-from", "/assembly_state")
    try:
        with bot.idling():
            code = proc.wait(60)
    finally:
        fed.stop()
    assert code == 1
    assert "give --torque-constant" in proc.output()
    assert not (tmp_path / "f").exists()
