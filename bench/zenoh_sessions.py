"""What zenoh itself keeps per connected session: a router with N client sessions, no kcfed.

    python bench/zenoh_sessions.py                       # 100 and 200 sessions, 400 kB messages
    python bench/zenoh_sessions.py --clients 5 --size 10000   # smoke

This process opens a zenoh router (TCP on 127.0.0.1, a free port, no scouting) with the
declarations a kcfed server makes (subscribers on ``hello/*`` and ``reply/*``, a liveliness
subscriber on ``alive/*`` and a token); a child process opens N client sessions with a client's
declarations (subscribers on its task key and the status key, a liveliness subscriber, a reply
publisher, a liveliness token), each answering a message on its task key with one of the same
size on its reply key. The router's private memory (``RssAnon``) is read before the sessions,
once they are all connected and idle, and after every session has exchanged one ``--size``
message each way, ``--par`` sessions at a time (so at most ``par`` messages are in flight).
Reported per N: the kB per session idle and after that traffic. It separates what zenoh keeps
per transport from what kcfed's server adds (``bench/scale.py``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, save_json
from bench.round_overhead import _free_port

__all__ = ["main", "measure"]

_FED = "kcfed/bench"


def _anon_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _config(mode: str, port: int, overrides: dict[str, Any]) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    where = "listen/endpoints" if mode == "router" else "connect/endpoints"
    conf.insert_json5(where, json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode != "router":
        conf.insert_json5("transport/shared_memory/enabled", "false")
    for k, v in overrides.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


def _sessions(args: argparse.Namespace) -> None:
    """The child: ``args.n`` client sessions that echo their task key onto their reply key."""
    import zenoh

    keep: list[Any] = []
    for i in range(args.n):
        z = zenoh.open(_config("client", args.port, {}))
        reply = z.declare_publisher(f"{_FED}/reply/c{i}",
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)

        def echo(sample: Any, reply: Any = reply) -> None:
            reply.put(sample.payload.to_bytes())

        keep += [z, reply, z.declare_subscriber(f"{_FED}/task/c{i}", echo),
                 z.declare_subscriber(f"{_FED}/status", lambda s: None),
                 z.liveliness().declare_subscriber(f"{_FED}/server", lambda s: None, history=True),
                 z.liveliness().declare_token(f"{_FED}/alive/c{i}")]
    print("up", flush=True)
    sys.stdin.read()  # until the parent closes our stdin (or ends us by PID)


def measure(n: int, size: int, par: int, overrides: dict[str, Any] | None = None,
            timeout: float = 120.0) -> dict[str, Any]:
    """One router and ``n`` sessions; the router's ``RssAnon`` per session, idle and after."""
    import zenoh

    port = _free_port()
    router = zenoh.open(_config("router", port, overrides or {}))
    got = threading.Semaphore(0)
    decl = [router.declare_subscriber(f"{_FED}/hello/*", lambda s: None),
            router.declare_subscriber(f"{_FED}/reply/*",
                                      lambda s: (s.payload.to_bytes(), got.release())),
            router.liveliness().declare_subscriber(f"{_FED}/alive/*", lambda s: None,
                                                   history=True),
            router.liveliness().declare_token(f"{_FED}/server")]
    time.sleep(0.5)
    before = _anon_mb()
    child = subprocess.Popen([sys.executable, __file__, "--role", "sessions", "--n", str(n),
                              "--port", str(port)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline() if child.stdout else ""
        if line.strip() != "up":
            raise RuntimeError("the sessions' process did not come up")
        pubs = [router.declare_publisher(f"{_FED}/task/c{i}",
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)
                for i in range(n)]
        time.sleep(1.0)  # the sessions' declarations settle
        idle = _anon_mb()
        blob = bytes(size)
        t0 = time.monotonic()
        for i in range(0, n, par):
            group = pubs[i:i + par]
            for p in group:
                p.put(blob)
            for _ in group:
                if not got.acquire(timeout=max(0.1, timeout - (time.monotonic() - t0))):
                    raise RuntimeError("a session did not answer in time")
        time.sleep(1.0)
        after = _anon_mb()
    finally:
        if child.stdin:
            child.stdin.close()
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        for d in decl:
            d.undeclare()
        router.close()
    return {"sessions": n, "size": size, "par": par, "overrides": overrides or {},
            "anon_before_mb": before, "anon_idle_mb": idle, "anon_after_mb": after,
            "idle_kb_per_session": (idle - before) * 1024 / n,
            "after_kb_per_session": (after - before) * 1024 / n}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", default="100,200", help="comma-separated session counts")
    ap.add_argument("--size", type=int, default=400_000, help="message bytes, each way")
    ap.add_argument("--par", type=int, default=1, help="sessions exchanging at once")
    ap.add_argument("--router-zenoh", default="{}", help="zenoh config overrides of the router")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "sessions":
        _sessions(args)
        return {}
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    print(f"# pure zenoh: a router and N client sessions; {args.size}-byte messages each way,"
          f" {args.par} at a time; router overrides {args.router_zenoh}")
    print(f"{'sessions':>9}{'idle kB/session':>17}{'after kB/session':>18}")
    for n in (int(x) for x in args.clients.split(",")):
        row = measure(n, args.size, args.par, json.loads(args.router_zenoh))
        result["rows"].append(row)
        print(f"{n:>9}{row['idle_kb_per_session']:>17.1f}{row['after_kb_per_session']:>18.1f}",
              flush=True)
    return save_json(result, args.json)


if __name__ == "__main__":
    main()
