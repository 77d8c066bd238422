"""Helpers shared by the benchmarks: model shapes, medians, machine facts, Flower's venv, memory,
and the verdict on an arm (a time only for an arm whose clients all trained).

The Flower parts of the benchmarks run in their own virtual environment, ``bench/.venv-flwr``,
which ``--setup-flwr`` (:func:`flwr_python`) creates: an isolated venv with ``torch==2.13.0``
(the CPU build), kcfed installed editable from this checkout and ``flwr[simulation]==1.42.0``,
so Flower's pins stay inside it and the main environment is never changed.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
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
TORCH_SPEC = "torch==2.13.0"
"""The only torch this project installs (the CPU build; another spec pulls a CUDA one)."""

HIDDEN = {"cnn": 256, "big": 2560}
"""Model sizes by name: the paper's CNN (fc1 width 256, 633,924 parameters, 2.5 MB) and the same
CNN with a 2560-wide hidden layer (5.5 M parameters, 22 MB)."""

__all__ = [
    "BENCH",
    "FLWR_VENV",
    "HIDDEN",
    "REPO",
    "ArmFailedError",
    "ReadyLog",
    "child_env",
    "cnn_arrays",
    "cnn_shapes",
    "exit_on_sigterm",
    "failed_rows",
    "fit_round",
    "flwr_fit_round",
    "flwr_python",
    "flwr_round",
    "flwr_venv_problem",
    "judge_rounds",
    "kcfed_round",
    "machine",
    "mark_failed",
    "median",
    "peak_rss_mb",
    "periods",
    "pss_mb",
    "require_rounds",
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


def flwr_venv_problem(py: Path | str | None = None) -> str | None:
    """Why the Flower venv cannot run the Flower arms (``None`` when it can).

    It must import flwr, torch and this checkout's kcfed (the Flower simulation arm trains
    kcfed's client; the venv's kcfed must be the repo, not another copy).
    """
    py = Path(py) if py is not None else FLWR_VENV / "bin" / "python"
    if not py.exists():
        return f"{FLWR_VENV} does not exist"
    probe = (
        "import importlib.util as u, sys\n"
        "missing = [m for m in ('flwr', 'torch', 'kcfed', 'zenoh') if u.find_spec(m) is None]\n"
        "if missing: sys.exit('lacks ' + ', '.join(missing))\n"
        "import flwr, torch, kcfed\n"
        "print(torch.__version__.split('+')[0], kcfed.__file__)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, env=env,
                       cwd="/", timeout=300)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["it does not start"])[-1]
        return f"{FLWR_VENV} {last}"
    version, where = r.stdout.split()
    if version != TORCH_SPEC.split("==")[1]:
        return f"{FLWR_VENV} has torch {version}, not {TORCH_SPEC.split('==')[1]}"
    if not Path(where).resolve().is_relative_to(REPO):
        return f"{FLWR_VENV}'s kcfed is {Path(where).parent}, not this checkout's"
    return None


def _pip(py: Path, *spec: str) -> str | None:
    cmd = [str(py), "-m", "pip", "install", "-q", *spec]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return f"pip install {' '.join(spec)} failed:\n{r.stderr[-2000:]}"
    return None


def flwr_python(setup: bool = False) -> str | None:
    """The Python of ``bench/.venv-flwr`` if it can run the Flower arms; with ``setup``, create
    or complete it first (torch, kcfed editable from this checkout, Flower).

    Returns ``None`` when it cannot (the reason is printed, with the set-up command).
    """
    py = FLWR_VENV / "bin" / "python"
    problem = flwr_venv_problem(py)
    if problem is not None and setup:
        print(f"setting up {FLWR_VENV} ({TORCH_SPEC}, kcfed from {REPO}, {FLWR_SPEC}) ...",
              file=sys.stderr, flush=True)
        if not py.exists():
            subprocess.run([sys.executable, "-m", "venv", str(FLWR_VENV)], check=True)
        failed = _pip(py, TORCH_SPEC) or _pip(py, "-e", str(REPO), FLWR_SPEC, TORCH_SPEC)
        problem = failed or flwr_venv_problem(py)
    if problem is not None:
        print(f"Flower arms unavailable: {problem}"
              + ("" if setup else " (run the benchmark with --setup-flwr to set it up)"),
              file=sys.stderr)
        return None
    return str(py)


def fit_round(replies: int, failures: dict[str, int] | None = None,
              examples: Sequence[int] = (), losses: Sequence[float | None] = ()) -> dict[str, Any]:
    """One round as the verdict needs it: successful fit replies, failures by reason, the
    replies' ``num_examples`` and, for training clients, their training losses."""
    return {"replies": int(replies), "failures": {k: int(v) for k, v in (failures or {}).items()
                                                  if v},
            "examples": [int(n) for n in examples],
            "losses": [None if x is None else float(x) for x in losses]}


