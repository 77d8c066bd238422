"""One Flower app's round time under Flower's deployment, Flower's gRPC path and kcfed, in one run.

    python bench/flower_app.py                                   # N = 2, 8; the 2.5 MB CNN
    python bench/flower_app.py --clients 2,8 --sizes cnn,big --rounds 10 --json out.json
    python bench/flower_app.py --clients 2 --sizes tiny --rounds 2   # smoke

The app, in this module and unmodified in every arm: ``client_fn`` returns a Flower
``NumPyClient`` (``client_app`` is ``ClientApp(client_fn=client_fn)``) whose model is the paper's
CNN (``cnn``, 2.5 MB), the same with a 2560-wide hidden layer (``big``, 22 MB) or a 16-wide one
(``tiny``, 0.4 MB), chosen by its node config ``hidden``. Its ``fit`` returns the parameters it
receives plus a constant per array drawn from a generator seeded by ``partition-id`` (one pass
over the model, no training: the bench measures the framework), with ``10 + partition-id``
examples. The server side is Flower's ``FedAvg`` (``fraction_evaluate=0``) with a time stamp
after each ``aggregate_fit`` (``TimedFedAvg``, built by ``timed_fedavg``; ``server_app`` is
``ServerApp(server_fn=server_fn)`` around it). Arms, per model size and N, one after the other
in an order that rotates from one (size, N) to the next:

- ``flwr-deploy``: Flower's deployment: ``flower-superlink --insecure``, N
  ``flower-supernode --insecure --node-config "hidden=H partition-id=i"``, and the app submitted
  by ``flwr run`` as a Flower App Bundle whose components are ``server_app`` and ``client_app``
  (the SuperLink runs the ServerApp, each SuperNode a ClientApp process per message);
- ``flwr-grpc``: Flower's legacy gRPC path: ``flwr.server.start_server`` with ``TimedFedAvg`` and
  N ``flwr.client.start_client`` processes, each with ``client_fn``'s client;
- ``kcfed-flwr``: ``kcfed-server --strategy flwr:bench.flower_app:timed_fedavg`` (Flower's
  ``FedAvg`` run by kcfed's engine) and N ``kcfed-client --app bench.flower_app:client_fn``;
- ``kcfed-native``: the same clients with kcfed's own streaming FedAvg
  (``--strategy bench.flower_app:TimedNativeFedAvg``, ``evaluate_every=0``).

Every server starts from the same seeded parameters, so the global model after R rounds is
known: each row holds ``final_sum``, the sum of its final parameters, and ``final_rel_err``, its
distance from :func:`expected_final_sum` relative to the model's total change. Per arm: the
median period between round completions after a warm-up round, as stamped inside the server, and
its ratio to ``kcfed-flwr`` of the same size and N, measured in the same run. Every process
listens on 127.0.0.1 on a free port, every wait is bounded and every process (with what it
spawned) is stopped by its PID. The Flower arms use this interpreter's flwr and its
``flower-superlink``, ``flower-supernode`` and ``flwr``; an arm that cannot run says why in its
row (``failed``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
from flwr.client import Client, ClientApp, NumPyClient
from flwr.common import (
    Context,
    FitRes,
    Parameters,
    RecordDict,
    Scalar,
    ndarrays_to_parameters,
    parameters_to_ndarrays,
)
from flwr.server import ServerApp, ServerAppComponents, ServerConfig
from flwr.server.client_proxy import ClientProxy
from flwr.server.strategy import FedAvg as FlwrFedAvg

from bench.common import (
    ArmFailedError,
    cnn_arrays,
    exit_on_sigterm,
    failed_rows,
    fit_round,
    flwr_fit_round,
    machine,
    mark_failed,
    median,
    periods,
    require_rounds,
    save_json,
)
from bench.round_overhead import (
    _APP_PYPROJECT,
    _free_port,
    _Procs,
    _wait_port,
    start_flwr_deployment,
)
from kcfed.server.strategy import FedAvg as KcfedFedAvg
from kcfed.server.strategy.base import ClientRes, Failure, Metrics

SIZES = {"tiny": 16, "cnn": 256, "big": 2560}
"""Model sizes by name: the fc1 width of the CNN (``cnn``: the paper's, 2.5 MB; ``big``: 22 MB;
``tiny``: 0.4 MB, for smoke runs)."""

SYSTEMS = ("flwr-deploy", "flwr-grpc", "kcfed-flwr", "kcfed-native")
BASELINE = "kcfed-flwr"
BIN = Path(sys.executable).parent

__all__ = [
    "SIZES",
    "SYSTEMS",
    "BenchClient",
    "TimedFedAvg",
    "TimedNativeFedAvg",
    "client_app",
    "client_fn",
    "expected_final_sum",
    "final_rel_err",
    "main",
    "server_app",
    "server_fn",
    "timed_fedavg",
]


# -- the Flower app ----------------------------------------------------------------------------
class BenchClient(NumPyClient):
    """A model of the CNN's shapes; ``fit`` adds a seeded constant to each array."""

    def __init__(self, hidden: int, partition_id: int) -> None:
        self.hidden, self.partition_id = hidden, partition_id

    def get_parameters(self, config: dict[str, Scalar]) -> list[np.ndarray]:
        return list(cnn_arrays(self.hidden).values())

    def fit(self, parameters: list[np.ndarray], config: dict[str, Scalar]
            ) -> tuple[list[np.ndarray], int, dict[str, Scalar]]:
        rng = np.random.default_rng(1000 + self.partition_id)
        shift = rng.normal(0.0, 1e-3, len(parameters)).astype(np.float32)
        return [p + s for p, s in zip(parameters, shift, strict=True)], 10 + self.partition_id, {}

    def evaluate(self, parameters: list[np.ndarray], config: dict[str, Scalar]
                 ) -> tuple[float, int, dict[str, Scalar]]:
        return 0.0, 10 + self.partition_id, {}


