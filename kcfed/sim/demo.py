"""``kcfed-sim demo``: the whole system on simulated factories, in one command.

1. Simulate (or take from the cache) the factories: by default one client factory each for
   P1, P2, G1, G2 (peg and gear families) and R1 (a ring task, new to the federation), and a
   second, disjoint copy of P2 and G2 as the reference factories that hold the prior knowledge.
2. Train a base model on each reference factory (``kcfed-client train-base``) and add it to the
   registry (``kcfed-server base add``): the paper's base models for P2 and G2.
3. Run ``kcfed-server --strategy kcfed`` and one ``kcfed-client`` per factory on loopback: SCM
   clusters the clients, FedAvg runs inside each cluster from its Tag=1 clients, and KAM turns
   the Tag=0 clients' models into new base models. The demo's clusters have two or three
   clients, where the paper's ``Mean - 2 Std`` rule provably cannot flag anyone, so it uses the
   leave-one-out rule (``threshold_rule=loo``) unless other strategy arguments are given.
4. Print the per-client table (cluster, Tag, accuracies), write ``accuracy.json``, the metrics
   log and a plot.

Every process is stopped by PID at the end, on an error, and on Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kcfed.sim.federation import (
    FederationResult,
    accuracy_table,
    plot_rounds,
    run_federation,
    train_base_models,
)

log = logging.getLogger(__name__)

__all__ = ["DemoResult", "run_demo"]


@dataclass(frozen=True)
class DemoResult:
    result: FederationResult
    table: list[dict[str, Any]]
    plot: Path
    new_base_models: list[str]
    seconds: float


def run_demo(
    out: str | Path = "demo-out",
    *,
    tasks: Sequence[str] = ("P1", "P2", "G1", "G2", "R1"),
    references: Sequence[str] = ("P2", "G2"),
    strategy: str = "kcfed",
    strategy_args: dict[str, Any] | None = None,
    runs: int = 20,
    train_runs: int = 5,
    test_runs: int = 5,
    rounds: int = 10,
    base_epochs: int = 20,
    augment: int = 10,
    workers: int = 2,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    on_round: Callable[[dict[str, Any]], None] | None = None,
) -> DemoResult:
    """Simulate factories, train base models, run the federation; see the module docstring."""
    from kcfed.sim.generate import factory_name, generate

    t0 = time.monotonic()
    out = Path(out)
    if strategy == "kcfed" and strategy_args is None:
        # The demo's clusters have two or three clients, where the paper's Mean - 2 Std rule
        # provably cannot flag anyone; leave-one-out statistics can (see kcfed.server.strategy.scm).
        strategy_args = {"threshold_rule": "loo"}
    fdir = out / "factories"
    refs = [t for t in references if strategy == "kcfed"]
    if refs:
        # copies 0 (client) and 1 (reference) of each reference task; disjoint train runs
        generate(fdir, refs, runs=runs, copies=2, train_runs=train_runs, test_runs=test_runs,
                 seed=seed, workers=workers, progress=progress)
    clients = generate(fdir, list(tasks), runs=runs, copies=1, train_runs=train_runs,
                       test_runs=test_runs, seed=seed, workers=workers, progress=progress)
    server_args: list[str] = []
    if refs:
        registry = out / "registry"
        if registry.exists():  # a fresh registry per demo run: KAM results are per run
            for p in sorted(registry.rglob("*"), reverse=True):
                p.unlink() if p.is_file() else p.rmdir()
        train_base_models({t: fdir / factory_name(t, 1) for t in refs}, registry,
                          workdir=out, epochs=base_epochs, augment=augment, seed=seed)
        server_args += ["--registry", str(registry.resolve())]
    result = run_federation(
        clients, out=out, strategy=strategy, rounds=rounds, strategy_args=strategy_args,
        client_args=["--augment", str(augment), "--seed", str(seed)],
        server_args=server_args, on_round=on_round,
    )
    table = accuracy_table(result)
    (out / "accuracy.json").write_text(json.dumps(table, indent=1))
    plot = plot_rounds(result, out / "plots" / "accuracy.png",
                       title=f"{strategy} on {', '.join(tasks)}")
    added = [n for r in result.records if r.get("event") == "final"
             for n in r.get("new_base_models", [])]
    return DemoResult(result, table, plot, added, time.monotonic() - t0)
