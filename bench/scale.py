"""A swarm: hundreds of light clients (many zenoh sessions per process) answering a round.

    python bench/scale.py                            # 2, 200 and 500 clients
    python bench/scale.py --clients 2,20 --hosts 2   # smoke

The server (``run_server``, FedAvg, no federated evaluation) runs in its own process; the clients
run in ``--hosts`` processes, each opening one zenoh session per client (client mode, connected
to the server) and serving it with :func:`kcfed.client.app.run_client` on its own thread. Every
client echoes a ``--size``-float32 model (default 100,000: 400 kB). Reported per swarm size:
the time from the server's start to the end of the first round (all joined), s/round (median of
``--rounds`` after the first), the server's peak RSS (``VmHWM``; it also counts the pages of the
clients' zenoh shared-memory pools that the server maps) and its peak private memory
(``RssAnon``, sampled every 20 ms) against the 2-client case: with streaming aggregation that
should grow by a few model sizes, not by one model per client. ``joined MB`` is the server's
``RssAnon`` when the last client has connected, before the first round: what the sessions
cost by themselves; ``after MB`` its ``RssAnon`` when the last round has ended (what stays, as
against the peak within a round). ``--max-inflight-mb`` is the server's budget of replies in
flight (default ``auto``; ``0``: none, every reply at once, no held replies).

``--router`` puts a zenoh router between them (``kcfed-router``, its own process, as in
``deploy/``): the server and every client connect to it, so the server has one session whatever
the number of clients, and the router holds the clients' sessions. The router's peak
``RssAnon`` (sampled every 50 ms by this script) is reported beside the server's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import (
    ArmFailedError,
    ReadyLog,
    exit_on_sigterm,
    failed_rows,
    kcfed_round,
    machine,
    median,
    periods,
    require_rounds,
    save_json,
)
from bench.round_overhead import _free_port, _Procs, _wait

__all__ = ["main", "run_swarm"]


def _server(args: argparse.Namespace) -> None:
    import numpy as np

    from kcfed.server.app import run_server
    from kcfed.server.engine import parse_inflight_mb
    from kcfed.server.strategy import FedAvg

    t0 = time.perf_counter()
    stamps: list[float] = []
    rss: list[float] = []

    held: list[int] = []
    anon_rounds: list[float] = []  # RssAnon as each round ends
    rounds: list[dict[str, Any]] = []

    heap = _HeapTrace() if args.trace_heap else None

    def on_record(rec: dict[str, Any]) -> None:
        if rec.get("event") == "round":
            stamps.append(time.perf_counter())
            rounds.append(kcfed_round(rec))
            rss.append(_self_hwm())
            held.append(int(rec.get("held_replies", 0)))
            anon_rounds.append(_self_anon())
            if heap is not None and len(stamps) == args.rounds + 1:
                heap.snap("end")

    init = {"w": np.zeros(args.size, np.float32)}
    before = _self_hwm()
    anon = _AnonPeak()

    def at_join() -> float:
        if heap is not None:
            heap.snap("joined")
        return _self_anon()

    joined = ReadyLog(args.n, at_join).attach()  # RssAnon once all clients are connected
    where: dict[str, Any] = (
        {"connect": [f"tcp/127.0.0.1:{args.port}"], "listen": [], "mode": "client"}
        if args.router else {"listen": [f"tcp/127.0.0.1:{args.port}"], "mode": "router"})
    run_server(FedAvg(initial_parameters=init, evaluate_every=0), num_rounds=args.rounds + 1,
               min_clients=args.n, round_timeout=600, join_timeout=args.join_timeout,
               on_record=on_record, **where,
               max_parallel=args.max_parallel or None, zenoh_overrides=json.loads(args.zenoh),
               max_inflight_bytes=parse_inflight_mb(args.max_inflight_mb))
    anon.stop()
    Path(args.out).write_text(json.dumps({
        "start": t0, "stamps": stamps, "hwm_mb": rss, "hwm_before_mb": before,
        "hwm_end_mb": _self_hwm(), "anon_peak_mb": anon.peak,
        "anon_joined_mb": joined.value, "held_replies": held, "anon_rounds_mb": anon_rounds,
        "heap": heap.report(args.trace_heap) if heap is not None else None,
        "rounds": rounds,
    }))


class _HeapTrace:
    """``tracemalloc`` snapshots of the server's Python heap (``--trace-heap``): at the start,
    when the swarm has joined and after the last round. The growth from start to end, by source
    line, splits the server's growth into Python objects and the rest (zenoh's native state;
    numpy's buffers count as Python, numpy reports them to tracemalloc)."""

    def __init__(self) -> None:
        import tracemalloc

        tracemalloc.start(1)
        self._tm = tracemalloc
        self.snaps: dict[str, Any] = {}
        self.traced: dict[str, float] = {}
        self.snap("start")

    def snap(self, name: str) -> None:
        self.snaps[name] = self._tm.take_snapshot()
        self.traced[name] = self._tm.get_traced_memory()[0] / 2**20

    def report(self, top: int) -> dict[str, Any]:
        out: dict[str, Any] = {"traced_mb": self.traced,
                               "traced_peak_mb": self._tm.get_traced_memory()[1] / 2**20}
        if "end" in self.snaps:
            diff = self.snaps["end"].compare_to(self.snaps["start"], "lineno")
            out["top_growth"] = [
                {"where": f"{d.traceback[0].filename}:{d.traceback[0].lineno}",
                 "kb": round(d.size_diff / 1024, 1), "count": d.count_diff}
                for d in diff[:top]]
        return out


