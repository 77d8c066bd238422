"""Secure aggregation's round time: kcfed's against Flower's SecAgg+ workflow, each against plain
FedAvg of the same framework, in one run.

    python bench/secagg.py --clients 16 --rounds 6 --json bench/results/secagg.json
    python bench/secagg.py --clients 16 --rounds 6 --deploy-rounds 3   # fewer deployment rounds
    python bench/secagg.py --clients 3 --sizes tiny --rounds 2 --systems kcfed-plain,kcfed-secagg

Run it with kcfed's Python (the ``kcfed[flower]`` extra: flwr 1.42 and its
``flower-superlink``, ``flower-supernode`` and ``flwr``), this tree first on the path; the
simulation arms run in ``bench/.venv-flwr`` (``--setup-flwr`` of the other benchmarks; it has
ray) unless this Python has ray.

The app is ``bench/flower_app.py``'s, unmodified: a Flower ``NumPyClient`` with the paper's
CNN (``cnn``, 2.5 MB; ``tiny``, 0.4 MB, for smoke runs) whose ``fit`` returns the parameters it
received plus a seeded constant per array, with ``10 + partition-id`` examples (no training:
the bench measures the framework), and Flower's ``FedAvg`` (``fraction_evaluate=0``) stamping
the time after each ``aggregate_fit``. The arms, per model size and N, one after the other in
an order that rotates from one (size, N) to the next:

- ``kcfed-plain``: ``kcfed-server`` with kcfed's streaming FedAvg
  (``bench.flower_app:TimedNativeFedAvg``) and N ``kcfed-client --app
  bench.flower_app:client_fn`` (``bench/flower_app.py``'s ``kcfed-native``);
- ``kcfed-secagg``: the same with ``--secagg threshold=T,clip=C,bits=B,mod_bits=M,neighbours=K``
  (:meth:`SecAggParams.kcfed_spec`);
- ``flwr-plain``: Flower's deployment (``flower-superlink``, N ``flower-supernode``, ``flwr
  run``) of a ``ServerApp`` running ``DefaultWorkflow()`` with that ``FedAvg``
  (``workflow_server_app``) and ``ClientApp(client_fn=client_fn)``;
- ``flwr-secaggplus``: the same with ``DefaultWorkflow(fit_workflow=SecAggPlusWorkflow(...))``
  and ``ClientApp(client_fn=client_fn, mods=[secaggplus_mod])`` (``secaggplus_client_app``);
- ``flwr-sim-plain``, ``flwr-sim-secaggplus``: the same two apps under Flower's simulation
  runtime (``flwr.simulation.run_simulation``, ray, N virtual SuperNodes of one CPU each, in
  one process tree) instead of the deployment.

The SecAgg+ parameters are the same on both sides (:class:`SecAggParams`; defaults in
brackets): each secret is shared among ``num_shares`` holders [5], the client and its
``num_shares - 1`` ring neighbours (Flower's ``num_shares``; kcfed's ``neighbours=K`` with
``K = num_shares - 1``); ``threshold`` of them rebuild it [3] (Flower's
``reconstruction_threshold``); values are clipped to ``[-clip, clip]`` [8.0, Flower's default
``clipping_range``] and quantised to ``2**quant_bits`` levels [22: Flower's default
``quantization_range = 2**22``; kcfed's ``bits``], summed modulo ``2**mod_bits`` [32: Flower's
``modulus_range = 2**32``; kcfed's ``mod_bits``]; Flower's ``max_weight`` [1000] scales its
weights. What they quantise differs: Flower's clients mask ``num_examples / max_weight`` times
their parameters, with stochastic rounding; kcfed's mask ``num_examples / sum(num_examples)``
times their delta, rounded to nearest.

Every server starts from the same seeded parameters, so the global model after R rounds is
known (``bench.flower_app.expected_final_sum``). Each row holds ``final_sum`` (the sum of the
final parameters), ``final_abs_err`` (its distance from the expected one), ``final_bound``
(:func:`final_bound`: float32 rounding for the plain arms, plus the quantisation bound for the
masked ones) and ``final_ok`` (the error is within it). Per arm: the median period between
round completions after a warm-up round, as stamped inside the server, its ratio to
``kcfed-plain`` of the same size and N (``x_kcfed_plain``) and to the plain arm of its own
runtime (``x_plain``). Every process listens on 127.0.0.1 on a free port, every wait is bounded
and every process (with what it spawned) is stopped by its PID; an arm that cannot run says why
in its row (``failed``).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flwr.client import Client, ClientApp
from flwr.client.mod import secaggplus_mod
from flwr.common import Context
from flwr.server import Grid, LegacyContext, ServerApp, ServerConfig
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow

from bench.common import (
    FLWR_VENV,
    ArmFailedError,
    cnn_arrays,
    exit_on_sigterm,
    failed_rows,
    save_json,
)
from bench.flower_app import (
    BenchClient,
    _arm,
    _param_sum,
    _stall,
    _watch,
    arm_parser,
    chosen,
    client_app,
    client_fn,
    end_group,
    expected_final_sum,
    groups,
    new_result,
    run_flwr_deploy,
    run_kcfed,
    timed_fedavg,
    work_root,
)
from bench.round_overhead import _Procs
from kcfed.privacy.secagg_quant import dequantise_sum, error_bound, quantise

SYSTEMS = ("kcfed-plain", "kcfed-secagg", "flwr-plain", "flwr-secaggplus", "flwr-sim-plain",
           "flwr-sim-secaggplus")
BASELINE = "kcfed-plain"
DEPLOYED = frozenset({"flwr-plain", "flwr-secaggplus"})
MASKED = frozenset({"kcfed-secagg", "flwr-secaggplus", "flwr-sim-secaggplus"})
FLOAT_TOL = 1e-3
"""The plain arms' tolerance, relative to the model's total change: float32 rounding (one
FedAvg round more or less, or another weighting, is off by over 0.1)."""
CONFIDENCE = 1e-9
"""The probability that stochastic rounding's error passes :func:`final_bound` (Hoeffding)."""

