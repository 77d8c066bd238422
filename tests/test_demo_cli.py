"""``kcfed-sim demo --quick`` as a user runs it: twice in one folder, the same table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")  # the simulator's tests

pytestmark = pytest.mark.slow


def _demo(out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(Path(sys.executable).parent / "kcfed-sim"), "demo", "--quick", "--out", str(out)],
        capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL,
    )


def test_quick_demo_is_repeatable_and_says_what_it_shows(tmp_path: Path) -> None:
    out = tmp_path / "demo-out"
    first = _demo(out)
    assert first.returncode == 0, first.stderr[-3000:]
    table = json.loads((out / "accuracy.json").read_text())
    assert {r["client"] for r in table} == {"P1-a", "P2-a", "G1-a", "G2-a", "R1-a"}
    assert "smoke-sized" in first.stdout
    assert "started afresh" not in first.stdout
    # one verdict per client, and a plain sentence when the story is not shown
    verdicts = [ln.split()[0] for ln in first.stdout.splitlines()
                if ln.startswith(("  ok ", "  NOT "))]
    assert len(verdicts) == 5
    assert ("NOT" in verdicts) == ("too small for it" in first.stdout)
    second = _demo(out)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "started afresh: removed the kept models" in second.stdout
    assert json.loads((out / "accuracy.json").read_text()) == table
    rounds = [r for r in map(json.loads, (out / "server-state" / "metrics.jsonl").read_text()
                             .splitlines()) if r.get("event") == "round"]
    assert [r["round"] for r in rounds] == [1, 2, 3]
