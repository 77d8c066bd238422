"""Server-side aggregation of one round: the block-wise loops against the plain numpy expressions.

    python bench/aggregate.py                      # the paper's CNN (2.5 MB) and 22 MB, 16 clients
    python bench/aggregate.py --clients 2 --sizes cnn --repeats 3    # smoke

One round's work on the server for N float32 deltas, three ways, measured alternately in one run
(medians of ``--repeats`` rounds); a memcpy of the N deltas is the floor:

- "plain": the numpy expressions (``s += np.multiply(d, w, dtype=float64)``,
  ``(s * (1 / W)).astype``, ``(p64 + lr·d64).astype``: a model-sized temporary per step);
- "blocked": N × ``FusedMeanAccumulator.add`` of writable arrays (each folded in at once), one
  ``mean`` and one ``apply_delta``, on one thread (no pool);
- "server": what FedAvg does with received deltas (read-only views of a ``bytes`` frame, so the
  accumulator keeps up to ``WINDOW`` and folds them together) and ``apply_mean``, on a
  :class:`~kcfed.server.strategy.fused.BlockPool` of
  :func:`~kcfed.server.strategy.fused.default_threads` threads.

All three give the same bits, which this script checks.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import cnn_arrays, machine, median, save_json
from kcfed.server.strategy import fused
from kcfed.server.strategy.fused import BlockPool, FusedMeanAccumulator, apply_delta

__all__ = ["main", "plain_round", "received", "server_round"]

SIZES = {"cnn": 256, "big": 2560}


def plain_round(params: dict[str, np.ndarray], deltas: list[dict[str, np.ndarray]],
                weights: list[float], lr: float = 1.0) -> dict[str, np.ndarray]:
    """The previous implementation, kept here as the reference."""
    sums: dict[str, np.ndarray] = {}
    for d, w in zip(deltas, weights, strict=True):
        for k, a in d.items():
            if k in sums:
                sums[k] += np.multiply(a, w, dtype=np.float64)
            else:
                sums[k] = np.asarray(a, dtype=np.float64) * w
    total = float(sum(weights))
    mean = {k: (s * (1.0 / total)).astype(deltas[0][k].dtype, copy=False) for k, s in sums.items()}
    return {k: (p.astype(np.float64) + lr * mean[k].astype(np.float64)).astype(p.dtype)
            for k, p in params.items()}


def blocked_round(params: dict[str, np.ndarray], deltas: list[dict[str, np.ndarray]],
                  weights: list[float], lr: float = 1.0) -> dict[str, np.ndarray]:
    acc = FusedMeanAccumulator()
    for d, w in zip(deltas, weights, strict=True):
        acc.add(d, w)
    return apply_delta(params, acc.mean(), lr)


def server_round(params: dict[str, np.ndarray], deltas: list[dict[str, np.ndarray]],
                 weights: list[float], lr: float = 1.0,
                 pool: BlockPool | None = None) -> dict[str, np.ndarray]:
    acc = FusedMeanAccumulator(pool)
    for d, w in zip(deltas, weights, strict=True):
        acc.add(d, w)
    return acc.apply_mean(params, lr)


def received(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays as a server decodes them: read-only views of one ``bytes`` frame."""
    frame = b"".join(a.tobytes() for a in arrays.values())
    out, off = {}, 0
    for k, a in arrays.items():
        out[k] = np.frombuffer(frame, a.dtype, a.size, off).reshape(a.shape)
        off += a.nbytes
    return out


def run_size(name: str, n: int, repeats: int, pool: BlockPool) -> dict[str, Any]:
    params = cnn_arrays(SIZES[name])
    rng = np.random.default_rng(1)
    deltas = [{k: (rng.standard_normal(v.shape) * 1e-3).astype(np.float32)
               for k, v in params.items()} for _ in range(n)]
    weights = [float(100 + 7 * i) for i in range(n)]
    nbytes = sum(a.nbytes for a in params.values())
    frames = [received(d) for d in deltas]
    a = plain_round(params, deltas, weights)
    def served(params: dict[str, np.ndarray], ds: list[dict[str, np.ndarray]],
               weights: list[float]) -> dict[str, np.ndarray]:
        return server_round(params, ds, weights, pool=pool)

    b, c = blocked_round(params, deltas, weights), served(params, frames, weights)
    same = all(np.array_equal(a[k].view(np.uint8), r[k].view(np.uint8)) for k in a for r in (b, c))
    times: dict[str, list[float]] = {"plain": [], "blocked": [], "server": [], "memcpy": []}
    for _ in range(repeats):
        for label, fn, ds in (("plain", plain_round, deltas), ("blocked", blocked_round, deltas),
                              ("server", served, frames)):
            t0 = time.perf_counter()
            fn(params, ds, weights)
            times[label].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for d in deltas:
            for v in d.values():
                np.copy(v)
        times["memcpy"].append(time.perf_counter() - t0)
    med = {k: median(v) for k, v in times.items()}
    return {"model": name, "model_mb": nbytes / 1e6, "clients": n, "bit_identical": same,
            "plain_s": med["plain"], "blocked_s": med["blocked"], "server_s": med["server"],
            "memcpy_s": med["memcpy"], "speedup": med["plain"] / med["blocked"],
            "server_speedup": med["plain"] / med["server"], "threads": pool.threads,
            "window": fused.WINDOW, "repeats": repeats}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "rows"}``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--sizes", default="cnn,big")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    try:
        import threadpoolctl  # type: ignore[import-not-found]

        threadpoolctl.threadpool_limits(1)
    except ImportError:
        pass
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    pool = BlockPool()
    print(f"# server: {pool.threads} threads, window {fused.WINDOW}")
    print(f"{'model':<6}{'MB':>7}{'N':>4}{'plain s':>10}{'blocked s':>11}{'server s':>10}"
          f"{'× plain':>9}{'memcpy s':>10}  same bits")
    try:
        for name in [s for s in args.sizes.split(",") if s]:
            row = run_size(name, args.clients, args.repeats, pool)
            result["rows"].append(row)
            print(f"{name:<6}{row['model_mb']:>7.2f}{row['clients']:>4}{row['plain_s']:>10.4f}"
                  f"{row['blocked_s']:>11.4f}{row['server_s']:>10.4f}"
                  f"{row['server_speedup']:>9.2f}{row['memcpy_s']:>10.4f}"
                  f"  {row['bit_identical']}", flush=True)
    finally:
        pool.close()
    return save_json(result, args.json)


if __name__ == "__main__":
    main()
