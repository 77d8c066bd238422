"""A client fleet's start-up: seconds from ``kcfed-client --data ×N`` until all N are welcomed.

    python bench/fleet_connect.py                         # 16 folders, both arms, 3 runs each
    python bench/fleet_connect.py --clients 4 --repeats 1   # smoke

A ``kcfed-server`` (FedAvg, ``--min-clients N``) listens on 127.0.0.1 first; then the clock
starts and one ``kcfed-client --data f1 ... --data fN`` is launched (a warm parent that forks one
client per folder). The time is taken when the server logs ``client ... connected (N ready)``:
every client has loaded its data, opened its zenoh session and been welcomed. Two arms, the same
16 synthetic factory folders:

- ``builtin``: kcfed's own fault-diagnosis client (it reads and augments each folder's runs;
  their image caches are built by an unmeasured first run, as on any start after the first);
- ``app``: ``--app torch_app:make_client``, a small user's client written by this script into the
  folder the command runs in (imported from the current directory); its module imports torch and
  its factory builds a torch model, as a real one would.

Each arm runs once unmeasured, then ``--repeats`` times; the table shows the median and every
run. The processes are stopped by their PIDs after each run. ``--json`` writes the figures.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import child_env, exit_on_sigterm, machine, median, save_json, wait_until

__all__ = ["main", "time_fleet"]

ARMS = ("builtin", "app")

TORCH_APP = '''"""A user's --app client: a torch model (written by bench/fleet_connect.py)."""

import numpy as np
import torch

from kcfed.client import NumPyClient


class TorchClient(NumPyClient):
    def __init__(self, data_dir: str) -> None:
        self.data_dir = data_dir
        self.model = torch.nn.Sequential(torch.nn.Linear(12, 32), torch.nn.ReLU(),
                                         torch.nn.Linear(32, 4))

    def get_parameters(self, config):
        return {k: v.detach().numpy().copy() for k, v in self.model.state_dict().items()}

    def fit(self, parameters, config):
        return parameters, 1, {}

    def evaluate(self, parameters, config):
        return 0.0, 1, {"accuracy": 0.0}


def make_client(data_dir: str) -> TorchClient:
    return TorchClient(data_dir)
'''


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def time_fleet(workdir: Path, folders: list[Path], arm: str, timeout: float = 300.0) -> float:
    """Seconds from launching the fleet until the server has welcomed every folder's client."""
    from kcfed.launch import Federation, LaunchError

    n = len(folders)
    workdir.mkdir(parents=True)
    (workdir / "torch_app.py").write_text(TORCH_APP)  # --app imports it from the current folder
    with Federation(workdir, env=child_env()) as fed:
        server = fed.start_server(rounds=1, min_clients=n, join_timeout=timeout,
                                  state=workdir / "state", extra=["--max-parallel", "1"])
        if not wait_until(lambda: _listening(fed.port), 60):
            raise LaunchError(f"server not listening after 60 s:\n{server.output()[-2000:]}")
        extra = ["--app", "torch_app:make_client"] if arm == "app" else ["--augment", "2"]
        start = time.monotonic()
        fleet = fed.start_fleet(folders, join_timeout=timeout, extra=extra)
        ready = f"connected ({n} ready)"
        if not wait_until(lambda: ready in server.output(), timeout, interval=0.01):
            raise LaunchError(f"not all {n} clients welcomed after {timeout:g} s:\n"
                              f"{fleet.output()[-2000:]}")
        return time.monotonic() - start


def run(clients: int, repeats: int, arms: list[str], timeout: float) -> dict[str, Any]:
    from kcfed.data import write_synthetic_factory

    root = Path(tempfile.mkdtemp(prefix="kcfed-fleet-connect-"))
    folders = [write_synthetic_factory(root / "data" / f"f{i:02d}", runs_per_state=5, seed=i)
               for i in range(clients)]
    result: dict[str, Any] = {"clients": clients, "repeats": repeats, "machine": machine(),
                              "arms": {}}
    for arm in arms:
        runs = []
        for i in range(repeats + 1):  # the first is unmeasured: caches, page cache
            secs = time_fleet(root / f"{arm}-{i}", folders, arm, timeout)
            if i:
                runs.append(secs)
            print(f"{arm} run {i}{' (warm-up)' if not i else ''}: {secs:.2f} s", file=sys.stderr)
        result["arms"][arm] = {"median_s": median(runs), "runs_s": runs}
    return result


def table(result: dict[str, Any]) -> str:
    lines = [f"{result['clients']} clients, medians of {result['repeats']} runs"
             f" ({result['machine']})",
             "| client | start to all welcomed, s | runs, s |", "|---|---|---|"]
    for arm, r in result["arms"].items():
        name = "built-in (--data ×N)" if arm == "builtin" else "--app torch_app:make_client"
        lines.append(f"| {name} | {r['median_s']:.2f} | "
                     + ", ".join(f"{x:.2f}" for x in r["runs_s"]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--arms", default=",".join(ARMS), help="builtin, app or both")
    p.add_argument("--timeout", type=float, default=300.0, help="bound on one run, seconds")
    p.add_argument("--json", help="also write the figures here")
    a = p.parse_args(argv)
    arms = [x for x in a.arms.split(",") if x]
    if any(x not in ARMS for x in arms) or a.clients < 1 or a.repeats < 1:
        p.error(f"--arms from {', '.join(ARMS)}; --clients and --repeats at least 1")
    exit_on_sigterm()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    result = run(a.clients, a.repeats, arms, a.timeout)
    save_json(result, a.json)
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
