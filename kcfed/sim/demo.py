"""``kcfed-sim demo``: the whole system on simulated factories, in one command.

1. Simulate (or take from the cache) the factories: by default one client factory each for
   P1, P2, G1, G2 (peg and gear families) and R1 (a ring task, new to the federation), each with
   a few runs per state (the few-shot problem), and a second, disjoint copy of P2 and G2 as the
   reference factories that hold the prior knowledge. A reference factory holds more runs
   (``reference_runs`` per state, 25 by default): the paper's base models are trained on
   datasets "selected by prior knowledge", not on a few-shot client's handful, and a base model
   trained on 5 runs per state is too weak and too variable to tell the families apart (its
   accuracy on a client of the other family can come within a few points of its own family's,
   and which family wins then flips with the CPU's floating-point kernels). The function's
   defaults are one reference cell at the reference station with the joint channels; the
   ``kcfed-sim demo`` command's are every factory its own cell (``stations="distinct"``) with a
   wrist sensor (``channels="task"``, ``wrench="wrist"``) and three reference cells per base
   model (``reference_cells=3``), the set-up in which its story held at every seed measured.
2. Train a base model on each reference factory (``kcfed-client train-base``) and add it to the
   registry (``kcfed-server base add``): the paper's base models for P2 and G2.
3. Run ``kcfed-server --strategy kcfed`` and one ``kcfed-client`` per factory on loopback: SCM
   clusters the clients, FedAvg runs inside each cluster from its Tag=1 clients, and KAM turns
   the Tag=0 clients' models into new base models. The demo's clusters have two or three
   clients, where the paper's ``Mean - 2 Std`` rule provably cannot flag anyone, so it uses the
   leave-one-out rule (``threshold_rule=loo``) unless other strategy arguments are given.
4. Print the per-client table (cluster, Tag, accuracies), write ``accuracy.json``, the metrics
   log and a plot, and check the result against the story the demo tells (:func:`headline`).

Each run starts afresh: the registry, the server state and the clients' kept models and
histories that a demo run left in the same folder are removed first (the simulation cache and
the clients' image caches are kept, so a second run is faster and gives the same table).
Every process is stopped by PID at the end, on an error, and on Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kcfed.launch import (
    FederationResult,
    accuracy_table,
    plot_rounds,
    run_federation,
    train_base_models,
)

log = logging.getLogger(__name__)

__all__ = ["DemoResult", "StepProgress", "headline", "run_demo"]


#: ``progress(step, done, total)``: step is ``simulate``, ``base-models`` or ``federation``.
StepProgress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class DemoResult:
    result: FederationResult
    table: list[dict[str, Any]]
    plot: Path
    new_base_models: list[str]
    seconds: float
    #: client folders whose kept models (left by a demo run in the same folder) were removed
    cleared: list[str] = field(default_factory=list)
    #: (holds, sentence) for each part of the demo's story; see :func:`headline`
    checks: list[tuple[bool, str]] = field(default_factory=list)


def _clear_kept_state(folders: Sequence[Path]) -> list[str]:
    """Remove each client's kept model and history (not its image cache): a fresh A_max."""
    from kcfed.data import CLIENT_DIR_NAME
    from kcfed.data.cache import CACHE_DIR_NAME

    cleared = []
    for folder in folders:
        state = folder / CLIENT_DIR_NAME
        if not state.is_dir():
            continue
        found = False
        for p in state.iterdir():
            if p.name == CACHE_DIR_NAME:
                continue
            found = True
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        if found:
            cleared.append(folder.name)
    return cleared


