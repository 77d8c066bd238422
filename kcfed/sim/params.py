"""The simulator's difficulty knobs, its factory stations and its fixed physics settings.

:class:`SimParams` holds every random effect a recording sees. Its defaults are calibrated so
that the paper's CNN, trained on 5 runs per state, is clearly worse than trained on 25 runs per
state (paper Table 2: 0.84 vs 0.94), without going to chance; ``kcfed-sim calibrate`` measures it.

:data:`SOLVER` is *not* a knob: pybullet's solver settings change outcomes, not only precision
(a peg can go through a fixture at too few iterations), so they are part of the simulation's
definition and of the cache key.

:class:`Station` is what differs between real assembly cells beyond the workpiece: where the
fixture stands in the arm's workspace, how the arm is mounted, the tool's mass and how joint
torque is measured (and, for the task channels, how the wrench at the tool is measured). A
factory folder is one cell: :func:`draw_station` draws its station once,
seeded by ``(seed, task, copy)``; ``Station()`` is the reference cell (floor-mounted arm, the
family's nominal fixture place, a massless tool, joint-torque sensors).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "CHANNEL_SETS",
    "JOINT_EFFORT",
    "MOUNTS",
    "SAMPLE_RATE_HZ",
    "SENSORS",
    "SIM_VERSION",
    "SOLVER",
    "STATION_MODES",
    "WRENCH_SOURCES",
    "SimParams",
    "Station",
    "check_wrench",
    "draw_station",
    "params_digest",
    "station_for",
]

#: Bump when a change to the simulator changes recordings (invalidates caches).
SIM_VERSION = "1"

#: pybullet physics settings, fixed (see module docstring).
SOLVER: dict[str, Any] = {
    "fixedTimeStep": 1.0 / 240.0,
    "numSolverIterations": 50,
    "numSubSteps": 0,
    "deterministicOverlappingPairs": 1,
    "contactERP": 0.2,
    "erp": 0.2,
    "frictionERP": 0.2,
    "enableConeFriction": 1,
}
#: Physics steps per recorded sample: 240 Hz physics, ~120 Hz recording.
RECORD_EVERY = 2
#: Recorded samples per second of simulated time.
SAMPLE_RATE_HZ = 1.0 / (SOLVER["fixedTimeStep"] * RECORD_EVERY)


@dataclass(frozen=True)
class SimParams:
    """Difficulty knobs of the assembly simulator (lengths in m, angles in degrees).

    Every run draws its own values from these ranges with a generator seeded by
    ``(seed, task, state, run)``.
    """

    #: σ of Gaussian sensor noise added to each recorded joint torque (N·m).
    torque_noise: float = 2.0
    #: σ of Gaussian encoder noise added to each recorded joint position (rad).
    position_noise: float = 2e-4
    #: σ of the robot's horizontal position error (m), per axis, applied to the whole commanded
    #: path; compare with the radial clearances (0.15–0.45 mm).
    xy_error: float = 3.0e-4
    #: σ of the robot's vertical position error (m) applied to the commanded path; compare with
    #: the 2 mm press past the seat.
    z_error: float = 1.5e-3
    #: range of the workpiece tilt about the tool centre point in the ``tilt`` state (degrees),
    #: times the task's ``tilt_scale`` (peg 0.5, gear 2, ring 3.5: thin parts self-align).
    tilt_min: float = 1.0
    tilt_max: float = 4.0
    #: relative spread of the part's mass: mass × U(1 − m, 1 + m).
    mass_jitter: float = 0.2
    #: relative spread of the part's friction coefficient.
    friction_jitter: float = 0.2
    #: relative spread of the insertion speed (and of the dwell time).
    speed_jitter: float = 0.15
    #: commanded press past the seat (m).
    press_depth: float = 2.0e-3
    #: vertical contact force (N) at which the guarded insertion switches to the press.
    guard_force: float = 8.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{field.name} must be a number >= 0, got {value!r}")
        if self.tilt_max < self.tilt_min:
            raise ValueError(
                f"tilt_max must be >= tilt_min, got {self.tilt_max} < {self.tilt_min}"
            )
        for name in ("mass_jitter", "friction_jitter", "speed_jitter"):
            if getattr(self, name) >= 1:
                raise ValueError(f"{name} must be < 1, got {getattr(self, name)}")

    def replace(self, **changes: float) -> SimParams:
        """A copy with some knobs changed (unknown names raise ``TypeError``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def params_digest(params: SimParams, seed: int) -> str:
    """A short hash of everything that determines a recording: knobs, seed, solver, version."""
    blob = json.dumps(
        {"params": params.to_dict(), "seed": seed, "solver": SOLVER, "version": SIM_VERSION,
         "record_every": RECORD_EVERY},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


# --- stations ---------------------------------------------------------------------------------

#: ``--channels``: what a run records (``kcfed.data.format.CHANNEL_SETS`` names the columns):
#: ``joint``, the joint positions and torques (the paper's), or ``task``, the TCP pose in the
#: fixture frame and the controller's estimate of the external wrench in the tool frame.
CHANNEL_SETS: tuple[str, ...] = ("joint", "task")

#: How the arm's base is fixed: on the floor (upright), on a wall (base axis horizontal), or
#: hanging from the ceiling (upside down).
MOUNTS: tuple[str, ...] = ("floor", "wall", "ceiling")
#: How joint torque is measured: a torque sensor in the joint, or the motor current times a
#: torque constant (what most industrial arms report).
SENSORS: tuple[str, ...] = ("torque", "current")
#: How the task channels' wrench at the tool is obtained: ``estimate``, from the joint torques
#: through the arm's model (what an arm without a force sensor gives), or ``wrist``, a six-axis
#: force/torque sensor between flange and tool (what force-controlled assembly cells fit).
WRENCH_SOURCES: tuple[str, ...] = ("estimate", "wrist")
#: ``wrist``: the moment noise's σ is the force noise's times this lever (m), the ratio of a
#: six-axis sensor's moment and force resolutions (ATI Mini45 about 0.012 m, UR e-Series' flange
#: sensor about 0.06 m).
WRIST_MOMENT_LEVER = 0.03
#: ``wrist``: the force noise (N) of the reference cell's sensor (``--stations same``).
WRIST_REFERENCE_NOISE = 0.5
#: ``--stations``: every factory its own cell, or every factory the reference cell.
STATION_MODES: tuple[str, ...] = ("distinct", "same")
#: The xArm6's joint effort limits (N·m, from its URDF), the scale of a motor's torque errors.
JOINT_EFFORT: tuple[float, ...] = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0)

_ZERO6 = (0.0,) * 6


@dataclass(frozen=True)
class Station:
    """One assembly cell: what a factory's recordings share and another factory's need not.

    Lengths in m, masses in kg, torques in N·m. The defaults are the reference cell.
    """

    #: displacement (x, y, z) of the fixture from its family's nominal place on the table; z is
    #: the table's height relative to the arm's base plane.
    workpiece: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: one of :data:`MOUNTS`.
    mount: str = "floor"
    #: mass of the tool and gripper on the flange, beyond the bare link.
    tool_mass: float = 0.0
    #: one of :data:`SENSORS`.
    sensor: str = "torque"
    #: ``current`` only: per joint, recorded torque = gain × (joint torque + friction) + offset,
    #: with the gain the error of the torque constant and gear ratio used to convert current,
    #: the offset the current sensor's bias, and the friction the gearbox's Coulomb friction
    #: (against the direction of motion), which the motor carries and a joint sensor does not.
    torque_gain: tuple[float, ...] = (1.0,) * 6
    torque_offset: tuple[float, ...] = _ZERO6
    friction: tuple[float, ...] = _ZERO6
    #: ``current`` only: σ of the current measurement's noise (N·m), on top of ``torque_noise``.
    current_noise: float = 0.0
    #: one of :data:`WRENCH_SOURCES` (matters for the task channels only).
    wrench: str = "estimate"
    #: ``wrist`` only: σ of the sensor's force noise (N); the moment's is this times
    #: :data:`WRIST_MOMENT_LEVER`.
    wrist_noise: float = 0.0
    #: ``wrist`` only: the sensor's bias left after the program tares it (fx, fy, fz in N,
    #: mx, my, mz in N·m; thermal drift).
    wrist_bias: tuple[float, ...] = _ZERO6

    def __post_init__(self) -> None:
        if self.mount not in MOUNTS:
            raise ValueError(f"mount must be one of {', '.join(MOUNTS)}, got {self.mount!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if len(self.workpiece) != 3:
            raise ValueError("workpiece must be (x, y, z)")
        if self.wrench not in WRENCH_SOURCES:
            raise ValueError(f"wrench must be one of {', '.join(WRENCH_SOURCES)}, "
                             f"got {self.wrench!r}")
        for name in ("torque_gain", "torque_offset", "friction", "wrist_bias"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"{name} must have 6 values (one per joint)")
        if (self.tool_mass < 0 or self.current_noise < 0 or min(self.friction) < 0
                or self.wrist_noise < 0):
            raise ValueError("tool_mass, current_noise, friction and wrist_noise must be >= 0")

    @property
    def is_reference(self) -> bool:
        """The reference cell (``Station()``): recordings as with no station at all."""
        return self == Station()

    def to_dict(self) -> dict[str, Any]:
        """The station's fields; a station without a wrist sensor leaves the sensor's fields
        out (so its manifest entry and digest are those of a station before they existed)."""
        d = dataclasses.asdict(self)
        if self.wrench == "estimate" and not self.wrist_noise and not any(self.wrist_bias):
            for name in ("wrench", "wrist_noise", "wrist_bias"):
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Station:
        args: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**args)

    def digest(self) -> str:
        """A short hash of the station (part of a run's cache key)."""
        blob = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


def draw_station(seed: int, task: str, copy: int, wrench: str = "estimate") -> Station:
    """The station of factory copy ``copy`` of ``task``: one seeded draw per factory folder.

    Every value is drawn every time, in a fixed order, whatever the mount and sensor come out as;
    the wrist sensor's values come last, so ``wrench`` changes nothing else. ``wrench`` is the
    federation's choice (:data:`WRENCH_SOURCES`): cells built for force-controlled assembly all
    carry a wrist sensor; which one, and its noise and bias, differ per cell.
    """
    rng = np.random.default_rng([seed, zlib.crc32(task.encode()), copy, 23])
    dxy = rng.uniform(-0.05, 0.05, size=2)
    dz = rng.uniform(-0.02, 0.05)
    mount = MOUNTS[int(rng.choice(3, p=(0.5, 0.25, 0.25)))]
    tool_mass = rng.uniform(0.2, 1.0)
    sensor = SENSORS[int(rng.integers(2))]
    effort = np.asarray(JOINT_EFFORT)
    gain = rng.uniform(0.9, 1.1, size=6)
    offset = rng.normal(0.0, 0.01, size=6) * effort
    friction = rng.uniform(0.02, 0.05, size=6) * effort
    noise = rng.uniform(0.5, 2.0)
    # from an ATI Mini45's resolution (about 0.06 N) to a UR e-Series flange sensor's
    # precision (3.5 N), log-uniform; the bias σ 0.3 N, 0.01 N·m
    wrist_noise = float(np.exp(rng.uniform(np.log(0.06), np.log(3.5))))
    wrist_bias = rng.normal(0.0, 1.0, size=6) * np.array([0.3] * 3 + [0.01] * 3)
    current = sensor == "current"
    wrist = wrench == "wrist"
    return Station(
        workpiece=(round(float(dxy[0]), 6), round(float(dxy[1]), 6), round(float(dz), 6)),
        mount=mount,
        tool_mass=round(float(tool_mass), 4),
        sensor=sensor,
        torque_gain=tuple(round(float(g), 4) for g in gain) if current else (1.0,) * 6,
        torque_offset=tuple(round(float(o), 4) for o in offset) if current else _ZERO6,
        friction=tuple(round(float(f), 4) for f in friction) if current else _ZERO6,
        current_noise=round(float(noise), 4) if current else 0.0,
        wrench=wrench,
        wrist_noise=round(wrist_noise, 4) if wrist else 0.0,
        wrist_bias=tuple(round(float(b), 4) for b in wrist_bias) if wrist else _ZERO6,
    )


def check_wrench(wrench: str, channels: str) -> None:
    """Refuse an unknown ``wrench``, and a wrist sensor with the ``joint`` channels (which do
    not record the wrench)."""
    if wrench not in WRENCH_SOURCES:
        raise ValueError(f"wrench must be one of {', '.join(WRENCH_SOURCES)}, got {wrench!r}")
    if wrench == "wrist" and channels != "task":
        raise ValueError("a wrist force/torque sensor gives the task channels' wrench: "
                         "use it with channels 'task'")


def station_for(mode: str, seed: int, task: str, copy: int,
                wrench: str = "estimate") -> Station:
    """``distinct``: :func:`draw_station`; ``same``: the reference cell for every factory (with
    ``wrench="wrist"``, a wrist sensor of force noise :data:`WRIST_REFERENCE_NOISE` and no
    bias)."""
    if wrench not in WRENCH_SOURCES:
        raise ValueError(f"wrench must be one of {', '.join(WRENCH_SOURCES)}, got {wrench!r}")
    if mode == "same":
        if wrench == "wrist":
            return Station(wrench="wrist", wrist_noise=WRIST_REFERENCE_NOISE)
        return Station()
    if mode == "distinct":
        return draw_station(seed, task, copy, wrench)
    raise ValueError(f"stations must be one of {', '.join(STATION_MODES)}, got {mode!r}")
