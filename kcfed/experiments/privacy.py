"""What privacy costs on the Fig. 5 set-up: secure aggregation and differential privacy.

The sixteen clients and two base models of :mod:`kcfed.experiments.fig5`, ``rounds`` rounds
(30 by default, the length the privacy question is asked at). Arms, one after the other:

- **KCFed** and **KCFed + secure aggregation** (``--secure-aggregation``: the server learns only
  each cluster's sum of its Tag=1 clients' quantised deltas; docs/privacy.md);
- **FedAvg** and **FedAvg + secure aggregation** (one model for all, ``share=all``);
- **KCFed + DP** at each noise multiplier in ``dp_noise`` (``--dp
  noise_multiplier=S,clip_norm=dp_clip``, placement ``client``: every client clips its delta to
  ``dp_clip`` and adds Gaussian noise before it leaves; its epsilon at delta 1e-5 is its own
  ledger's, from ``dp-accounting``).

KCFed runs with ``kam=false`` in every arm (its knowledge accumulation uploads a client's
un-noised model, which both privacy modes refuse), so the plain arm is the one to compare with.
Per arm: the mean fine-tuned test accuracy of all clients per round and over the last ``last``
rounds, each KCFed cluster's curve, the mean kept (A_max) accuracy after the last round, the
clustering's purity, the median seconds per round (the engine's ``duration_s``, measured in this
one run, arms side by side), the bytes of each round's fit replies (under secure aggregation
they carry metrics and keys only, so 0: the masked vectors travel in the protocol's later
stages, which this does not count), and for DP the largest and
smallest epsilon any client had spent after the last round. The secure arm's accuracy differs
from the plain one only by the quantisation error (``error_bound`` in docs/privacy.md) and what
that changes in training; ``secure_gap`` is the largest per-round difference of the mean curves.
"""

from __future__ import annotations

import statistics
from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    _num,
    cluster_purity,
    federate,
    markdown_table,
    mean_series,
    pyplot,
    save_figure,
    scm_table,
    train_references,
)
from kcfed.experiments.fig5 import cluster_curves, round_bytes, setup
from kcfed.experiments.table2 import TASKS8

SIZES = {
    "quick": {"stations": "distinct", "tasks": ["P1", "G1"], "copies": 1, "rounds": 2, "runs": 3,
              "test_pool": 1, "train_runs": 1, "test_runs": 1, "augment": 2, "base_epochs": 2,
              "threshold_rule": "paper", "patience": 5, "last": 1,
              "dp_noise": [1.0], "dp_clip": 0.5},
    "default": {"stations": "distinct",
                "tasks": TASKS8, "copies": 2, "rounds": 30, "runs": 30, "test_pool": 10,
                "train_runs": 5, "test_runs": 5, "augment": 5, "base_epochs": 15,
                "threshold_rule": "paper", "patience": 30, "last": 10,
                "dp_noise": [1.0, 2.0], "dp_clip": 0.5},
}


def _tail_mean(series: list[float | None], k: int) -> float | None:
    vals = [v for v in series[-k:] if v is not None]
    return sum(vals) / len(vals) if vals else None


def _epsilons(res: Any) -> list[float]:
    """Every client's spent epsilon after its last DP fit (its ledger's total)."""
    last: dict[str, float] = {}
    for r in res.rounds:
        for cid, m in r.get("fit_clients", {}).items():
            if (v := _num(m.get("dp_epsilon"))) is not None:
                last[cid] = v
    return sorted(last.values())


def _summary(res: Any, ctx: Context, base: list[str] | None) -> dict[str, Any]:
    curve = mean_series(res, "test_accuracy")
    kept = mean_series(res, "best_test_accuracy")
    durations = [d for r in res.rounds if (d := _num(r.get("duration_s"))) is not None]
    out: dict[str, Any] = {
        "rounds": len(res.rounds),
        "mean_test_accuracy": curve,
        "last_mean": _tail_mean(curve, ctx["last"]),
        "final_kept": kept[-1] if kept else None,
        "median_round_s": statistics.median(durations) if durations else None,
        "round_bytes": round_bytes(res),
        "failures": sum(sum((r.get("failures") or {}).values()) for r in res.rounds),
    }
    groups = [g for r in res.rounds for g in r.get("secagg") or []]
    if groups:  # each group's secure sum, by how it ended (``ok`` or the reason it failed)
        out["secagg_groups"] = {s: sum(1 for g in groups if g.get("status") == s)
                                for s in sorted({str(g.get("status")) for g in groups})}
    if base is not None:
        scm = scm_table(res)
        used = {row["cluster"] for row in scm.values() if "cluster" in row}
        clusters = [b for b in base if b in used]
        curves = cluster_curves(res, clusters)
        out.update(scm=scm, purity=cluster_purity({c: r.get("cluster") for c, r in scm.items()}),
                   cluster_test_accuracy=curves,
                   cluster_last_mean={c: _tail_mean(curves[c], ctx["last"]) for c in clusters})
    eps = _epsilons(res)
    if eps:
        out.update(epsilon_max=eps[-1], epsilon_min=eps[0])
    return out


