"""Training: the default client's throughput, and a 16-client training round against sequential
work in one process and Flower's simulation engine, in the same run.

    python bench/train.py --setup-flwr                     # everything (sets up Flower's venv)
    python bench/train.py --clients 2 --rounds 1 --runs-per-state 4 --train-runs 2 \
        --systems seq,kcfed,flwr-sim-2 --setup-flwr            # smoke

Data: one synthetic factory folder per client (:func:`kcfed.data.write_synthetic_factory`, 13 runs
per state, 10 train runs per state kept, 10 augmented images per run: 400 training images and
120 test images per client). Each client is the default
:class:`~kcfed.client.fault.FaultDiagnosisClient` (the paper's CNN, Adam, batch 32, one thread);
one round is one ``fit`` per client: one local epoch plus the client's own evaluations (received
model, train and test accuracy) and its A_max bookkeeping, the same call in every system:

- ``throughput``: images/s of one local epoch (``train_epochs``) and of a whole ``fit``;
- ``seq``: the 16 fits one after the other in one plain process (the work; ideal on C cores is
  this divided by C); ``seq-tuned``: the same with kcfed's malloc setting
  (:func:`kcfed.malloc.tune`, which the kcfed arms run with); the ideal is the faster of the two;
- ``seq-2``: the same work split between two such (tuned) processes that run at once, each doing
  half the clients' fits with no framework at all: what two cores give when nothing is shared
  (the hardware's own scaling, the floor of any federation here);
- ``kcfed``: ``run_server`` (FedAvg, no federated evaluation) and the 16 clients of one
  ``kcfed-client --data f1 ... --data f16`` (one process per client, forked from one warm parent
  that imported torch once: ``kcfed.client.fleet``), on loopback over zenoh; as shipped, the
  fleet's children take turns on the cores (``--slots``, default one per core);
  it starts cold (no client state, no image cache: the fleet builds the caches while it warms
  up); ``kcfed-warm``: the same fleet restarted, each client's image cache already there
  (``kcfed.data.cache``) and no kept model;
  ``kcfed-all``: the same fleet with ``--slots 0``, every client training at once;
  ``kcfed-mp``: ``--slots 0`` with the server's ``max_parallel`` = the cores instead (the server
  makes the clients take turns); ``kcfed-cli``: 16 plain ``kcfed-client --data`` processes (each
  imports torch itself, every one training at once);
- ``flwr-sim`` / ``flwr-sim-2``: Flower's simulation engine (Ray, ``run_simulation``) with the same
  client wrapped in a Flower ``ClientApp``: default resources (2 CPUs per client: one actor here)
  and 1 CPU per client (two actors), in ``bench/.venv-flwr`` (``--setup-flwr`` creates it:
  torch, kcfed from this checkout, Flower; :func:`bench.common.flwr_python`).

Reported: s/round (median period between round completions after the first round), the ratio to
the ideal, the time from launch until every client is connected (and until the first round is
done), and the peak PSS of all processes of the system (sampled every 2 s). An arm in which a
fit failed, a client did not reply, or a client reported no examples or no training loss is
reported as ``FAILED: <reason>`` instead (:func:`bench.common.judge_rounds`), and the script
exits 1.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import (
    ReadyLog,
    child_env,
    cnn_arrays,
    exit_on_sigterm,
    failed_rows,
    fit_round,
    flwr_python,
    flwr_round,
    judge_rounds,
    kcfed_round,
    machine,
    mark_failed,
    median,
    periods,
    pss_mb,
    save_json,
)
from bench.round_overhead import _free_port, _Procs, _wait

SYSTEMS = (
    "throughput", "seq", "seq-tuned", "seq-2", "kcfed", "kcfed-warm", "kcfed-all", "kcfed-mp",
    "kcfed-cli",
    "flwr-sim", "flwr-sim-2",
)
RUNS_PER_STATE = 13
TRAIN_RUNS = 10

__all__ = ["main", "make_factories"]


def make_factories(root: Path, n: int, runs_per_state: int = RUNS_PER_STATE) -> list[Path]:
    """``n`` synthetic factory folders under ``root`` (seeded by index)."""
    from kcfed.data import write_synthetic_factory

    out = []
    for i in range(n):
        folder = root / f"factory{i:02d}"
        if not (folder / "manifest.json").exists():
            write_synthetic_factory(folder, runs_per_state=runs_per_state, seed=100 + i)
        out.append(folder)
    return out


def _client(folder: Path, state: Path, train_runs: int) -> Any:
    from kcfed.client.fault import FaultDiagnosisClient

    return FaultDiagnosisClient(folder, train_runs=train_runs, state_dir=state, num_threads=1)


# -- roles ----------------------------------------------------------------------------------
def _role_throughput(args: argparse.Namespace) -> None:
    import torch

    from kcfed.nn import FaultCNN, train_epochs

    c = _client(Path(args.folders[0]), Path(args.out).parent / "tp-state", args.train_runs)
    ds = c.dataset
    model = FaultCNN()
    train_epochs(model, ds.x_train, ds.y_train, epochs=1, lr=1e-3, batch_size=32, seed=99)  # warm
    epoch = []
    for rep in range(args.repeats):
        t0 = time.perf_counter()
        train_epochs(model, ds.x_train, ds.y_train, epochs=1, lr=1e-3, batch_size=32, seed=rep)
        epoch.append(time.perf_counter() - t0)
    params = c.get_parameters({})
    c.fit(params, {"local_epochs": 1, "server_round": 99})  # warm-up
    fit, rounds = [], []
    for rep in range(args.repeats):
        t0 = time.perf_counter()
        _, k, m = c.fit(params, {"local_epochs": 1, "server_round": rep + 1})
        fit.append(time.perf_counter() - t0)
        rounds.append(fit_round(1, examples=[k], losses=[m.get("train_loss")]))
    n = len(ds.y_train)
    Path(args.out).write_text(json.dumps({
        "images": n, "threads": torch.get_num_threads(), "epoch_s": median(epoch),
        "fit_s": median(fit), "images_per_s": n / median(epoch),
        "fit_images_per_s": n / median(fit), "rounds": rounds,
    }))


def _role_seq(args: argparse.Namespace) -> None:
    if args.tune:  # the malloc setting kcfed's server and clients run with (kcfed.malloc)
        from kcfed import malloc

        malloc.tune()
    t0 = time.perf_counter()
    root = Path(args.out).parent
    clients = [_client(Path(f), root / f"seq-state-{i}", args.train_runs)
               for i, f in enumerate(args.folders)]
    load = time.perf_counter() - t0
    params = {k: v.copy() for k, v in cnn_arrays(256).items()}
    stamps = [time.perf_counter()]
    rounds = []
    for r in range(args.rounds + 1):  # the first round warms up, as in the federations
        fits = [c.fit(params, {"local_epochs": 1, "server_round": r + 1}) for c in clients]
        stamps.append(time.perf_counter())
        rounds.append(fit_round(len(fits), examples=[k for _, k, _ in fits],
                                losses=[m.get("train_loss") for _, _, m in fits]))
    Path(args.out).write_text(json.dumps({"load_s": load, "stamps": stamps, "rounds": rounds}))


def _role_server(args: argparse.Namespace) -> None:
    from kcfed.server.app import run_server
    from kcfed.server.strategy import FedAvg

    ready = ReadyLog(args.n).attach()
    stamps: list[float] = []
    rounds: list[dict[str, Any]] = []

    def on_record(rec: dict[str, Any]) -> None:
        if rec.get("event") == "round":
            stamps.append(time.monotonic())
            rounds.append(kcfed_round(rec))

    strategy = FedAvg(initial_parameters=cnn_arrays(256), evaluate_every=0)
    run_server(strategy, num_rounds=args.rounds, min_clients=args.n, round_timeout=900,
               join_timeout=600, listen=[f"tcp/127.0.0.1:{args.port}"], mode="router",
               on_record=on_record, max_parallel=args.max_parallel or None)
    Path(args.out).write_text(json.dumps({"ready": ready.value, "stamps": stamps,
                                          "rounds": rounds}))


# -- Flower simulation (runs in bench/.venv-flwr) ---------------------------------------------
_FLWR_CLIENTS: dict[int, Any] = {}


def _role_flwr_sim(args: argparse.Namespace) -> None:
    import numpy as np
    from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict
    from flwr.clientapp import ClientApp
    from flwr.serverapp import Grid, ServerApp
    from flwr.serverapp.strategy import FedAvg
    from flwr.simulation import run_simulation

    folders, train_runs = list(args.folders), args.train_runs
    state_root = str(Path(args.out).parent / "flwr-state")
    stamps: list[float] = []
    names = list(cnn_arrays(256))

    rounds: list[dict[str, Any]] = []

    class TimedFedAvg(FedAvg):
        def aggregate_train(self, server_round, replies):  # type: ignore[no-untyped-def]
            replies = list(replies)
            res = super().aggregate_train(server_round, replies)
            stamps.append(time.monotonic())
            rounds.append(flwr_round(replies))
            return res

    client_app = ClientApp()

    @client_app.train()
    def train(msg: Message, context: Context) -> Message:
        pid = int(context.node_config["partition-id"])
        if pid not in _FLWR_CLIENTS:  # data loaded once per actor, as a kcfed client does
            _FLWR_CLIENTS[pid] = _client(Path(folders[pid]), Path(state_root) / str(pid),
                                         train_runs)
        c = _FLWR_CLIENTS[pid]
        arrays = msg.content["arrays"].to_numpy_ndarrays()
        params = {k: np.asarray(a, dtype=np.float32) for k, a in zip(names, arrays, strict=True)}
        new, n, m = c.fit(params, {"local_epochs": 1, "server_round": 1})
        content = RecordDict({"arrays": ArrayRecord([new[k] for k in names]),
                              "metrics": MetricRecord({"num-examples": n,
                                                       "train_loss": m["train_loss"]})})
        return Message(content=content, reply_to=msg)

    server_app = ServerApp()

    @server_app.main()
    def main(grid: Grid, context: Context) -> None:
        strategy = TimedFedAvg(fraction_train=1.0, fraction_evaluate=0.0,
                               min_train_nodes=len(folders), min_available_nodes=len(folders))
        init = ArrayRecord(list(cnn_arrays(256).values()))
        strategy.start(grid=grid, initial_arrays=init, num_rounds=args.rounds)

    backend = {"client_resources": {"num_cpus": args.cpus_per_client, "num_gpus": 0.0}}
    run_simulation(server_app=server_app, client_app=client_app,
                   num_supernodes=len(folders), backend_config=backend)
    Path(args.out).write_text(json.dumps({"stamps": stamps, "rounds": rounds}))


# -- driver ---------------------------------------------------------------------------------------
class _PssSampler:
    """Peak of the summed PSS of some processes and all their descendants.

    Every 2 s: reading ``smaps_rollup`` walks each process's page tables, and at 0.25 s it took
    about 13 % of the two cores' time from a 17-process federation (``perf``), so it
    slowed the systems with many processes more than the others. The peak is a plateau reached
    in the first round (every client holds its data, model and optimiser from then on).
    """

    def __init__(self, procs: _Procs, interval: float = 2.0) -> None:
        self.procs, self.interval, self.peak = procs, interval, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            pids: set[int] = set()
            for p in list(self.procs.procs):
                try:
                    root = psutil.Process(p.pid)
                    pids.add(root.pid)
                    pids.update(c.pid for c in root.children(recursive=True))
                except psutil.Error:
                    continue
            self.peak = max(self.peak, pss_mb(sorted(pids)))
            self._stop.wait(self.interval)

    def __enter__(self) -> _PssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _run_system(system: str, args: argparse.Namespace, folders: list[Path], work: Path,
                flwr_py: str | None) -> dict[str, Any]:
    out = work / "out.json"
    def args_for(some: list[Path], to: Path) -> list[str]:
        return ["--folders", *map(str, some), "--train-runs", str(args.train_runs),
                "--out", str(to)]

    def seq_argv(some: list[Path], to: Path, tune: bool) -> list[str]:
        return [sys.executable, __file__, "--role", "seq", "--rounds", str(args.rounds),
                *(["--tune"] if tune else []), *args_for(some, to)]

    common = args_for(folders, out)
    procs = _Procs(work)
    t0 = time.monotonic()
    row: dict[str, Any] = {"system": system, "clients": len(folders)}
    failed: str | None = None
    with _PssSampler(procs) as pss:
        try:
            if system == "throughput":
                p = procs.start(system, [sys.executable, __file__, "--role", "throughput",
                                         "--repeats", str(args.repeats), *common])
                _wait(p, 900, procs, system)
                rec = json.loads(out.read_text())
                failed = judge_rounds(rec.pop("rounds"), 1, expected=args.repeats)
                row.update(rec)
            elif system in ("seq", "seq-tuned"):
                p = procs.start(system, seq_argv(folders, out, system == "seq-tuned"))
                _wait(p, 3600, procs, system)
                rec = json.loads(out.read_text())
                failed = judge_rounds(rec["rounds"], len(folders), expected=args.rounds + 1)
                row["load_s"] = rec["load_s"]
                row["periods"] = periods(rec["stamps"], skip=1)
            elif system == "seq-2":
                halves = [folders[: len(folders) // 2], folders[len(folders) // 2:]]
                ps = [procs.start(f"{system}-{k}", seq_argv(half, work / f"out-{k}.json", True))
                      for k, half in enumerate(halves)]
                for k, p in enumerate(ps):
                    _wait(p, 3600, procs, f"{system}-{k}")
                recs = [json.loads((work / f"out-{k}.json").read_text()) for k in range(2)]
                failed = next((f"half {k}: {why}" for k, (rec, half) in enumerate(
                    zip(recs, halves, strict=True)) if (why := judge_rounds(
                        rec["rounds"], len(half), expected=args.rounds + 1))), None)
                each = [periods(rec["stamps"], skip=1) for rec in recs]
                row["periods"] = [max(a, b) for a, b in zip(*each, strict=True)]
            elif system.startswith("kcfed"):
                for f in folders:  # no kept model from an earlier system's run
                    shutil.rmtree(f / "kcfed-client", ignore_errors=True)
                if system == "kcfed-warm":  # a restart: the clients' image caches are there
                    from kcfed.data.cache import prepare_cache

                    for f in folders:
                        prepare_cache(f, train_runs=args.train_runs)
                    t0 = time.monotonic()
                port = _free_port()
                mp = (os.cpu_count() or 1) if system == "kcfed-mp" else 0
                server = procs.start("server", [
                    sys.executable, __file__, "--role", "server", "--port", str(port),
                    "--n", str(len(folders)), "--rounds", str(args.rounds + 1),
                    "--max-parallel", str(mp), *common])
                row["max_parallel"] = mp or None
                if system != "kcfed-cli":
                    fleet = [sys.executable, "-m", "kcfed.client.cli", "--train-runs",
                             str(args.train_runs), "--connect", f"tcp/127.0.0.1:{port}",
                             "--log-level", "WARNING"]
                    if system in ("kcfed-all", "kcfed-mp"):  # all at once (or as the server says)
                        fleet += ["--slots", "0"]
                    for i, f in enumerate(folders):
                        fleet += ["--data", str(f), "--id", f"trainer{i:02d}"]
                    procs.start("fleet", fleet)
                else:
                    for i, f in enumerate(folders):
                        procs.start(f"client-{i}", [
                            sys.executable, "-m", "kcfed.client.cli", "--data", str(f),
                            "--train-runs", str(args.train_runs), "--id", f"trainer{i:02d}",
                            "--connect", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"])
                _wait(server, 3600, procs, "server")
                rec = json.loads(out.read_text())
                failed = judge_rounds(rec["rounds"], len(folders), expected=args.rounds + 1)
                row["ready_s"] = rec["ready"] - t0 if rec["ready"] else None
                row["first_round_done_s"] = rec["stamps"][0] - t0
                row["periods"] = periods(rec["stamps"], skip=0)
            else:
                assert flwr_py is not None
                cpus = 2 if system == "flwr-sim" else 1
                p = procs.start(system, [
                    flwr_py, __file__, "--role", "flwr-sim", "--rounds", str(args.rounds + 1),
                    "--cpus-per-client", str(cpus), *common], env=child_env(RAY_DEDUP_LOGS="0"))
                _wait(p, 3600, procs, system)
                rec = json.loads(out.read_text())
                failed = judge_rounds(rec["rounds"], len(folders), expected=args.rounds + 1)
                row["first_round_done_s"] = rec["stamps"][0] - t0
                row["periods"] = periods(rec["stamps"], skip=0)
        finally:
            procs.stop()
    row["peak_pss_mb"] = pss.peak
    row["wall_s"] = time.monotonic() - t0
    if "periods" in row:
        row["s_per_round"] = median(row["periods"])
    return mark_failed(row, failed)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "rows"}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3, help="timed rounds (after the first)")
    ap.add_argument("--repeats", type=int, default=3, help="throughput repeats")
    ap.add_argument("--train-runs", type=int, default=TRAIN_RUNS, help="train runs per state")
    ap.add_argument("--runs-per-state", type=int, default=RUNS_PER_STATE)
    ap.add_argument("--systems", default=",".join(SYSTEMS))
    ap.add_argument("--setup-flwr", action="store_true")
    ap.add_argument("--data", help="where the factory folders go (default: a temporary folder)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--folders", nargs="*", default=[], help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--cpus-per-client", type=float, default=2.0, help=argparse.SUPPRESS)
    ap.add_argument("--max-parallel", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--tune", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    roles = {"throughput": _role_throughput, "seq": _role_seq, "server": _role_server,
             "flwr-sim": _role_flwr_sim}
    if args.role:
        roles[args.role](args)
        return {}
    exit_on_sigterm()
    systems = [s for s in args.systems.split(",") if s]
    flwr_py = flwr_python(args.setup_flwr) if any(s.startswith("flwr") for s in systems) else None
    if flwr_py is None:
        skipped = [s for s in systems if s.startswith("flwr")]
        if skipped:
            print(f"flwr not available: skipping {skipped}", file=sys.stderr)
        systems = [s for s in systems if not s.startswith("flwr")]
    result: dict[str, Any] = {"machine": machine(), "cores": os.cpu_count(), "rows": []}
    print(f"# {result['machine']}")
    with tempfile.TemporaryDirectory(prefix="kcfed-train-") as tmp:
        root = Path(args.data) if args.data else Path(tmp) / "factories"
        folders = make_factories(root, args.clients, args.runs_per_state)
        seq = None
        print(f"{'system':<12}{'s/round':>9}{'x ideal':>9}{'ready s':>9}{'1st round s':>12}"
              f"{'peak PSS MB':>12}  notes")
        for system in systems:
            work = Path(tmp) / system
            work.mkdir()
            try:
                row = _run_system(system, args, folders, work, flwr_py)
            except Exception as exc:
                row = {"system": system, "failed": f"{type(exc).__name__}: {exc}"[:3000]}
            if system in ("seq", "seq-tuned") and "s_per_round" in row:  # the faster one
                seq = min(seq or row["s_per_round"], row["s_per_round"])
            if seq and "s_per_round" in row:
                row["ideal_s"] = seq / (os.cpu_count() or 1)
                row["x_ideal"] = row["s_per_round"] / row["ideal_s"]
            result["rows"].append(row)
            if row.get("failed"):
                print(f"{system:<12}  FAILED: {row['failed'][:600]}", flush=True)
                continue
            note = ""
            if system == "throughput":
                note = (f"{row['images_per_s']:.0f} images/s one epoch,"
                        f" {row['fit_images_per_s']:.0f} images/s whole fit"
                        f" ({row['images']} images, {row['threads']} thread)")
            print(f"{system:<12}{row.get('s_per_round', float('nan')):>9.2f}"
                  f"{row.get('x_ideal', float('nan')):>9.2f}"
                  f"{row.get('ready_s') or float('nan'):>9.2f}"
                  f"{row.get('first_round_done_s', float('nan')):>12.2f}"
                  f"{row.get('peak_pss_mb', float('nan')):>12.0f}  {note[:300]}", flush=True)
    if seq:  # rows printed before the faster sequential arm was known: the final ideal
        for row in result["rows"]:
            if "s_per_round" in row:
                row["ideal_s"] = seq / (os.cpu_count() or 1)
                row["x_ideal"] = row["s_per_round"] / row["ideal_s"]
    return save_json(result, args.json)


if __name__ == "__main__":
    sys.exit(1 if failed_rows(main()) else 0)
