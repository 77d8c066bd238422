"""Simulated factories as a robot records them: a ROS 2 bag of ``/joint_states`` and a labels file.

A real factory has no kcfed folder, it has a bag (``ros2 bag record /joint_states``) holding one
long recording, and a list of which time spans were which assembly. This module writes the
simulated runs of one factory that way, so the whole import path (``kcfed-data import``) is
exercised on data whose labels and accuracy are known:

- ``<folder>/bag/``: a rosbag2 folder (``metadata.yaml`` and one ``.mcap`` or ``.db3`` file)
  written by ``rosbags``, the library the importer reads it with. It holds
  ``sensor_msgs/msg/JointState`` on ``/joint_states`` at ``rate_hz`` (the simulator's 120 Hz
  runs resampled linearly), with joint names ``joint1``..``joint6`` in a shuffled order (a
  reader must match joints by name), ``effort`` in N·m, and ``/rosout`` log lines beside them.
  Between runs the arm rests at the next run's first pose for ``idle_s`` seconds.
- ``<folder>/labels.csv``: ``source,start,end,label,split``, one row per run, times in seconds
  from the recording's first sample, ``split`` the factory folder's train/test split.
- ``<folder>/kcfed-sim-recording.json``: what was written (task, copy, seed, rate, joint order);
  a folder without it is never overwritten.

``rosbags`` is imported on use: ``pip install 'kcfed[ros]'``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from kcfed.errors import KcfedError
from kcfed.sim.params import SAMPLE_RATE_HZ
from kcfed.sim.tasks import STATES

__all__ = ["BAG_DIR", "JOINT_TOPIC", "LABELS_NAME", "MARKER_NAME", "write_recording"]

JOINT_TOPIC = "/joint_states"
BAG_DIR = "bag"
LABELS_NAME = "labels.csv"
MARKER_NAME = "kcfed-sim-recording.json"
JOINTS = tuple(f"joint{i}" for i in range(1, 7))


def _rosbags() -> Any:
    try:
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError as exc:
        raise KcfedError("writing ROS 2 bags needs rosbags: pip install 'kcfed[ros]'") from exc
    return rosbags


def resample(data: np.ndarray, rate_in: float, rate_out: float) -> tuple[np.ndarray, np.ndarray]:
    """``data`` (T, C) sampled at ``rate_in`` as ``(t, values)`` at ``rate_out``, linearly
    interpolated over the same span (first and last sample kept)."""
    n = data.shape[0]
    span = (n - 1) / rate_in
    t = np.arange(int(np.floor(span * rate_out + 1e-9)) + 1, dtype=np.float64) / rate_out
    src = np.arange(n, dtype=np.float64) / rate_in
    out = np.stack([np.interp(t, src, data[:, c].astype(np.float64))
                    for c in range(data.shape[1])], axis=1)
    return t, out


def write_recording(
    folder: str | os.PathLike[str],
    runs: Sequence[tuple[str, str, np.ndarray]],
    *,
    rate_hz: float = 250.0,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    seed: int = 0,
    idle_s: float = 1.0,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``runs`` (``(split, state, (T, 12) array at the simulator's rate)``, in recording
    order) as one ROS 2 bag and its labels file under ``folder`` (see the module docstring)."""
    if not rate_hz >= 1.0:
        raise ValueError(f"rate_hz must be >= 1, got {rate_hz}")
    if storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
    for _, state, _ in runs:
        if state not in STATES:
            raise ValueError(f"unknown state {state!r}")
    rb = _rosbags()
    root = Path(folder)
    marker = root / MARKER_NAME
    if root.exists() and any(root.iterdir()) and not marker.exists():
        raise FileExistsError(f"{root} exists and was not written by kcfed-sim; not overwriting"
                              " it")
    shutil.rmtree(root / BAG_DIR, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 11])
    order = [JOINTS[i] for i in rng.permutation(len(JOINTS))]
    perm = [JOINTS.index(n) for n in order]  # message slot k carries joint perm[k]
    store = rb.typesys.get_typestore(rb.typesys.Stores.ROS2_HUMBLE)
    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    Stamp = store.types["builtin_interfaces/msg/Time"]
    Log = store.types["rcl_interfaces/msg/Log"]
    plugin = (rb.rosbag2.StoragePlugin.MCAP if storage == "mcap"
              else rb.rosbag2.StoragePlugin.SQLITE3)
    t0_ns = 1_700_000_000 * 10**9  # a recording starts at some wall-clock time
    labels: list[tuple[str, str, str, str, str]] = []
    source = BAG_DIR
    with rb.rosbag2.Writer(root / BAG_DIR, version=8, storage_plugin=plugin) as writer:
        joints = writer.add_connection(JOINT_TOPIC, JointState.__msgtype__, typestore=store)
        rosout = writer.add_connection("/rosout", Log.__msgtype__, typestore=store)

        def put(t: float, row: np.ndarray) -> None:
            ns = t0_ns + round(t * 1e9)
            stamp = Stamp(sec=ns // 10**9, nanosec=ns % 10**9)
            msg = JointState(header=Header(stamp=stamp, frame_id=""), name=list(order),
                             position=row[:6][perm].astype(np.float64),
                             velocity=np.zeros(0, dtype=np.float64),
                             effort=row[6:12][perm].astype(np.float64))
            writer.write(joints, ns, store.serialize_cdr(msg, JointState.__msgtype__))

        def note(t: float, text: str) -> None:
            ns = t0_ns + round(t * 1e9)
            msg = Log(stamp=Stamp(sec=ns // 10**9, nanosec=ns % 10**9), level=20,
                      name="assembly_cell", msg=text, file="cell.py", function="run", line=1)
            writer.write(rosout, ns, store.serialize_cdr(msg, Log.__msgtype__))

        clock = 0.0
        step = 1.0 / rate_hz
        for i, (split, state, data) in enumerate(runs):
            t, values = resample(np.asarray(data), SAMPLE_RATE_HZ, rate_hz)
            for k in range(round(idle_s * rate_hz)):  # resting at the run's first pose
                put(clock + k * step, values[0])
            clock += round(idle_s * rate_hz) * step
            note(clock, f"assembly {i} starts")
            for tk, row in zip(t, values, strict=True):
                put(clock + tk, row)
            labels.append((source, f"{clock:.6f}", f"{clock + t[-1]:.6f}", state, split))
            clock += t[-1] + step
    tmp = root / (LABELS_NAME + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["source", "start", "end", "label", "split"])
        w.writerows(labels)
    os.replace(tmp, root / LABELS_NAME)
    marker.write_text(json.dumps({"rate_hz": rate_hz, "storage": storage, "joint_order": order,
                                  "topic": JOINT_TOPIC, "runs": len(labels), **(meta or {})},
                                 indent=1) + "\n")
    return root
