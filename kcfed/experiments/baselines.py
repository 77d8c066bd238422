"""What the paper does not compare: KCFed against standard baselines, over seeds.

On the Fig. 5 setup (the small-data clients over P1–P4, G1–G4; the P2 and G2 base models from
reference factories), each seed runs:

- **Local**: each client alone (``clustered``, one cluster per client).
- **FedAvg** (``share=all``), read two ways from the same run:
  *global model* — the received global model's accuracy on the client's test data
  (``received_test_accuracy``, measured before local training; for the last round, the final
  global model's federated evaluation, ``evaluate_clients[*].accuracy``), and
  *FedAvg + local fine-tuning* — the accuracy after the client fine-tunes the received model on
  its own data (``test_accuracy``, what kcfed's clients report every round).
- **IFCA** (``clustered`` without an assignment, 2 clusters: each round every client joins the
  cluster model with the lowest loss on its data; Ghosh et al. 2020).
- **Oracle clustering** (``clustered`` with the true family as the assignment).
- **KCFed** (SCM on the two base models, Tag-filtered FedAvg per cluster).

Per method and seed: the mean client test accuracy after the last round (fine-tuned unless said),
the mean A_max, the cluster purity against the true family, the rounds until the mean
fine-tuned test accuracy first reaches ``target``, and (KCFed) how many clients were Tag=0.
Seeds change the clients' split draws, augmentation, initialisation and training order and the
base models' training; the simulated recordings are the same (``--seed`` of the command).
"""

from __future__ import annotations

import math
from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    cluster_purity,
    federate,
    first_round_reaching,
    fmt,
    local_assignment,
    markdown_table,
    mean_series,
    pyplot,
    save_figure,
    scm_table,
    train_references,
)
from kcfed.experiments.fig5 import setup
from kcfed.experiments.table2 import TASKS8

SIZES = {
    "quick": {"stations": "distinct", "reference_cells": 1, "tasks": ["P1", "G1"], "copies": 1,
              "rounds": 2, "runs": 3,
              "test_pool": 1, "train_runs": 1, "test_runs": 1, "augment": 2, "base_epochs": 2,
              "seeds": 1, "target": 0.9, "threshold_rule": "paper", "patience": 5},
    "default": {"stations": "distinct", "reference_cells": 1,
                "tasks": TASKS8, "copies": 2, "rounds": 30, "runs": 30, "test_pool": 10,
                "train_runs": 5, "test_runs": 5, "augment": 5, "base_epochs": 15, "seeds": 3,
                "target": 0.9, "threshold_rule": "paper", "patience": 30},
}

METHODS = ["Local", "FedAvg (global model)", "FedAvg + local fine-tuning", "IFCA (2 clusters)",
           "Oracle clustering", "KCFed"]


