"""Shared fixtures: a launcher for multi-process federations on loopback, stopped by PID."""

from __future__ import annotations

import json
import os
import shutil
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from kcfed.data import write_synthetic_factory
from kcfed.launch import Federation

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def fed(tmp_path: Path) -> Iterator[Federation]:
    """A :class:`Federation` in ``tmp_path`` whose children can import ``tests/apps.py``."""
    path = os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    f = Federation(tmp_path, env={"PYTHONPATH": path})
    try:
        yield f
    finally:
        f.stop()
        for p in f.procs.values():
            assert not p.alive(), f"{p.name} (pid {p.pid}) still running"


@pytest.fixture
def sigint_default() -> Iterator[None]:
    """Start the children with SIGINT's default action, also when this run inherited it ignored
    (a shell starts background jobs so: ``bash .ci/run &``). An ignored SIGINT is inherited
    across exec and Python keeps it ignored, so the child could not be tested for Ctrl-C; its
    own behaviour (respect an inherited ignore, as Python does) is not what is under test."""
    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if before == signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.fixture(scope="module")
def factory(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 states × 6 runs of ~300 samples, separable by torque offset / motion / load."""
    return write_synthetic_factory(tmp_path_factory.mktemp("f") / "factory", runs_per_state=6)


@pytest.fixture
def folder(factory: Path, tmp_path: Path) -> Path:
    """A private copy of ``factory``, so each test has its own kcfed-client/ state."""
    return Path(shutil.copytree(factory, tmp_path / "factory"))


def read_metrics(state: Path) -> list[dict]:
    return [json.loads(x) for x in (state / "metrics.jsonl").read_text().splitlines() if x]
