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

``--behind-router`` measures the server's side of ``deploy/``'s layout instead: the measured
session (the same declarations) is a *client* of a router in a child process, which holds the N
sessions; what it keeps is zenoh's records of the N remote clients, not their transports.
``--task-put`` sends the tasks with ``Session.put`` (as kcfed's server does) instead of a
publisher declared per session; ``--no-liveliness`` leaves out the presence subscriber, to
show what the clients' liveliness tokens cost it.

    python bench/zenoh_sessions.py --behind-router --clients 300 --size 2000 --par 20 [--task-put]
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


def _router(args: argparse.Namespace) -> None:
    """The child of ``--behind-router``: a router between the measured session and the N."""
    import zenoh

    with zenoh.open(_config("router", args.port, {})):
        print("up", flush=True)
        sys.stdin.read()  # until the parent closes our stdin (or ends us by PID)


def _child(role: str, n: int, port: int) -> subprocess.Popen[str]:
    child = subprocess.Popen([sys.executable, __file__, "--role", role, "--n", str(n),
                              "--port", str(port)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    line = child.stdout.readline() if child.stdout else ""
    if line.strip() != "up":
        _end(child)
        raise RuntimeError(f"the {role} process did not come up")
    return child


def _end(child: subprocess.Popen[str]) -> None:
    if child.stdin:
        child.stdin.close()
    try:
        child.wait(timeout=20)
    except subprocess.TimeoutExpired:
        child.kill()  # by its PID
        child.wait()


def measure(n: int, size: int, par: int, overrides: dict[str, Any] | None = None,
            timeout: float = 120.0, behind_router: bool = False, task_put: bool = False,
            liveliness: bool = True) -> dict[str, Any]:
    """The server-like session and ``n`` client sessions; its ``RssAnon`` per session, idle
    and after. It is the router they connect to, or with ``behind_router`` a client of one."""
    import zenoh

    port = _free_port()
    middle = _child("router", 0, port) if behind_router else None
    mode = "client" if behind_router else "router"
    child = server = None
    try:
        server = zenoh.open(_config(mode, port, overrides or {}))
        got = threading.Semaphore(0)
        # kept referenced: they live until the session closes
        decl = [server.declare_subscriber(f"{_FED}/hello/*", lambda s: None),
                server.declare_subscriber(f"{_FED}/reply/*",
                                          lambda s: (s.payload.to_bytes(), got.release())),
                server.liveliness().declare_token(f"{_FED}/server")]
        if liveliness:
            decl.append(server.liveliness().declare_subscriber(f"{_FED}/alive/*",
                                                               lambda s: None, history=True))
        time.sleep(0.5)
        before = _anon_mb()
        child = _child("sessions", n, port)
        keys = [f"{_FED}/task/c{i}" for i in range(n)]
        block = zenoh.CongestionControl.BLOCK
        if task_put:
            def send(i: int, blob: bytes) -> None:
                server.put(keys[i], blob, congestion_control=block)
        else:
            pubs = [server.declare_publisher(k, congestion_control=block,
                                             reliability=zenoh.Reliability.RELIABLE)
                    for k in keys]

            def send(i: int, blob: bytes) -> None:
                pubs[i].put(blob)
        time.sleep(1.0)  # the sessions' declarations settle
        idle = _anon_mb()
        blob = bytes(size)
        t0 = time.monotonic()
        for i in range(0, n, par):
            group = range(i, min(n, i + par))
            for j in group:
                send(j, blob)
            for _ in group:
                if not got.acquire(timeout=max(0.1, timeout - (time.monotonic() - t0))):
                    raise RuntimeError("a session did not answer in time")
        time.sleep(1.0)
        after = _anon_mb()
    finally:
        if child is not None:
            _end(child)
        if middle is not None:
            _end(middle)
        if server is not None:
            server.close()  # its peers are gone by now: closing is quick
    return {"sessions": n, "size": size, "par": par, "overrides": overrides or {},
            "behind_router": behind_router, "task_put": task_put, "liveliness": liveliness,
            "anon_before_mb": before, "anon_idle_mb": idle, "anon_after_mb": after,
            "idle_kb_per_session": (idle - before) * 1024 / n,
            "after_kb_per_session": (after - before) * 1024 / n}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", default="100,200", help="comma-separated session counts")
    ap.add_argument("--size", type=int, default=400_000, help="message bytes, each way")
    ap.add_argument("--par", type=int, default=1, help="sessions exchanging at once")
    ap.add_argument("--router-zenoh", default="{}",
                    help="zenoh config overrides of the measured session")
    ap.add_argument("--behind-router", action="store_true",
                    help="the measured session is a client of a router (deploy/'s layout)")
    ap.add_argument("--task-put", action="store_true",
                    help="tasks with Session.put, not a publisher declared per session")
    ap.add_argument("--no-liveliness", action="store_true",
                    help="no liveliness subscriber on the clients' presence tokens")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "sessions":
        _sessions(args)
        return {}
    if args.role == "router":
        _router(args)
        return {}
    result: dict[str, Any] = {"machine": machine(), "rows": []}
    print(f"# {result['machine']}")
    where = ("a client of a router, which holds N client sessions" if args.behind_router
             else "a router and N client sessions")
    print(f"# pure zenoh: {where}; {args.size}-byte messages each way, {args.par} at a time;"
          f" tasks by {'Session.put' if args.task_put else 'declared publishers'};"
          f" liveliness {'off' if args.no_liveliness else 'on'};"
          f" overrides {args.router_zenoh}")
    print(f"{'sessions':>9}{'idle kB/session':>17}{'after kB/session':>18}")
    for n in (int(x) for x in args.clients.split(",")):
        row = measure(n, args.size, args.par, json.loads(args.router_zenoh),
                      behind_router=args.behind_router, task_put=args.task_put,
                      liveliness=not args.no_liveliness)
        result["rows"].append(row)
        print(f"{n:>9}{row['idle_kb_per_session']:>17.1f}{row['after_kb_per_session']:>18.1f}",
              flush=True)
    return save_json(result, args.json)


if __name__ == "__main__":
    main()
