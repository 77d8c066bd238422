"""Benchmark the assembly simulator: runs/s and CPU-s per run, per family, 1 and 2 workers.

    python bench/sim_speed.py                 # per family, 2 runs per task and state, 3 repeats
    python bench/sim_speed.py --full          # also: all 1440 runs (12 tasks x 4 states x 30)

No cache is used. CPU-s per run counts the parent and its worker processes (getrusage), so the
pool's start-up (spawn, imports) is included in the 2-worker figures. Medians over repeats.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

from kcfed.sim import TASKS, SimParams, simulate_runs


def _cpu() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def measure(tasks: list[str], runs: int, workers: int, seed: int) -> tuple[float, float, int]:
    """(wall s, CPU s, number of runs) of simulating ``runs`` runs per task and state."""
    c0, t0 = _cpu(), time.perf_counter()
    store = simulate_runs(tasks, runs, SimParams(), seed, workers=workers)
    return time.perf_counter() - t0, _cpu() - c0, sum(len(v) for v in store.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=2, help="runs per task and state")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--full", action="store_true", help="also time all 1440 runs, 2 workers")
    args = ap.parse_args()
    families = {"peg": "P", "gear": "G", "ring": "R"}
    print(f"{'family':<7}{'workers':>8}{'runs':>6}{'wall s':>9}{'runs/s':>9}{'CPU-s/run':>11}")
    for fam, letter in families.items():
        tasks = [t for t in TASKS if t.startswith(letter)]
        for w in (int(x) for x in args.workers.split(",")):
            rows = [measure(tasks, args.runs, w, seed=rep) for rep in range(args.repeats)]
            wall = statistics.median(r[0] for r in rows)
            cpu = statistics.median(r[1] for r in rows)
            n = rows[0][2]
            print(f"{fam:<7}{w:>8}{n:>6}{wall:>9.2f}{n / wall:>9.2f}{cpu / n:>11.3f}", flush=True)
    if args.full:
        wall, cpu, n = measure(list(TASKS), 30, 2, seed=0)
        print(f"{'all':<7}{2:>8}{n:>6}{wall:>9.1f}{n / wall:>9.2f}{cpu / n:>11.3f}")


if __name__ == "__main__":
    main()