def _last(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return v[-1] if v else None


def _global_eval(res: Any) -> float | None:
    """Mean over clients of the last federated evaluation of the global model(s)."""
    for r in reversed(res.rounds):
        accs = [m.get("accuracy") for m in r.get("evaluate_clients", {}).values()]
        accs = [a for a in accs if isinstance(a, int | float)]
        if accs:
            return sum(accs) / len(accs)
    return None


def _ifca_assignment(res: Any) -> dict[str, Any]:
    last: dict[str, Any] = {}
    for r in res.rounds:
        for key, value in r.get("assign", {}).items():
            parts = key.split("/")
            if len(parts) == 2 and parts[0] == "cluster":
                last[parts[1]] = value
    return last


def _row(res: Any, target: float, *, key: str = "test_accuracy") -> dict[str, Any]:
    curve = mean_series(res, key)
    return {
        "mean_test_accuracy": _last(curve),
        "mean_best_test_accuracy": _last(mean_series(res, "best_test_accuracy")),
        "rounds_to_target": first_round_reaching(curve, target),
        "curve": curve,
        "rounds": len(res.rounds),
    }


def run(ctx: Context) -> Report:
    clients, refs = setup(ctx)
    names = [f.name for f in clients]
    rounds, target = int(ctx["rounds"]), float(ctx["target"])
    oracle = {n: 0 if n.startswith("P") else 1 for n in names}
    seeds = [ctx.seed + k for k in range(int(ctx["seeds"]))]
    per_seed: dict[str, dict[str, Any]] = {}
    for seed in seeds:
        out: dict[str, Any] = {}
        s = f"s{seed}"
        res = federate(ctx, f"baselines-{s}-local", clients, strategy="clustered",
                       rounds=rounds, strategy_args=local_assignment(clients), seed=seed)
        out["Local"] = _row(res, target)
        res = federate(ctx, f"baselines-{s}-fedavg", clients, strategy="fedavg", rounds=rounds,
                       strategy_args={"evaluate_every": rounds, "seed": seed}, seed=seed)
        g = _row(res, target, key="received_test_accuracy")
        g["mean_test_accuracy"] = _global_eval(res)
        g["mean_best_test_accuracy"] = None  # A_max is the fine-tuned model's
        out["FedAvg (global model)"] = g
        out["FedAvg + local fine-tuning"] = _row(res, target)
        res = federate(ctx, f"baselines-{s}-ifca", clients, strategy="clustered", rounds=rounds,
                       strategy_args={"num_clusters": 2, "evaluate_every": rounds,
                                      "seed": seed}, seed=seed)
        row = _row(res, target)
        assign = _ifca_assignment(res)
        row["purity"] = cluster_purity(assign)
        row["assignment"] = assign
        row["global_model_accuracy"] = _global_eval(res)
        out["IFCA (2 clusters)"] = row
        res = federate(ctx, f"baselines-{s}-oracle", clients, strategy="clustered",
                       rounds=rounds, strategy_args={"num_clusters": 2, "assignment": oracle,
                                                     "evaluate_every": rounds, "seed": seed},
                       seed=seed)
        row = _row(res, target)
        row["purity"] = 1.0
        row["global_model_accuracy"] = _global_eval(res)
        out["Oracle clustering"] = row
        registry = ctx.out / "runs" / f"baselines-{s}-registry"
        base_acc = train_references(ctx, refs, registry, seed=seed)
        res = federate(ctx, f"baselines-{s}-kcfed", clients, strategy="kcfed", rounds=rounds,
                       strategy_args={"threshold_rule": ctx["threshold_rule"],
                                      "patience": ctx["patience"], "kam": False, "seed": seed},
                       server_args=["--registry", str(registry)], seed=seed)
        row = _row(res, target)
        scm = scm_table(res)
        row["purity"] = cluster_purity({c: r.get("cluster") for c, r in scm.items()})
        row["tag0"] = sum(1 for r in scm.values() if r.get("tag") == 0)
        row["tag0_clients"] = [c for c, r in scm.items() if r.get("tag") == 0]
        row["base_models"] = base_acc
        out["KCFed"] = row
        per_seed[str(seed)] = out

    def stat(method: str, key: str) -> tuple[float | None, float | None]:
        vals = [per_seed[str(s)][method].get(key) for s in seeds]
        vals = [v for v in vals if isinstance(v, int | float)]
        if not vals:
            return None, None
        m = sum(vals) / len(vals)
        sd = math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals))
        return m, sd

    def pm(method: str, key: str) -> str:
        m, sd = stat(method, key)
        if m is None:
            return "–"
        return fmt(m) if len(seeds) == 1 else f"{m:.4f} ± {sd:.4f}"

    summary: dict[str, Any] = {}
    rows = []
    for method in METHODS:
        reached = [per_seed[str(s)][method]["rounds_to_target"] for s in seeds]
        got = [r for r in reached if r is not None]
        rtt = (f"{sum(got) / len(got):.1f} ({len(got)}/{len(seeds)} seeds)" if got
               else f">{rounds} (0/{len(seeds)})")
        tag0 = pm(method, "tag0") if method == "KCFed" else "–"
        rows.append([method, pm(method, "mean_test_accuracy"),
                     pm(method, "mean_best_test_accuracy"), pm(method, "purity"), rtt, tag0])
        summary[method] = {k: stat(method, k) for k in
                           ("mean_test_accuracy", "mean_best_test_accuracy", "purity", "tag0")}
        summary[method]["rounds_to_target"] = reached
    table = markdown_table(["method", "mean client test accuracy", "mean A_max",
                            "cluster purity", f"rounds to {target}", "Tag=0 clients"], rows)
    md = (f"### Baselines — {len(clients)} clients, {rounds} rounds, seeds "
          f"{', '.join(map(str, seeds))} (mean ± population std over seeds)\n\n{table}\n\n"
          "`FedAvg (global model)`: the final global model on each client's test data (federated"
          " evaluation), its curve the received model's accuracy before local training; every"
          " other row: the model after the client's local fine-tuning (`test_accuracy`). "
          "A_max: each client's best kept fine-tuned model. Purity against the task family.\n")
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for method in METHODS:
        curves = [per_seed[str(s)][method]["curve"] for s in seeds]
        n = max(len(c) for c in curves)
        mean = [_mean([c[i] if i < len(c) else c[-1] for c in curves]) for i in range(n)]
        ax.plot(range(1, n + 1), mean, label=method)
    ax.set_xlabel("round")
    ax.set_ylabel("mean client test accuracy (mean over seeds)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ms = [stat(m, "mean_test_accuracy") for m in METHODS]
    ax2.bar(range(len(METHODS)), [m or 0 for m, _ in ms], yerr=[sd or 0 for _, sd in ms],
            capsize=3)
    ax2.set_xticks(range(len(METHODS)), [m.replace(" (", "\n(").replace(" + ", "\n+ ")
                                         for m in METHODS], fontsize=7)
    ax2.set_ylim(0, 1.05)
    ax2.set_title("after the last round", fontsize=9)
    figure = save_figure(fig, ctx.out / "baselines.png")
    return Report({"clients": names, "seeds": seeds, "methods": METHODS, "per_seed": per_seed,
                   "summary": summary}, md, [figure])


def _mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return sum(v) / len(v) if v else None
