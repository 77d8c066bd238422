"""ROS 2 bags (a folder with ``metadata.yaml`` and sqlite3 ``.db3`` or ``.mcap`` storage) and bare
``.mcap``/``.db3`` files, read with ``rosbags`` (pure Python, no ROS install).

The topic (``/joint_states`` unless ``topic`` says otherwise) must carry
``sensor_msgs/msg/JointState``; other topics (``/rosout``, ``/tf``) are ignored. A sample's time
is its ``header.stamp`` when every message has one, else the time the bag recorded it. Efforts
are N·m, except for a Universal Robots arm (the joints matched by UR's names): the UR ROS 2
driver fills ``effort`` with the motor currents (A), so those need ``--torque-constant``, unless
``effort_unit`` says otherwise.

``rosbags`` is imported here, on first use, not with :mod:`kcfed.data.importers`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from kcfed.data.importers.core import (
    JointSample,
    Recording,
    effort_unit,
    is_ur_layout,
    recording_from_samples,
)
from kcfed.errors import DataError

__all__ = ["DEFAULT_TOPIC", "JOINT_STATE", "is_bag", "read_rosbag"]

DEFAULT_TOPIC = "/joint_states"
JOINT_STATE = "sensor_msgs/msg/JointState"
_SUFFIXES = (".mcap", ".db3")


def is_bag(path: Path) -> bool:
    """A bag folder (``metadata.yaml``) or a bare ``.mcap``/``.db3`` file."""
    return (path / "metadata.yaml").is_file() if path.is_dir() else path.suffix in _SUFFIXES


def _rosbags() -> Any:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise DataError(
            "reading ROS 2 bags needs the rosbags package: pip install 'kcfed[ros]'"
        ) from None
    return AnyReader, get_typestore(Stores.ROS2_HUMBLE)


def _stamp(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def read_rosbag(
    path: str | Path,
    *,
    topic: str = DEFAULT_TOPIC,
    joints: Sequence[str] | None = None,
    effort: str = "auto",
) -> Recording:
    """Read the ``JointState`` messages of ``topic`` into a :class:`Recording`.

    ``effort`` is ``"auto"`` (A for Universal Robots joint names, else N·m), ``"N·m"`` or ``"A"``.
    """
    p = Path(path)
    AnyReader, typestore = _rosbags()
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    raw: list[tuple[int, Any]] = []
    try:
        with AnyReader([p], default_typestore=typestore) as reader:
            topics = reader.topics
            if topic not in topics:
                have = ", ".join(f"{k} ({v.msgtype})" for k, v in sorted(topics.items()))
                raise DataError(
                    f"{p}: no topic {topic}; the bag has: {have or 'no topics'} "
                    "(choose one with --topic)"
                )
            msgtype = topics[topic].msgtype
            if msgtype != JOINT_STATE:
                raise DataError(f"{p}: topic {topic} carries {msgtype}, not {JOINT_STATE}")
            conns = [c for c in reader.connections if c.topic == topic]
            for conn, logtime, data in reader.messages(connections=conns):
                raw.append((logtime, reader.deserialize(data, conn.msgtype)))
    except DataError:
        raise
    except (AnyReaderError, ReaderError, OSError, KeyError, ValueError) as exc:
        raise DataError(f"{p}: cannot read it as a ROS 2 bag: {exc}") from exc
    if not raw:
        raise DataError(f"{p}: topic {topic} has no messages")
    use_stamp = all(_stamp(m) > 0 for _, m in raw)

    def samples() -> Iterator[JointSample]:
        for logtime, m in raw:
            ns = _stamp(m) if use_stamp else logtime
            yield ns * 1e-9, list(m.name), m.position, m.effort

    unit = "N·m" if effort == "auto" else effort_unit(effort, "--effort-unit")
    rec = recording_from_samples(
        samples(), source=p, joints=joints, effort_unit=unit,
        info={"importer": "rosbag", "topic": topic,
              "time": "header.stamp" if use_stamp else "bag time"},
    )
    if effort == "auto" and is_ur_layout(rec.joints):
        note = (" (the UR ROS 2 driver publishes motor currents as effort; if these are torques,"
                " say --effort-unit Nm)")
        rec = dataclasses.replace(rec, effort_unit="A", info={**rec.info, "effort_note": note})
    return rec
