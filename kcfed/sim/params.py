"""The simulator's difficulty knobs and its fixed physics settings.

:class:`SimParams` holds every random effect a recording sees. Its defaults are calibrated so
that the paper's CNN, trained on 5 runs per state, is clearly worse than trained on 25 runs per
state (paper Table 2: 0.84 vs 0.94), without going to chance; ``kcfed-sim calibrate`` measures it.

:data:`SOLVER` is *not* a knob: pybullet's solver settings change outcomes, not only precision
(a peg can go through a fixture at too few iterations), so they are part of the simulation's
definition and of the cache key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

__all__ = ["SAMPLE_RATE_HZ", "SIM_VERSION", "SOLVER", "SimParams", "params_digest"]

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
