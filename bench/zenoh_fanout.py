"""Fan-out across a router tree, plain zenoh: how the send pattern sets the time per direction.

    python bench/zenoh_fanout.py --json bench/results/zenoh_fanout.json   # 4x4, 100 Mbit/s
    python bench/zenoh_fanout.py --configs q16 --patterns site,interleaved --sizes big
    python bench/zenoh_fanout.py --sites 2x2 --sizes cnn --reps 1 --patterns site,up   # smoke

The tree of :mod:`kcfed.launch.netns` (root needed): a server namespace and a hub router on an
unshaped link, ``--sites`` site routers (``kcfed-router``) each on an uplink of ``--rate``
Mbit/s (``tc tbf``, both directions), factories behind them on unshaped links. No kcfed engine:
one zenoh client session in the server's namespace and one in each factory's, shared memory
off everywhere, multicast scouting off. Every put is ``CongestionControl.BLOCK`` (as kcfed's
task puts). Patterns, each a model of ``--sizes`` bytes for every factory:

- ``site``: one put per factory key ``fan/<trial>/to/<id>``, in site order (s0f0, s0f1, ...,
  s1f0, ...), as kcfed's server sends its tasks;
- ``interleaved``: the same puts, the sites taking turns (s0f0, s1f0, s2f0, s3f0, s0f1, ...);
- ``chunks``: each factory's model as ``--chunk``-byte puts on ``fan/<trial>/to/<id>/<n>``, the
  chunks round-robin over all factories in the interleaved order;
- ``broadcast``: one put on ``fan/<trial>/all``, which every factory subscribes to (the routers
  copy it once per link);
- ``bchunks``: the broadcast as ``--chunk``-byte puts on ``fan/<trial>/all/<n>``;
- ``up``: the other direction: the server puts ``fan/<trial>/go``, and every factory answers at
  once with one put of the model on ``fan/<trial>/up/<id>``;
- ``upchunks``: the same answers as ``--chunk``-byte puts on ``fan/<trial>/up/<id>/<n>``.

Each trial is timed from the first put to the last full receipt (each receiver stamps
``time.time()`` when its last byte arrives; all namespaces share one clock). The floor is the
bytes the busiest site uplink carried in the timed direction (interface counters) ÷ its rate.
``--configs`` names zenoh configurations (:data:`CONFIGS`), each on a fresh tree. Results are
medians over ``--reps`` trials, printed as a table and, with ``--json``, saved as one document.
A trial in which a receiver got nothing within 60 s (a message lost) is listed in its row's
``failed_reps`` with the receivers missing, and left out of the median; a row whose every trial
was lost is ``FAILED`` and the script exits 1.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import cnn_arrays, exit_on_sigterm, machine, median, save_json

ROOT = Path(__file__).resolve().parent.parent
SIZES = {"cnn": 256, "big": 2560}
PATTERNS = ("site", "interleaved", "chunks", "broadcast", "bchunks", "up", "upchunks")
CONFIGS: dict[str, dict[str, Any]] = {
    "default": {},
    "q16": {"transport/link/tx/queue/size/data": 16},
    "block60": {"transport/link/tx/queue/congestion_control/block/wait_before_close": 60_000_000},
}
"""zenoh config keys set in every session (routers, server, factories) beside shared memory off:
``q16`` gives each link 16 batches of queue (zenoh's default: 2), ``block60`` lets a blocked put
wait 60 s for room in a link's queue before that link is closed (default: 5 s)."""
TRIAL_TIMEOUT = 60.0


def model_bytes(size: str) -> int:
    """The bytes of the ``cnn`` (2.5 MB) or ``big`` (22 MB) model of ``bench/wan.py``."""
    return sum(a.nbytes for a in cnn_arrays(SIZES[size]).values())


def site_order(ids: list[str]) -> list[str]:
    """Factory ids sorted by site, then factory (``s0f0, s0f1, ..., s1f0, ...``)."""
    return sorted(ids, key=_site_factory)


def interleaved_order(ids: list[str]) -> list[str]:
    """Factory ids with the sites taking turns (``s0f0, s1f0, ..., s0f1, s1f1, ...``)."""
    return sorted(ids, key=lambda i: _site_factory(i)[::-1])


def _site_factory(fid: str) -> tuple[int, int]:
    s, _, f = fid[1:].partition("f")
    return int(s), int(f)


# ---------------------------------------------------------------- the zenoh processes

def _session(endpoint: str, knobs: str) -> Any:
    import zenoh

    from kcfed.protocol.link import build_config

    conf = build_config(mode="client", connect=[endpoint], connect_timeout_s=60,
                        overrides={"transport/shared_memory/enabled": False,
                                   **CONFIGS[knobs]})
    return zenoh.open(conf)


def _stamp(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value))
    os.replace(tmp, path)


