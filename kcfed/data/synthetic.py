"""A tiny synthetic factory folder, for tests, examples and smoke runs (not the simulator).

Each run is a smooth joint trajectory with torques that follow it, plus noise; the four states
differ in ways loosely like the real faults: ``tilt`` adds a torque offset on the wrist joints,
``repeated`` does the insertion motion twice, ``missing`` has a lighter load (smaller torques).
Lengths vary from run to run, so the 12-part resampling matters. Deterministic under ``seed``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kcfed.data.format import CHANNELS, STATES, write_manifest, write_run_csv, write_run_npz

__all__ = ["synthetic_run", "write_synthetic_factory"]


def synthetic_run(
    state: str, rng: np.random.Generator, *, num_samples: int = 300, difficulty: float = 1.0
) -> np.ndarray:
    """One synthetic ``(num_samples, 12)`` float32 run of ``state``; ``difficulty`` scales noise."""
    if state not in STATES:
        raise ValueError(f"unknown state {state!r}")
    n = len(CHANNELS) // 2
    s = np.linspace(0.0, 1.0, num_samples)[:, None]
    amp = rng.uniform(0.8, 1.2, size=n)
    phase = rng.uniform(-0.2, 0.2, size=n)
    reps = 2.0 if state == "repeated" else 1.0
    q = amp * np.sin(np.pi * reps * s + phase) + 0.1 * np.arange(n)
    load = 0.5 if state == "missing" else 1.0
    tau = load * (2.0 * np.cos(q) + np.gradient(q, axis=0) * num_samples * 0.1)
    if state == "tilt":
        tau[:, 3:] += 0.8
    data = np.concatenate([q, tau], axis=1)
    data += rng.normal(0.0, 0.05 * difficulty, size=data.shape)
    return data.astype(np.float32)


def write_synthetic_factory(
    folder: str | os.PathLike[str],
    *,
    runs_per_state: int = 6,
    num_samples: int = 300,
    seed: int = 0,
    task: str = "synthetic",
    difficulty: float = 1.0,
    csv_every: int = 3,
) -> Path:
    """Write a ``runs/<state>/`` folder with a manifest; every ``csv_every``-th run is CSV."""
    root = Path(folder)
    rng = np.random.default_rng(seed)
    for state in STATES:
        for i in range(runs_per_state):
            length = int(rng.integers(int(num_samples * 0.8), int(num_samples * 1.2) + 1))
            data = synthetic_run(state, rng, num_samples=length, difficulty=difficulty)
            t = np.arange(length) / 120.0
            base = root / "runs" / state / f"run_{i:03d}"
            if csv_every and i % csv_every == csv_every - 1:
                write_run_csv(base.with_suffix(".csv"), data, t)
            else:
                write_run_npz(base.with_suffix(".npz"), data, t)
    write_manifest(root, task=task, source="kcfed.data.synthetic")
    return root