def kcfed_round(rec: dict[str, Any]) -> dict[str, Any]:
    """A kcfed server's ``round`` record (``on_record``) as a :func:`fit_round`."""
    fits = list((rec.get("fit_clients") or {}).values())
    return fit_round(len(fits), rec.get("failures"),
                     [int(f.get("num_examples") or 0) for f in fits],
                     [f.get("train_loss") for f in fits])


def flwr_round(replies: Sequence[Any]) -> dict[str, Any]:
    """The replies of a Flower Message-API training round as a :func:`fit_round` (an error
    reply is a failure, by the last line of its reason)."""
    failures: dict[str, int] = {}
    examples, losses = [], []
    for msg in replies:
        if msg.has_error():
            why = (str(msg.error.reason).strip().splitlines() or ["error"])[-1][:200]
            failures[why] = failures.get(why, 0) + 1
            continue
        metrics = msg.content.get("metrics", {}) if hasattr(msg.content, "get") else {}
        examples.append(int(metrics.get("num-examples", 0)))
        losses.append(metrics.get("train_loss"))
    return fit_round(len(examples), failures, examples, losses)


def flwr_fit_round(results: Sequence[Any], failures: Sequence[Any]) -> dict[str, Any]:
    """Flower's legacy ``aggregate_fit(results, failures)`` arguments as a :func:`fit_round`."""
    reasons: dict[str, int] = {}
    for f in failures:
        why = type(f).__name__ if isinstance(f, BaseException) else "failed reply"
        reasons[why] = reasons.get(why, 0) + 1
    examples = [int(res.num_examples) for _, res in results]
    return fit_round(len(examples), reasons, examples)


def _round_problem(rec: dict[str, Any], clients: int, trains: bool) -> str | None:
    fails = rec.get("failures") or {}
    if fails:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(fails.items()))
        return f"{sum(fails.values())} failed fits ({reasons})"
    if rec["replies"] < clients:
        return f"{rec['replies']} of {clients} clients replied"
    if sum(rec["examples"]) <= 0:
        return "the clients reported 0 examples"
    if trains:
        bad = sum(1 for x in rec["losses"] if x is None or not math.isfinite(x))
        missing = rec["replies"] - len(rec["losses"]) + bad
        if missing:
            return f"{missing} of {rec['replies']} clients reported no training loss"
    return None


def judge_rounds(rounds: Sequence[dict[str, Any]], clients: int, trains: bool = True,
                 expected: int | None = None) -> str | None:
    """Why an arm's rounds (:func:`fit_round` records) are not a result, or ``None``.

    Not a result: fewer rounds than ``expected``, a round with failed fits, fewer replies than
    ``clients``, no examples, or (``trains``) a reply without a finite training loss.
    """
    if not rounds:
        return "no round completed"
    if expected is not None and len(rounds) < expected:
        return f"{len(rounds)} of {expected} rounds completed"
    bad = [(i + 1, p) for i, rec in enumerate(rounds)
           if (p := _round_problem(rec, clients, trains)) is not None]
    if not bad:
        return None
    first, why = bad[0]
    more = f" (and {len(bad) - 1} more of {len(rounds)} rounds)" if len(bad) > 1 else ""
    return f"round {first}: {why}{more}"


TIME_KEYS = ("periods", "s_per_round", "median_s", "min_s", "x_ideal", "ideal_s",
             "first_round_done_s", "ready_s", "images_per_s", "fit_images_per_s", "epoch_s",
             "fit_s")


class ArmFailedError(RuntimeError):
    """An arm whose rounds are not a result (:func:`judge_rounds` says why)."""


def require_rounds(rounds: Sequence[dict[str, Any]], clients: int, trains: bool = True,
                   expected: int | None = None) -> None:
    """Raise :class:`ArmFailedError` with :func:`judge_rounds`'s reason, if it gives one."""
    why = judge_rounds(rounds, clients, trains, expected)
    if why is not None:
        raise ArmFailedError(why)


def failed_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of a benchmark's result that failed (``failed`` or an old-style ``error``)."""
    return [r for r in result.get("rows", []) if r.get("failed") or r.get("error")]


def mark_failed(row: dict[str, Any], reason: str | None) -> dict[str, Any]:
    """With a ``reason``: the row says ``failed`` and carries no time (a failed arm's timings
    measure something else, such as clients that crash at once). Returns ``row``."""
    if reason:
        row["failed"] = reason
        for k in TIME_KEYS:
            row.pop(k, None)
    return row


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
