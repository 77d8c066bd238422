"""Round overhead: a server and N echo clients as separate processes on loopback, s/round.

    python bench/round_overhead.py                       # kcfed, raw TCP, Flower gRPC + deployment
    python bench/round_overhead.py --clients 2 --sizes cnn --rounds 3 --systems kcfed,tcp  # smoke
    python bench/round_overhead.py --setup-flwr          # create or complete bench/.venv-flwr first

Every client returns the parameters it receives without training (``bench/echo_app.py`` for
kcfed, the same for Flower), so a round is one model down to each client and one back, plus the
framework's own work (encode, decode, validation, aggregation). Model sizes: ``cnn`` (the
paper's CNN, 633,924 float32 parameters, 2.5 MB) and ``big`` (fc1 2560 wide, 22 MB). The figure
is the median period between consecutive round completions after a warm-up round, as measured
inside each server:

- ``kcfed``: ``kcfed.server.app.run_server`` (FedAvg, no federated evaluation, no state folder)
  in one process, each client ``kcfed-client --app bench.echo_app:make_client`` in its own;
- ``tcp``: the physical floor: the same bytes to and from N processes over raw TCP sockets;
- ``flwr-grpc``: Flower's long-lived gRPC path (``start_server`` / ``start_client``, FedAvg,
  ``fraction_evaluate=0``), in ``bench/.venv-flwr``;
- ``flwr-deploy``: a Flower deployment (``flower-superlink``, ``flower-supernode`` per client,
  ``flwr run`` of a generated Flower App using the Message API FedAvg), ``cnn`` size only by
  default (it takes seconds per round).

Results print as a table and, with ``--json``, as one JSON document. An arm with a failed fit
or a missing reply in any round prints ``FAILED: <reason>`` instead of a time (and the script
exits 1).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import (
    HIDDEN,
    ArmFailedError,
    child_env,
    cnn_arrays,
    cnn_shapes,
    exit_on_sigterm,
    failed_rows,
    fit_round,
    flwr_fit_round,
    flwr_python,
    kcfed_round,
    machine,
    mark_failed,
    median,
    periods,
    require_rounds,
    save_json,
)

SYSTEMS = ("kcfed", "tcp", "flwr-grpc", "flwr-deploy")

__all__ = ["echo_client_argv", "main", "run_kcfed", "run_tcp", "start_flwr_deployment"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _model_bytes(hidden: int) -> int:
    return sum(a.nbytes for a in cnn_arrays(hidden).values())


class _Procs:
    """Child processes, each logging to a file; stopped by PID (SIGTERM, then SIGKILL)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None,
              cwd: Path | None = None) -> subprocess.Popen[bytes]:
        log = open(self.workdir / f"{name}.log", "ab")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=env or child_env(), cwd=cwd or self.workdir)
        log.close()
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        path = self.workdir / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def stop(self) -> None:
        """Stop every started process and whatever they started (Flower's detached helpers)."""
        import psutil

        kids: list[psutil.Process] = []
        for p in self.procs:
            try:
                kids += psutil.Process(p.pid).children(recursive=True)
            except psutil.Error:
                pass
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        for k in kids:
            try:
                k.terminate()
            except psutil.Error:
                pass
        _, alive = psutil.wait_procs(kids, timeout=5)
        for k in alive:
            try:
                k.kill()
            except psutil.Error:
                pass


def _wait_port(port: int, timeout: float, proc: subprocess.Popen[bytes] | None = None) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:``port`` (bounded)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the process meant to listen on {port} exited ({proc.returncode})")
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


def _wait(p: subprocess.Popen[bytes], timeout: float, procs: _Procs, name: str) -> None:
    try:
        rc = p.wait(timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"{name} still running after {timeout:g} s:\n{procs.log(name)}") from exc
    if rc != 0:
        raise RuntimeError(f"{name} exited with {rc}:\n{procs.log(name)}")


