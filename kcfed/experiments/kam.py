"""Tables 3 and 4 and Fig. 6 of the KCFed paper: the knowledge accumulation mechanism (6.4).

The paper's Eq. 5, per ring task R_i:

- scenario (a): ``peers`` P2 clients, ``peers`` G2 clients and **one** R_i client join a KCFed
  federation whose registry holds the P2 and G2 base models. SCM puts R_i with the base model it
  does best on; if it is flagged new (Tag=0), KAM uploads its best fine-tuned model after training
  and registers it as base model ``kam-R_i-a``.
- scenario (b): the same P2 and G2 clients and ``newcomers`` *other* R_i clients, twice: with the
  prior registry (before KAM) and with the registry (a) left (after KAM).

For the R_i clients of (b): the rounds ("epochs") until their mean best test accuracy (A_max,
monotone) reaches ``target`` (0.92, the paper's), and their mean A_max at the end (Tables 3, 4).
Fig. 6: each client's accuracy on P2's base model (x) against G2's (y), before KAM; after KAM the
accuracy on the new base model colours the points.

**Reference cells.** ``reference_cells`` N > 1 trains each base model on copies ``peers`` to
``peers + N - 1`` of its task, pooled (``kcfed-client train-base --data A --data B``): prior
knowledge recorded in N cells (each its own at ``stations="distinct"``), N times a client's
runs.

**Threshold rule.** The paper's ``Mean − 2·Std`` can flag no one in a cluster of five or fewer
(``kcfed/server/strategy/scm.py``): with ``peers`` G2 clients plus R_i it needs ``peers >= 5`` and
tight accuracies among the G2 clients. To keep the runs affordable the default size uses
``threshold_rule=loo`` (each client against the mean and std of the others) with 3 peers; set
``--set threshold_rule='"paper"' --set peers=6 --set runs=45`` for the paper's rule (7 copies of
P2 and G2 of 5 training runs each need a train pool of 35 runs per state; with the default 30,
copies e to g would repeat a to c).
"""

from __future__ import annotations

from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    factories,
    federate,
    first_round_reaching,
    markdown_table,
    mean_series,
    new_base_models,
    pyplot,
    registry_copy,
    save_figure,
    scm_table,
    train_references,
)

SIZES = {
    "quick": {"stations": "distinct", "reference_cells": 1,
              "rings": ["R1"], "peers": 1, "newcomers": 1, "rounds": 2, "runs": 3,
              "test_pool": 1, "train_runs": 1, "test_runs": 1, "augment": 2, "base_epochs": 2,
              "threshold_rule": "loo", "patience": 5, "target": 0.92,
              "extra_targets": [0.8]},
    "default": {"stations": "distinct", "reference_cells": 1,
                "rings": ["R1", "R2", "R3"], "peers": 3, "newcomers": 3, "rounds": 120,
                "runs": 30, "test_pool": 10, "train_runs": 5, "test_runs": 5, "augment": 5,
                "base_epochs": 15, "threshold_rule": "loo", "patience": 30, "target": 0.92,
                "extra_targets": [0.8, 0.85]},
}

PAPER: dict[str, Any] = {
    "epochs_before": {"R1": 63, "R2": 49, "R3": 117},
    "epochs_after": {"R1": 25, "R2": 38, "R3": 65},
    "accuracy_before": {"R1": 0.9625, "R2": 1.0, "R3": 0.9375},
    "accuracy_after": {"R1": 0.9718, "R2": 1.0, "R3": 0.9406},
    "mean_epoch_decrease": 0.424,
    "mean_accuracy_increase": 0.0043,
}


def _ring_stats(
    res: Any, ring_clients: list[str], target: float, extra: list[float]
) -> dict[str, Any]:
    best = mean_series(res, "best_test_accuracy", ring_clients)
    test = mean_series(res, "test_accuracy", ring_clients)
    scm = scm_table(res)
    return {
        "clients": ring_clients,
        "mean_best_test_accuracy": best,
        "mean_test_accuracy": test,
        "rounds_to_target": first_round_reaching(best, target),
        "rounds_to": {str(t): first_round_reaching(best, t) for t in [target, *extra]},
        "rounds_run": len(res.rounds),
        "final_accuracy": best[-1] if best else None,
        "final_test_accuracy": test[-1] if test else None,
        "scm": scm,
        "ring_clusters": {c: scm.get(c, {}).get("cluster") for c in ring_clients},
        "ring_tags": {c: scm.get(c, {}).get("tag") for c in ring_clients},
    }