__all__ = [
    "SYSTEMS",
    "SecAggParams",
    "client_app",
    "final_bound",
    "flower_weights",
    "main",
    "plain_of",
    "run_workflow",
    "secaggplus_client_app",
    "workflow_server_app",
]


@dataclass(frozen=True)
class SecAggParams:
    """One set of SecAgg+ parameters, as both frameworks take them (see the module's text)."""

    num_shares: int = 5
    threshold: int = 3
    clip: float = 8.0
    quant_bits: int = 22
    mod_bits: int = 32
    max_weight: float = 1000.0

    def __post_init__(self) -> None:
        if self.num_shares < 3 or self.num_shares % 2 == 0:
            raise ValueError(f"num_shares must be an odd number >= 3, got {self.num_shares}")
        if not 2 <= self.threshold < self.num_shares:
            raise ValueError(f"threshold must be 2 to num_shares - 1 ({self.num_shares - 1}),"
                             f" got {self.threshold}")
        if not 1 <= self.quant_bits < self.mod_bits <= 32:
            raise ValueError("need 1 <= quant_bits < mod_bits <= 32 (Flower's modulus is at"
                             f" most 2**32), got {self.quant_bits}, {self.mod_bits}")

    def kcfed_spec(self) -> str:
        """``kcfed-server --secagg``'s value."""
        return (f"threshold={self.threshold},clip={self.clip:g},bits={self.quant_bits},"
                f"mod_bits={self.mod_bits},neighbours={self.num_shares - 1}")

    def flower_kwargs(self) -> dict[str, Any]:
        """``SecAggPlusWorkflow``'s arguments."""
        return {"num_shares": self.num_shares, "reconstruction_threshold": self.threshold,
                "max_weight": self.max_weight, "clipping_range": self.clip,
                "quantization_range": 2 ** self.quant_bits,
                "modulus_range": 2 ** self.mod_bits}

    def run_config(self, secaggplus: bool) -> dict[str, int | float]:
        """The Flower app's run config keys for these parameters."""
        return {"secaggplus": int(secaggplus), **asdict(self)}