def _expected(trial: str) -> int:
    """A trial's name is ``<n>x<bytes>``: the bytes each receiver gets."""
    return int(trial.rpartition("x")[2])


def _factory(args: argparse.Namespace) -> None:
    """Subscribe to this factory's keys; stamp each trial's full receipt; answer ``go``."""
    import zenoh

    work, me = Path(args.dir), args.id
    session = _session(args.endpoint, args.config)
    got: dict[str, int] = {}
    lock = threading.Lock()

    def upload(trial: str, chunk: int) -> None:
        data, block = bytes(_expected(trial)), zenoh.CongestionControl.BLOCK
        if not chunk:
            session.put(f"fan/{trial}/up/{me}", data, congestion_control=block)
            return
        for n, i in enumerate(range(0, len(data), chunk)):
            session.put(f"fan/{trial}/up/{me}/{n}", data[i:i + chunk], congestion_control=block)

    def on_sample(sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        trial = parts[1]
        if parts[2] == "go":
            chunk = int(sample.payload.to_bytes() or b"0")
            threading.Thread(target=upload, args=(trial, chunk), daemon=True).start()
            return
        with lock:
            got[trial] = got.get(trial, 0) + len(sample.payload)
            done = got[trial] == _expected(trial)
        if done:
            _stamp(work / "recv" / trial / me, time.time())

    subs = [session.declare_subscriber(k, on_sample)
            for k in (f"fan/*/to/{me}", f"fan/*/to/{me}/*", "fan/*/all", "fan/*/all/*",
                      "fan/*/go")]
    _stamp(work / "ready" / me, time.time())
    try:
        while not (work / "plan" / "stop").exists():
            time.sleep(0.2)
    finally:
        for s in subs:
            s.undeclare()
        session.close()


def _server(args: argparse.Namespace) -> None:
    """Run the trials that ``plan/<n>.json`` asks for, in order, until ``plan/stop``."""
    import zenoh

    work = Path(args.dir)
    ids = args.ids.split(",")
    session = _session(args.endpoint, args.config)
    ups: dict[str, dict[str, int]] = {}
    up_done: dict[str, dict[str, float]] = {}
    lock = threading.Lock()

    def on_up(sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        trial, fid = parts[1], parts[3]
        with lock:
            n = ups.setdefault(trial, {}).get(fid, 0) + len(sample.payload)
            ups[trial][fid] = n
            if n == _expected(trial):
                up_done.setdefault(trial, {})[fid] = time.time()

    subs = [session.declare_subscriber(k, on_up) for k in ("fan/*/up/*", "fan/*/up/*/*")]
    block = zenoh.CongestionControl.BLOCK

    def received(trial: str, up: bool) -> dict[str, float]:
        if up:
            with lock:
                return dict(up_done.get(trial, {}))
        d = work / "recv" / trial
        return {p.name: json.loads(p.read_text()) for p in d.glob("*") if "." not in p.name} \
            if d.exists() else {}

    def trial(name: str, pattern: str, size: int, chunk: int,
              timeout: float = TRIAL_TIMEOUT) -> dict[str, Any]:
        payload = bytes(size)
        t0 = time.time()
        if pattern in ("site", "interleaved"):
            for fid in (site_order if pattern == "site" else interleaved_order)(ids):
                session.put(f"fan/{name}/to/{fid}", payload, congestion_control=block)
        elif pattern == "chunks":
            pieces = [payload[i:i + chunk] for i in range(0, size, chunk)]
            t0 = time.time()
            order = interleaved_order(ids)
            for n, piece in enumerate(pieces):
                for fid in order:
                    session.put(f"fan/{name}/to/{fid}/{n}", piece, congestion_control=block)
        elif pattern == "broadcast":
            session.put(f"fan/{name}/all", payload, congestion_control=block)
        elif pattern == "bchunks":
            pieces = [payload[i:i + chunk] for i in range(0, size, chunk)]
            t0 = time.time()
            for n, piece in enumerate(pieces):
                session.put(f"fan/{name}/all/{n}", piece, congestion_control=block)
        elif pattern == "up":
            session.put(f"fan/{name}/go", b"", congestion_control=block)
        elif pattern == "upchunks":
            session.put(f"fan/{name}/go", str(chunk).encode(), congestion_control=block)
        else:
            raise ValueError(f"unknown pattern {pattern!r}")
        sent = time.time()
        end = time.monotonic() + timeout
        while len(got := received(name, pattern.startswith("up"))) < len(ids):
            if time.monotonic() > end:
                return {"failed": f"{len(got)} of {len(ids)} received within {timeout:g} s",
                        "missing": sorted(set(ids) - set(got))}
            time.sleep(0.02)
        return {"t0": t0, "sent_s": sent - t0, "done": {k: v - t0 for k, v in got.items()}}

    try:
        end = time.monotonic() + 120
        while len(set(ids) & {p.name for p in (work / "ready").glob("*")}) < len(ids):
            if time.monotonic() > end:
                sys.exit("error: the factories did not come up within 120 s")
            time.sleep(0.1)
        for n, pattern in enumerate(("broadcast", "site", "up")):  # routes in both directions
            res: dict[str, Any] = {"failed": "not run"}
            for attempt in range(20):
                res = trial(f"w{n}{attempt}x1000", pattern, 1000, 1000, timeout=3)
                if "failed" not in res:
                    break
            if "failed" in res:
                sys.exit(f"error: warm-up {pattern}: {res['failed']}")
        _stamp(work / "ready" / "server", time.time())
        n = 0
        while not (work / "plan" / "stop").exists():
            plan = work / "plan" / f"{n}.json"
            if not plan.exists():
                time.sleep(0.05)
                continue
            p = json.loads(plan.read_text())
            _stamp(work / "result" / f"{n}.json",
                   trial(f"{n}x{p['size']}", p["pattern"], p["size"], p["chunk"]))
            n += 1
    finally:
        for s in subs:
            s.undeclare()
        session.close()


# ---------------------------------------------------------------- the driver

def _net_class(knobs: dict[str, Any]) -> Any:
    """A :class:`~kcfed.launch.netns.Net` whose routers get the zenoh config keys ``knobs``."""
    from kcfed.launch.netns import Net

    class KnobNet(Net):
        def _router_config(self) -> list[str]:
            conf: dict[str, Any] = {}
            for key, value in {"transport/shared_memory/enabled": False, **knobs}.items():
                node = conf
                *path, last = key.split("/")
                for part in path:
                    node = node.setdefault(part, {})
                node[last] = value
            path_ = self.workdir / "router.json5"
            path_.write_text(json.dumps(conf))
            return ["--config", str(path_)]

    return KnobNet


def _wait_file(path: Path, procs: list[Any], timeout: float) -> str | None:
    """None once ``path`` exists; else why not (a process died, or the time ran out)."""
    end = time.monotonic() + timeout
    while not path.exists():
        for p in procs:
            if not p.alive():
                return f"{p.name} exited {p.popen.returncode}: {p.output()[-300:].strip()}"
        if time.monotonic() > end:
            return f"{path.name} not written within {timeout:g} s"
        time.sleep(0.05)
    return None


def run_config(work: Path, config: str, sites: tuple[int, ...], rate: float,
               trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Build a tree whose routers use ``CONFIGS[config]``, run ``trials`` on it in order, and
    tear it down; each trial's result gets its uplink bytes (per site: up, down)."""
    from kcfed.launch.netns import Topology

    net_cls = _net_class(CONFIGS[config])
    out: list[dict[str, Any]] = []
    with net_cls(work, Topology(sites=sites, uplink_mbit=rate),
                 env={"PYTHONPATH": str(ROOT)}) as net:
        net.start_routers()
        me = [str(Path(__file__).resolve()), "--dir", str(net.workdir), "--config", config]
        procs = [net.spawn(f"fan-{f}", f, [*me, "--role", "factory", "--id", f,
                                           "--endpoint", net.endpoint(f)])
                 for f in net.factories]
        procs.append(net.spawn("fan-server", "server", [
            *me, "--role", "server", "--ids", ",".join(net.factories),
            "--endpoint", net.endpoint("server")]))
        try:
            why = _wait_file(net.workdir / "ready" / "server", procs, 180)
            if why is not None:
                return [{**t, "failed": why} for t in trials]
            for n, t in enumerate(trials):
                before = {s: net.counters(s) for s in net.sites}
                _stamp(net.workdir / "plan" / f"{n}.json", t)
                why = _wait_file(net.workdir / "result" / f"{n}.json", procs,
                                 TRIAL_TIMEOUT + 30)
                if why is not None:
                    out += [{**x, "failed": why} for x in trials[n:]]
                    break
                time.sleep(0.3)  # acknowledgements and keep-alives settle
                after = {s: net.counters(s) for s in net.sites}
                res = json.loads((net.workdir / "result" / f"{n}.json").read_text())
                res["uplink_bytes"] = {s: {"up": after[s][0] - before[s][0],
                                           "down": after[s][1] - before[s][1]}
                                       for s in net.sites}
                out.append({**t, **res})
                print(f"  {config:8} {t['name']:22} " + (
                    f"FAILED: {res['failed']}" if "failed" in res else
                    f"{max(res['done'].values()):7.2f} s"), flush=True)
        finally:
            _stamp(net.workdir / "plan" / "stop", time.time())
            for p in procs:
                p.stop(grace=10)
    return out


def summarise(results: list[dict[str, Any]], rate: float) -> list[dict[str, Any]]:
    """One row per (config, size, pattern): medians over the repetitions."""
    rows: list[dict[str, Any]] = []
    keys = list(dict.fromkeys((r["config"], r["size"], r["pattern"]) for r in results))
    for config, size, pattern in keys:
        reps = [r for r in results if (r["config"], r["size"], r["pattern"]) == (config, size,
                                                                                  pattern)]
        row: dict[str, Any] = {"config": config, "size": size, "pattern": pattern,
                               "mbytes": round(reps[0]["size_bytes"] / 1e6, 2)}
        bad = [r for r in reps if "failed" in r]
        if bad:  # a lost message: the trial says which receivers and what they got
            row["failed_reps"] = [{k: r[k] for k in ("failed", "missing") if k in r}
                                  for r in bad]
        reps = [r for r in reps if "failed" not in r]
        if not reps:
            rows.append({**row, "failed": bad[0]["failed"]})
            continue
        way = "up" if pattern.startswith("up") else "down"
        sites = sorted(reps[0]["uplink_bytes"])
        times = [max(r["done"].values()) for r in reps]
        busiest = [max(r["uplink_bytes"][s][way] for s in sites) for r in reps]
        site_done = {s: median([max(v for k, v in r["done"].items() if k.startswith(s + "f"))
                                for r in reps]) for s in sites}
        rows.append({**row, "times_s": [round(t, 3) for t in times], "median_s": median(times),
                     "floor_s": median(busiest) * 8 / (rate * 1e6),
                     "busiest_uplink_mb": round(median(busiest) / 1e6, 2),
                     "site_done_s": {s: round(v, 2) for s, v in site_done.items()},
                     "sent_s": median([r["sent_s"] for r in reps])})
    return rows


def _line(r: dict[str, Any]) -> str:
    head = f"{r['config']:8} {r['mbytes']:6.2f} MB {r['pattern']:12}"
    if "failed" in r:
        return f"{head} FAILED: {r['failed']}"
    sites = " ".join(f"{v:6.2f}" for v in r["site_done_s"].values())
    lost = f"  {len(r['failed_reps'])} trial(s) lost a message" if r.get("failed_reps") else ""
    return (f"{head} {r['median_s']:7.2f} s  floor {r['floor_s']:6.2f} s "
            f"({r['median_s'] / r['floor_s']:4.2f}x)  sites done {sites}  "
            f"last put returned {r['sent_s']:6.2f} s{lost}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sites", default="4x4", help="SITESxFACTORIES, e.g. 4x4")
    ap.add_argument("--rate", type=float, default=100.0, help="site uplink rate, Mbit/s")
    ap.add_argument("--sizes", default="big,cnn", help="big (22 MB), cnn (2.5 MB)")
    ap.add_argument("--patterns", default=",".join(PATTERNS), help=", ".join(PATTERNS))
    ap.add_argument("--configs", default="default,q16,block60",
                    help=f"{', '.join(CONFIGS)}; all patterns and sizes for the first, "
                    "--knob-patterns and --knob-sizes for the others")
    ap.add_argument("--knob-patterns", default="site,broadcast,up")
    ap.add_argument("--knob-sizes", default="big")
    ap.add_argument("--reps", type=int, default=3, help="trials per pattern, size and config")
    ap.add_argument("--chunk", type=int, default=256 * 1024, help="bytes a chunk (chunks)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--dir", help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    ap.add_argument("--ids", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--config", default="default", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        {"factory": _factory, "server": _server}[args.role](args)
        return {}
    exit_on_sigterm()
    from kcfed.launch.netns import unavailable

    why = unavailable()
    if why is not None:
        sys.exit(f"skipped: {why} (network namespaces need root)")
    n_sites, _, per_site = args.sites.partition("x")
    sites = (int(per_site),) * int(n_sites)
    configs = args.configs.split(",")
    for name, given, known in (("pattern", args.patterns, PATTERNS),
                               ("pattern", args.knob_patterns, PATTERNS),
                               ("config", args.configs, CONFIGS),
                               ("size", args.sizes, SIZES), ("size", args.knob_sizes, SIZES)):
        for x in given.split(","):
            if x not in known:
                sys.exit(f"error: unknown {name} {x!r} (one of {', '.join(known)})")
    started = machine()
    work = Path(tempfile.mkdtemp(prefix="kcfed-fanout-"))
    results: list[dict[str, Any]] = []
    for k, config in enumerate(configs):
        patterns, sizes = (args.patterns, args.sizes) if k == 0 else (args.knob_patterns,
                                                                      args.knob_sizes)
        trials = [{"name": f"{size}-{pattern}-{rep}", "config": config, "size": size,
                   "pattern": pattern, "rep": rep, "chunk": args.chunk}
                  for size in sizes.split(",") for pattern in patterns.split(",")
                  for rep in range(args.reps)]
        for t in trials:
            t["size_bytes"] = model_bytes(t["size"])
        plan = [{**t, "size": t["size_bytes"]} for t in trials]
        for t, r in zip(trials, run_config(work / config, config, sites, args.rate, plan),
                        strict=True):
            results.append({**r, "size": t["size"]})
    rows = summarise(results, args.rate)
    print(f"{args.sites} sites, {args.rate:g} Mbit/s uplinks; s from the first put to the "
          "last receipt (median), sites done: each site's last receipt")
    for r in rows:
        print(_line(r))
    result = {"machine": started, "command": " ".join(["python bench/zenoh_fanout.py",
                                                       *(argv if argv is not None else
                                                         sys.argv[1:])]),
              "sites": list(sites), "uplink_mbit": args.rate, "chunk": args.chunk,
              "rows": rows, "trials": results}
    save_json(result, args.json)
    if any("failed" in r for r in rows):
        sys.exit(1)
    return result


if __name__ == "__main__":
    main()