def headline(
    table: Sequence[dict[str, Any]], new_base_models: Sequence[str], references: Sequence[str]
) -> list[tuple[bool, str]]:
    """Does the run show what the demo is for? One ``(holds, sentence)`` per client.

    A client whose task family has a reference (a base model) should join that family's base
    model with Tag=1; a client of a family with none should be flagged new (Tag=0) and its
    model become the base model ``kam-<client>``. A client that is no simulated task (a
    ``newcomers`` folder of :func:`run_demo`) counts as a family with none.
    """
    from kcfed.sim.tasks import TASKS

    family_base = {TASKS[r].family: r for r in references}
    checks = []
    for row in table:
        cid = str(row["client"])
        spec = TASKS.get(cid.split("-")[0])
        fam = spec.family if spec is not None else "foreign"  # a folder from elsewhere
        cluster, tag = row.get("cluster"), row.get("tag")
        if fam in family_base:
            want = family_base[fam]
            ok = cluster == want and tag == 1
            checks.append((ok, f"{cid} joined {cluster} with Tag={tag}"
                               + ("" if ok else f" (expected {want}, Tag=1)")))
        else:
            kam = f"kam-{cid}"
            ok = tag == 0 and kam in new_base_models
            checks.append((ok, f"{cid} (a {fam} task, new to the federation) got Tag={tag}"
                               + (f" and became base model {kam}" if ok else
                                  " (expected Tag=0 and a new base model " + kam + ")")))
    return checks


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
    reference_runs: int = 25,
    reference_cells: int = 1,
    newcomers: Sequence[str | Path] = (),
    rounds: int = 10,
    base_epochs: int = 20,
    augment: int = 10,
    workers: int = 2,
    seed: int = 0,
    stations: str = "same",
    channels: str = "joint",
    wrench: str = "estimate",
    progress: StepProgress | None = None,
    on_round: Callable[[dict[str, Any]], None] | None = None,
) -> DemoResult:
    """Simulate factories, train base models, run the federation; see the module docstring.

    ``runs`` runs per task and state are simulated for the client tasks (a third held out as
    the test pool), ``train_runs`` of them train each client; a reference task gets as many
    more runs as its reference factory's ``reference_runs`` need, disjoint from its client
    copy's; with ``reference_cells`` N > 1 a reference task's prior knowledge is recorded in N
    cells (copies 1..N, each its own cell at ``stations="distinct"``) of ``ceil(reference_runs
    / N)`` training runs each, pooled into one base model. ``newcomers`` are factory folders
    from elsewhere (real recordings, or another robot's) that join the federation as clients
    beside the simulated ones, ids their folder names. ``stations`` is
    :func:`~kcfed.sim.generate.generate`'s: ``same`` (every factory the reference cell) or
    ``distinct`` (each its own), and so are ``channels`` (``joint`` or ``task``; with ``task``
    the server trains on the task layout) and ``wrench``.
    """
    from kcfed.sim.generate import factory_name, generate

    t0 = time.monotonic()
    out = Path(out)
    if strategy == "kcfed" and strategy_args is None:
        # The demo's clusters have two or three clients, where the paper's Mean - 2 Std rule
        # provably cannot flag anyone; leave-one-out statistics can (see kcfed.server.strategy.scm).
        strategy_args = {"threshold_rule": "loo"}
    if reference_cells < 1:
        raise ValueError(f"reference_cells must be >= 1, got {reference_cells}")
    fdir = out / "factories"
    refs = [t for t in references if strategy == "kcfed"]
    per_cell = -(-reference_runs // reference_cells)

    def step(name: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda done, total: progress(name, done, total))

    test_pool = runs // 3
    sim = step("simulate")
    folders: dict[str, Path] = {}
    if refs:
        # copy 0 (the client) and copies 1..N (the reference cells) of each reference task,
        # disjoint train runs; the same test pool size as the other clients'
        ref_runs = test_pool + train_runs + per_cell * reference_cells
        for p in generate(fdir, refs, runs=ref_runs, copies=1 + reference_cells,
                          test_pool=test_pool, test_runs=test_runs,
                          train_runs=(train_runs, *[per_cell] * reference_cells),
                          seed=seed, workers=workers, stations=stations, channels=channels,
                          wrench=wrench, progress=sim):
            folders[p.name] = p
    others = [t for t in tasks if t not in refs]
    if others:
        for p in generate(fdir, others, runs=runs, copies=1, train_runs=train_runs,
                          test_pool=test_pool, test_runs=test_runs, seed=seed, workers=workers,
                          stations=stations, channels=channels, wrench=wrench,
                          progress=sim):
            folders[p.name] = p
    clients = [folders[factory_name(t, 0)] for t in tasks] + [Path(f) for f in newcomers]
    cleared = _clear_kept_state(clients)
    if cleared:
        log.info("starting afresh: removed the kept models of an earlier run for %s",
                 ", ".join(cleared))
    server_args: list[str] = ["--data-layout", "kcfed-task"] if channels == "task" else []
    if refs:
        registry = out / "registry"
        if registry.exists():  # a fresh registry per demo run: KAM results are per run
            shutil.rmtree(registry)
        cells = range(1, 1 + reference_cells)
        train_base_models({t: [folders[factory_name(t, k)] for k in cells] for t in refs},
                          registry,
                          workdir=out, epochs=base_epochs, augment=augment, seed=seed,
                          progress=step("base-models"))
        server_args += ["--registry", str(registry.resolve())]
    fed_step = step("federation")

    def round_done(record: dict[str, Any]) -> None:
        if fed_step is not None:
            fed_step(int(record["round"]), rounds)
        if on_round is not None:
            on_round(record)

    result = run_federation(
        clients, out=out, strategy=strategy, rounds=rounds, strategy_args=strategy_args,
        client_args=["--augment", str(augment), "--seed", str(seed)],
        server_args=server_args, on_round=round_done,
    )
    table = accuracy_table(result)
    (out / "accuracy.json").write_text(json.dumps(table, indent=1))
    plot = plot_rounds(result, out / "plots" / "accuracy.png",
                       title=f"{strategy} on {', '.join(tasks)}")
    added = [n for r in result.records if r.get("event") == "final"
             for n in r.get("new_base_models", [])]
    checks = headline(table, added, refs) if refs else []
    return DemoResult(result, table, plot, added, time.monotonic() - t0, cleared, checks)