def run(ctx: Context) -> Report:
    peers, newcomers = int(ctx["peers"]), int(ctx["newcomers"])
    cells = int(ctx.size.get("reference_cells", 1))
    known = factories(ctx, "kam", ["P2", "G2"], copies=peers + cells)
    rings = factories(ctx, "kam", list(ctx["rings"]), copies=newcomers + 1)
    base = [f for t in ("P2", "G2") for f in known[t][:peers]]
    prior = ctx.out / "runs" / "kam-registry-prior"
    refs: dict[str, Any] = {t: known[t][peers] if cells == 1 else known[t][peers:]
                            for t in ("P2", "G2")}
    base_acc = train_references(ctx, refs, prior)
    args = {"threshold_rule": ctx["threshold_rule"], "patience": ctx["patience"]}
    per: dict[str, Any] = {}
    for ring in ctx["rings"]:
        a_client = rings[ring][0]
        b_clients = rings[ring][1:]
        b_names = [f.name for f in b_clients]
        reg_a = registry_copy(prior, ctx.out / "runs" / f"kam-{ring}-a-registry")
        res_a = federate(ctx, f"kam-{ring}-a", [*base, a_client], strategy="kcfed",
                         rounds=ctx["rounds"], strategy_args={**args, "kam": True},
                         server_args=["--registry", str(reg_a)])
        added = new_base_models(res_a)
        scm_a = scm_table(res_a)
        out: dict[str, Any] = {
            "a": {"client": a_client.name, "scm": scm_a, "new_base_models": added,
                  "tag": scm_a.get(a_client.name, {}).get("tag"),
                  "cluster": scm_a.get(a_client.name, {}).get("cluster")},
        }
        for when, reg_src in (("before", prior), ("after", reg_a)):
            reg = registry_copy(reg_src, ctx.out / "runs" / f"kam-{ring}-b-{when}-registry")
            res = federate(ctx, f"kam-{ring}-b-{when}", [*base, *b_clients], strategy="kcfed",
                           rounds=ctx["rounds"], strategy_args={**args, "kam": False},
                           server_args=["--registry", str(reg)])
            out[when] = _ring_stats(res, b_names, ctx["target"], list(ctx["extra_targets"]))
        b, a = out["before"], out["after"]
        out["epoch_decrease"] = (
            (b["rounds_to_target"] - a["rounds_to_target"]) / b["rounds_to_target"]
            if b["rounds_to_target"] and a["rounds_to_target"] else None)
        out["accuracy_increase"] = (
            (a["final_accuracy"] - b["final_accuracy"]) / b["final_accuracy"]
            if a["final_accuracy"] is not None and b["final_accuracy"] else None)
        per[ring] = out

    def mean(xs: list[float | None]) -> float | None:
        v = [x for x in xs if x is not None]
        return sum(v) / len(v) if v else None

    rings_list = list(ctx["rings"])
    lim = f">{ctx['rounds']}"
    t3 = [["Before KAM", *[per[r]["before"]["rounds_to_target"] or lim for r in rings_list]],
          ["After KAM", *[per[r]["after"]["rounds_to_target"] or lim for r in rings_list]],
          ["Decreasing level", *[None if per[r]["epoch_decrease"] is None
                                 else f"{100 * per[r]['epoch_decrease']:.1f}%"
                                 for r in rings_list]]]
    for t in ctx["extra_targets"]:  # lower bars, for data on which 0.92 is out of reach
        for when in ("before", "after"):
            t3.append([f"{when.capitalize()} KAM, to {t}",
                       *[per[r][when]["rounds_to"][str(t)] or lim for r in rings_list]])
    t4 = [["Before KAM", *[per[r]["before"]["final_accuracy"] for r in rings_list]],
          ["After KAM", *[per[r]["after"]["final_accuracy"] for r in rings_list]],
          ["Increasing level", *[None if per[r]["accuracy_increase"] is None
                                 else f"{100 * per[r]['accuracy_increase']:.2f}%"
                                 for r in rings_list]]]
    scen = [[r, per[r]["a"]["client"], per[r]["a"]["cluster"], per[r]["a"]["tag"],
             ", ".join(per[r]["a"]["new_base_models"]) or "none",
             ", ".join(f"{c}:{k}/{per[r]['before']['ring_tags'][c]}"
                       for c, k in per[r]["before"]["ring_clusters"].items()),
             ", ".join(f"{c}:{k}/{per[r]['after']['ring_tags'][c]}"
                       for c, k in per[r]["after"]["ring_clusters"].items())]
            for r in rings_list]
    ed = mean([per[r]["epoch_decrease"] for r in rings_list])
    ai = mean([per[r]["accuracy_increase"] for r in rings_list])
    pr = [r for r in rings_list if r in PAPER["epochs_before"]]
    paper3 = markdown_table(["", *pr], [
        ["Before KAM", *[PAPER["epochs_before"][r] for r in pr]],
        ["After KAM", *[PAPER["epochs_after"][r] for r in pr]]])
    paper4 = markdown_table(["", *pr], [
        ["Before KAM", *[PAPER["accuracy_before"][r] for r in pr]],
        ["After KAM", *[PAPER["accuracy_after"][r] for r in pr]]])
    md = (f"### KAM — Tables 3 and 4 ({2 * peers} P2/G2 clients; (a) 1 ring client, (b) "
          f"{newcomers}; rule `{ctx['threshold_rule']}`; {ctx['rounds']} rounds at most)\n\n"
          f"Base models: " + ", ".join(f"{b} ({v:.4f})" for b, v in base_acc.items()) + "\n\n"
          + markdown_table(["ring", "(a) client", "(a) cluster", "(a) Tag", "KAM added",
                            "(b) before: cluster/Tag", "(b) after: cluster/Tag"], scen)
          + f"\n\nTable 3 — rounds until the ring clients' mean A_max reaches {ctx['target']}:"
          f"\n\n{markdown_table(['', *rings_list], t3)}\n\nPaper:\n\n{paper3}\n\n"
          f"Table 4 — ring clients' mean A_max at the end:\n\n"
          f"{markdown_table(['', *rings_list], t4)}\n\nPaper:\n\n{paper4}\n\n"
          f"Mean epoch decrease: {'–' if ed is None else f'{100 * ed:.1f}%'} (paper 42.4%); "
          f"mean accuracy increase: {'–' if ai is None else f'{100 * ai:.2f}%'} "
          f"(paper 0.43%).\n")

    plt = pyplot()
    fig, axes = plt.subplots(len(rings_list), 2, figsize=(9, 3.8 * len(rings_list)),
                             squeeze=False)
    for i, r in enumerate(rings_list):
        for j, when in enumerate(("before", "after")):
            ax = axes[i][j]
            scm = per[r][when]["scm"]
            extra = [b for row in scm.values() for b in row["acc"] if b not in ("P2", "G2")]
            kam_name = extra[0] if extra else None
            xs = [row["acc"].get("P2") for row in scm.values()]
            ys = [row["acc"].get("G2") for row in scm.values()]
            names = list(scm)
            if when == "after" and kam_name:
                cs = [row["acc"].get(kam_name) for row in scm.values()]
                sc = ax.scatter(xs, ys, c=cs, cmap="viridis", vmin=0, vmax=1, s=40)
                fig.colorbar(sc, ax=ax, label=f"accuracy on {kam_name}")
            else:
                colours = {"P": "tab:blue", "G": "tab:orange", "R": "tab:red"}
                ax.scatter(xs, ys, c=[colours[n[0]] for n in names], s=40)
            for x, y, n in zip(xs, ys, names, strict=True):
                ax.annotate(n, (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
            ax.plot([0, 1], [0, 1], color="grey", lw=0.5, ls=":")
            ax.set_xlim(0, 1.05)
            ax.set_ylim(0, 1.05)
            ax.set_xlabel("accuracy on P2's base model")
            ax.set_ylabel("accuracy on G2's base model")
            ax.set_title(f"{r}, scenario (b) {when} KAM", fontsize=9)
    figure = save_figure(fig, ctx.out / "kam.png")
    return Report({"rings": rings_list, "base_models": base_acc, "per_ring": per,
                   "mean_epoch_decrease": ed, "mean_accuracy_increase": ai, "paper": PAPER},
                  md, [figure])