# -- the Flower apps ---------------------------------------------------------------------------
secaggplus_client_app = ClientApp(client_fn=client_fn, mods=[secaggplus_mod])


def run_workflow(grid: Grid, context: Context, cfg: dict[str, Any]) -> None:
    """A ServerApp's main: ``DefaultWorkflow`` (with ``SecAggPlusWorkflow`` as its fit workflow
    when ``cfg["secaggplus"]``) around ``bench.flower_app.timed_fedavg``. ``cfg``: ``out``,
    ``clients``, ``hidden``, ``rounds`` and :class:`SecAggParams`' fields."""
    rounds = int(cfg["rounds"])
    strategy = timed_fedavg(str(cfg["out"]), int(cfg["clients"]), int(cfg["hidden"]), rounds)
    legacy = LegacyContext(context=context, strategy=strategy,
                           config=ServerConfig(num_rounds=rounds, round_timeout=600))
    if int(cfg.get("secaggplus", 0)):
        names = SecAggParams.__dataclass_fields__
        params = SecAggParams(**{k: type(getattr(SecAggParams, k))(cfg[k]) for k in names})
        DefaultWorkflow(fit_workflow=SecAggPlusWorkflow(**params.flower_kwargs()))(grid, legacy)
    else:
        DefaultWorkflow()(grid, legacy)


workflow_server_app = ServerApp()


@workflow_server_app.main()
def _deployed_main(grid: Grid, context: Context) -> None:
    run_workflow(grid, context, dict(context.run_config))


def _sim_client(hidden: int, context: Context) -> Client:
    return BenchClient(hidden, int(context.node_config["partition-id"])).to_client()


def _simulate(args: argparse.Namespace) -> None:
    """The simulation arms' process: both apps under ``run_simulation`` (ray)."""
    from flwr.simulation import run_simulation

    cfg = {"out": args.out, "clients": args.n, "hidden": args.hidden, "rounds": args.total,
           **SecAggParams(args.num_shares, args.threshold, args.clip, args.quant_bits,
                          args.mod_bits).run_config(args.secaggplus)}
    server = ServerApp()
    server.main()(partial(_sim_main, cfg))
    fn = partial(_sim_client, args.hidden)
    client = ClientApp(client_fn=fn, mods=[secaggplus_mod] if args.secaggplus else None)
    run_simulation(server_app=server, client_app=client, num_supernodes=args.n,
                   backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0},
                                   "init_args": {"num_cpus": os.cpu_count() or 1,
                                                 "include_dashboard": False}})


def _sim_main(cfg: dict[str, Any], grid: Grid, context: Context) -> None:
    run_workflow(grid, context, cfg)


# -- the arms ----------------------------------------------------------------------------------
def sim_python(given: str | None = None) -> tuple[str | None, str]:
    """The Python that runs the simulation arms: ``given``, else this one if it has ray, else
    ``bench/.venv-flwr``'s (``None`` and why not, when it cannot import ray and flwr)."""
    import importlib.util

    if given is None and importlib.util.find_spec("ray"):
        return sys.executable, ""
    py = Path(given) if given else FLWR_VENV / "bin" / "python"
    if not py.exists():
        return None, f"ray is not installed in {sys.prefix} and {py} does not exist"
    r = subprocess.run([str(py), "-c", "import ray, flwr"], capture_output=True, text=True,
                       timeout=120, env={k: v for k, v in os.environ.items()
                                         if k != "PYTHONPATH"})
    if r.returncode:
        last = (r.stderr.strip().splitlines() or ["it does not start"])[-1]
        return None, f"ray is not installed in {sys.prefix}; {py}: {last}"
    return str(py), ""


