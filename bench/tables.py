"""Markdown tables for ``bench/RESULTS.md`` from the benchmarks' ``--json`` files.

    python bench/tables.py bench/results/round_overhead.json bench/results/codec.json \\
        bench/results/scale.json bench/results/train.json

Each file is recognised by its rows; ratios are computed here, from the medians in the file, so
the table and the raw figures cannot disagree.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "render"]


def _f(x: Any, fmt: str = ".3f") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _round_overhead(rows: list[dict[str, Any]]) -> list[str]:
    by = {(r["size"], r["clients"], r["system"]): r for r in rows}
    out = ["| model | N | kcfed s | raw TCP s | Flower gRPC s | Flower deployment s |"
           " kcfed / gRPC (goal ≤ 0.25) | deployment / kcfed (goal ≥ 100) |"
           " kcfed / TCP (goal ≤ 2 for 22 MB) |", "|" + "---|" * 9]
    for size, n in sorted({(r["size"], r["clients"]) for r in rows},
                          key=lambda k: (k[0] != "cnn", k[1])):
        arms = {s: by.get((size, n, s), {}) for s in ("kcfed", "tcp", "flwr-grpc", "flwr-deploy")}
        get = {s: None if _failed_row(r) else r.get("median_s") for s, r in arms.items()}
        k, t, g, d = get["kcfed"], get["tcp"], get["flwr-grpc"], get["flwr-deploy"]
        mb = next(r["mbytes"] for r in rows if r["size"] == size)

        def cell(system: str, fmt: str, arms: dict[str, Any] = arms,
                 get: dict[str, Any] = get) -> str:
            return "FAILED" if _failed_row(arms[system]) else _f(get[system], fmt)

        out.append(
            f"| {mb:g} MB | {n} | {cell('kcfed', '.4f')} | {cell('tcp', '.4f')} |"
            f" {cell('flwr-grpc', '.4f')} | {cell('flwr-deploy', '.2f')} |"
            f" {_f(k / g if k and g else None, '.2f')} | {_f(d / k if k and d else None, '.0f')} |"
            f" {_f(k / t if k and t else None, '.2f')} |"
        )
    out += [f"\n{r['system']}, {r['mbytes']:g} MB, N = {r['clients']}: {_failed(r)}"
            for r in rows if _failed_row(r)]
    return out


def _codec(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| model | memcpy ms | encode ms (× memcpy, goal ≤ 3) | decode ms (× memcpy, goal ≤ 2) |"
           " decode + writable copy ms (×) | Flower serialise ms (×) | Flower deserialise ms (×) |",
           "|" + "---|" * 7]
    for r in rows:
        def cell(k: str, r: dict[str, Any] = r) -> str:
            return f"{r[k] * 1e3:.3f} ({r[k + '_x']:.2f})" if k in r else "–"

        out.append(f"| {r['nbytes'] / 1e6:.2f} MB | {r['memcpy'] * 1e3:.3f} | {cell('encode')} |"
                   f" {cell('decode')} | {cell('decode_copy')} | {cell('flwr_serialise')} |"
                   f" {cell('flwr_deserialise')} |")
    return out


def _scale(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| clients | client processes | tasks out at once | model MB |"
           " start → 1st round done s | s/round |"
           " server peak RSS MB | server peak private (RssAnon) MB | private growth vs 2 clients"
           " (× model) |", "|" + "---|" * 9]
    for r in rows:
        if _failed_row(r):
            out.append(f"| {r['clients']} | {_failed(r)} |")
            continue
        out.append(f"| {r['clients']} | {r['hosts']} | {r.get('max_parallel') or 'all'} |"
                   f" {r['model_mb']:.2f} |"
                   f" {r['first_round_done_s']:.2f} | {r['s_per_round']:.3f} |"
                   f" {r['server_peak_rss_mb']:.0f} | {r['server_peak_anon_mb']:.0f} |"
                   f" {r['growth_mb']:+.1f} MB ({r['growth_models']:+.1f}) |")
    return out


def _train(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| system | s/round | × ideal (goal ≤ 1.1) | connected s (goal < 3) |"
           " 1st round done s | peak PSS MB |", "|" + "---|" * 6]
    for r in rows:
        if r["system"] == "throughput":
            continue
        if _failed_row(r):
            out.append(f"| {r['system']} | {_failed(r)} |")
            continue
        out.append(f"| {r['system']} | {_f(r.get('s_per_round'), '.2f')} |"
                   f" {_f(r.get('x_ideal'), '.2f')} | {_f(r.get('ready_s'), '.2f')} |"
                   f" {_f(r.get('first_round_done_s'), '.1f')} |"
                   f" {_f(r.get('peak_pss_mb'), '.0f')} |")
    return out


def _failed_row(row: dict[str, Any]) -> bool:
    return bool(row.get("failed") or row.get("error"))


def _failed(row: dict[str, Any]) -> str:
    """A failed arm's cell: FAILED and the reason's first line, never a time."""
    why = str(row.get("failed") or row.get("error")).strip().splitlines()[0]
    return "FAILED: " + why[:200].replace("|", "/")


def _aggregate(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| model MB | N | plain s | block-wise s | speed-up | memcpy of the N deltas s |"
           " same bits |", "|" + "---|" * 7]
    for r in rows:
        out.append(f"| {r['model_mb']:.2f} | {r['clients']} | {r['plain_s']:.4f} |"
                   f" {r['blocked_s']:.4f} | {r['speedup']:.2f} | {r['memcpy_s']:.4f} |"
                   f" {r['bit_identical']} |")
    return out


def render(doc: dict[str, Any]) -> str:
    """One benchmark's JSON document as a markdown table (with its machine line)."""
    rows = doc["rows"]
    first = {k: v for r in rows for k, v in r.items()}  # the keys of every row
    if "system" in first and "size" in first:
        lines = _round_overhead(rows)
    elif "speedup" in first:
        lines = _aggregate(rows)
    elif "encode" in first:
        lines = _codec(rows)
    elif "server_peak_rss_mb" in first or "hosts" in first:
        lines = _scale(rows)
    else:
        lines = _train(rows)
    return "\n".join([f"Machine: {doc['machine']}.", "", *lines])


def main(argv: list[str] | None = None) -> None:
    """Print the tables of the given JSON files."""
    for path in argv if argv is not None else sys.argv[1:]:
        print(f"<!-- {path} -->")
        print(render(json.loads(Path(path).read_text())))
        print()


if __name__ == "__main__":
    main()