def client_fn(context: Context) -> Client:
    """The app's ``client_fn``: node config ``hidden`` (default 256) and ``partition-id``."""
    cfg = context.node_config
    return BenchClient(int(cfg.get("hidden", 256)), int(cfg.get("partition-id", 0))).to_client()


client_app = ClientApp(client_fn=client_fn)


def _param_sum(arrays: Sequence[np.ndarray]) -> float:
    return float(sum(np.sum(a, dtype=np.float64) for a in arrays))


def _stamp(out: str, server_round: int, rounds: int, rec: dict[str, Any],
           final: Sequence[np.ndarray] | None) -> None:
    line = {"round": server_round, "time": time.time(), **rec}
    if server_round >= rounds and final is not None:  # after the stamp: outside every period
        line["final_sum"] = _param_sum(final)
    with open(out, "a") as f:
        f.write(json.dumps(line) + "\n")


class TimedFedAvg(FlwrFedAvg):
    """Flower's ``FedAvg``, appending one JSON line per round to ``out`` after aggregating."""

    def __init__(self, out: str, rounds: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.out, self.rounds = out, rounds

    def aggregate_fit(
        self, server_round: int, results: list[tuple[ClientProxy, FitRes]],
        failures: list[tuple[ClientProxy, FitRes] | BaseException],
    ) -> tuple[Parameters | None, dict[str, Scalar]]:
        agg = super().aggregate_fit(server_round, results, failures)
        rec = flwr_fit_round(results, failures)
        final = None
        if server_round >= self.rounds and agg[0] is not None:  # decoded in the last round only
            final = parameters_to_ndarrays(agg[0])
        _stamp(self.out, server_round, self.rounds, rec, final)
        return agg


def timed_fedavg(out: str, clients: int = 2, hidden: int = 256, rounds: int = 1) -> TimedFedAvg:
    """The app's strategy: ``TimedFedAvg`` over ``clients`` clients, no federated evaluation,
    starting from the seeded CNN of width ``hidden``."""
    init = ndarrays_to_parameters(list(cnn_arrays(int(hidden)).values()))
    return TimedFedAvg(str(out), int(rounds), fraction_fit=1.0, fraction_evaluate=0.0,
                       min_fit_clients=int(clients), min_available_clients=int(clients),
                       initial_parameters=init)


def server_fn(context: Context) -> ServerAppComponents:
    """The app's ``server_fn``: run config ``out``, ``clients``, ``hidden``, ``rounds``."""
    cfg = context.run_config
    rounds = int(cfg["rounds"])
    strategy = timed_fedavg(str(cfg["out"]), int(cfg["clients"]), int(cfg["hidden"]), rounds)
    return ServerAppComponents(strategy=strategy,
                               config=ServerConfig(num_rounds=rounds, round_timeout=600))


server_app = ServerApp(server_fn=server_fn)


class TimedNativeFedAvg(KcfedFedAvg):
    """kcfed's own FedAvg from the same seeded parameters, stamping each round as
    :class:`TimedFedAvg` does."""

    def __init__(self, out: str, clients: int = 2, hidden: int = 256, rounds: int = 1,
                 **kwargs: Any) -> None:
        init = {f"{i:04d}": a for i, a in enumerate(cnn_arrays(int(hidden)).values())}
        kwargs.setdefault("evaluate_every", 0)
        super().__init__(initial_parameters=init, min_fit_clients=int(clients), **kwargs)
        self.out, self.rounds = str(out), int(rounds)

    def aggregate_fit(self, server_round: int, results: Sequence[ClientRes],
                      failures: Sequence[Failure]) -> Metrics:
        metrics = super().aggregate_fit(server_round, results, failures)
        reasons: dict[str, int] = {}
        for f in failures:
            reasons[f.reason or "failed"] = reasons.get(f.reason or "failed", 0) + 1
        rec = fit_round(len(results), reasons, [r.num_examples for r in results])
        params = self.parameters
        final = [params[k] for k in sorted(params)] if params is not None else None
        _stamp(self.out, server_round, self.rounds, rec, final)
        return metrics


# -- the arms ----------------------------------------------------------------------------------
def _read(out: Path) -> list[dict[str, Any]]:
    if not out.exists():
        return []
    return [json.loads(x) for x in out.read_text().splitlines() if x.strip()]


def _watch(out: Path, total: int, procs: _Procs, key: Any, key_name: str,
           stall: float) -> list[dict[str, Any]]:
    """Wait until ``out`` holds ``total`` rounds; fail if ``key`` exits first or no round
    completes for ``stall`` seconds."""
    last, seen = time.monotonic(), 0
    while True:
        recs = _read(out)
        if len(recs) >= total:
            return recs
        if len(recs) > seen:
            last, seen = time.monotonic(), len(recs)
        if key.poll() is not None:
            raise ArmFailedError(f"{key_name} exited with {key.returncode} after {seen} rounds:"
                                 f" {procs.log(key_name)[-1500:]}")
        if time.monotonic() - last > stall:
            raise ArmFailedError(f"no round completed for {stall:g} s after {seen} rounds:"
                                 f" {procs.log(key_name)[-1500:]}")
        time.sleep(0.1)


def _stall(n: int, hidden: int) -> float:
    return 120 + 10 * n * (1 + hidden // 256)


def run_kcfed(n: int, hidden: int, total: int, work: Path, native: bool,
              server_args: Sequence[str] = ()) -> list[dict[str, Any]]:
    """kcfed: ``kcfed-server`` with Flower's FedAvg (or kcfed's, ``native``), ``n`` clients;
    ``server_args`` are added to the server's command line."""
    port, out = _free_port(), work / "rounds.jsonl"
    spec = "bench.flower_app:TimedNativeFedAvg" if native else "flwr:bench.flower_app:timed_fedavg"
    args = [f"out={out}", f"clients={n}", f"hidden={hidden}", f"rounds={total}"]
    procs = _Procs(work)
    try:
        server = procs.start("kcfed-server", [
            sys.executable, "-m", "kcfed.server.cli", "--strategy", spec,
            *(x for a in args for x in ("--strategy-arg", a)),
            "--rounds", str(total), "--min-clients", str(n), "--listen", f"tcp/127.0.0.1:{port}",
            "--round-timeout", "600", "--join-timeout", "300", "--no-progress",
            "--log-level", "WARNING", *server_args,
        ])  # fmt: skip
        for i in range(n):
            procs.start(f"kcfed-client-{i}", [
                sys.executable, "-m", "kcfed.client.cli", "--app", "bench.flower_app:client_fn",
                "--app-arg", f"hidden={hidden}", "--app-arg", f"partition-id={i}",
                "--id", f"fl{i}", "--connect", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING",
            ])  # fmt: skip
        return _watch(out, total, procs, server, "kcfed-server", _stall(n, hidden))
    finally:
        procs.stop()


def run_flwr_grpc(n: int, hidden: int, total: int, work: Path) -> list[dict[str, Any]]:
    """Flower's legacy gRPC path: ``start_server`` and ``n`` ``start_client`` processes."""
    port, out = _free_port(), work / "rounds.jsonl"
    me = str(Path(__file__).resolve())
    procs = _Procs(work)
    try:
        server = procs.start("flwr-grpc-server", [
            sys.executable, me, "--role", "grpc-server", "--port", str(port), "--n", str(n),
            "--hidden", str(hidden), "--total", str(total), "--out", str(out),
        ])  # fmt: skip
        _wait_port(port, 120, server)  # start_client gives up if nothing listens yet
        for i in range(n):
            procs.start(f"flwr-grpc-client-{i}", [
                sys.executable, me, "--role", "grpc-client", "--port", str(port),
                "--hidden", str(hidden), "--n", str(i),
            ])  # fmt: skip
        return _watch(out, total, procs, server, "flwr-grpc-server", _stall(n, hidden))
    finally:
        procs.stop()


def _grpc_server(args: argparse.Namespace) -> None:
    from flwr.server import start_server

    strategy = timed_fedavg(args.out, args.n, args.hidden, args.total)
    start_server(server_address=f"127.0.0.1:{args.port}", strategy=strategy,
                 config=ServerConfig(num_rounds=args.total, round_timeout=600),
                 grpc_max_message_length=1 << 30)


def _grpc_client(args: argparse.Namespace) -> None:
    from flwr.client import start_client

    ctx = Context(run_id=0, node_id=args.n + 1, state=RecordDict(), run_config={},
                  node_config={"hidden": args.hidden, "partition-id": args.n})
    start_client(server_address=f"127.0.0.1:{args.port}", client=client_fn(ctx), insecure=True,
                 grpc_max_message_length=1 << 30)


_FAB_PYPROJECT = _APP_PYPROJECT.replace("echoapp", "fbapp")
"""The echo app's bundle layout (the same run config keys), with this app's package."""

_FAB_MODULE = """\
from {1} import {0}

app = {0}  # flwr checks the bundle's source for an assignment to the component's name
"""


def flwr_deploy_problem() -> str | None:
    """Why Flower's deployment cannot run from this interpreter (``None`` when it can)."""
    missing = [b for b in ("flower-superlink", "flower-supernode", "flwr")
               if not (BIN / b).exists()]
    return f"{', '.join(missing)} not in {BIN}" if missing else None


def run_flwr_deploy(n: int, hidden: int, total: int, work: Path,
                    module: str = "bench.flower_app", server: str = "server_app",
                    client: str = "client_app", config: dict[str, int | float] | None = None,
                    ) -> list[dict[str, Any]]:
    """Flower's deployment: a SuperLink, ``n`` SuperNodes and ``flwr run`` of this app (or of
    ``module``'s ``server`` and ``client`` apps, with the run config's ``config`` added)."""
    why = flwr_deploy_problem()
    if why is not None:
        raise ArmFailedError(why)
    app, out = work / "app", work / "rounds.jsonl"
    extra = config or {}
    (app / "fbapp").mkdir(parents=True)
    (app / "pyproject.toml").write_text(
        _FAB_PYPROJECT + "".join(f"{k} = {v!r}\n" for k, v in extra.items()))
    (app / "fbapp" / "__init__.py").write_text("")
    (app / "fbapp" / "server_app.py").write_text(_FAB_MODULE.format(server, module))
    (app / "fbapp" / "client_app.py").write_text(_FAB_MODULE.format(client, module))
    procs = _Procs(work)
    try:
        env = start_flwr_deployment(procs, BIN, n, work / "flwr-home",
                                    [f"hidden={hidden} partition-id={i}" for i in range(n)])
        link = procs.procs[0]  # the SuperLink, which runs the ServerApp
        cfg = " ".join([f'clients={n} hidden={hidden} rounds={total} out="{out}"',
                        *(f"{k}={v!r}" for k, v in extra.items())])
        # without --stream, flwr run submits the run and exits (--stream's log stream can end,
        # with 0, while the run goes on); the SuperLink then runs the ServerApp
        run = procs.start("flwr-run", [str(BIN / "flwr"), "run", str(app), "bench",
                                       "--run-config", cfg], env=env, cwd=app)
        try:
            rc = run.wait(timeout=300)
        except subprocess.TimeoutExpired as exc:
            raise ArmFailedError(f"flwr run did not submit within 300 s: {procs.log('flwr-run')}"
                                 ) from exc
        if rc != 0:
            raise ArmFailedError(f"flwr run exited with {rc}: {procs.log('flwr-run')[-1500:]}")
        try:
            recs = _watch(out, total, procs, link, "flwr-superlink", 3 * _stall(n, hidden))
            recs[-1]["clientapps_stopped"] = _clientapps_stopped(work, n)
            return recs
        except ArmFailedError as exc:
            raise ArmFailedError(f"{exc} | superlink: {procs.log('flwr-superlink')[-800:]}"
                                 ) from exc
    finally:
        procs.stop()


def _clientapps_stopped(work: Path, n: int) -> int:
    """How many ClientApp processes logged ``Task stopped.`` (signalled to stop; in this
    bench's runs after ``Runtime task-token authentication failed``), from the SuperNodes' logs."""
    logs = (work / f"flwr-supernode-{i}.log" for i in range(n))
    return sum(p.read_text(errors="replace").count("Task stopped.") for p in logs if p.exists())


# -- the driver --------------------------------------------------------------------------------
def _run(system: str, n: int, hidden: int, total: int, work: Path) -> list[dict[str, Any]]:
    if system == "flwr-deploy":
        return run_flwr_deploy(n, hidden, total, work)
    if system == "flwr-grpc":
        return run_flwr_grpc(n, hidden, total, work)
    return run_kcfed(n, hidden, total, work, native=system == "kcfed-native")


def _model_mb(hidden: int) -> float:
    return round(sum(a.nbytes for a in cnn_arrays(hidden).values()) / 1e6, 2)


def expected_final_sum(hidden: int, n: int, total: int,
                       weights: Sequence[float] | None = None) -> float:
    """The sum of the global parameters after ``total`` FedAvg rounds of ``n`` clients of this
    app: each array moves by the examples-weighted mean of the clients' constants each round
    (or the ``weights``-weighted one)."""
    arrays = list(cnn_arrays(hidden).values())
    w = np.array([10 + i for i in range(n)] if weights is None else weights, dtype=np.float64)
    shifts = np.array([np.random.default_rng(1000 + i).normal(0.0, 1e-3, len(arrays))
                       .astype(np.float32) for i in range(n)], dtype=np.float64)
    mean = w @ shifts / w.sum()
    return _param_sum(arrays) + float(total * sum(m * a.size for m, a in zip(mean, arrays,
                                                                             strict=True)))


def final_rel_err(row: dict[str, Any], hidden: int) -> float | None:
    """How far a row's final model is from :func:`expected_final_sum` (relative to its total
    change), or ``None`` for a row without one."""
    if row.get("final_sum") is None or "periods" not in row:
        return None
    total = len(row["periods"]) + 2
    start = _param_sum(list(cnn_arrays(hidden).values()))
    want = expected_final_sum(hidden, int(row["clients"]), total)
    return abs(row["final_sum"] - want) / (abs(want - start) or 1.0)


def _ratios(rows: list[dict[str, Any]]) -> None:
    base = next((r for r in rows if r["system"] == BASELINE and "median_s" in r), None)
    for r in rows:
        if base is not None and "median_s" in r:
            r["x_kcfed"] = r["median_s"] / base["median_s"]


def arm_parser(doc: str, clients: str, rounds: int, systems: Sequence[str],
               deploy: str = "flwr-deploy") -> argparse.ArgumentParser:
    """The options of a benchmark of ``systems`` over model sizes and N (``deploy``: the arms
    that ``--deploy-rounds`` times), and its child processes' hidden ones."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--clients", default=clients, help="comma-separated N")
    ap.add_argument("--sizes", default="cnn", help=f"comma-separated, of {', '.join(SIZES)}")
    ap.add_argument("--rounds", type=int, default=rounds,
                    help="timed round periods (after warm-up)")
    ap.add_argument("--deploy-rounds", type=int, help=f"timed periods of {deploy} (--rounds)")
    ap.add_argument("--systems", default=",".join(systems))
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--keep", help="keep every arm's logs in this folder")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--hidden", type=int, default=256, help=argparse.SUPPRESS)
    ap.add_argument("--total", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    return ap


def chosen(ap: argparse.ArgumentParser, args: argparse.Namespace, known: Sequence[str]
           ) -> tuple[list[str], list[str]]:
    """``--systems`` and ``--sizes`` as lists; an unknown name is the parser's error."""
    systems = [s for s in args.systems.split(",") if s]
    sizes = [s for s in args.sizes.split(",") if s]
    bad = sorted(set(systems) - set(known)) + sorted(set(sizes) - set(SIZES))
    if bad:
        ap.error(f"unknown {', '.join(bad)}; systems: {', '.join(known)}; sizes:"
                 f" {', '.join(SIZES)}")
    return systems, sizes


def new_result(script: str, argv: list[str] | None) -> dict[str, Any]:
    """A benchmark's result before its rows: the machine, the load, the command, flwr's
    version."""
    return {"machine": machine(), "loadavg_start": list(os.getloadavg()),
            "command": " ".join([f"python {script}", *(sys.argv[1:] if argv is None else argv)]),
            "flwr": _flwr_version(), "rows": []}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "loadavg_start", "rows": [...], ...}``."""
    ap = arm_parser(__doc__, "2,8", 10, SYSTEMS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        {"grpc-server": _grpc_server, "grpc-client": _grpc_client}[args.role](args)
        return {}
    exit_on_sigterm()
    systems, sizes = chosen(ap, args, SYSTEMS)
    result = new_result("bench/flower_app.py", argv)
    print(f"# {result['machine']}; flwr {result['flwr']}", flush=True)
    print(f"{'size':<5}{'N':>4}  {'system':<13}{'rounds':>7}{'median s':>10}{'min s':>9}"
          f"{'x kcfed':>9}", flush=True)
    with work_root(args.keep, "kcfed-flowerapp-") as root:
        for size, hidden, n, order in groups(sizes, args.clients, systems):
            rows = [_arm(system, size, n, hidden, args, root) for system in order]
            for r in rows:
                r["final_rel_err"] = final_rel_err(r, hidden)
            end_group(result, rows, systems, _ratios, _line, args.json)
    return save_json(result, args.json)


def groups(sizes: Sequence[str], clients: str, systems: Sequence[str]
           ) -> Iterator[tuple[str, int, int, list[str]]]:
    """Each model size (its name and fc1 width) and N of a benchmark, with its arms in an
    order that rotates from one to the next."""
    turn = 0
    for size in sizes:
        for n in (int(x) for x in clients.split(",")):
            k = turn % len(systems)
            yield size, SIZES[size], n, [*systems[k:], *systems[:k]]
            turn += 1


@contextmanager
def work_root(keep: str | None, prefix: str) -> Iterator[Path]:
    """The arms' folder: ``keep``, or a temporary one removed afterwards."""
    root = Path(keep) if keep else Path(tempfile.mkdtemp(prefix=prefix))
    try:
        yield root
    finally:
        if not keep:
            shutil.rmtree(root, ignore_errors=True)


def end_group(result: dict[str, Any], rows: list[dict[str, Any]], systems: Sequence[str],
              ratios: Callable[[list[dict[str, Any]]], None],
              line: Callable[[dict[str, Any]], str], path: str | None) -> None:
    """One group's rows in the order of ``systems``, with their ``ratios``, printed (``line``),
    added to ``result`` and saved to ``path``."""
    rows.sort(key=lambda r: list(systems).index(r["system"]))
    ratios(rows)
    for r in rows:
        print(line(r), flush=True)
    result["rows"] += rows
    save_json(result, path)


Runner = Callable[[str, int, int, int, Path], list[dict[str, Any]]]
"""An arm's runner: ``(system, n, hidden, total rounds, work folder)`` to its round records."""


def _arm(system: str, size: str, n: int, hidden: int, args: argparse.Namespace,
         root: Path, run: Runner | None = None) -> dict[str, Any]:
    """One arm's row (``run``: :func:`_run` by default); its failure is the row's ``failed``."""
    timed = args.deploy_rounds if system == "flwr-deploy" and args.deploy_rounds else args.rounds
    total = timed + 2  # a warm-up round, then `timed` periods between completions
    work = root / f"{size}-{n}-{system}"
    work.mkdir(parents=True)
    t0 = time.monotonic()
    row: dict[str, Any] = {"size": size, "mbytes": _model_mb(hidden), "clients": n,
                           "system": system}
    try:
        recs = (run or _run)(system, n, hidden, total, work)
        require_rounds(recs, n, trains=False, expected=total)
        ps = periods([r["time"] for r in recs])
        row.update(periods=[round(p, 5) for p in ps], median_s=median(ps), min_s=min(ps),
                   final_sum=recs[-1].get("final_sum"))
        if "clientapps_stopped" in recs[-1]:
            row["clientapps_stopped"] = recs[-1]["clientapps_stopped"]
        failed = None
    except ArmFailedError as exc:
        failed = str(exc)
    except Exception as exc:  # one failing arm must not lose the others
        failed = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = round(time.monotonic() - t0, 1)
    return mark_failed(row, failed[:3000] if failed else None)


def _flwr_version() -> str:
    import flwr

    return str(flwr.__version__)


def _line(r: dict[str, Any]) -> str:
    head = f"{r['size']:<5}{r['clients']:>4}  {r['system']:<13}"
    if "failed" in r:
        return f"{head}  FAILED: {r['failed'][:600]}"
    x = r.get("x_kcfed", math.nan)
    return (f"{head}{len(r['periods']):>7}{r['median_s']:>10.4f}{r['min_s']:>9.4f}"
            f"{x:>9.2f}")


if __name__ == "__main__":
    sys.exit(1 if failed_rows(main()) else 0)
