"""Codec speed: encode and decode of a model's parameters against a numpy copy of the same bytes.

    python bench/codec.py                   # both model sizes, Flower's serialisation if installed
    python bench/codec.py --sizes cnn --repeats 5 --no-flwr   # smoke

Per size (``cnn``: the paper's CNN, 2.5 MB; ``big``: 22 MB) it times, one thread, medians over
``--repeats``:

- ``memcpy``: ``np.copy`` of one flat float32 array holding the same bytes (allocation included,
  as encode allocates its frame), and ``copyto`` into a buffer allocated once;
- ``encode``: :func:`kcfed.protocol.codec.encode` of a fit ``Task`` carrying the model;
- ``decode``: :func:`kcfed.protocol.codec.decode` of that frame (msgpack head, checks, pydantic
  validation; the arrays are read-only views of the frame: zero-copy);
- ``decode+copy``: decode, then a writable copy of every array (what a client hands its user);
- with flwr in ``bench/.venv-flwr``: Flower's ``ndarrays_to_parameters`` and
  ``parameters_to_ndarrays`` of the same arrays, for comparison.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import (
    HIDDEN,
    child_env,
    cnn_arrays,
    flwr_python,
    machine,
    median,
    save_json,
)

__all__ = ["main", "measure"]


def _time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up
    xs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        xs.append(time.perf_counter() - t0)
    return median(xs)


def measure(hidden: int, repeats: int) -> dict[str, float]:
    """Seconds per call (medians) of the copies, encode and decode for one model size."""
    from kcfed.protocol.codec import decode, encode
    from kcfed.protocol.messages import Task

    arrays = cnn_arrays(hidden)
    flat = np.concatenate([a.reshape(-1) for a in arrays.values()])
    dst = np.empty_like(flat)
    task = Task(task_id="t1", server_round=1, op="fit", models={"global": arrays}, config={},
                timeout_s=60.0)
    frame = encode(task)
    got = decode(frame).models["global"]
    for k, a in arrays.items():  # the benchmark is only worth something if the codec is right
        if got[k].tobytes() != a.tobytes():
            raise AssertionError(f"{k} changed in a round trip")
    return {
        "nbytes": float(flat.nbytes),
        "frame_bytes": float(len(frame)),
        "memcpy": _time(lambda: np.copy(flat), repeats),
        "copyto": _time(lambda: np.copyto(dst, flat), repeats),
        "encode": _time(lambda: encode(task), repeats),
        "decode": _time(lambda: decode(frame), repeats),
        "decode_copy": _time(
            lambda: {k: np.array(v) for k, v in decode(frame).models["global"].items()}, repeats
        ),
    }


def _flwr_measure(hidden: int, repeats: int) -> dict[str, float]:
    from flwr.common import ndarrays_to_parameters, parameters_to_ndarrays

    arrays = list(cnn_arrays(hidden).values())
    params = ndarrays_to_parameters(arrays)
    return {
        "flwr_serialise": _time(lambda: ndarrays_to_parameters(arrays), repeats),
        "flwr_deserialise": _time(lambda: parameters_to_ndarrays(params), repeats),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "rows"}`` (seconds, and ratios to memcpy)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="cnn,big")
    ap.add_argument("--repeats", type=int, default=31)
    ap.add_argument("--no-flwr", action="store_true")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--flwr-child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.flwr_child is not None:
        print(json.dumps(_flwr_measure(args.flwr_child, args.repeats)))
        return {}
    py = None if args.no_flwr else flwr_python()
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    cols = ("memcpy", "copyto", "encode", "decode", "decode_copy", "flwr_serialise",
            "flwr_deserialise")
    print(f"{'size':<5}{'MB':>7}" + "".join(f"{c:>17}" for c in cols) + "   (ms; x memcpy)")
    for size in [s for s in args.sizes.split(",") if s]:
        row: dict[str, Any] = {"size": size, **measure(HIDDEN[size], args.repeats)}
        if py is not None:
            r = subprocess.run([py, __file__, "--flwr-child", str(HIDDEN[size]), "--repeats",
                                str(args.repeats)], capture_output=True, text=True,
                               env=child_env(), check=False)
            if r.returncode == 0:
                row.update(json.loads(r.stdout.strip().splitlines()[-1]))
            else:
                row["flwr_error"] = r.stderr[-1000:]
        for c in cols:
            if c in row:
                row[f"{c}_x"] = row[c] / row["memcpy"]
        result["rows"].append(row)
        cells = "".join(
            f"{row[c] * 1e3:>9.3f} ({row[c + '_x']:>4.2f})" if c in row else f"{'-':>17}"
            for c in cols
        )
        print(f"{size:<5}{row['nbytes'] / 1e6:>7.2f}{cells}", flush=True)
    return save_json(result, args.json)


if __name__ == "__main__":
    main()
