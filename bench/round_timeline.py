"""Where a round's time goes: a server-side timeline of each round, and the CPU it costs.

    python bench/round_timeline.py --clients 16 --hidden 2560 --rounds 12
    python bench/round_timeline.py --clients 16 --hidden 256 --rounds 30 --max-parallel 2

The echo federation of ``round_overhead`` (``bench.echo_app`` clients, each its own process;
FedAvg, no federated evaluation), with the server in this process and its strategy stamping,
in each round: the tasks going out (``configure_fit``), each reply being folded in
(``accumulate_fit``, start and end) and the aggregation (``aggregate_fit``). Printed as
medians over the rounds after two warm-up rounds:

- ``first_reply_ms`` / ``last_reply_ms``: from the tasks going out to the first and the last
  reply reaching the strategy (when the clients share the host's cores they finish together);
- ``accumulate_busy_ms``: the time spent folding the replies in; ``aggregate_ms``;
- ``period_ms``: from one round's tasks to the next's;
- ``user_ms`` / ``system_ms`` per round: CPU time of the server and every client, from
  ``/proc`` at the end of the warm-up and at the end (``system_ms`` is the kernel's share:
  page faults, copies, wake-ups).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import cnn_arrays, fit_round, judge_rounds, machine, median, save_json
from bench.round_overhead import _free_port, _Procs, _wait, echo_client_argv

__all__ = ["main"]

WARMUP = 2


def _cpu(pids: list[int]) -> tuple[float, float]:
    import psutil

    user = system = 0.0
    for pid in pids:
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.Error:
            continue
        user += t.user
        system += t.system
    return user, system


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run one federation; returns ``{"machine", "config", "summary", "rounds"}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--hidden", type=int, default=2560, help="256: 2.5 MB, 2560: 22 MB")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--max-parallel", type=int, default=0, help="the server's (0: all)")
    ap.add_argument("--max-inflight-mb", default="auto",
                    help="the server's budget of replies in flight (auto, 0: none, or MiB)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if args.rounds <= WARMUP + 1:
        ap.error(f"--rounds must be more than {WARMUP + 1}")

    from kcfed.server.app import run_server
    from kcfed.server.engine import parse_inflight_mb
    from kcfed.server.strategy import FedAvg

    events: list[tuple[str, int, float]] = []
    fits: list[dict[str, Any]] = []
    cpu_marks: dict[str, tuple[float, float]] = {}
    procs: list[subprocess.Popen[bytes]] = []

    def mark_cpu(name: str) -> None:
        cpu_marks[name] = _cpu([p.pid for p in procs] + [os.getpid()])

    class Timed(FedAvg):
        def configure_fit(self, server_round: int, clients: Any) -> Any:
            if server_round == WARMUP + 1:
                mark_cpu("start")
            events.append(("tasks", server_round, time.perf_counter()))
            return super().configure_fit(server_round, clients)

        def accumulate_fit(self, server_round: int, res: Any) -> None:
            t0 = time.perf_counter()
            super().accumulate_fit(server_round, res)
            events.append(("acc0", server_round, t0))
            events.append(("acc1", server_round, time.perf_counter()))

        def aggregate_fit(self, server_round: int, results: Any, failures: Any) -> Any:
            t0 = time.perf_counter()
            fits.append(fit_round(len(results), Counter(f.reason for f in failures),
                                  [r.num_examples for r in results]))
            out = super().aggregate_fit(server_round, results, failures)
            events.append(("agg0", server_round, t0))
            events.append(("agg1", server_round, time.perf_counter()))
            if server_round == args.rounds:
                mark_cpu("end")
            return out

    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="kcfed-timeline-") as tmp:
        clients = _Procs(Path(tmp))
        try:
            for i in range(args.clients):
                procs.append(clients.start(f"echo-{i}", echo_client_argv(i, args.hidden, port)))
            run_server(Timed(initial_parameters=cnn_arrays(args.hidden), evaluate_every=0),
                       num_rounds=args.rounds, min_clients=args.clients, round_timeout=300,
                       join_timeout=120, listen=[f"tcp/127.0.0.1:{port}"], mode="router",
                       max_parallel=args.max_parallel or None,
                       max_inflight_bytes=parse_inflight_mb(args.max_inflight_mb))
            for i, p in enumerate(procs):  # they exit by themselves once the server finishes
                _wait(p, 30, clients, f"echo-{i}")
        finally:
            clients.stop()

    failed = judge_rounds(fits, args.clients, trains=False, expected=args.rounds)
    if failed:
        print(f"FAILED: {failed}")
        return save_json({"machine": machine(), "config": vars(args) | {"json": None},
                          "failed": failed, "rows": [{"failed": failed}]}, args.json)
    by: dict[int, dict[str, list[float]]] = {}
    for kind, r, t in events:
        by.setdefault(r, {}).setdefault(kind, []).append(t)
    rounds = []
    timed = [r for r in sorted(by) if r > WARMUP]
    for r in timed:
        e = by[r]
        t0 = e["tasks"][0]
        nxt = by.get(r + 1, {}).get("tasks")
        rounds.append({
            "round": r,
            "first_reply_ms": 1000 * (min(e["acc0"]) - t0),
            "last_reply_ms": 1000 * (max(e["acc1"]) - t0),
            "accumulate_busy_ms": 1000 * sum(b - a for a, b in zip(e["acc0"], e["acc1"],
                                                                   strict=True)),
            "aggregate_ms": 1000 * (e["agg1"][0] - e["agg0"][0]),
            "period_ms": 1000 * (nxt[0] - t0) if nxt else None,
        })
    n = len(timed)
    (u0, s0), (u1, s1) = cpu_marks["start"], cpu_marks["end"]
    summary = {k: median([x[k] for x in rounds if x[k] is not None])
               for k in ("first_reply_ms", "last_reply_ms", "accumulate_busy_ms",
                         "aggregate_ms", "period_ms")}
    summary["user_ms"] = 1000 * (u1 - u0) / n
    summary["system_ms"] = 1000 * (s1 - s0) / n
    result = {"machine": machine(), "config": vars(args) | {"json": None}, "summary": summary,
              "rounds": rounds}
    print(f"# {result['machine']}")
    print(f"# {args.clients} clients, hidden {args.hidden}, max_parallel {args.max_parallel},"
          f" max_inflight_mb {args.max_inflight_mb},"
          f" {n} timed rounds (medians)")
    for k, v in summary.items():
        print(f"{k:<20}{v:10.1f}")
    return save_json(result, args.json)


if __name__ == "__main__":
    sys.exit(1 if "failed" in main() else 0)
