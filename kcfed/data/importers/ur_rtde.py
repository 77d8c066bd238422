"""Universal Robots RTDE recorder logs (UR's ``rtde`` client, ``examples/record.py``).

The recorder writes one space-delimited header line of the recipe's fields, a vector field
expanded as ``name_0 .. name_5`` (``timestamp actual_q_0 ... actual_q_5 ...``), then one row per
sample (125 Hz by default, 500 Hz on e-Series). Joint ``i`` is UR's joint ``i``, base to
tool: ``shoulder_pan``, ``shoulder_lift``, ``elbow``, ``wrist_1``, ``wrist_2``, ``wrist_3``.

Positions come from ``actual_q_*`` (rad). Torques, in this order of preference:
``actual_current_as_torque_*`` (N·m, PolyScope 5.23 and later), ``target_moment_*`` (N·m),
``actual_current_*`` (motor current in A: needs ``--torque-constant``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kcfed.data.importers.core import NUM_JOINTS, UR_JOINTS, Recording, select_joints
from kcfed.data.importers.table import read_table
from kcfed.errors import DataError

__all__ = ["TORQUE_FIELDS", "is_rtde_log", "read_ur_rtde"]

TORQUE_FIELDS = (
    ("actual_current_as_torque", "N·m"),
    ("target_moment", "N·m"),
    ("actual_current", "A"),
)
"""The fields a torque is taken from, best first, with their units."""


def _fields(name: str) -> list[str]:
    return [f"{name}_{i}" for i in range(NUM_JOINTS)]


def is_rtde_log(path: Path) -> bool:
    """True when the first line reads like an RTDE recorder header."""
    try:
        with path.open(encoding="utf-8-sig") as f:
            first = f.readline()
    except (OSError, UnicodeDecodeError):
        return False
    names = first.split()
    return "timestamp" in names and "actual_q_0" in names


def read_ur_rtde(path: str | Path, *, joints: Sequence[str] | None = None) -> Recording:
    """Read an RTDE recorder log into a :class:`Recording` (``timestamp`` in seconds)."""
    p = Path(path)
    table = read_table(p, delimiter="space")
    table.require(["timestamp", *_fields("actual_q")], "the RTDE timestamp and joint positions")
    for name, unit in TORQUE_FIELDS:
        if all(f in table.header for f in _fields(name)):
            torque_field, torque_unit = name, unit
            break
    else:
        raise DataError(
            f"{p}: no joint torques: the log needs the fields "
            f"{', '.join(n + '_0..5' for n, _ in TORQUE_FIELDS)} (one of them) in the recipe; "
            f"columns found: {', '.join(table.header)}"
        )
    chosen, rule = select_joints(UR_JOINTS, joints, str(p))
    order = [UR_JOINTS.index(j) for j in chosen]
    q = np.column_stack([table.column(f) for f in _fields("actual_q")])[:, order]
    tau = np.column_stack([table.column(f) for f in _fields(torque_field)])[:, order]
    rec = Recording(
        source=p, t=table.column("timestamp"), joints=chosen, position=q, effort=tau,
        effort_unit=torque_unit, row_word="line", first_row=0, row_numbers=table.lines,
        info={"importer": "ur-rtde", "torque_field": torque_field, "joints": list(chosen),
              "joint_rule": rule},
    )
    rec.check()
    return rec