def run_sim(n: int, hidden: int, total: int, work: Path, params: SecAggParams,
            secaggplus: bool, python: str | None = None) -> list[dict[str, Any]]:
    """Flower's simulation runtime: one process tree (``python``: :func:`sim_python`), ``n``
    virtual SuperNodes."""
    py, why = sim_python(python)
    if py is None:
        raise ArmFailedError(why)
    out = work / "rounds.jsonl"
    procs = _Procs(work)
    try:
        sim = procs.start("flwr-sim", [
            py, str(Path(__file__).resolve()), "--role", "sim", "--n", str(n),
            "--hidden", str(hidden), "--total", str(total), "--out", str(out),
            "--num-shares", str(params.num_shares), "--threshold", str(params.threshold),
            "--clip", str(params.clip), "--quant-bits", str(params.quant_bits),
            "--mod-bits", str(params.mod_bits), *(["--secaggplus"] if secaggplus else []),
        ])  # fmt: skip
        return _watch(out, total, procs, sim, "flwr-sim", 2 * _stall(n, hidden))
    finally:
        procs.stop()


def run_arm(params: SecAggParams, sim_py: str | None, system: str, n: int, hidden: int,
            total: int, work: Path) -> list[dict[str, Any]]:
    """One arm's round records (``sim_py``: the simulation arms' Python, :func:`sim_python`)."""
    masked = system in MASKED
    if system.startswith("kcfed"):
        extra = ["--secagg", params.kcfed_spec()] if masked else []
        return run_kcfed(n, hidden, total, work, native=True, server_args=extra)
    if system.startswith("flwr-sim"):
        return run_sim(n, hidden, total, work, params, masked, sim_py)
    return run_flwr_deploy(n, hidden, total, work, module="bench.secagg",
                           server="workflow_server_app",
                           client="secaggplus_client_app" if masked else "client_app",
                           config=params.run_config(masked))


# -- the check ---------------------------------------------------------------------------------
def flower_weights(n: int, params: SecAggParams) -> list[float]:
    """The weights of Flower's SecAgg+ mean: each client's ``num_examples / max_weight``,
    quantised to ``1 / 2**quant_bits`` as ``secaggplus_mod`` does."""
    q = 2 ** params.quant_bits
    return [round((10 + i) / params.max_weight * q) / q for i in range(n)]


def kcfed_secagg_sum(hidden: int, n: int, total: int, params: SecAggParams
                     ) -> tuple[float, float]:
    """The final parameter sum of ``kcfed-secagg`` and how far from it float32 rounding may
    take it. Each round, each array moves by the dequantised sum of the clients' quantised
    ``num_examples / sum(num_examples)`` times their constant (``BenchClient.fit``'s), as
    ``kcfed.privacy.secagg_quant`` quantises it. A client's delta is that constant in every
    coordinate up to float32 rounding (``(p + c) - p``, within ``2**-24 * |p + c|``), which
    moves the coordinates of an array one level either way only where the weighted constant
    lies that close to a rounding boundary: such an array's coordinates, one level each, every
    round, are the second value (with ``FLOAT_TOL``, :func:`final_bound`)."""
    arrays = list(cnn_arrays(hidden).values())
    scale = 1.0 / sum(10 + i for i in range(n))
    levels = (1 << params.quant_bits) - 1
    lstep = 2 * params.clip / levels
    slack, each = 0.0, []
    for i in range(n):
        const = np.random.default_rng(1000 + i).normal(0.0, 1e-3, len(arrays))
        x = np.asarray(const.astype(np.float32), dtype=np.float64) * (scale * (10 + i))
        each.append(quantise(x, params.clip, params.quant_bits))
        v = (x + params.clip) / lstep
        near = np.abs(v - np.floor(v) - 0.5) * lstep
        for a, d, c in zip(arrays, near, const, strict=True):
            noise = scale * (10 + i) * 2.0 ** -24 * (float(np.abs(a).max()) + 1e-2 + abs(c))
            if d <= noise:
                slack += a.size * lstep * total
    mean = dequantise_sum(np.asarray(np.sum(each, axis=0, dtype=np.uint64)), n, params.clip,
                          params.quant_bits)
    moved = float(total * sum(m * a.size for m, a in zip(mean, arrays, strict=True)))
    return _param_sum(arrays) + moved, slack