def run(ctx: Context) -> Report:
    clients, refs = setup(ctx)
    registry = ctx.out / "runs" / "privacy-registry"
    base_acc = train_references(ctx, refs, registry)
    base = list(base_acc)
    kcfed_args = {"threshold_rule": ctx["threshold_rule"], "patience": ctx["patience"],
                  "kam": False}
    fedavg_args = {"share": "all", "evaluate_every": 0}
    reg = ["--registry", str(registry)]
    secure = ["--secure-aggregation"]
    arms: list[tuple[str, str, dict[str, Any], list[str]]] = [
        ("KCFed", "kcfed", kcfed_args, reg),
        ("KCFed + secure aggregation", "kcfed", kcfed_args, [*reg, *secure]),
        ("FedAvg", "fedavg", fedavg_args, []),
        ("FedAvg + secure aggregation", "fedavg", fedavg_args, secure),
    ]
    for s in ctx["dp_noise"]:
        dp = f"noise_multiplier={float(s):g},clip_norm={float(ctx['dp_clip']):g}"
        arms.append((f"KCFed + DP (noise multiplier {float(s):g})", "kcfed", kcfed_args,
                     [*reg, "--dp", dp]))
    results: dict[str, dict[str, Any]] = {}
    for k, (name, strategy, sargs, server_args) in enumerate(arms):
        res = federate(ctx, f"privacy-{k}", clients, strategy=strategy, rounds=ctx["rounds"],
                       strategy_args=sargs, server_args=server_args, reuse=False)
        results[name] = {"strategy": strategy, "server_args": [a for a in server_args
                                                               if a != str(registry)],
                         **_summary(res, ctx, base if strategy == "kcfed" else None)}

    def gap(a: str, b: str) -> float | None:
        xs, ys = results[a]["mean_test_accuracy"], results[b]["mean_test_accuracy"]
        d = [abs(x - y) for x, y in zip(xs, ys, strict=False) if x is not None and y is not None]
        return max(d) if d else None

    gaps = {"KCFed": gap("KCFed", "KCFed + secure aggregation"),
            "FedAvg": gap("FedAvg", "FedAvg + secure aggregation")}
    plain_s = {"kcfed": results["KCFed"]["median_round_s"],
               "fedavg": results["FedAvg"]["median_round_s"]}
    rows = []
    for name, r in results.items():
        ref = plain_s[r["strategy"]]
        ratio = (r["median_round_s"] / ref) if ref and r["median_round_s"] else None
        eps = (f"{r['epsilon_min']:.1f}–{r['epsilon_max']:.1f}" if "epsilon_max" in r else "–")
        rows.append([name, r["last_mean"], r["mean_test_accuracy"][-1] if r["rounds"] else None,
                     r["final_kept"], r.get("purity"), r["median_round_s"], ratio, eps,
                     r["failures"]])
    last = ctx["last"]
    table = markdown_table(
        ["arm", f"mean test accuracy, last {last} rounds", "after the last round",
         "kept (A_max)", "purity", "s/round (median)", "× plain", "epsilon spent (δ 1e-5)",
         "failed fits"], rows)
    md = (f"### Privacy on the Fig. 5 set-up: {len(clients)} clients, {ctx['rounds']} rounds\n\n"
          f"Base models: " + ", ".join(f"{b} ({a:.4f})" for b, a in base_acc.items())
          + f". DP: client placement, clip_norm {ctx['dp_clip']:g}. Largest per-round gap of the"
          f" mean curve, secure against plain: KCFed {gaps['KCFed']}, FedAvg"
          f" {gaps['FedAvg']}.\n\n{table}\n")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in results.items():
        ys = r["mean_test_accuracy"]
        ax.plot(range(1, len(ys) + 1), ys, ls="--" if "secure" in name else "-", label=name)
    ax.set_xlabel("round")
    ax.set_ylabel("mean test accuracy (fine-tuned), all clients")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    figure = save_figure(fig, ctx.out / "privacy.png")
    return Report({"clients": [f.name for f in clients], "base_models": base_acc,
                   "arms": results, "secure_gap": gaps, "last": last}, md, [figure])