class _AnonPeak:
    """Samples a process's private resident memory (``RssAnon``: heap, not mapped files or the
    peers' shared-memory segments that ``VmHWM`` also counts) every ``interval`` seconds; keeps
    the first value and the peak. ``pid`` ``"self"``: this process."""

    def __init__(self, pid: int | str = "self", interval: float = 0.02) -> None:
        self.pid, self.interval = pid, interval
        self.first, self.peak = float("nan"), 0.0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._done.is_set():
            v = _self_anon(self.pid)
            if v == v:  # not NaN (the process may be gone)
                if self.first != self.first:
                    self.first = v
                self.peak = max(self.peak, v)
            self._done.wait(self.interval)

    def stop(self) -> None:
        self._done.set()
        self._thread.join()


def _self_anon(pid: int | str = "self") -> float:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    for line in text.splitlines():
        if line.startswith("RssAnon:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _wait_port(port: int, proc: Any, timeout: float) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the router exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on port {port} after {timeout} s")


def _self_hwm() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _host(args: argparse.Namespace) -> None:
    """Serve clients ``first .. first+count-1``, one zenoh session and thread each."""
    from bench.echo_app import EchoClient
    from kcfed.client.app import run_client
    from kcfed.protocol.link import NO_SHM, build_config, open_session

    errors: list[str] = []
    opening = threading.Lock()  # hundreds of concurrent zenoh.open calls stalled (500 clients)

    def serve(i: int) -> None:
        cid = f"swarm{i:04d}"
        try:
            extra = {} if args.client_shm else dict(NO_SHM)
            conf = build_config(mode="client", connect=[f"tcp/127.0.0.1:{args.port}"],
                                connect_timeout_s=300,
                                overrides={**extra, **json.loads(args.zenoh)})
            with opening:
                session = open_session(conf)
            with session:
                run_client(EchoClient(size=args.size), client_id=cid, session=session,
                           join_timeout=600, shm=args.client_shm)
        except Exception as exc:  # report, keep the others going
            errors.append(f"{cid}: {exc!r}")

    threads = [threading.Thread(target=serve, args=(i,), daemon=True)
               for i in range(args.first, args.first + args.count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        print("\n".join(errors[:20]), file=sys.stderr)
        sys.exit(1)


def run_swarm(n: int, hosts: int, size: int, rounds: int, workdir: Path,
              zenoh: str = "{}", join_timeout: float = 240.0,
              client_shm: bool = False, max_parallel: int = 0,
              server_zenoh: str = "{}", max_inflight_mb: str = "auto",
              router: bool = False, trace_heap: int = 0) -> dict[str, Any]:
    """One swarm of ``n`` clients in ``hosts`` processes; timings and the server's memory (and
    the router's, with ``router``: everybody connects to a ``kcfed-router`` in between)."""
    port, out = _free_port(), workdir / f"swarm-{n}.json"
    procs = _Procs(workdir)
    sampler: _AnonPeak | None = None
    try:
        if router:
            rproc = procs.start("router", [
                sys.executable, "-c", "from kcfed.cli.router import main; main()",
                "-l", f"tcp/127.0.0.1:{port}",
            ])  # fmt: skip
            _wait_port(port, rproc, 60)
            sampler = _AnonPeak(rproc.pid, 0.05)
        server = procs.start("server", [
            sys.executable, __file__, "--role", "server", "--port", str(port), "--n", str(n),
            "--size", str(size), "--rounds", str(rounds), "--out", str(out),
            "--join-timeout", str(join_timeout), "--max-parallel", str(max_parallel),
            "--max-inflight-mb", str(max_inflight_mb),
            "--zenoh", server_zenoh, *(["--router"] if router else []),
            "--trace-heap", str(trace_heap),
        ])  # fmt: skip
        hosts = max(1, min(hosts, n))
        per = -(-n // hosts)
        for h in range(hosts):
            first, count = h * per, min(per, n - h * per)
            if count <= 0:
                break
            procs.start(f"host-{h}", [
                sys.executable, __file__, "--role", "host", "--port", str(port),
                "--first", str(first), "--count", str(count), "--size", str(size),
                "--zenoh", zenoh, *(["--client-shm"] if client_shm else []),
            ])  # fmt: skip
        _wait(server, 1800, procs, "server")
    finally:
        if sampler is not None:
            sampler.stop()
        procs.stop()
    rec = json.loads(out.read_text())
    require_rounds(rec["rounds"], n, trains=False, expected=rounds + 1)
    stamps = rec["stamps"]
    return {
        "clients": n,
        "hosts": hosts,
        "client_shm": client_shm,
        "max_parallel": max_parallel,
        "max_inflight_mb": max_inflight_mb,
        "model_mb": size * 4 / 1e6,
        "first_round_done_s": stamps[0] - rec["start"],
        "s_per_round": median(periods(stamps, skip=0)),
        "periods": periods(stamps, skip=0),
        "server_peak_rss_mb": rec["hwm_end_mb"],
        "server_rss_before_mb": rec["hwm_before_mb"],
        "server_peak_anon_mb": rec["anon_peak_mb"],
        "server_joined_anon_mb": rec["anon_joined_mb"],
        "server_anon_after_rounds_mb": rec["anon_rounds_mb"],
        "held_replies_per_round": rec["held_replies"],
        "router": router,
        "router_start_anon_mb": sampler.first if sampler else None,
        "router_peak_anon_mb": sampler.peak if sampler else None,
        "heap": rec.get("heap"),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "rows"}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", default="2,200,500")
    ap.add_argument("--hosts", type=int, default=5, help="client processes (sessions shared out)")
    ap.add_argument("--size", type=int, default=100_000, help="model size, float32 values")
    ap.add_argument("--rounds", type=int, default=3, help="timed rounds after the first")
    ap.add_argument("--zenoh", default="{}", help="zenoh config overrides of the clients (JSON)")
    ap.add_argument("--server-zenoh", default="{}", help="zenoh config overrides of the server")
    ap.add_argument("--max-inflight-mb", default="auto",
                    help="the server's budget of replies in flight (auto, 0: no limit, or MiB)")
    ap.add_argument("--max-parallel", type=int, default=0,
                    help="the server's max_parallel: tasks out at once (0: all)")
    ap.add_argument("--client-shm", action="store_true",
                    help="keep zenoh shared memory on in the client sessions (off by default: "
                         "one router stops accepting sessions at ~350 shared-memory peers)")
    ap.add_argument("--join-timeout", type=float, default=240.0,
                    help="seconds the server waits for the whole swarm")
    ap.add_argument("--router", action="store_true",
                    help="server and clients connect to a kcfed-router in between (deploy/)")
    ap.add_argument("--trace-heap", type=int, default=0, metavar="TOP",
                    help="trace the server's Python heap (tracemalloc; slows it): report its "
                         "growth from the start to the last round, TOP lines")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--first", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "server":
        _server(args)
        return {}
    if args.role == "host":
        _host(args)
        return {}
    exit_on_sigterm()
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    print(f"# server's budget of replies in flight: {args.max_inflight_mb} MiB;"
          f" max_parallel {args.max_parallel or 'all'}"
          f"{'; through a kcfed-router' if args.router else ''}")
    print(f"{'clients':>8}{'hosts':>6}{'model MB':>9}{'1st round s':>12}{'s/round':>9}"
          f"{'peak RSS MB':>12}{'joined MB':>10}{'after MB':>9}{'anon MB':>9}{'anon vs 2':>10}"
          f"{'x model':>8}"
          + (f"{'router MB':>10}" if args.router else ""))
    base = None
    with tempfile.TemporaryDirectory(prefix="kcfed-scale-") as tmp:
        for n in (int(x) for x in args.clients.split(",")):
            work = Path(tmp) / f"n{n}"
            work.mkdir()
            try:
                row = run_swarm(n, args.hosts, args.size, args.rounds, work, args.zenoh,
                                args.join_timeout, args.client_shm, args.max_parallel,
                                args.server_zenoh, args.max_inflight_mb, args.router,
                                args.trace_heap)
            except RuntimeError as exc:  # e.g. not every client could join: report it
                why = str(exc) if isinstance(exc, ArmFailedError) else str(exc)[-1500:]
                row = {"clients": n, "failed": why}
                result["rows"].append(row)
                print(f"{n:>8}  FAILED: {why[-600:]}", flush=True)
                continue
            base = row["server_peak_anon_mb"] if base is None else base
            row["growth_mb"] = row["server_peak_anon_mb"] - base
            row["growth_models"] = row["growth_mb"] / row["model_mb"]
            result["rows"].append(row)
            print(f"{n:>8}{row['hosts']:>6}{row['model_mb']:>9.2f}"
                  f"{row['first_round_done_s']:>12.2f}{row['s_per_round']:>9.3f}"
                  f"{row['server_peak_rss_mb']:>12.1f}"
                  f"{row['server_joined_anon_mb'] or float('nan'):>10.1f}"
                  f"{(row['server_anon_after_rounds_mb'] or [float('nan')])[-1]:>9.1f}"
                  f"{row['server_peak_anon_mb']:>9.1f}"
                  f"{row['growth_mb']:>10.1f}{row['growth_models']:>8.1f}"
                  + (f"{row['router_peak_anon_mb']:>10.1f}" if args.router else ""), flush=True)
            if row.get("heap"):
                h = row["heap"]
                print(f"#   python heap MB: {h['traced_mb']}, peak {h['traced_peak_mb']:.1f}")
                for g in h.get("top_growth", []):
                    print(f"#     {g['kb']:>9.1f} kB {g['count']:>7} {g['where']}")
    return save_json(result, args.json)


if __name__ == "__main__":
    sys.exit(1 if failed_rows(main()) else 0)
