"""What every experiment shares: sizes, data, federations, record reading, outputs.

An experiment is a function ``run(ctx) -> Report`` over a :class:`Context` (output folder, seed,
simulation workers, and its size: a dict of knobs, the quick or the default preset with the
user's ``--set`` overrides). It drives kcfed only through the public API a user has:
:func:`kcfed.sim.generate.generate` for the factory folders and
:func:`kcfed.launch.run_federation` (a real ``kcfed-server`` and one ``kcfed-client``
process per factory, over zenoh on loopback) for every training run, local training included.

Every experiment's simulated runs share one cache (``ctx.cache``, default
``<out>/sim-cache``): a factory set is written to ``<out>/data/<set>/`` with its ``.cache`` a
link to the shared one, so the same runs are simulated once per (knobs, seed, station), whatever
the split. The size's ``stations`` (``distinct`` by default) gives every factory folder its own
assembly cell (``docs/simulator.md``, Stations) or, with ``same``, the reference cell to all;
its ``channels`` (``joint`` by default, or ``task``) the channel set the runs record, and its
``wrench`` (``estimate`` by default, or ``wrist``) how the task set's wrench is measured. With
``channels: task`` every federation's server trains on the task layout (``--data-layout
kcfed-task``).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kcfed._plot import pyplot
from kcfed.atomic import atomic_open
from kcfed.launch import FederationResult

log = logging.getLogger(__name__)

__all__ = [
    "Context",
    "Report",
    "cluster_purity",
    "factories",
    "family_of",
    "federate",
    "first_round_reaching",
    "fmt",
    "local_assignment",
    "markdown_table",
    "mean_series",
    "per_client_series",
    "pyplot",
    "registry_copy",
    "train_references",
]


@dataclass
class Context:
    """Where and how one experiment runs."""

    name: str
    out: Path
    size: dict[str, Any]
    quick: bool = False
    seed: int = 0
    workers: int = 1
    cache: Path | None = None
    timeout: float = 3600.0
    progress: Callable[[str], None] | None = None
    started: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.out = Path(self.out).resolve()
        self.cache = Path(self.cache).resolve() if self.cache else self.out / "sim-cache"

    def say(self, message: str) -> None:
        log.info("%s: %s", self.name, message)
        if self.progress is not None:
            self.progress(f"[{self.name} {time.monotonic() - self.started:6.0f} s] {message}")

    def __getitem__(self, key: str) -> Any:
        return self.size[key]


@dataclass
class Report:
    """What an experiment returns: JSON-able results, a markdown report, the figures it drew."""

    results: dict[str, Any]
    markdown: str
    figures: list[Path] = field(default_factory=list)


# ---------------------------------------------------------------------------------- data


def factories(
    ctx: Context,
    name: str,
    tasks: Sequence[str],
    *,
    copies: int = 1,
    train_runs: int | None = None,
    test_runs: int | None = None,
) -> dict[str, list[Path]]:
    """Factory folders ``<out>/data/<name>/<task>-<letter>``, task → its copies' folders.

    ``runs``, ``test_pool``, ``train_runs``, ``test_runs`` come from the size unless given, and
    ``stations`` (``distinct``: every folder its own assembly cell; ``same``: one cell for all),
    ``channels`` and ``wrench`` (see the module docstring).
    """
    root = ctx.out / "data" / name
    root.mkdir(parents=True, exist_ok=True)
    assert ctx.cache is not None
    ctx.cache.mkdir(parents=True, exist_ok=True)
    link = root / ".cache"
    if not link.exists():
        link.symlink_to(ctx.cache, target_is_directory=True)
    from kcfed.sim.generate import generate

    ctx.say(f"factories {name}: {len(tasks)} tasks x {copies} copies")
    folders = generate(
        root, list(tasks), runs=ctx["runs"], copies=copies,
        train_runs=train_runs or ctx["train_runs"], test_runs=test_runs or ctx["test_runs"],
        test_pool=ctx["test_pool"], seed=ctx.seed, workers=ctx.workers,
        stations=ctx.size.get("stations", "distinct"),
        channels=ctx.size.get("channels", "joint"), wrench=ctx.size.get("wrench", "estimate"),
    )  # fmt: skip
    by_task: dict[str, list[Path]] = {}
    for f in folders:
        by_task.setdefault(f.name.rsplit("-", 1)[0], []).append(f)
    return by_task


def family_of(client_or_task: str) -> str:
    """``P3-b`` → ``peg``, ``G1-a`` → ``gear``, ``R2-a`` → ``ring``."""
    return {"P": "peg", "G": "gear", "R": "ring"}[client_or_task[0]]


# ---------------------------------------------------------------------------------- runs


def federate(
    ctx: Context,
    tag: str,
    folders: Sequence[Path],
    *,
    strategy: str,
    rounds: int,
    strategy_args: Mapping[str, Any] | None = None,
    server_args: Sequence[str] = (),
    seed: int | None = None,
    reuse: bool = True,
) -> FederationResult:
    """One federation over ``folders`` (client id = folder name), in ``<out>/runs/<tag>``.

    A finished registry-free run with the same fingerprint (:func:`run_fingerprint`) under
    ``<out>/runs`` is reused instead of trained again (Fig. 4's federated arms are Fig. 3's
    Full0 and ALL, Fig. 5's FedAvg is Fig. 3's ALL); ``reuse=False`` or the size knob
    ``reuse_runs: false`` turns that off.

    Each client's kept state (its A_max model, ``<folder>/kcfed-client``) is wiped first: a
    factory used by several runs must not resume the previous run's best model. The clients get
    the size's ``augment``, ``local_epochs`` and ``lr``, and ``seed`` (default ``ctx.seed``).
    """
    from kcfed.data import CLIENT_DIR_NAME
    from kcfed.launch import run_federation

    seed = ctx.seed if seed is None else seed
    if ctx.size.get("channels", "joint") == "task" and "--data-layout" not in server_args:
        server_args = [*server_args, "--data-layout", "kcfed-task"]
    client_args = [
        "--augment", str(ctx["augment"]), "--seed", str(seed),
        "--local-epochs", str(ctx.size.get("local_epochs", 1)),
        "--lr", str(ctx.size.get("lr", 1e-3)),
    ]  # fmt: skip
    out = ctx.out / "runs" / tag
    # A run with a registry (KCFed) has side effects (KAM uploads) and depends on the registry's
    # contents, so only registry-free runs are reused.
    key = None
    if reuse and ctx.size.get("reuse_runs", True) and "--registry" not in server_args:
        key = run_fingerprint(folders, strategy=strategy, rounds=rounds,
                              strategy_args=strategy_args or {}, client_args=client_args,
                              server_args=server_args)
        found = find_run(ctx.out / "runs", key)
        if found is not None:
            ctx.say(f"run {tag}: the same run is in {found.parent.name}, reused")
            return found_result(found)
    for f in folders:
        shutil.rmtree(Path(f) / CLIENT_DIR_NAME, ignore_errors=True)
    (out / RUN_FILE).unlink(missing_ok=True)
    ctx.say(f"run {tag}: {strategy}, {len(folders)} clients, {rounds} rounds")

    def on_round(r: dict[str, Any]) -> None:
        acc = [m.get("test_accuracy") for m in r.get("fit_clients", {}).values()]
        acc = [a for a in acc if isinstance(a, int | float)]
        mean = f"{sum(acc) / len(acc):.3f}" if acc else "-"
        ctx.say(f"  {tag} round {r.get('round')}: mean fine-tuned test accuracy {mean}"
                f" ({r.get('duration_s', 0):.1f} s)")

    t0 = time.monotonic()
    res = run_federation(
        [Path(f).resolve() for f in folders], out=out.resolve(), strategy=strategy,
        rounds=rounds, strategy_args=dict(strategy_args or {}), client_args=client_args,
        server_args=list(server_args), timeout=ctx.timeout, on_round=on_round,
    )  # fmt: skip
    ctx.say(f"run {tag} done in {time.monotonic() - t0:.0f} s")
    if key is not None:
        from kcfed.atomic import write_json

        write_json(out / RUN_FILE, {"fingerprint": key, "tag": tag, "seconds": res.seconds})
    return res


RUN_FILE = "run.json"


def run_fingerprint(
    folders: Sequence[Path],
    *,
    strategy: str,
    rounds: int,
    strategy_args: Mapping[str, Any],
    client_args: Sequence[str],
    server_args: Sequence[str],
) -> str:
    """What makes two federations the same run: the factories' contents, strategy and arguments.

    A factory counts by its name, its ``kcfed-data.json`` and the names and sizes of its files
    (the generator writes a run's file once, so a changed recording changes a name or a size).
    """
    import hashlib

    from kcfed.data import CLIENT_DIR_NAME

    h = hashlib.sha256()
    spec = {"strategy": strategy, "rounds": rounds, "strategy_args": dict(strategy_args),
            "client_args": list(client_args), "server_args": list(server_args)}
    h.update(json.dumps(spec, sort_keys=True, default=str).encode())
    for f in sorted(Path(x) for x in folders):
        h.update(f.name.encode())
        for p in sorted(f.rglob("*")):
            rel = p.relative_to(f)
            if p.is_file() and rel.parts[0] != CLIENT_DIR_NAME:
                h.update(f"{rel}:{p.stat().st_size}".encode())
        meta = f / "kcfed-data.json"
        if meta.exists():
            h.update(meta.read_bytes())
    return h.hexdigest()


def find_run(runs: Path, key: str) -> Path | None:
    """A finished run's ``run.json`` under ``runs`` with this fingerprint, if any."""
    if not runs.is_dir():
        return None
    for p in sorted(runs.glob(f"*/{RUN_FILE}")):
        try:
            if json.loads(p.read_text()).get("fingerprint") == key:
                if (p.parent / "server-state" / "metrics.jsonl").exists():
                    return p
        except (OSError, ValueError):
            continue
    return None


def found_result(run_file: Path) -> FederationResult:
    """The :class:`FederationResult` of a finished run, read back from its folder."""
    from kcfed.launch.federation import _read_metrics

    run = run_file.parent
    info = json.loads(run_file.read_text())
    state = run / "server-state"
    return FederationResult(_read_metrics(state), state, run / "logs",
                            float(info.get("seconds", 0.0)))


def local_assignment(folders: Sequence[Path]) -> dict[str, Any]:
    """Strategy arguments for local training: ``clustered`` with one cluster per client.

    Each cluster's FedAvg is over one client, so each model is that client's alone (server_lr 1:
    the client's own parameters come back); nothing is ever averaged between factories.
    """
    names = sorted(Path(f).name for f in folders)
    return {"num_clusters": len(names), "assignment": {n: i for i, n in enumerate(names)},
            "ifca": False, "evaluate_every": 0}


def train_references(
    ctx: Context, references: Mapping[str, Path | Sequence[Path]], registry: Path, *,
    seed: int | None = None
) -> dict[str, float]:
    """Train base models (``kcfed-client train-base``) into a fresh ``registry`` (a sequence of
    folders: one model pooled from all of them).

    Returns name → the base model's own test accuracy on its reference factory.
    """
    from kcfed.launch import train_base_models
    from kcfed.server.registry import BaseModelRegistry

    shutil.rmtree(registry, ignore_errors=True)
    ctx.say(f"base models {', '.join(references)} ({ctx['base_epochs']} epochs)")
    train_base_models(dict(references), registry, workdir=registry.parent / "base-train",
                      epochs=ctx["base_epochs"], augment=ctx["augment"],
                      seed=ctx.seed if seed is None else seed, timeout=ctx.timeout)
    entries = BaseModelRegistry(registry).entries()
    return {n: float(e.get("accuracy", float("nan"))) for n, e in entries.items()}


def registry_copy(src: Path, dst: Path) -> Path:
    """A copy of a registry folder (each federation's KAM writes into its own)."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------------------- records


def _num(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        return None
    return float(x)


def per_client_series(
    result: FederationResult, key: str, clients: Sequence[str] | None = None
) -> dict[str, list[float | None]]:
    """client → ``fit_clients[client][key]`` per round (``None`` where it did not train)."""
    rounds = result.rounds
    names = clients or sorted({c for r in rounds for c in r.get("fit_clients", {})})
    return {c: [_num(r.get("fit_clients", {}).get(c, {}).get(key)) for r in rounds]
            for c in names}


def mean_series(
    result: FederationResult, key: str, clients: Sequence[str] | None = None
) -> list[float | None]:
    """Mean over clients of ``fit_clients[.][key]`` per round; a client whose cluster stopped
    keeps its last value (it holds that model), one that has not trained yet is left out."""
    series = per_client_series(result, key, clients)
    out: list[float | None] = []
    last: dict[str, float] = {}
    for i in range(len(result.rounds)):
        for c, ys in series.items():
            if ys[i] is not None:
                last[c] = ys[i]  # type: ignore[assignment]
        out.append(sum(last.values()) / len(last) if last else None)
    return out


def first_round_reaching(series: Sequence[float | None], target: float) -> int | None:
    """The first round (1-based) whose value is ``>= target``; ``None`` if none is."""
    for i, v in enumerate(series):
        if v is not None and v >= target - 1e-12:
            return i + 1
    return None


def cluster_purity(assignment: Mapping[str, Any]) -> float | None:
    """Purity of a clustering against the true task family: Σ_k max_f |k ∩ f| / n."""
    if not assignment:
        return None
    counts: dict[Any, dict[str, int]] = {}
    for cid, k in assignment.items():
        fam = family_of(cid)
        counts.setdefault(k, {}).setdefault(fam, 0)
        counts[k][fam] += 1
    return sum(max(v.values()) for v in counts.values()) / len(assignment)


def scm_table(result: FederationResult) -> dict[str, dict[str, Any]]:
    """client → ``{"cluster", "tag", "acc": {base: accuracy}}`` from the SCM assign records."""
    table: dict[str, dict[str, Any]] = {}
    for r in result.rounds:
        for key, value in r.get("assign", {}).items():
            parts = key.split("/")
            if len(parts) < 3 or parts[0] != "scm":
                continue
            row = table.setdefault(parts[1], {"acc": {}})
            if parts[2] == "acc" and len(parts) == 4:
                row["acc"][parts[3]] = value
            elif parts[2] in ("cluster", "tag", "threshold"):
                row[parts[2]] = value
    return dict(sorted(table.items()))


def new_base_models(result: FederationResult) -> list[str]:
    return [n for r in result.records if r.get("event") == "final"
            for n in r.get("new_base_models", [])]


# ---------------------------------------------------------------------------------- output


def fmt(x: Any, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` places, ``None`` as ``–``."""
    if x is None:
        return "–"
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.{digits}f}"
    return str(x)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def save_figure(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    pyplot().close(fig)
    return path


def write_json(path: Path, data: Any) -> Path:
    """Write JSON atomically (:func:`kcfed.atomic.atomic_open`), keys in their given order."""
    with atomic_open(path, "w", shared=True) as f:
        f.write(json.dumps(data, indent=1, sort_keys=False, default=str))
    return path
