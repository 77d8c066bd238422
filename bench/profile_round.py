"""Where a round's time goes: py-spy on the server and one echo client of a kcfed federation.

    pip install py-spy
    python bench/profile_round.py --clients 8 --hidden 2560 --rounds 30

Runs the ``round_overhead`` kcfed case (``run_server`` + ``--app bench.echo_app:make_client``
clients) with the server and client 0 under ``py-spy record`` (raw collapsed stacks, 250 Hz,
Python threads only), then prints, for each, the share of samples per function: inclusive (the
function and what it calls) and self (its own lines). Start-up (imports) is in the samples too;
the round loop is everything under ``RoundEngine.run`` / ``ClientLoop.run``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import judge_rounds
from bench.round_overhead import _free_port, _Procs, _wait, echo_client_argv

__all__ = ["main", "summarise"]

_TRIM = re.compile(r" \(/[^ ]*?/(?:site-packages|main)/")


def summarise(path: Path, top: int = 25) -> dict[str, list[tuple[float, str]]]:
    """Inclusive and self shares (percent of samples) per frame of a py-spy raw file."""
    inclusive: Counter[str] = Counter()
    own: Counter[str] = Counter()
    total = 0
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [_TRIM.sub(" (", f) for f in stack.split(";")]
        for f in set(frames):
            inclusive[f] += n
        own[frames[-1]] += n
    skip = ("threading.py", "<module>", "importlib", "runpy", "typer", "click")
    total = max(total, 1)
    return {
        "inclusive": [(100 * n / total, f) for f, n in inclusive.most_common(top * 3)
                      if not any(s in f for s in skip)][:top],
        "self": [(100 * n / total, f) for f, n in own.most_common(top)],
        "samples": [(float(total), "")],
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Profile one federation; returns the summaries of the server and the client."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--hidden", type=int, default=2560)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)
    spy = shutil.which("py-spy")
    if spy is None:
        sys.exit("py-spy is not installed (pip install py-spy)")
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="kcfed-prof-") as tmp:
        work = Path(tmp)
        port = _free_port()
        record = [spy, "record", "-f", "raw", "-r", "250", "-o"]
        procs = _Procs(work)
        try:
            server = procs.start("server", [
                *record, str(work / "server.txt"), "--", sys.executable, __file__.replace(
                    "profile_round.py", "round_overhead.py"), "--role", "kcfed-server",
                "--port", str(port), "--n", str(args.clients), "--hidden", str(args.hidden),
                "--rounds", str(args.rounds), "--out", str(work / "stamps.json"),
            ])  # fmt: skip
            for i in range(args.clients):
                cmd = echo_client_argv(i, args.hidden, port)
                if i == 0:
                    cmd = [*record, str(work / "client.txt"), "--", *cmd]
                procs.start(f"client-{i}", cmd)
            _wait(server, 900, procs, "server")
            procs.procs[1].wait(timeout=60)  # py-spy writes its file when the client exits
        finally:
            procs.stop()
        rounds = json.loads((work / "stamps.json").read_text())["rounds"]
        failed = judge_rounds(rounds, args.clients, trains=False, expected=args.rounds)
        if failed:  # a profile of failing rounds profiles the failure, not a round
            print(f"FAILED: {failed}", file=sys.stderr)
            return {"failed": failed}
        for who in ("server", "client"):
            path = work / f"{who}.txt"
            if not path.exists():
                print(f"no profile of the {who}", file=sys.stderr)
                continue
            summary = summarise(path, args.top)
            out[who] = summary
            print(f"## {who} ({summary['samples'][0][0]:.0f} samples)")
            for kind in ("inclusive", "self"):
                print(f"-- {kind}")
                for pct, frame in summary[kind]:
                    print(f"{pct:5.1f}%  {frame[:140]}")
    return out


if __name__ == "__main__":
    sys.exit(1 if "failed" in main() else 0)
