"""A federation across slow links: factories behind site routers on shaped uplinks; s/round, bytes.

    python bench/wan.py                      # 16 clients on 4 sites, 100 and 10 Mbit/s uplinks
    python bench/wan.py --sites 2x2 --rates 10 --sizes cnn --rounds 2 --systems kcfed   # smoke
    python bench/wan.py --setup-flwr         # create or complete bench/.venv-flwr first

Every node runs in its own Linux network namespace (:mod:`kcfed.launch.netns`, root needed):
the server and a hub router on an unshaped link, ``--sites`` site routers each on an uplink of
``--rates`` Mbit/s (``tc tbf``, both directions), and the factories behind each site on
unshaped links. Each client returns what it receives plus a small seeded change (its delta is not
zero, so a compressed delta costs what a real one would). Arms:

- ``kcfed``: ``kcfed-server`` (FedAvg, no federated evaluation) reached through the hub router,
  ``kcfed-client --app bench.echo_app:make_client`` through its site router;
- ``kcfed-<codec>``: the same with ``kcfed-server --compress <codec>`` (``--codecs``), when this
  kcfed has update compression;
- ``flwr-grpc``: Flower's ``start_server``/``start_client`` (FedAvg, ``fraction_evaluate=0``) in
  ``bench/.venv-flwr``, the clients connecting straight to the server over the same links (the
  namespaces routed as one IP network, :meth:`~kcfed.launch.netns.Net.route`).

Per arm: the median period between round completions after a warm-up round (measured inside
the server), the bytes each site's uplink carried per round in each direction (its interface
counters), and the physical floor: the busiest uplink direction's bytes ÷ its rate. Results print
as a table and, with ``--json``, as one JSON document. An arm with a failed round prints
``FAILED: <reason>``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import (
    ArmFailedError,
    cnn_arrays,
    exit_on_sigterm,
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

ROOT = Path(__file__).resolve().parent.parent
SIZES = {"cnn": 256, "big": 2560}
FLWR_PORT = 9092


def _model_bytes(hidden: int) -> int:
    return sum(a.nbytes for a in cnn_arrays(hidden).values())


def _topology(sites: tuple[int, ...], rate: float) -> Any:
    from kcfed.launch.netns import Topology

    return Topology(sites=sites, uplink_mbit=rate)


def _uplink_bytes(net: Any) -> dict[str, tuple[int, int]]:
    return {s: net.counters(s) for s in net.sites}


def _per_round(before: dict[str, tuple[int, int]], after: dict[str, tuple[int, int]],
               rounds: int) -> dict[str, dict[str, float]]:
    """Per site: bytes up (site -> hub) and down per round, between two counter readings."""
    return {s: {"up": (after[s][0] - before[s][0]) / rounds,
                "down": (after[s][1] - before[s][1]) / rounds} for s in before}


def _wait_file(path: Path, procs: list[Any], timeout: float) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        for p in procs:
            if not p.alive() and p.popen.returncode != 0:
                raise ArmFailedError(f"{p.name} exited {p.popen.returncode}: "
                                     f"{p.output()[-400:]}")
        if time.monotonic() > end:
            raise ArmFailedError(f"{path.name} not written within {timeout:g} s")
        time.sleep(0.2)


def run_kcfed(net: Any, hidden: int, rounds: int, codec: str | None) -> dict[str, Any]:
    """One kcfed arm on ``net``: periods and per-round uplink bytes over the timed rounds."""
    state = net.workdir / f"state-{hidden}-{codec or 'none'}"
    extra = ["--no-progress", "--log-level", "WARNING", "--strategy-arg", "evaluate_every=0"]
    if codec is not None:
        extra += ["--compress", codec]
    server = net.start_server(rounds=rounds + 1, min_clients=len(net.factories), state=state,
                              round_timeout=1800, join_timeout=300, extra=extra,
                              name=f"server-{hidden}-{codec or 'none'}")
    clients = [net.start_factory(f, app="bench.echo_app:make_client",
                                 extra=["--app-arg", f"hidden={hidden}", "--app-arg",
                                        f"seed={i}", "--app-arg", "jitter=0.001",
                                        "--log-level", "WARNING"],
                                 name=f"{f}-{hidden}-{codec or 'none'}")
               for i, f in enumerate(net.factories)]
    metrics = state / "metrics.jsonl"
    try:
        # the counters start once the warm-up round is recorded
        deadline = time.monotonic() + 3600
        while True:
            recs = [json.loads(x) for x in metrics.read_text().splitlines()] \
                if metrics.exists() else []
            if any(r.get("event") == "round" for r in recs):
                break
            if not server.alive():
                raise ArmFailedError(f"server exited: {server.output()[-400:]}")
            if time.monotonic() > deadline:
                raise ArmFailedError("no round within an hour")
            time.sleep(0.2)
        before = _uplink_bytes(net)
        server.wait(3600)
        after = _uplink_bytes(net)
    finally:
        for p in (*clients, server):
            p.stop()
    if server.popen.returncode != 0:
        raise ArmFailedError(f"server exited {server.popen.returncode}: {server.output()[-400:]}")
    recs = [json.loads(x) for x in metrics.read_text().splitlines()]
    rounds_rec = [r for r in recs if r.get("event") == "round"]
    require_rounds([kcfed_round(r) for r in rounds_rec], len(net.factories), trains=False,
                   expected=rounds + 1)
    return {"periods": periods([r["time"] for r in rounds_rec], skip=0),
            "bytes": _per_round(before, after, rounds)}


def _flwr_server(args: argparse.Namespace) -> None:
    import flwr as fl

    stamps: list[float] = []
    rounds: list[dict[str, Any]] = []
    out = Path(args.out)

    class TimedFedAvg(fl.server.strategy.FedAvg):
        def aggregate_fit(self, server_round, results, failures):  # type: ignore[no-untyped-def]
            agg = super().aggregate_fit(server_round, results, failures)
            stamps.append(time.time())
            rounds.append(flwr_fit_round(results, failures))
            if len(stamps) == 1:
                out.with_suffix(".warm").write_text("")
            return agg

    init = fl.common.ndarrays_to_parameters(list(cnn_arrays(args.hidden).values()))
    strategy = TimedFedAvg(fraction_fit=1.0, fraction_evaluate=0.0, min_fit_clients=args.n,
                           min_available_clients=args.n, initial_parameters=init)
    fl.server.start_server(server_address=f"{args.host}:{FLWR_PORT}",
                           config=fl.server.ServerConfig(num_rounds=args.rounds,
                                                         round_timeout=1800),
                           strategy=strategy, grpc_max_message_length=1 << 30)
    out.write_text(json.dumps({"stamps": stamps, "rounds": rounds}))


def _flwr_client(args: argparse.Namespace) -> None:
    import flwr as fl
    import numpy as np

    rng = np.random.default_rng(args.n)

    class Echo(fl.client.NumPyClient):
        def get_parameters(self, config):
            return list(cnn_arrays(args.hidden).values())

        def fit(self, parameters, config):
            return [p + rng.normal(0, 1e-3, p.shape).astype(p.dtype) for p in parameters], 10, {}

        def evaluate(self, parameters, config):  # type: ignore[no-untyped-def]
            return 0.0, 10, {}

    for _ in range(600):  # the server may not listen yet
        try:
            fl.client.start_client(server_address=f"{args.host}:{FLWR_PORT}",
                                   client=Echo().to_client(), insecure=True,
                                   grpc_max_message_length=1 << 30)
            return
        except Exception:  # gRPC's "unavailable" before the server is up
            time.sleep(0.5)


def run_flwr(net: Any, py: str, hidden: int, rounds: int) -> dict[str, Any]:
    """Flower's gRPC arm on ``net`` (routed): periods and per-round uplink bytes."""
    from kcfed.launch import Federation

    host = net.links["server"].lower_addr
    out = net.workdir / f"flwr-{hidden}.json"
    common = ["--hidden", str(hidden), "--host", host]
    fed = Federation(net.workdir, env={"PYTHONPATH": str(ROOT)}, python=py)
    server = fed.spawn(f"flwr-server-{hidden}", [
        __file__, "--role", "flwr-server", "--n", str(len(net.factories)),
        "--rounds", str(rounds + 1), "--out", str(out), *common],
        wrap=["ip", "netns", "exec", net.ns("server")])
    clients = [fed.spawn(f"flwr-{f}-{hidden}", [
        __file__, "--role", "flwr-client", "--n", str(i), *common],
        wrap=["ip", "netns", "exec", net.ns(f)]) for i, f in enumerate(net.factories)]
    try:
        _wait_file(out.with_suffix(".warm"), [server], 3600)
        before = _uplink_bytes(net)
        _wait_file(out, [server], 3600)
        after = _uplink_bytes(net)
    finally:
        for p in (*clients, server):
            p.stop()
    rec = json.loads(out.read_text())
    require_rounds(rec["rounds"], len(net.factories), trains=False, expected=rounds + 1)
    return {"periods": periods(rec["stamps"], skip=0), "bytes": _per_round(before, after, rounds)}


