"""Fig. 5 of the KCFed paper: SCM's two clusters against unclustered FedAvg (section 6.3).

The sixteen small-data clients of Fig. 3 (two per task over P1–P4, G1–G4). Two base models — the
prior knowledge — are trained by reference factories of P2 and G2 (a third copy of each task,
whose training runs no client has) with ``kcfed-client train-base`` and registered with
``kcfed-server base add`` (:func:`kcfed.launch.train_base_models`). Then:

- **KCFed** (``--strategy kcfed``): SCM clusters the clients by which base model does best on
  their data, each cluster starts from its base model and averages its Tag=1 clients' deltas.
  The curve per cluster is ``<cluster>/test_accuracy`` in the ``fit`` metrics: the mean
  fine-tuned test accuracy of its Tag=1 clients (what the paper plots).
- **FedAvg** on the same clients (one model for all, from scratch): the mean fine-tuned test
  accuracy of all clients.

Also: the cluster of each client and its accuracy on each base model, and the clustering's purity
against the true family (P → P2's cluster, G → G2's). The size knob ``compress`` (``none``,
``fp16``, ``int8``, ``topk:F``) runs both federations with ``kcfed-server --compress``; the bytes
of each round's fit replies are in the results either way.
"""

from __future__ import annotations

from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    cluster_purity,
    factories,
    federate,
    markdown_table,
    mean_series,
    pyplot,
    save_figure,
    scm_table,
    train_references,
)
from kcfed.experiments.table2 import TASKS8

SIZES = {
    "quick": {"stations": "distinct", "reference_cells": 1, "tasks": ["P1", "G1"], "copies": 1,
              "rounds": 2, "runs": 3,
              "test_pool": 1, "train_runs": 1, "test_runs": 1, "augment": 2, "base_epochs": 2,
              "threshold_rule": "paper", "patience": 5, "compress": "none"},
    "default": {"stations": "distinct", "reference_cells": 1,
                "tasks": TASKS8, "copies": 2, "rounds": 100, "runs": 30, "test_pool": 10,
                "train_runs": 5, "test_runs": 5, "augment": 5, "base_epochs": 15,
                "threshold_rule": "paper", "patience": 20, "compress": "none"},
}

PAPER = ("Fig. 5 (curves only): both clusters (Cluster0 = peg base model, Cluster1 = gear) reach "
         "a higher mean accuracy than unclustered federated learning, close to or above Table 2's "
         "Period=25 (0.9424).")


def setup(ctx: Context) -> tuple[list[Any], dict[str, Any]]:
    """The 16 clients and the reference factories of P2 and G2 (copy ``copies``, disjoint; with
    ``reference_cells`` N > 1, copies ``copies`` to ``copies + N - 1``, pooled into one base
    model: prior knowledge recorded in N cells)."""
    by_task = factories(ctx, "fed16", ctx["tasks"], copies=ctx["copies"])
    clients = [f for fs in by_task.values() for f in fs]
    cells = int(ctx.size.get("reference_cells", 1))
    refs = factories(ctx, "refs", ["P2", "G2"], copies=ctx["copies"] + cells)
    if cells == 1:
        return clients, {t: fs[-1] for t, fs in refs.items()}
    return clients, {t: fs[ctx["copies"]:] for t, fs in refs.items()}


def cluster_curves(res: Any, clusters: list[str]) -> dict[str, list[float | None]]:
    """``<cluster>/test_accuracy`` per round (last value carried once a cluster stopped)."""
    out: dict[str, list[float | None]] = {}
    for c in clusters:
        ys: list[float | None] = []
        last = None
        for r in res.rounds:
            v = r.get("fit", {}).get(f"{c}/test_accuracy")
            last = v if isinstance(v, int | float) else last
            ys.append(last)
        out[c] = ys
    return out


def round_bytes(res: Any) -> list[int | None]:
    """The bytes of each round's fit replies on the wire (the record's ``compression``)."""
    return [(r.get("compression") or {}).get("bytes") for r in res.rounds]


def run(ctx: Context) -> Report:
    clients, refs = setup(ctx)
    registry = ctx.out / "runs" / "fig5-registry"
    base_acc = train_references(ctx, refs, registry)
    codec = str(ctx["compress"] or "none")
    compress = [] if codec == "none" else ["--compress", codec]
    kc = federate(ctx, "fig5-kcfed", clients, strategy="kcfed", rounds=ctx["rounds"],
                  strategy_args={"threshold_rule": ctx["threshold_rule"],
                                 "patience": ctx["patience"], "kam": False},
                  server_args=["--registry", str(registry), *compress])
    fa = federate(ctx, "fig5-fedavg", clients, strategy="fedavg", rounds=ctx["rounds"],
                  strategy_args={"share": "all", "evaluate_every": 0},  # = Fig. 3's ALL
                  server_args=compress)
    scm = scm_table(kc)
    used = {row["cluster"] for row in scm.values() if "cluster" in row}
    clusters = [b for b in base_acc if b in used]  # registry order: Cluster0 = P2's, as the paper
    curves = cluster_curves(kc, clusters)
    fed_curve = mean_series(fa, "test_accuracy")
    kc_all = mean_series(kc, "test_accuracy")
    purity = cluster_purity({c: row.get("cluster") for c, row in scm.items()})
    rows = [[cid, row.get("cluster"), row.get("tag"), *[row["acc"].get(b) for b in base_acc]]
            for cid, row in scm.items()]
    assign_md = markdown_table(["client", "cluster", "Tag", *[f"acc on {b}" for b in base_acc]],
                               rows)
    final = [[f"KCFed cluster {c} (Tag=1 clients)", curves[c][-1] if curves[c] else None,
              sum(1 for r in scm.values() if r.get("cluster") == c)] for c in clusters]
    final.append(["KCFed, all clients", kc_all[-1] if kc_all else None, len(scm)])
    final.append(["FedAvg (unclustered)", fed_curve[-1] if fed_curve else None, len(clients)])
    final_md = markdown_table(["curve", "final mean test accuracy", "clients"], final)
    md = (f"### Fig. 5 — SCM clustering, {len(clients)} clients, {ctx['rounds']} rounds\n\n"
          f"Base models: " + ", ".join(f"{b} (its own test accuracy {a:.4f})"
                                       for b, a in base_acc.items())
          + f". Threshold rule `{ctx['threshold_rule']}`; cluster purity against the task "
          f"family: {purity:.3f}.\n\n{assign_md}\n\n{final_md}\n\nPaper: {PAPER}\n")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, c in enumerate(clusters):
        ax.plot(range(1, len(curves[c]) + 1), curves[c], label=f"Cluster{k} ({c}), Tag=1")
    ax.plot(range(1, len(fed_curve) + 1), fed_curve, "k--", label="FedAvg, unclustered")
    ax.axhline(0.9424, color="grey", ls=":", lw=1, label="paper Table 2, Period=25")
    ax.set_xlabel("round")
    ax.set_ylabel("mean test accuracy (fine-tuned)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    figure = save_figure(fig, ctx.out / "fig5.png")
    return Report({"clients": [f.name for f in clients], "base_models": base_acc,
                   "scm": scm, "clusters": clusters, "purity": purity,
                   "cluster_test_accuracy": curves, "kcfed_mean_test_accuracy": kc_all,
                   "fedavg_mean_test_accuracy": fed_curve, "rounds": len(fed_curve),
                   "compress": codec, "kcfed_round_bytes": round_bytes(kc),
                   "fedavg_round_bytes": round_bytes(fa),
                   "kcfed_rounds": len(kc.rounds), "paper": PAPER}, md, [figure])
