"""``bench/secagg.py``: the SecAgg+ parameters as each framework takes them, the final-model check,
and (slow) every arm at the tiniest size.

No figure is checked: timings belong in ``bench/RESULTS.md``. What is checked is that every arm
completed its rounds with every client's reply and ended with the global model that this many
FedAvg rounds of the app give, within float32 rounding (plain) or the quantisation bound
(masked).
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

from bench.flower_app import flwr_deploy_problem  # noqa: E402
from bench.secagg import (  # noqa: E402
    FLOAT_TOL,
    SYSTEMS,
    SecAggParams,
    _check,
    _ratios,
    expected_sum,
    final_bound,
    flower_weights,
    kcfed_secagg_sum,
    plain_of,
    quantisation_bound,
    sim_python,
)

DEPLOY_PROBLEM = flwr_deploy_problem()


def test_parameters_are_the_same_for_both_frameworks() -> None:
    p = SecAggParams(num_shares=5, threshold=3, clip=8.0, quant_bits=22, mod_bits=32)
    assert p.kcfed_spec() == "threshold=3,clip=8,bits=22,mod_bits=32,neighbours=4"
    kw = p.flower_kwargs()
    assert kw["num_shares"] == 5 and kw["reconstruction_threshold"] == 3
    assert kw["clipping_range"] == 8.0
    assert kw["quantization_range"] == 2 ** 22 and kw["modulus_range"] == 2 ** 32
    # kcfed's own parser takes the spec, with the same numbers
    from kcfed.server.secure import parse_secagg

    s = parse_secagg(p.kcfed_spec())
    assert (s.threshold, s.clip, s.bits, s.mod_bits, s.neighbours) == (3, 8.0, 22, 32, 4)


def test_flower_workflow_accepts_the_parameters() -> None:
    from flwr.server.workflow import SecAggPlusWorkflow

    w = SecAggPlusWorkflow(**SecAggParams().flower_kwargs())
    assert (w.num_shares, w.reconstruction_threshold) == (5, 3)


@pytest.mark.parametrize("kw", [{"num_shares": 4}, {"num_shares": 1}, {"threshold": 5},
                                {"threshold": 1}, {"quant_bits": 32}, {"mod_bits": 64}])
def test_parameters_refused(kw: dict[str, int]) -> None:
    with pytest.raises(ValueError):
        SecAggParams(**kw)


def test_run_config_round_trip() -> None:
    cfg = SecAggParams(num_shares=7, threshold=4).run_config(True)
    assert cfg["secaggplus"] == 1 and cfg["num_shares"] == 7 and cfg["threshold"] == 4


def test_flower_weights_are_quantised_ratios() -> None:
    p = SecAggParams(quant_bits=4, max_weight=100.0)
    # 10/100 * 16 = 1.6 -> 2/16; 11/100 * 16 = 1.76 -> 2/16; 12/100 * 16 = 1.92 -> 2/16
    assert flower_weights(3, p) == [0.125, 0.125, 0.125]
    fine = flower_weights(3, SecAggParams())
    assert all(abs(w - (10 + i) / 1000) <= 2 ** -23 for i, w in enumerate(fine))


def test_bounds_grow_with_quantisation() -> None:
    p = SecAggParams()
    plain = final_bound("kcfed-plain", 16, 8, 4, p)
    assert final_bound("flwr-secaggplus", 16, 8, 4, p) > plain
    assert final_bound("kcfed-secagg", 16, 8, 4, p) >= plain
    fine, coarse = (quantisation_bound(s, 16, 8, 4, SecAggParams(quant_bits=b))
                    for s in ("kcfed-secagg",) for b in (22, 12))
    assert 0 < fine < coarse
    assert quantisation_bound("kcfed-plain", 16, 8, 4, p) == 0


def test_kcfed_quantised_sum_is_fedavg_within_the_bound_and_not_at_coarse_levels() -> None:
    from bench.flower_app import expected_final_sum

    fedavg = expected_final_sum(16, 3, 4)
    for bits in (22, 8):
        p = SecAggParams(quant_bits=bits)
        got, slack = kcfed_secagg_sum(16, 3, 4, p)
        assert abs(got - fedavg) <= quantisation_bound("kcfed-secagg", 16, 3, 4, p) + slack
    fine = kcfed_secagg_sum(16, 3, 4, SecAggParams(quant_bits=29))[0]
    coarse = kcfed_secagg_sum(16, 3, 4, SecAggParams(quant_bits=8))[0]
    assert abs(fine - fedavg) < 1e-3 * abs(fedavg)
    assert abs(coarse - fedavg) > 10 * abs(fine - fedavg)


def _row(system: str, final_sum: float) -> dict[str, object]:
    return {"system": system, "clients": 4, "final_sum": final_sum, "median_s": 1.0}


def test_check_accepts_the_expected_model_and_refuses_one_round_more() -> None:
    from bench.flower_app import expected_final_sum

    p = SecAggParams()
    for system in SYSTEMS:
        right = _row(system, expected_sum(system, 16, 4, 4, p))
        _check(right, 16, 4, p)
        assert right["final_ok"] is True, system
        wrong = _row(system, expected_sum(system, 16, 4, 5, p))  # a round more
        _check(wrong, 16, 4, p)
        assert wrong["final_ok"] is False, (system, wrong)
    unweighted = _row("kcfed-plain", expected_final_sum(16, 4, 4, [1, 1, 1, 1]))
    _check(unweighted, 16, 4, p)
    assert unweighted["final_ok"] is False
    assert FLOAT_TOL < 0.1


def test_ratios_against_kcfed_and_own_plain() -> None:
    rows = [{"system": s, "median_s": m} for s, m in
            [("kcfed-plain", 1.0), ("kcfed-secagg", 3.0), ("flwr-plain", 10.0),
             ("flwr-secaggplus", 40.0)]] + [{"system": "flwr-sim-plain", "failed": "x"},
                                            {"system": "flwr-sim-secaggplus", "median_s": 8.0}]
    _ratios(rows)
    by = {r["system"]: r for r in rows}
    assert by["kcfed-secagg"]["x_plain"] == 3.0 and by["kcfed-secagg"]["x_kcfed_plain"] == 3.0
    assert by["flwr-secaggplus"]["x_plain"] == 4.0
    assert by["flwr-secaggplus"]["x_kcfed_plain"] == 40.0
    assert "x_plain" not in by["flwr-sim-secaggplus"]  # its plain arm failed
    assert plain_of("flwr-sim-secaggplus") == "flwr-sim-plain"
    assert plain_of("kcfed-secagg") == "kcfed-plain"


def _run(tmp_path: Path, systems: list[str]) -> dict[str, dict[str, object]]:
    out = tmp_path / "secagg.json"
    r = subprocess.run(
        [sys.executable, str(REPO / "bench" / "secagg.py"), "--clients", "3", "--sizes", "tiny",
         "--rounds", "2", "--systems", ",".join(systems), "--json", str(out)],
        capture_output=True, text=True, timeout=1200, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    result = json.loads(out.read_text())
    assert len(result["loadavg_start"]) == 3
    assert result["kcfed_secagg"] == SecAggParams().kcfed_spec()
    rows = {row["system"]: row for row in result["rows"]}
    assert sorted(rows) == sorted(systems)
    for system, row in rows.items():
        assert "failed" not in row, f"{system}: {row.get('failed')}"
        assert row["clients"] == 3
        assert len(row["periods"]) == 2, system
        for t in [*row["periods"], row["median_s"]]:
            assert math.isfinite(t) and t > 0, (system, t)
        # the model this many FedAvg rounds give, within float32 rounding or the bound of the
        # quantisation (one round more or less is off by far more: the unit tests above)
        assert row["final_ok"] is True, (system, row)
    return rows


@pytest.mark.slow
def test_kcfed_arms_time_two_rounds(tmp_path: Path) -> None:
    rows = _run(tmp_path, ["kcfed-plain", "kcfed-secagg"])
    assert rows["kcfed-secagg"]["x_plain"] == rows["kcfed-secagg"]["x_kcfed_plain"]


@pytest.mark.slow
@pytest.mark.skipif(DEPLOY_PROBLEM is not None,
                    reason=f"Flower's CLI is missing: {DEPLOY_PROBLEM}")
def test_flower_deployment_secaggplus_arm_times_two_rounds(tmp_path: Path) -> None:
    # Flower's plain deployment arm is bench/flower_app.py's, tested in test_bench_flower.py
    _run(tmp_path, ["kcfed-plain", "flwr-secaggplus"])


@pytest.mark.slow
@pytest.mark.skipif(sim_python()[0] is None, reason=f"no simulation runtime: {sim_python()[1]}")
def test_flower_simulation_arms_time_two_rounds(tmp_path: Path) -> None:
    _run(tmp_path, ["kcfed-plain", "flwr-sim-plain", "flwr-sim-secaggplus"])
