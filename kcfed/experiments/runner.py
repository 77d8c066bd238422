"""Run one of the paper's experiments by name and write its JSON, markdown and plots.

``run_experiment("fig3", out="exp", quick=True)`` writes ``exp/fig3.json`` (the results, the size
used, the seed, the time taken, the paper's numbers), ``exp/fig3.md`` (the tables beside the
paper's) and ``exp/fig3*.png``; the federations' state folders and logs stay under
``exp/runs/``, the factory folders under ``exp/data/`` and the simulated runs in
``exp/sim-cache/`` (reused by every later experiment with the same ``--out`` or ``--cache``).
"""

from __future__ import annotations

import importlib
import platform
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from kcfed.experiments.common import Context, Report, write_json

__all__ = ["DATA_KNOBS", "EXPERIMENTS", "run_experiment", "sizes"]

#: name → (module, one-line description)
EXPERIMENTS: dict[str, tuple[str, str]] = {
    "table2": ("kcfed.experiments.table2", "local training on 25/15/5 runs per state (Table 2)"),
    "fig3": ("kcfed.experiments.fig3", "parameter-sharing ablation ALL/Full0/Full1/Full2 (Fig. 3)"),
    "fig4": ("kcfed.experiments.fig4", "local vs federated, Hard-X and Uniform-X (Fig. 4)"),
    "fig5": ("kcfed.experiments.fig5", "SCM clusters vs unclustered FedAvg (Fig. 5)"),
    "kam": ("kcfed.experiments.kam", "knowledge accumulation on ring tasks (Tables 3-4, Fig. 6)"),
    "baselines": ("kcfed.experiments.baselines",
                  "local, FedAvg, FedAvg+FT, IFCA, oracle, KCFed over seeds"),
    "privacy": ("kcfed.experiments.privacy",
                "secure aggregation and DP on the Fig. 5 set-up: accuracy, epsilon, s/round"),
}


#: size knobs every experiment has, for the simulated factories it trains on: the channel set
#: their runs record and how the task set's wrench is measured (``docs/simulator.md``).
DATA_KNOBS: dict[str, Any] = {"channels": "joint", "wrench": "estimate"}


def sizes(name: str) -> dict[str, dict[str, Any]]:
    """The ``quick`` and ``default`` size presets of experiment ``name`` (with
    :data:`DATA_KNOBS` where the experiment does not set them)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}")
    presets = importlib.import_module(EXPERIMENTS[name][0]).SIZES
    return {which: {**DATA_KNOBS, **knobs} for which, knobs in presets.items()}


def run_experiment(
    name: str,
    *,
    out: str | Path,
    quick: bool = False,
    seed: int = 0,
    workers: int = 1,
    overrides: Mapping[str, Any] | None = None,
    cache: str | Path | None = None,
    timeout: float = 3600.0,
    progress: Callable[[str], None] | None = None,
    command: str | None = None,
) -> Report:
    """Run experiment ``name`` at its quick or default size (with ``overrides``) into ``out``."""
    presets = sizes(name)
    size = dict(presets["quick" if quick else "default"])
    unknown = sorted(set(overrides or {}) - set(size))
    if unknown:
        raise ValueError(f"{name} has no size knob {', '.join(unknown)}; "
                         f"knobs: {', '.join(sorted(size))}")
    size.update(overrides or {})
    ctx = Context(name, Path(out), size, quick=quick, seed=seed, workers=workers,
                  cache=Path(cache) if cache else None, timeout=timeout, progress=progress)
    ctx.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    report: Report = importlib.import_module(EXPERIMENTS[name][0]).run(ctx)
    seconds = time.monotonic() - t0
    doc = {
        "experiment": name,
        "description": EXPERIMENTS[name][1],
        "quick": quick,
        "size": size,
        "seed": seed,
        "seconds": round(seconds, 1),
        "command": command,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "figures": [str(p.relative_to(ctx.out)) for p in report.figures],
        "results": report.results,
    }
    write_json(ctx.out / f"{name}.json", doc)
    head = f"<!-- {command} -->\n" if command else ""
    (ctx.out / f"{name}.md").write_text(
        f"{head}{report.markdown}\n_{name}: {'quick' if quick else 'default'} size, seed {seed},"
        f" {seconds:.0f} s._\n")
    report.results["seconds"] = round(seconds, 1)
    return report