def expected_sum(system: str, hidden: int, n: int, total: int, params: SecAggParams) -> float:
    """An arm's final parameter sum after ``total`` rounds: FedAvg's
    (``bench.flower_app.expected_final_sum``), with Flower's quantised weights for its SecAgg+
    (:func:`flower_weights`) and kcfed's quantised means for ``kcfed-secagg``
    (:func:`kcfed_secagg_sum`)."""
    if system == "kcfed-secagg":
        return kcfed_secagg_sum(hidden, n, total, params)[0]
    weights = flower_weights(n, params) if system.endswith("secaggplus") else None
    return expected_final_sum(hidden, n, total, weights)


def quantisation_bound(system: str, hidden: int, n: int, total: int,
                       params: SecAggParams) -> float:
    """The largest distance quantisation may put between a masked arm's final parameter sum
    and FedAvg's: kcfed's round-to-nearest bound per coordinate of the mean (``error_bound``)
    for every coordinate and round; for Flower's SecAgg+, Hoeffding's bound, at
    ``CONFIDENCE``, on the sum of its stochastic rounding errors (each client's, per
    coordinate, in an interval of width ``2 * clip / 2**quant_bits``, divided by the sum of
    the weights). 0 for a plain arm."""
    coords = sum(a.size for a in cnn_arrays(hidden).values())
    if system == "kcfed-secagg":
        return total * coords * error_bound(n, params.clip, params.quant_bits)
    if system in MASKED:
        width = 2 * params.clip / 2 ** params.quant_bits / sum(flower_weights(n, params))
        return width * math.sqrt(n * coords * total * math.log(2 / CONFIDENCE) / 2)
    return 0.0


def final_bound(system: str, hidden: int, n: int, total: int, params: SecAggParams) -> float:
    """How far an arm's final parameter sum may be from :func:`expected_sum`: ``FLOAT_TOL`` of
    the model's total change, plus Flower's stochastic rounding (:func:`quantisation_bound`)
    for its SecAgg+, plus the levels float32 rounding may move for ``kcfed-secagg`` (kcfed's
    rounding to nearest is deterministic: :func:`kcfed_secagg_sum` has it)."""
    start = _param_sum(list(cnn_arrays(hidden).values()))
    bound = FLOAT_TOL * abs(expected_final_sum(hidden, n, total) - start)
    if system == "kcfed-secagg":
        bound += kcfed_secagg_sum(hidden, n, total, params)[1]
    if system.endswith("secaggplus"):
        bound += quantisation_bound(system, hidden, n, total, params)
    return bound


def _check(row: dict[str, Any], hidden: int, total: int, params: SecAggParams) -> None:
    if row.get("final_sum") is None:
        return
    n, system = int(row["clients"]), row["system"]
    want = expected_sum(system, hidden, n, total, params)
    fedavg = expected_final_sum(hidden, n, total)
    start = _param_sum(list(cnn_arrays(hidden).values()))
    err = abs(row["final_sum"] - want)
    bound = final_bound(system, hidden, n, total, params)
    row.update(expected_sum=want, final_abs_err=err, final_rel_err=err / abs(want - start),
               final_bound=bound, final_ok=err <= bound,
               fedavg_rel_err=abs(row["final_sum"] - fedavg) / abs(fedavg - start),
               quantisation_bound=quantisation_bound(system, hidden, n, total, params))


def plain_of(system: str) -> str:
    """The plain arm of a system's runtime."""
    return system.replace("-secaggplus", "-plain").replace("-secagg", "-plain")


