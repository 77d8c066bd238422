"""Helpers shared by the benchmarks: model shapes, medians, machine facts, Flower's venv, memory.

The Flower parts of the benchmarks run in their own virtual environment, ``bench/.venv-flwr``
(created by :func:`flwr_python` with ``--system-site-packages``, so it sees this environment's
torch 2.13.0 and kcfed while ``flwr[simulation]`` and its pins stay inside it). The main
environment is never changed.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
FLWR_VENV = BENCH / ".venv-flwr"
FLWR_SPEC = "flwr[simulation]==1.42.0"

HIDDEN = {"cnn": 256, "big": 2560}
"""Model sizes by name: the paper's CNN (fc1 width 256, 633,924 parameters, 2.5 MB) and the same
CNN with a 2560-wide hidden layer (5.5 M parameters, 22 MB)."""

__all__ = [
    "BENCH",
    "FLWR_VENV",
    "HIDDEN",
    "REPO",
    "ReadyLog",
    "child_env",
    "cnn_arrays",
    "cnn_shapes",
    "exit_on_sigterm",
    "flwr_python",
    "machine",
    "median",
    "peak_rss_mb",
    "periods",
    "pss_mb",
    "save_json",
    "wait_until",
]


def cnn_shapes(hidden: int = 256, num_classes: int = 4) -> dict[str, tuple[int, ...]]:
    """The parameter shapes of :class:`kcfed.nn.FaultCNN` with an ``hidden``-wide fc1 (no torch)."""
    return {
        "conv1.weight": (32, 1, 3, 3),
        "conv1.bias": (32,),
        "conv2.weight": (64, 32, 3, 3),
        "conv2.bias": (64,),
        "conv3.weight": (128, 64, 3, 3),
        "conv3.bias": (128,),
        "fc1.weight": (hidden, 2048),
        "fc1.bias": (hidden,),
        "fc2.weight": (64, hidden),
        "fc2.bias": (64,),
        "fc3.weight": (num_classes, 64),
        "fc3.bias": (num_classes,),
    }


def cnn_arrays(hidden: int = 256, seed: int = 0) -> dict[str, np.ndarray]:
    """Random float32 parameters of those shapes (seeded)."""
    rng = np.random.default_rng(seed)
    return {
        k: rng.standard_normal(s, dtype=np.float32) * 0.05 for k, s in cnn_shapes(hidden).items()
    }


def median(xs: Sequence[float]) -> float:
    """The median (NaN for no values)."""
    return float(statistics.median(xs)) if xs else float("nan")


def periods(stamps: Sequence[float], skip: int = 1) -> list[float]:
    """Differences of consecutive time stamps, after dropping the first ``skip`` (warm-up)."""
    s = list(stamps)[skip:]
    return [b - a for a, b in itertools.pairwise(s)]


def machine() -> str:
    """One line: CPU model, cores, memory, Python, and the load when measured."""
    cpu = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    load = os.getloadavg()[0]
    return (
        f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()},"
        f" load {load:.1f} at start (shared with other engineers' tests)"
    )


def child_env(**extra: str) -> dict[str, str]:
    """The environment for benchmark children: repo on the path, one BLAS/OpenMP thread."""
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {
        **os.environ,
        "PYTHONPATH": path,
        "PYTHONUNBUFFERED": "1",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        **extra,
    }


def flwr_python(setup: bool = False) -> str | None:
    """The Python of ``bench/.venv-flwr`` if flwr imports there; with ``setup``, create it first.

    Returns ``None`` when Flower is not available (and ``setup`` is false, or it failed: the
    error is printed).
    """
    py = FLWR_VENV / "bin" / "python"
    if not py.exists() and setup:
        print(f"creating {FLWR_VENV} with {FLWR_SPEC} ...", file=sys.stderr, flush=True)
        subprocess.run(
            [sys.executable, "-m", "venv", "--system-site-packages", str(FLWR_VENV)], check=True
        )
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "-q", FLWR_SPEC], capture_output=True, text=True
        )
        if r.returncode != 0:
            print(f"pip install {FLWR_SPEC} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
            return None
    if not py.exists():
        return None
    r = subprocess.run([str(py), "-c", "import flwr"], capture_output=True, text=True)
    if r.returncode != 0:
        print(f"flwr does not import in {FLWR_VENV}: {r.stderr[-500:]}", file=sys.stderr)
        return None
    return str(py)


def exit_on_sigterm() -> None:
    """Turn SIGTERM into ``SystemExit`` so the benchmark's ``finally`` blocks stop its children."""

    def handler(signum: int, frame: object) -> None:
        sys.exit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def save_json(result: dict[str, Any], path: str | None) -> dict[str, Any]:
    """Write ``result`` to ``path`` as JSON (if a path is given); returns ``result``."""
    if path:
        Path(path).write_text(json.dumps(result, indent=1))
    return result


def _status_kb(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1])
    return float("nan")


def peak_rss_mb(pid: int) -> float:
    """The peak resident set (VmHWM) of a live process, MB."""
    return _status_kb(pid, "VmHWM") / 1024


def pss_mb(pids: Sequence[int]) -> float:
    """The summed proportional set size of live processes, MB (shared pages split fairly)."""
    total = 0.0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += float(line.split()[1]) / 1024
                    break
        except OSError:
            continue
    return total


def wait_until(pred: Callable[[], bool], timeout: float, interval: float = 0.05) -> bool:
    """Poll ``pred()`` until true or ``timeout`` seconds passed; returns the last value."""
    end = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(interval)


class ReadyLog(logging.Handler):
    """Takes ``measure()`` once, when the round engine logs that ``n`` clients are ready.

    :meth:`attach` hooks it to ``kcfed.server.engine`` (at INFO). ``value`` is ``None`` until
    then: ``ReadyLog(n)`` stamps ``time.monotonic()``; ``bench/scale.py`` measures memory.
    """

    def __init__(self, n: int, measure: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.n, self.measure = n, measure
        self.value: float | None = None

    def emit(self, record: logging.LogRecord) -> None:
        if self.value is None and "connected (%d ready)" in str(record.msg) and record.args:
            if record.args[-1] >= self.n:  # type: ignore[index,operator]
                self.value = self.measure()

    def attach(self) -> ReadyLog:
        eng = logging.getLogger("kcfed.server.engine")
        eng.addHandler(self)
        eng.setLevel(logging.INFO)
        return self