def _has_compress() -> bool:
    out = subprocess.run([sys.executable, "-m", "kcfed.server.cli", "--help"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    return "--compress" in out.stdout


def _row(system: str, size: str, rate: float, sites: tuple[int, ...], result: dict[str, Any]
         ) -> dict[str, Any]:
    per = result["bytes"]
    busiest = max(max(v["up"], v["down"]) for v in per.values())
    return {"system": system, "size": size, "mbytes": round(_model_bytes(SIZES[size]) / 1e6, 2),
            "uplink_mbit": rate, "sites": list(sites), "clients": sum(sites),
            "periods": [round(p, 4) for p in result["periods"]],
            "median_s": median(result["periods"]),
            "uplink_mb_per_round": {s: {k: round(v / 1e6, 3) for k, v in d.items()}
                                    for s, d in per.items()},
            "floor_s": busiest * 8 / (rate * 1e6)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sites", default="4x4", help="SITESxFACTORIES, e.g. 4x4")
    ap.add_argument("--rates", default="100,10", help="uplink rates, Mbit/s")
    ap.add_argument("--sizes", default="cnn,big", help="cnn (2.5 MB), big (22 MB)")
    ap.add_argument("--rounds", type=int, default=2, help="timed round periods (after a warm-up)")
    ap.add_argument("--systems", default="kcfed,flwr-grpc")
    ap.add_argument("--codecs", default="fp16,int8", help="kcfed --compress arms")
    ap.add_argument("--zenoh", action="append", default=[], metavar="KEY=JSON",
                    help="a zenoh config key for every kcfed session, e.g."
                    " transport/link/tx/queue/congestion_control/block/wait_before_close=60000000")
    ap.add_argument("--setup-flwr", action="store_true", help="create bench/.venv-flwr if missing")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--hidden", type=int, default=256, help=argparse.SUPPRESS)
    ap.add_argument("--host", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        {"flwr-server": _flwr_server, "flwr-client": _flwr_client}[args.role](args)
        return {}
    exit_on_sigterm()
    from kcfed.launch.netns import Net, unavailable

    why = unavailable()
    if why is not None:
        sys.exit(f"error: {why}")
    n_sites, _, per_site = args.sites.partition("x")
    sites = (int(per_site),) * int(n_sites)
    systems = args.systems.split(",")
    codecs = [c for c in args.codecs.split(",") if c] if _has_compress() else []
    py = flwr_python(setup=args.setup_flwr) if "flwr-grpc" in systems else None
    overrides = {k: json.loads(v) for k, _, v in (z.partition("=") for z in args.zenoh)}
    rows: list[dict[str, Any]] = []
    work = Path(tempfile.mkdtemp(prefix="kcfed-wan-"))
    env = {"PYTHONPATH": str(ROOT)}
    for rate in [float(r) for r in args.rates.split(",")]:
        with Net(work / f"r{rate:g}", _topology(sites, rate), env=env, zenoh=overrides) as net:
            net.route()
            net.start_routers()
            for size in args.sizes.split(","):
                hidden = SIZES[size]
                arms: list[tuple[str, Any]] = []
                if "kcfed" in systems:
                    arms.append(("kcfed", lambda h=hidden: run_kcfed(net, h, args.rounds, None)))
                    arms += [(f"kcfed-{c}", lambda h=hidden, c=c: run_kcfed(net, h, args.rounds, c))
                             for c in codecs]
                if py is not None:
                    arms.append(("flwr-grpc", lambda h=hidden: run_flwr(net, py, h, args.rounds)))
                for system, run in arms:
                    try:
                        row = _row(system, size, rate, sites, run())
                    except ArmFailedError as exc:
                        row = mark_failed({"system": system, "size": size, "uplink_mbit": rate,
                                           "clients": sum(sites)}, str(exc))
                    rows.append(row)
                    print(_line(row), flush=True)
    result = {"machine": machine(), "command": " ".join(["python bench/wan.py", *(argv or
              sys.argv[1:])]), "rows": rows}
    save_json(result, args.json)
    if any("failed" in r for r in rows):
        sys.exit(1)
    return result


def _line(r: dict[str, Any]) -> str:
    head = (f"{r['size']:4} {r['uplink_mbit']:>5g} Mbit/s {r.get('clients', '?'):>3}"
            f" {r['system']:12}")
    if "failed" in r:
        return f"{head} FAILED: {r['failed']}"
    up = max(v["up"] for v in r["uplink_mb_per_round"].values())
    down = max(v["down"] for v in r["uplink_mb_per_round"].values())
    return (f"{head} {r['median_s']:8.2f} s/round  floor {r['floor_s']:7.2f} s  "
            f"({r['median_s'] / r['floor_s']:.2f}x)  busiest uplink {up:.1f} MB up,"
            f" {down:.1f} MB down per round")


if __name__ == "__main__":
    main()