# -- kcfed ------------------------------------------------------------------------------------
def echo_client_argv(i: int, hidden: int, port: int) -> list[str]:
    """The command of echo client ``i`` (``bench.echo_app``) for a kcfed server on ``port``."""
    return [sys.executable, "-m", "kcfed.client.cli", "--app", "bench.echo_app:make_client",
            "--app-arg", f"hidden={hidden}", "--id", f"echo{i}",
            "--connect", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"]


def _kcfed_server(args: argparse.Namespace) -> None:
    from kcfed.server.app import run_server
    from kcfed.server.strategy import FedAvg

    stamps: list[float] = []
    rounds: list[dict[str, Any]] = []

    def on_record(rec: dict[str, Any]) -> None:
        if rec.get("event") == "round":
            stamps.append(time.perf_counter())
            rounds.append(kcfed_round(rec))

    strategy = FedAvg(initial_parameters=cnn_arrays(args.hidden), evaluate_every=0)
    run_server(strategy, num_rounds=args.rounds, min_clients=args.n, round_timeout=300,
               join_timeout=120, listen=[f"tcp/127.0.0.1:{args.port}"], mode="router",
               on_record=on_record, zenoh_overrides=json.loads(args.zenoh or "{}"))
    Path(args.out).write_text(json.dumps({"stamps": stamps, "rounds": rounds}))


def run_kcfed(n: int, hidden: int, rounds: int, workdir: Path,
              zenoh: dict[str, Any] | None = None) -> list[float]:
    """Round periods (s) of a kcfed federation of ``n`` echo clients (:class:`ArmFailedError` if a
    round had failures or missing replies)."""
    port, out = _free_port(), workdir / f"kcfed-{n}-{hidden}.json"
    procs = _Procs(workdir)
    try:
        server = procs.start("kcfed-server", [
            sys.executable, __file__, "--role", "kcfed-server", "--port", str(port),
            "--n", str(n), "--hidden", str(hidden), "--rounds", str(rounds + 2),
            "--out", str(out), "--zenoh", json.dumps(zenoh or {}),
        ])  # fmt: skip
        for i in range(n):
            procs.start(f"kcfed-client-{i}", echo_client_argv(i, hidden, port))
        _wait(server, 600, procs, "kcfed-server")
    finally:
        procs.stop()
    rec = json.loads(out.read_text())
    require_rounds(rec["rounds"], n, trains=False, expected=rounds + 2)
    return periods(rec["stamps"])


# -- raw TCP floor ----------------------------------------------------------------------------
def _recv_exact(conn: socket.socket, buf: memoryview) -> None:
    got = 0
    while got < len(buf):
        k = conn.recv_into(buf[got:])
        if not k:
            raise ConnectionError("peer closed")
        got += k


def _tcp_client(args: argparse.Namespace) -> None:
    buf = memoryview(bytearray(args.nbytes))
    with socket.create_connection(("127.0.0.1", args.port)) as conn:
        for _ in range(args.rounds):
            _recv_exact(conn, buf)
            conn.sendall(buf)


def run_tcp(n: int, nbytes: int, rounds: int, workdir: Path) -> list[float]:
    """Round periods of the same bytes sent to ``n`` processes and back over raw TCP."""
    procs = _Procs(workdir)
    with socket.socket() as ls:
        ls.bind(("127.0.0.1", 0))
        ls.listen(n)
        port = ls.getsockname()[1]
        try:
            for i in range(n):
                procs.start(f"tcp-client-{i}", [
                    sys.executable, __file__, "--role", "tcp-client", "--port", str(port),
                    "--nbytes", str(nbytes), "--rounds", str(rounds + 1),
                ])  # fmt: skip
            conns = [ls.accept()[0] for _ in range(n)]
            payload = memoryview(bytearray(os.urandom(1024)) * (nbytes // 1024 + 1))[:nbytes]
            bufs = [memoryview(bytearray(nbytes)) for _ in range(n)]

            def exchange(i: int) -> None:
                conns[i].sendall(payload)
                _recv_exact(conns[i], bufs[i])

            stamps = []
            with ThreadPoolExecutor(n) as pool:
                for _ in range(rounds + 1):
                    list(pool.map(exchange, range(n)))
                    stamps.append(time.perf_counter())
            for c in conns:
                c.close()
        finally:
            procs.stop()
    return periods([0.0, *stamps], skip=1)


# -- Flower: the long-lived gRPC path -----------------------------------------------------------
def _flwr_grpc_server(args: argparse.Namespace) -> None:
    import flwr as fl

    stamps: list[float] = []
    rounds: list[dict[str, Any]] = []

    class TimedFedAvg(fl.server.strategy.FedAvg):
        def aggregate_fit(self, server_round, results, failures):  # type: ignore[no-untyped-def]
            out = super().aggregate_fit(server_round, results, failures)
            stamps.append(time.perf_counter())
            rounds.append(flwr_fit_round(results, failures))
            return out

    init = fl.common.ndarrays_to_parameters(list(cnn_arrays(args.hidden).values()))
    strategy = TimedFedAvg(fraction_fit=1.0, fraction_evaluate=0.0, min_fit_clients=args.n,
                           min_available_clients=args.n, initial_parameters=init)
    fl.server.start_server(server_address=f"127.0.0.1:{args.port}",
                           config=fl.server.ServerConfig(num_rounds=args.rounds),
                           strategy=strategy)
    Path(args.out).write_text(json.dumps({"stamps": stamps, "rounds": rounds}))


def _flwr_grpc_client(args: argparse.Namespace) -> None:
    import flwr as fl

    class Echo(fl.client.NumPyClient):
        def get_parameters(self, config):  # type: ignore[no-untyped-def]
            return list(cnn_arrays(args.hidden).values())

        def fit(self, parameters, config):  # type: ignore[no-untyped-def]
            return parameters, 10, {}

        def evaluate(self, parameters, config):  # type: ignore[no-untyped-def]
            return 0.0, 10, {}

    fl.client.start_client(server_address=f"127.0.0.1:{args.port}", client=Echo().to_client(),
                           insecure=True)


def run_flwr_grpc(py: str, n: int, hidden: int, rounds: int, workdir: Path) -> list[float]:
    """Round periods of Flower's ``start_server``/``start_client`` with ``n`` echo clients."""
    port, out = _free_port(), workdir / f"flwr-grpc-{n}-{hidden}.json"
    procs = _Procs(workdir)
    try:
        server = procs.start("flwr-grpc-server", [
            py, __file__, "--role", "flwr-grpc-server", "--port", str(port), "--n", str(n),
            "--hidden", str(hidden), "--rounds", str(rounds + 2), "--out", str(out),
        ])  # fmt: skip
        _wait_port(port, 120, server)  # start_client gives up if nothing listens yet
        for i in range(n):
            procs.start(f"flwr-grpc-client-{i}", [
                py, __file__, "--role", "flwr-grpc-client", "--port", str(port),
                "--hidden", str(hidden),
            ])  # fmt: skip
        _wait(server, 1200, procs, "flwr-grpc-server")
    finally:
        procs.stop()
    rec = json.loads(out.read_text())
    require_rounds(rec["rounds"], n, trains=False, expected=rounds + 2)
    return periods(rec["stamps"])


# -- Flower: a deployment (SuperLink, SuperNodes, flwr run) -----------------------------------
_APP_PYPROJECT = """\
[build-system]
requires = ["hatchling"]
build-backend = "hatchling.build"

[project]
name = "echoapp"
version = "1.0.0"
dependencies = []

[tool.hatch.build.targets.wheel]
packages = ["."]

[tool.flwr.app]
publisher = "kcfedbench"

[tool.flwr.app.components]
serverapp = "echoapp.server_app:app"
clientapp = "echoapp.client_app:app"

[tool.flwr.app.config]
clients = 2
hidden = 256
rounds = 3
out = ""
"""

_APP_SERVER = """\
import json
import time

import numpy as np
from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

SHAPES = {shapes}

app = ServerApp()


class TimedFedAvg(FedAvg):
    def __init__(self, out, **kw):
        super().__init__(**kw)
        self.out = out

    def aggregate_train(self, server_round, replies):
        replies = list(replies)
        res = super().aggregate_train(server_round, replies)
        errors = [str(m.error.reason).strip().splitlines()[-1][:200] if str(m.error.reason).strip()
                  else "error" for m in replies if m.has_error()]
        examples = [int(m.content["metrics"]["num-examples"]) for m in replies
                    if not m.has_error()]
        line = {{"time": time.time(), "errors": errors, "examples": examples}}
        with open(self.out, "a") as f:
            f.write(json.dumps(line) + "\\n")
        return res


@app.main()
def main(grid: Grid, context: Context) -> None:
    cfg = context.run_config
    n, hidden = int(cfg["clients"]), int(cfg["hidden"])
    shapes = {{k: tuple(hidden if d == 256 else d for d in s) for k, s in SHAPES.items()}}
    rng = np.random.default_rng(0)
    arrays = [rng.standard_normal(s, dtype=np.float32) * 0.05 for s in shapes.values()]
    strategy = TimedFedAvg(str(cfg["out"]), fraction_train=1.0, fraction_evaluate=0.0,
                           min_train_nodes=n, min_available_nodes=n)
    strategy.start(grid=grid, initial_arrays=ArrayRecord(arrays), num_rounds=int(cfg["rounds"]))
"""

_APP_CLIENT = """\
from flwr.app import Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

app = ClientApp()


@app.train()
def train(msg: Message, context: Context) -> Message:
    content = RecordDict({"arrays": msg.content["arrays"],
                          "metrics": MetricRecord({"num-examples": 10})})
    return Message(content=content, reply_to=msg)
"""


def start_flwr_deployment(procs: _Procs, bindir: Path, n: int, home: Path,
                          node_configs: list[str] | None = None) -> dict[str, str]:
    """Start a SuperLink and ``n`` SuperNodes (``node_configs[i]``: SuperNode ``i``'s
    ``--node-config``) on 127.0.0.1; returns the environment for ``flwr run <app> bench``."""
    link = _free_port()
    home.mkdir(parents=True, exist_ok=True)
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "bench"\n\n[superlink.bench]\naddress = "127.0.0.1:{link}"\n'
        "insecure = true\n"
    )
    env = child_env(FLWR_HOME=str(home), PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}")
    # Flower 1.42: the SuperLink serves the Fleet, ServerAppIo and Control APIs on one port
    procs.start("flwr-superlink", [
        str(bindir / "flower-superlink"), "--insecure", "--host", "127.0.0.1",
        "--port", str(link), "--disable-runtime-dependency-installation",
    ], env=env)  # fmt: skip
    _wait_port(link, 120, procs.procs[-1])
    time.sleep(1.0)  # the port opens before the SuperLink's start-up has finished
    for i in range(n):
        extra = ["--node-config", node_configs[i]] if node_configs else []
        procs.start(f"flwr-supernode-{i}", [
            str(bindir / "flower-supernode"), "--insecure",
            "--superlink", f"127.0.0.1:{link}", "--host", "127.0.0.1",
            "--port", str(_free_port()), *extra,
        ], env=env)  # fmt: skip
    return env


def run_flwr_deploy(py: str, n: int, hidden: int, rounds: int, workdir: Path) -> list[float]:
    """Round periods of a Flower deployment: SuperLink, ``n`` SuperNodes, ``flwr run``."""
    bindir = Path(py).parent
    app = workdir / f"flwr-app-{n}-{hidden}"
    (app / "echoapp").mkdir(parents=True, exist_ok=True)
    (app / "pyproject.toml").write_text(_APP_PYPROJECT)
    (app / "echoapp" / "__init__.py").write_text("")
    (app / "echoapp" / "server_app.py").write_text(_APP_SERVER.format(shapes=cnn_shapes(256)))
    (app / "echoapp" / "client_app.py").write_text(_APP_CLIENT)
    out = workdir / f"flwr-deploy-{n}-{hidden}.txt"
    out.unlink(missing_ok=True)
    procs = _Procs(workdir)
    try:
        env = start_flwr_deployment(procs, bindir, n, workdir / f"flwr-home-{n}-{hidden}")
        cfg = f'clients={n} hidden={hidden} rounds={rounds + 2} out="{out}"'
        run = procs.start("flwr-run", [str(bindir / "flwr"), "run", str(app), "bench",
                                       "--run-config", cfg, "--stream"], env=env, cwd=app)
        stall = 180 + 15 * n  # no round completed for this long: the deployment is stuck
        last, seen = time.monotonic(), 0
        while True:
            lines = out.read_text().splitlines() if out.exists() else []
            if len(lines) >= rounds + 2:
                break
            if len(lines) > seen:
                last, seen = time.monotonic(), len(lines)
            exited = run.poll() is not None
            if exited or time.monotonic() - last > stall:
                why = f"flwr run exited with {run.returncode}" if exited else (
                    f"no round completed for {stall} s")
                raise RuntimeError(f"{why} after {seen} rounds:\n{procs.log('flwr-run')}\n"
                                   f"{procs.log('flwr-superlink')}")
            time.sleep(0.5)
    finally:
        procs.stop()
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    require_rounds([_deploy_round(r) for r in recs], n, trains=False, expected=rounds + 2)
    return periods([r["time"] for r in recs])


def _deploy_round(rec: dict[str, Any]) -> dict[str, Any]:
    return fit_round(len(rec["examples"]), dict(Counter(rec["errors"])), rec["examples"])


# -- driver ---------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "rows": [...]}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", default="2,8,16", help="comma-separated N")
    ap.add_argument("--sizes", default="cnn,big", help="cnn (2.5 MB), big (22 MB)")
    ap.add_argument("--rounds", type=int, default=10, help="timed round periods (after a warm-up)")
    ap.add_argument("--deploy-rounds", type=int, default=5, help="timed rounds, Flower deployment")
    ap.add_argument("--deploy-sizes", default="cnn")
    ap.add_argument("--systems", default=",".join(SYSTEMS))
    ap.add_argument("--setup-flwr", action="store_true", help="create bench/.venv-flwr if missing")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--shm", action="store_true", help="also kcfed with zenoh shared memory on")
    # internal roles (children)
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--hidden", type=int, default=256, help=argparse.SUPPRESS)
    ap.add_argument("--nbytes", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--zenoh", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    roles = {"kcfed-server": _kcfed_server, "tcp-client": _tcp_client,
             "flwr-grpc-server": _flwr_grpc_server, "flwr-grpc-client": _flwr_grpc_client}
    if args.role:
        roles[args.role](args)
        return {}
    exit_on_sigterm()
    systems = [s for s in args.systems.split(",") if s]
    unknown = set(systems) - set(SYSTEMS)
    if unknown:
        ap.error(f"unknown systems {sorted(unknown)}; choose from {SYSTEMS}")
    py = flwr_python(args.setup_flwr) if any(s.startswith("flwr") for s in systems) else None
    if py is None:
        dropped = [s for s in systems if s.startswith("flwr")]
        if dropped:
            print(f"flwr not available (bench/.venv-flwr; --setup-flwr): skipping {dropped}",
                  file=sys.stderr)
        systems = [s for s in systems if not s.startswith("flwr")]
    if args.shm and "kcfed" in systems:
        systems.insert(systems.index("kcfed") + 1, "kcfed-shm")
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    print(f"{'size':<5}{'N':>4}  {'system':<12}{'rounds':>7}{'median s':>10}{'min s':>9}")
    with tempfile.TemporaryDirectory(prefix="kcfed-bench-") as tmp:
        for size in [s for s in args.sizes.split(",") if s]:
            hidden = HIDDEN[size]
            nbytes = _model_bytes(hidden)
            for n in (int(x) for x in args.clients.split(",")):
                for system in systems:
                    if system == "flwr-deploy" and size not in args.deploy_sizes.split(","):
                        continue
                    work = Path(tmp) / f"{system}-{size}-{n}"
                    work.mkdir()
                    t0 = time.monotonic()
                    try:
                        ps = _run_one(system, py, n, hidden, nbytes, args, work)
                        failed = None
                    except ArmFailedError as exc:
                        ps, failed = [], str(exc)
                    except Exception as exc:  # one failing system must not lose the others
                        ps, failed = [], f"{type(exc).__name__}: {exc}"[:4000]
                    row = mark_failed({
                        "size": size, "mbytes": round(nbytes / 1e6, 2), "clients": n,
                        "system": system, "periods": [round(p, 5) for p in ps],
                        "median_s": median(ps), "min_s": min(ps) if ps else float("nan"),
                        "wall_s": round(time.monotonic() - t0, 1)}, failed)
                    result["rows"].append(row)
                    if failed:
                        print(f"{size:<5}{n:>4}  {system:<12}  FAILED: {failed[:600]}",
                              flush=True)
                        continue
                    print(f"{size:<5}{n:>4}  {system:<12}{len(ps):>7}{row['median_s']:>10.4f}"
                          f"{row['min_s']:>9.4f}", flush=True)
    return save_json(result, args.json)


def _run_one(system: str, py: str | None, n: int, hidden: int, nbytes: int,
             args: argparse.Namespace, work: Path) -> list[float]:
    if system == "kcfed":
        return run_kcfed(n, hidden, args.rounds, work)
    if system == "kcfed-shm":
        return run_kcfed(n, hidden, args.rounds, work, zenoh=SHM_CONFIG)
    if system == "tcp":
        return run_tcp(n, nbytes, args.rounds, work)
    assert py is not None
    if system == "flwr-grpc":
        return run_flwr_grpc(py, n, hidden, args.rounds, work)
    return run_flwr_deploy(py, n, hidden, args.deploy_rounds, work)


SHM_CONFIG: dict[str, Any] = {"transport/shared_memory/enabled": True}

if __name__ == "__main__":
    sys.exit(1 if failed_rows(main()) else 0)
