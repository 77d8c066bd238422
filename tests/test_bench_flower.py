"""``bench/flower_app.py`` runs every arm (Flower's deployment, Flower's gRPC path, kcfed with
Flower's FedAvg and with its own) at the tiniest size, and each yields a time.

No figure is checked: timings belong in ``bench/RESULTS.md``. What is checked is that every arm
completed its rounds with every client's reply and ended with the global model that this many
FedAvg rounds of the app give.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("flwr", reason="flwr is not installed (the kcfed[flower] extra)")

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.flower_app import SYSTEMS, flwr_deploy_problem  # noqa: E402

DEPLOY_PROBLEM = flwr_deploy_problem()


@pytest.mark.slow
@pytest.mark.skipif(DEPLOY_PROBLEM is not None,
                    reason=f"Flower's CLI is missing: {DEPLOY_PROBLEM}")
def test_every_arm_times_two_rounds(tmp_path: Path) -> None:
    out = tmp_path / "flower_app.json"
    r = subprocess.run(
        [sys.executable, str(REPO / "bench" / "flower_app.py"), "--clients", "2",
         "--sizes", "tiny", "--rounds", "2", "--json", str(out)],
        capture_output=True, text=True, timeout=900, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    result = json.loads(out.read_text())
    rows = {row["system"]: row for row in result["rows"]}
    assert sorted(rows) == sorted(SYSTEMS)
    for system, row in rows.items():
        assert "failed" not in row, f"{system}: {row.get('failed')}"
        assert row["clients"] == 2
        assert len(row["periods"]) == 2, system
        for t in [*row["periods"], row["median_s"]]:
            assert math.isfinite(t) and t > 0, (system, t)
        assert math.isfinite(row["x_kcfed"]) and row["x_kcfed"] > 0, system
        # the same deterministic app from the same start: the model its rounds must give (one
        # round more or less, or another weighting, is off by over 0.1)
        assert row["final_rel_err"] is not None and row["final_rel_err"] < 1e-3, system
    assert len(result["loadavg_start"]) == 3
