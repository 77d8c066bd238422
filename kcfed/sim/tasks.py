"""The twelve simulated assembly tasks: three families × four variants (paper section 4.1.2).

- **Peg-in-hole** P1–P4: a peg is inserted into a blind hole in a plate and bottoms out.
- **Gear** G1–G4: a toothed gear is slid onto a shaft and seats on its shoulder.
- **Ring** R1–R4: a thin ring is slid down a long post and seats on the base.

Variants differ in size, shape, clearance, mass and depth ("slight but decisive variants"), so
their contact physics differ, not only their label. Each family has its own station (where
the fixture stands), grasp (where the tool centre point is on the part), stroke and motion
(gears are turned while they go down, rings are carried sideways onto the post first); within
a family these are shared, so variants of a family look alike to a model and families do not.
Geometry is built only from primitive shapes (a mesh collider's margin eats sub-millimetre
clearances) in compounds of at most 16 shapes.

All lengths are in metres, masses in kg.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["FAMILIES", "STATES", "TASKS", "TaskSpec", "get_task", "parse_tasks", "tasks_digest"]

Family = Literal["peg", "gear", "ring"]

#: The four states of every task, in label order (the same as ``kcfed.data.STATES``).
STATES: tuple[str, ...] = ("normal", "tilt", "repeated", "missing")
FAMILIES: tuple[str, ...] = ("peg", "gear", "ring")


@dataclass(frozen=True)
class TaskSpec:
    """One assembly task: workpiece, fixture and the scripted controller's parameters."""

    name: str
    family: Family
    #: fixture position on the table (x, y) and the height of its base's top face.
    station: tuple[float, float]
    base_z: float
    #: part cross-section: ``sides`` = 0 for a round peg (cylinder), else the polygon the
    #: part's outline (peg) or bore (gear, ring) is built from.
    sides: int
    #: peg: radius (half-side if square); gear and ring: outer radius.
    outer: float
    #: gear and ring: bore radius (inscribed); 0 for a peg.
    inner: float
    #: peg length or gear/ring thickness.
    height: float
    #: gear teeth (0 for pegs and rings).
    teeth: int
    mass: float
    friction: float
    #: radial clearance between part and hole/shaft/post.
    clearance: float
    #: peg: hole depth; gear: shaft length above the shoulder; ring: post height.
    depth: float
    #: tool centre point offset from the part axis (rings are held at the rim).
    tcp_radius: float
    #: flange height above the tool centre point (gripper length).
    grasp: float
    #: height of the part's bottom above the entry surface when the insertion starts.
    approach: float
    #: insertion speed (m/s); retract is twice as fast.
    speed: float
    #: the ``tilt`` state's angle is SimParams' tilt range × this: thin parts (gears, rings)
    #: self-align at the angles that jam a long peg, so they are held more askew.
    tilt_scale: float = 1.0
    #: gears: tool rotation about its axis during insertion and press (rad/s), unwound on retract.
    spin: float = 0.0
    #: rings: sideways carry (m) onto the post's axis before the descent.
    traverse: float = 0.0

    @property
    def entry_z(self) -> float:
        """Height of the surface the part meets first (plate top, shaft top, post top)."""
        if self.family == "peg":
            return self.base_z + self.depth
        if self.family == "gear":
            return self.seat_z + self.depth
        return self.base_z + self.depth

    @property
    def seat_z(self) -> float:
        """Height of the part's bottom when seated."""
        if self.family == "gear":
            return self.base_z + GEAR_SHOULDER_HEIGHT
        return self.base_z


#: Height of the gear shaft's shoulder above the fixture base.
GEAR_SHOULDER_HEIGHT = 0.010

_PEG: dict[str, Any] = dict(family="peg", station=(0.40, -0.14), base_z=0.02, teeth=0, inner=0.0,
            tcp_radius=0.0, grasp=0.035, approach=0.012, speed=0.020,
            tilt_scale=0.5)
_GEAR: dict[str, Any] = dict(family="gear", station=(0.42, 0.12), base_z=0.03, tcp_radius=0.0,
                             grasp=0.045, approach=0.010, speed=0.016, tilt_scale=2.0, spin=1.0)
_RING: dict[str, Any] = dict(family="ring", station=(0.30, 0.28), base_z=0.01, teeth=0, grasp=0.030,
             approach=0.008, speed=0.030, tilt_scale=3.5,
             traverse=0.06)

TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec(name="P1", sides=0, outer=0.010, height=0.060, mass=0.15, friction=0.5,
                 clearance=0.20e-3, depth=0.025, **_PEG),
        TaskSpec(name="P2", sides=0, outer=0.008, height=0.050, mass=0.10, friction=0.5,
                 clearance=0.15e-3, depth=0.020, **_PEG),
        TaskSpec(name="P3", sides=4, outer=0.009, height=0.060, mass=0.20, friction=0.6,
                 clearance=0.45e-3, depth=0.025, **_PEG),
        TaskSpec(name="P4", sides=0, outer=0.012, height=0.070, mass=0.25, friction=0.4,
                 clearance=0.30e-3, depth=0.030, **_PEG),
        TaskSpec(name="G1", sides=8, outer=0.030, inner=0.008, height=0.012, teeth=8,
                 mass=0.20, friction=0.5, clearance=0.40e-3, depth=0.026, **_GEAR),
        TaskSpec(name="G2", sides=8, outer=0.025, inner=0.007, height=0.010, teeth=6,
                 mass=0.15, friction=0.5, clearance=0.35e-3, depth=0.022, **_GEAR),
        TaskSpec(name="G3", sides=8, outer=0.036, inner=0.010, height=0.014, teeth=8,
                 mass=0.30, friction=0.6, clearance=0.45e-3, depth=0.028, **_GEAR),
        TaskSpec(name="G4", sides=6, outer=0.028, inner=0.008, height=0.012, teeth=6,
                 mass=0.22, friction=0.45, clearance=0.50e-3, depth=0.026, **_GEAR),
        TaskSpec(name="R1", sides=12, outer=0.028, inner=0.022, height=0.006, mass=0.08,
                 friction=0.4, clearance=0.30e-3, depth=0.040, tcp_radius=0.025, **_RING),
        TaskSpec(name="R2", sides=12, outer=0.034, inner=0.027, height=0.007, mass=0.10,
                 friction=0.4, clearance=0.35e-3, depth=0.045, tcp_radius=0.0305, **_RING),
        TaskSpec(name="R3", sides=8, outer=0.026, inner=0.020, height=0.006, mass=0.07,
                 friction=0.5, clearance=0.25e-3, depth=0.035, tcp_radius=0.023, **_RING),
        TaskSpec(name="R4", sides=6, outer=0.032, inner=0.024, height=0.008, mass=0.12,
                 friction=0.35, clearance=0.40e-3, depth=0.040, tcp_radius=0.028, **_RING),
    ]
}


def get_task(name: str) -> TaskSpec:
    """The task called ``name`` (``ValueError`` listing the known ones otherwise)."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None


def parse_tasks(text: str) -> list[str]:
    """``"P1,G2"`` → ``["P1", "G2"]``; ``"all"`` or ``"P"`` (a family letter) expand."""
    names: list[str] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if item.lower() == "all":
            names.extend(TASKS)
        elif item.upper() in ("P", "G", "R"):
            names.extend(n for n in TASKS if n[0] == item.upper())
        else:
            names.append(get_task(item.upper()).name)
    if not names:
        raise ValueError(f"no task named in {text!r}")
    return list(dict.fromkeys(names))


def tasks_digest(names: list[str]) -> str:
    blob = json.dumps([dataclasses.asdict(TASKS[n]) for n in names], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
