"""pybullet simulator of robotic assembly faults: writes kcfed factory data folders.

Three task families × four variants (peg-in-hole P1–P4, gear G1–G4, ring R1–R4), four states
each (normal, tilt, repeated, missing), recorded at ~120 Hz as six joint positions and six joint
torques (KCFed paper, section 4.1.2). See :mod:`kcfed.sim.physics` for the controller and states,
:class:`SimParams` for the difficulty knobs and :mod:`kcfed.sim.generate` for folders and cache.
"""

from kcfed.sim.generate import (
    FactoryPlan,
    cache_root,
    factory_name,
    generate,
    plan_factories,
    simulate_runs,
    write_factory,
)
from kcfed.sim.params import SIM_VERSION, SOLVER, SimParams
from kcfed.sim.physics import SAMPLE_RATE_HZ, Simulator, run_seed, simulate_run
from kcfed.sim.tasks import FAMILIES, STATES, TASKS, TaskSpec, get_task, parse_tasks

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
