"""pybullet simulator of robotic assembly faults: writes kcfed factory data folders.

Three task families × four variants (peg-in-hole P1–P4, gear G1–G4, ring R1–R4), four states
each (normal, tilt, repeated, missing), recorded at ~120 Hz as six joint positions and six joint
torques (KCFed paper, section 4.1.2) or, with ``channels="task"``, as the tool's pose in the
fixture frame and the estimated wrench at it. See :mod:`kcfed.sim.physics` for the controller
and states, :class:`SimParams` for the difficulty knobs and :mod:`kcfed.sim.generate` for folders
and cache.

pybullet is imported with :mod:`kcfed.sim.physics` only, when a run is simulated (or
:class:`Simulator`, :func:`run_seed` or :func:`simulate_run` is first asked for): the task table,
the parameters, folder planning, the run cache and ``kcfed-sim --help`` work without it.
"""

from typing import TYPE_CHECKING

from kcfed._lazy import lazy_exports
from kcfed.sim.generate import (
    FactoryPlan,
    cache_root,
    factory_name,
    generate,
    plan_factories,
    simulate_runs,
    write_factory,
)
from kcfed.sim.params import SAMPLE_RATE_HZ, SIM_VERSION, SOLVER, SimParams
from kcfed.sim.tasks import FAMILIES, STATES, TASKS, TaskSpec, get_task, parse_tasks

if TYPE_CHECKING:
    from kcfed.sim.physics import Simulator, run_seed, simulate_run

__all__ = [
    "FAMILIES",
    "SAMPLE_RATE_HZ",
    "SIM_VERSION",
    "SOLVER",
    "STATES",
    "TASKS",
    "FactoryPlan",
    "SimParams",
    "Simulator",
    "TaskSpec",
    "cache_root",
    "factory_name",
    "generate",
    "get_task",
    "parse_tasks",
    "plan_factories",
    "run_seed",
    "simulate_run",
    "simulate_runs",
    "write_factory",
]

__getattr__, __dir__ = lazy_exports(__name__, {
    "kcfed.sim.physics": ("Simulator", "run_seed", "simulate_run"),
})
