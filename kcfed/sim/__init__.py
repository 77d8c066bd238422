"""pybullet simulator of robotic assembly faults: writes kcfed factory data folders.

Three task families × four variants (peg-in-hole P1–P4, gear G1–G4, ring R1–R4), four states
each (normal, tilt, repeated, missing), recorded at ~120 Hz as six joint positions and six joint
torques (KCFed paper, section 4.1.2). See :mod:`kcfed.sim.physics` for the controller and states,
:class:`SimParams` for the difficulty knobs and :mod:`kcfed.sim.generate` for folders and cache.
"""

import importlib
from typing import Any

# Names are resolved on first use, so that importing a light module of this package (the
# launcher, the demo's CLI) does not load pybullet, which prints a banner on import.
_WHERE = {
    "FactoryPlan": "generate", "cache_root": "generate", "factory_name": "generate",
    "generate": "generate", "plan_factories": "generate", "simulate_runs": "generate",
    "write_factory": "generate", "SIM_VERSION": "params", "SOLVER": "params",
    "SimParams": "params", "SAMPLE_RATE_HZ": "physics", "Simulator": "physics",
    "run_seed": "physics", "simulate_run": "physics", "FAMILIES": "tasks", "STATES": "tasks",
    "TASKS": "tasks", "TaskSpec": "tasks", "get_task": "tasks", "parse_tasks": "tasks",
}  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"kcfed.sim.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'kcfed.sim' has no attribute {name!r}")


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
