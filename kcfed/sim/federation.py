"""Run a whole federation on simulated factories, and the one-command demo.

:func:`run_federation` starts ``kcfed-server`` and one ``kcfed-client`` per factory folder through
:class:`~kcfed.sim.launcher.Federation`, waits (bounded) for the server to finish, and returns the
metrics log. :func:`run_demo` generates a small set of factories with the simulator (or takes
them from its cache), runs a federation on them, prints a per-client accuracy table and writes
plots and the metrics log. Both end every process they started, also on Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kcfed.sim.launcher import Federation, LaunchError

log = logging.getLogger(__name__)

__all__ = [
    "FederationResult",
    "accuracy_table",
    "plot_rounds",
    "run_demo",
    "run_federation",
]


@dataclass(frozen=True)
class FederationResult:
    """What a finished federation left: its metrics records and where its files are."""

    records: list[dict[str, Any]]
    state_dir: Path
    logs_dir: Path
    seconds: float

    @property
    def rounds(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r.get("event") == "round"]


def _read_metrics(state: Path) -> list[dict[str, Any]]:
    path = state / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_federation(
    factories: Sequence[str | Path],
    *,
    out: str | Path,
    strategy: str = "fedavg",
    rounds: int = 10,
    strategy_args: Mapping[str, Any] | None = None,
    client_args: Sequence[str] = (),
    server_args: Sequence[str] = (),
    min_clients: int | None = None,
    round_timeout: float = 300.0,
    timeout: float = 1800.0,
    on_round: Callable[[dict[str, Any]], None] | None = None,
    poll: float = 0.5,
) -> FederationResult:
    """Run ``kcfed-server`` and one ``kcfed-client`` per folder on loopback until it finishes.

    Client ids are the folder names. ``timeout`` bounds the whole run; on expiry, an error in the
    server, or Ctrl-C, every process is stopped by PID and :class:`LaunchError` (or
    ``KeyboardInterrupt``) propagates.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = out / "server-state"
    if state.exists():
        for p in sorted(state.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    folders = [Path(f).resolve() for f in factories]
    if not folders:
        raise LaunchError("no factory folders given")
    extra = list(server_args)
    for key, value in (strategy_args or {}).items():
        text = value if isinstance(value, str) else json.dumps(value)
        extra += ["--strategy-arg", f"{key}={text}"]
    t0 = time.monotonic()
    seen = 0
    with Federation(out) as fed:
        fed.start_server(
            strategy=strategy,
            rounds=rounds,
            min_clients=min_clients or len(folders),
            state=state,
            round_timeout=round_timeout,
            join_timeout=min(timeout, 300.0),
            extra=extra,
        )
        for folder in folders:
            fed.start_client(folder.name, data=folder, join_timeout=120.0, extra=client_args)
        assert fed.server is not None
        deadline = t0 + timeout
        while fed.server.alive():
            if time.monotonic() > deadline:
                raise LaunchError(f"the federation did not finish within {timeout:g} s")
            if on_round is not None:
                rounds_now = [r for r in _read_metrics(state) if r.get("event") == "round"]
                for r in rounds_now[seen:]:
                    on_round(r)
                seen = len(rounds_now)
            dead = [p.name for p in fed.clients() if not p.alive() and p.popen.returncode != 0]
            if dead and len(dead) == len(folders):
                raise LaunchError(
                    f"every client failed; first one's log:\n{fed.procs[dead[0]].output()[-2000:]}"
                )
            time.sleep(poll)
        fed.wait_server(timeout=5)
        fed.wait_clients(timeout=30)
        records = _read_metrics(state)
        if on_round is not None:
            for r in [x for x in records if x.get("event") == "round"][seen:]:
                on_round(r)
        return FederationResult(records, state, fed.logs, time.monotonic() - t0)


def accuracy_table(result: FederationResult) -> list[dict[str, Any]]:
    """Per client: its best kept local accuracy (A_max) and the last global model's accuracy."""
    rows: dict[str, dict[str, Any]] = {}
    for r in result.rounds:
        for cid, m in r.get("fit_clients", {}).items():
            row = rows.setdefault(cid, {"client": cid})
            if "best_test_accuracy" in m:
                row["best_local_accuracy"] = m["best_test_accuracy"]
            if "test_accuracy" in m:
                row["last_local_accuracy"] = m["test_accuracy"]
        for cid, m in r.get("evaluate_clients", {}).items():
            if "accuracy" in m:
                rows.setdefault(cid, {"client": cid})["global_model_accuracy"] = m["accuracy"]
    return [rows[k] for k in sorted(rows)]


def plot_rounds(result: FederationResult, path: str | Path, *, title: str = "") -> Path:
    """Accuracy over rounds: the mean and each client's local test accuracy, and the global's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = result.rounds
    fig, ax = plt.subplots(figsize=(8, 4.5))
    xs = [r["round"] for r in rounds]
    clients = sorted({c for r in rounds for c in r.get("fit_clients", {})})
    for cid in clients:
        ys = [r.get("fit_clients", {}).get(cid, {}).get("test_accuracy") for r in rounds]
        ax.plot(xs, ys, lw=0.8, alpha=0.5, label=f"{cid} (local, fine-tuned)")
    mean = [r.get("fit", {}).get("test_accuracy") for r in rounds]
    ax.plot(xs, mean, lw=2.5, color="black", label="mean local test accuracy")
    glob = [r.get("evaluate", {}).get("accuracy") for r in rounds]
    if any(g is not None for g in glob):
        ax.plot(xs, glob, lw=2.5, ls="--", color="tab:red", label="global model, mean")
    ax.set_xlabel("round")
    ax.set_ylabel("test accuracy")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title or "federation accuracy over rounds")
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_demo(
    out: str | Path = "demo-out",
    *,
    tasks: Sequence[str] = ("P1", "P2", "G1", "G2"),
    runs: int = 15,
    train_runs: int = 5,
    test_runs: int = 5,
    copies: int = 1,
    rounds: int = 10,
    strategy: str = "fedavg",
    workers: int = 2,
    seed: int = 0,
    augment: int = 10,
    progress: Any = None,
    on_round: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[FederationResult, list[dict[str, Any]], Path]:
    """Generate (or reuse) simulated factories and run a federation on them.

    Returns the result, the per-client accuracy table (also written to ``accuracy.json``) and
    the plot's path.
    """
    from kcfed.sim.generate import generate

    out = Path(out)
    folders = generate(
        out / "factories",
        list(tasks),
        runs=runs,
        copies=copies,
        train_runs=train_runs,
        test_runs=test_runs,
        seed=seed,
        workers=workers,
        progress=progress,
    )
    result = run_federation(
        folders,
        out=out,
        strategy=strategy,
        rounds=rounds,
        client_args=["--augment", str(augment), "--seed", str(seed)],
        on_round=on_round,
    )
    table = accuracy_table(result)
    (out / "accuracy.json").write_text(json.dumps(table, indent=1))
    plot = plot_rounds(result, out / "plots" / "accuracy.png",
                       title=f"{strategy} on {', '.join(tasks)} ({len(folders)} factories)")
    return result, table, plot
