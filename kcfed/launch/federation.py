"""Run a whole federation on factory folders: the launcher the demo, experiments and tests share.

:func:`run_federation` starts ``kcfed-server`` and one ``kcfed-client`` per factory folder through
:class:`~kcfed.launch.launcher.Federation`, waits (bounded) for the server to finish, and returns
the metrics log; it ends every process it started, also on Ctrl-C. :func:`train_base_models` trains
base models on reference factories with ``kcfed-client train-base`` (in parallel processes) and
registers them with ``kcfed-server base add``.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kcfed.launch.launcher import Federation, LaunchError

log = logging.getLogger(__name__)

__all__ = [
    "FederationResult",
    "accuracy_table",
    "plot_rounds",
    "run_federation",
    "train_base_models",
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
    launch: str = "fork",
) -> FederationResult:
    """Run ``kcfed-server`` and one ``kcfed-client`` per folder on loopback until it finishes.

    Client ids are the folder names. ``launch="fork"`` (default) starts the clients with one
    ``kcfed-client --data ... --data ...`` that forks a process per folder from one warm parent
    (torch imported once: 16 clients ready in seconds); ``"process"`` starts one
    ``kcfed-client`` per folder. Either way each client is its own OS process with only its own
    folder. ``timeout`` bounds the whole run; on expiry, an error in the server, or Ctrl-C, every
    process is stopped by PID and :class:`LaunchError` (or ``KeyboardInterrupt``) propagates.
    """
    if launch not in ("fork", "process"):
        raise ValueError(f"launch must be fork or process, got {launch!r}")
    out = Path(out).resolve()  # the children run with out as their working directory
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
        if launch == "fork":
            fed.start_fleet(folders, join_timeout=120.0, extra=client_args)
        else:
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
            if dead and len(dead) == len(fed.clients()):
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
    """Per client: cluster and Tag (clustering strategies), its best kept local accuracy
    (A_max), its last fine-tuned accuracy, and the last global model's accuracy on its data."""
    rows: dict[str, dict[str, Any]] = {}
    for r in result.rounds:
        for key, value in r.get("assign", {}).items():
            parts = key.split("/")
            if len(parts) == 3 and parts[0] == "scm" and parts[2] in ("cluster", "tag"):
                rows.setdefault(parts[1], {"client": parts[1]})[parts[2]] = value
            elif len(parts) == 2 and parts[0] == "cluster":
                rows.setdefault(parts[1], {"client": parts[1]})["cluster"] = value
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
    from kcfed._plot import pyplot

    plt = pyplot()
    rounds = result.rounds
    fig, ax = plt.subplots(figsize=(8, 4.5))
    xs = [r["round"] for r in rounds]
    clients = sorted({c for r in rounds for c in r.get("fit_clients", {})})
    last: dict[str, float] = {}
    mean: list[float] = []  # NaN: no client yet (a gap in the line)
    for r in rounds:  # a client whose cluster stopped keeps its last value (carried forward)
        for cid, m in r.get("fit_clients", {}).items():
            if isinstance(m.get("test_accuracy"), int | float):
                last[cid] = float(m["test_accuracy"])
        mean.append(sum(last.values()) / len(last) if last else float("nan"))
    for cid in clients:
        ys = [r.get("fit_clients", {}).get(cid, {}).get("test_accuracy") for r in rounds]
        ax.plot(xs, ys, lw=0.8, alpha=0.5, label=f"{cid} (local, fine-tuned)")
    ax.plot(xs, mean, lw=2.5, color="black", label="mean over clients (last value carried)")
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


_EPOCH_LINE = re.compile(r"epoch (\d+)/\d+: test accuracy")


def _epochs_done(output: str) -> int:
    """The last epoch a ``kcfed-client train-base`` log reports as done (0: none yet)."""
    found = _EPOCH_LINE.findall(output)
    return int(found[-1]) if found else 0


def train_base_models(
    references: Mapping[str, str | Path | Sequence[str | Path]],
    registry: str | Path,
    *,
    workdir: str | Path,
    epochs: int = 20,
    augment: int = 10,
    seed: int = 0,
    timeout: float = 1800.0,
    progress: Callable[[int, int], None] | None = None,
    poll: float = 0.5,
) -> dict[str, Path]:
    """Train one base model per reference factory and add it to ``registry`` under its name
    (a sequence of folders: one model on all of them, ``train-base --data A --data B``).

    Runs ``kcfed-client train-base`` for every reference at once (separate processes, one torch
    thread each), then ``kcfed-server base add``. A name already in the registry is skipped.
    ``progress(done, total)`` is called as epochs complete (read from the processes' logs; total
    is epochs times the models to train). Returns name → model file.
    """

    from kcfed.server.registry import BaseModelRegistry

    reg = BaseModelRegistry(registry)
    have = reg.entries()
    todo = {name: [Path(folder)] if isinstance(folder, str | Path) else [Path(f) for f in folder]
            for name, folder in references.items() if name not in have}
    out: dict[str, Path] = {}
    if not todo:
        return out
    fed = Federation(workdir)
    try:
        procs = {}
        for name, folder in todo.items():
            model = Path(workdir) / "base-models-trained" / f"{name}.npz"
            out[name] = model
            procs[name] = fed.spawn(f"train-base-{name}", [
                "-m", "kcfed.client.cli", "train-base",
                *[a for f in folder for a in ("--data", str(f.resolve()))],
                "--out", str(model.resolve()), "--epochs", str(epochs),
                "--augment", str(augment), "--seed", str(seed)])
        deadline = time.monotonic() + timeout
        total = epochs * len(procs)
        while progress is not None and any(p.alive() for p in procs.values()):
            if time.monotonic() > deadline:
                break  # the bounded waits below report it
            progress(sum(_epochs_done(p.output()) for p in procs.values()), total)
            time.sleep(poll)
        for name, proc in procs.items():
            rc = proc.wait(max(1.0, deadline - time.monotonic()))
            if progress is not None:
                progress(sum(_epochs_done(p.output()) for p in procs.values()), total)
            if rc != 0:
                raise LaunchError(f"train-base for {name} failed:\n{proc.output()[-2000:]}")
        for name, model in out.items():
            add = fed.spawn(f"base-add-{name}", [
                "-m", "kcfed.server.cli", "base", "add", name, str(model.resolve()),
                "--registry", str(Path(registry).resolve()), "--task", name])
            if add.wait(120) != 0:
                raise LaunchError(f"base add {name} failed:\n{add.output()[-2000:]}")
    finally:
        fed.stop()
    return out