def _ratios(rows: list[dict[str, Any]]) -> None:
    by = {r["system"]: r for r in rows if "median_s" in r}
    for r in by.values():
        if BASELINE in by:
            r["x_kcfed_plain"] = r["median_s"] / by[BASELINE]["median_s"]
        if plain_of(r["system"]) in by:
            r["x_plain"] = r["median_s"] / by[plain_of(r["system"])]["median_s"]


# -- the driver --------------------------------------------------------------------------------
def _line(r: dict[str, Any]) -> str:
    head = f"{r['size']:<5}{r['clients']:>4}  {r['system']:<21}"
    if "failed" in r:
        return f"{head}  FAILED: {r['failed'][:600]}"
    ok = {True: "ok", False: "WRONG", None: "?"}[r.get("final_ok")]
    return (f"{head}{len(r['periods']):>7}{r['median_s']:>10.3f}{r['min_s']:>9.3f}"
            f"{r.get('x_kcfed_plain', math.nan):>9.2f}{r.get('x_plain', math.nan):>9.2f}"
            f"  {ok} (err {r.get('final_abs_err', math.nan):.3g} <= {r.get('final_bound', 0):.3g})")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns ``{"machine", "loadavg_start", "rows": [...], ...}``."""
    ap = arm_parser(__doc__, "16", 6, SYSTEMS, deploy="flwr-plain and flwr-secaggplus")
    ap.add_argument("--num-shares", type=int, default=SecAggParams.num_shares)
    ap.add_argument("--threshold", type=int, default=SecAggParams.threshold)
    ap.add_argument("--clip", type=float, default=SecAggParams.clip)
    ap.add_argument("--quant-bits", type=int, default=SecAggParams.quant_bits)
    ap.add_argument("--mod-bits", type=int, default=SecAggParams.mod_bits)
    ap.add_argument("--sim-python", help="the simulation arms' Python, with flwr and ray"
                    " (default: this one if it has ray, else bench/.venv-flwr's)")
    ap.add_argument("--secaggplus", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "sim":
        _simulate(args)
        return {}
    exit_on_sigterm()
    try:
        params = SecAggParams(args.num_shares, args.threshold, args.clip, args.quant_bits,
                              args.mod_bits)
    except ValueError as exc:
        ap.error(str(exc))
    systems, sizes = chosen(ap, args, SYSTEMS)
    if args.deploy_rounds is None:
        args.deploy_rounds = args.rounds
    result = {**new_result("bench/secagg.py", argv), "secagg": asdict(params),
              "kcfed_secagg": params.kcfed_spec(), "flower_secaggplus": params.flower_kwargs()}
    print(f"# {result['machine']}; flwr {result['flwr']}; --secagg {params.kcfed_spec()}",
          flush=True)
    print(f"{'size':<5}{'N':>4}  {'system':<21}{'rounds':>7}{'median s':>10}{'min s':>9}"
          f"{'x kcfed':>9}{'x plain':>9}  final model", flush=True)
    run = partial(run_arm, params, args.sim_python)
    with work_root(args.keep, "kcfed-secagg-") as root:
        for size, hidden, n, order in groups(sizes, args.clients, systems):
            rows = []
            for system in order:
                timed = args.rounds if system not in DEPLOYED else args.deploy_rounds
                arm_args = argparse.Namespace(rounds=timed, deploy_rounds=None)
                row = _arm(system, size, n, hidden, arm_args, root, run)
                row["loadavg_end"] = list(os.getloadavg())
                _check(row, hidden, timed + 2, params)
                rows.append(row)
                print(_line(row), file=sys.stderr, flush=True)
                save_json({**result, "rows": result["rows"] + rows}, args.json)  # so far
            end_group(result, rows, systems, _ratios, _line, args.json)
    result["loadavg_end"] = list(os.getloadavg())
    return save_json(result, args.json)


def wrong_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows that failed or whose final model is not the expected one."""
    return failed_rows(result) + [r for r in result.get("rows", [])
                                  if r.get("final_ok") is False]


if __name__ == "__main__":
    sys.exit(1 if wrong_rows(main()) else 0)
