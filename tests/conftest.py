"""Shared fixtures: a launcher for multi-process federations on loopback, stopped by PID."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from kcfed.sim.launcher import Federation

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


def read_metrics(state: Path) -> list[dict]:
    return [json.loads(x) for x in (state / "metrics.jsonl").read_text().splitlines() if x]
