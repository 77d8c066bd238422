"""Table 2 of the KCFed paper: the few-shot problem (section 6.1).

Each of the peg and gear tasks P1–P4, G1–G4 trains a fault-diagnosis model **alone**, on 25, 15
and 5 runs ("periods") per state, and is tested on the same held-out runs (5 per state). The
paper trains "until it hardly changes"; here each model gets an epoch budget (``epochs``) and
keeps its best test-accuracy model (the A_max rule, Algorithm 1 lines 13–15), and we also report
the last epoch's accuracy and the epoch of the last improvement.

Local training runs over the real federation, with a strategy that never averages: ``clustered``
with one cluster per client (``local_assignment``), so each factory's model only ever sees its
own data, one local epoch per round, through the same ``kcfed-client`` a user runs. (The clients
of one size share one federation; the three sizes are three federations. The 5-run set is a
subset of the 15-run set, itself a subset of the 25-run set, and the test runs are the same.)
"""

from __future__ import annotations

from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    factories,
    federate,
    fmt,
    local_assignment,
    markdown_table,
    per_client_series,
    pyplot,
    save_figure,
)

TASKS8 = ["P1", "P2", "P3", "P4", "G1", "G2", "G3", "G4"]

PAPER = {
    25: [0.9433, 0.9816, 0.9283, 0.9250, 0.9416, 0.9583, 0.9650, 0.9233, 0.9424],
    15: [0.8527, 0.9944, 0.8667, 0.9250, 0.8167, 0.9417, 0.9056, 0.9222, 0.8956],
    5: [0.8333, 0.8083, 0.8916, 0.8000, 0.8083, 0.8916, 0.8333, 0.8666, 0.8398],
    "decline": [0.1166, 0.1766, 0.0394, 0.1351, 0.1515, 0.0696, 0.1364, 0.0614, 0.1083],
}

SIZES = {
    "quick": {"stations": "distinct",
              "tasks": ["P1", "G1"], "train_sizes": [2, 1], "runs": 3, "test_pool": 1,
              "test_runs": 1, "train_runs": 1, "augment": 2, "epochs": 2},
    "default": {"stations": "distinct",
                "tasks": TASKS8, "train_sizes": [25, 15, 5], "runs": 30, "test_pool": 5,
                "test_runs": 5, "train_runs": 5, "augment": 5, "epochs": 50},
}


def _last(xs: list[float | None]) -> float | None:
    vals = [x for x in xs if x is not None]
    return vals[-1] if vals else None


def run(ctx: Context) -> Report:
    tasks: list[str] = list(ctx["tasks"])
    sizes: list[int] = [int(n) for n in ctx["train_sizes"]]
    per: dict[str, dict[str, Any]] = {}
    curves: dict[str, list[float | None]] = {}
    for n in sizes:
        folders = [fs[0] for fs in factories(ctx, f"table2-n{n}", tasks, train_runs=n).values()]
        res = federate(ctx, f"table2-n{n}", folders, strategy="clustered",
                       rounds=ctx["epochs"], strategy_args=local_assignment(folders))
        best = per_client_series(res, "best_test_accuracy")
        test = per_client_series(res, "test_accuracy")
        train = per_client_series(res, "train_accuracy")
        rows = {}
        for f in folders:
            cid = f.name
            b = best[cid]
            imp = [i + 1 for i, v in enumerate(b)
                   if v is not None and (i == 0 or (prev := b[i - 1]) is None or v > prev)]
            rows[cid.rsplit("-", 1)[0]] = {
                "client": cid,
                "best_test_accuracy": _last(best[cid]),
                "last_test_accuracy": _last(test[cid]),
                "last_train_accuracy": _last(train[cid]),
                "epochs": len([x for x in test[cid] if x is not None]),
                "last_improvement_epoch": imp[-1] if imp else None,
                "test_accuracy_per_epoch": test[cid],
            }
        per[str(n)] = rows
        ts = list(zip(*[best[f.name] for f in folders], strict=True))
        curves[str(n)] = [sum(v) / len(v) if None not in v else None for v in ts]

    def avg(n: int, key: str) -> float | None:
        vals = [per[str(n)][t][key] for t in tasks if per[str(n)][t][key] is not None]
        return sum(vals) / len(vals) if vals else None

    hi, lo = sizes[0], sizes[-1]
    decline = {t: (per[str(hi)][t]["best_test_accuracy"] - per[str(lo)][t]["best_test_accuracy"])
               / per[str(hi)][t]["best_test_accuracy"] for t in tasks}
    avg_hi, avg_lo = avg(hi, "best_test_accuracy"), avg(lo, "best_test_accuracy")
    decline["Average"] = (avg_hi - avg_lo) / avg_hi if avg_hi and avg_lo is not None else None
    mean_of_declines = sum(decline[t] for t in tasks) / len(tasks)

    header = ["", *tasks, "Average"]
    rows_md = []
    for n in sizes:
        rows_md.append([f"Period={n} (A_max)",
                        *[per[str(n)][t]["best_test_accuracy"] for t in tasks],
                        avg(n, "best_test_accuracy")])
    avg_decline = decline["Average"]
    rows_md.append(["Decline", *[f"{100 * decline[t]:.2f}%" for t in tasks],
                    fmt(None) if avg_decline is None else f"{100 * avg_decline:.2f}%"])
    for n in sizes:
        rows_md.append([f"Period={n}, last epoch test", *[per[str(n)][t]["last_test_accuracy"]
                                                          for t in tasks],
                        avg(n, "last_test_accuracy")])
    for n in sizes:
        rows_md.append([f"Period={n}, last epoch train", *[per[str(n)][t]["last_train_accuracy"]
                                                           for t in tasks],
                        avg(n, "last_train_accuracy")])
    ours = markdown_table(header, rows_md)
    paper_tasks = [t for t in tasks if t in TASKS8]
    idx = [TASKS8.index(t) for t in paper_tasks]
    paper_rows = [[f"Period={n}", *[PAPER[n][i] for i in idx], PAPER[n][8]] for n in (25, 15, 5)]
    paper_rows.append(["Decline", *[f"{100 * PAPER['decline'][i]:.2f}%" for i in idx], "10.83%"])
    avg_label = "Average" if paper_tasks == TASKS8 else "Average (all 8 tasks)"
    paper_md = markdown_table(["", *paper_tasks, avg_label], paper_rows)
    md = (f"### Table 2 — local training, {', '.join(map(str, sizes))} runs per state\n\n"
          f"Ours (best test accuracy kept within {ctx['epochs']} epochs, A_max; test set "
          f"{ctx['test_runs']} runs/state x {ctx['augment']} draws):\n\n{ours}\n\n"
          f"Mean of the per-task declines: {100 * mean_of_declines:.2f}%.\n\n"
          f"Paper:\n\n{paper_md}\n")

    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]})
    w = 0.8 / len(sizes)
    for k, n in enumerate(sizes):
        xs = [i + (k - (len(sizes) - 1) / 2) * w for i in range(len(tasks))]
        ax.bar(xs, [per[str(n)][t]["best_test_accuracy"] or 0 for t in tasks], w,
               label=f"ours, {n} runs/state")
        if n in PAPER and paper_tasks == tasks:
            ax.plot(xs, [PAPER[n][i] for i in idx], "k_", ms=12, mew=2)
    ax.plot([], [], "k_", ms=12, mew=2, label="paper")
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("test accuracy (A_max)")
    ax.set_title("Table 2: local training by data size")
    ax.legend(fontsize=7, loc="lower right")
    for n in sizes:
        ax2.plot(range(1, len(curves[str(n)]) + 1), curves[str(n)], label=f"{n} runs/state")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("mean A_max over tasks")
    ax2.set_ylim(0, 1.02)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    figure = save_figure(fig, ctx.out / "table2.png")

    results = {"tasks": tasks, "train_sizes": sizes, "per_size": per,
               "average": {str(n): {k: avg(n, k) for k in
                                    ("best_test_accuracy", "last_test_accuracy",
                                     "last_train_accuracy")} for n in sizes},
               "decline": decline, "mean_of_declines": mean_of_declines,
               "mean_best_per_epoch": curves, "paper": {str(k): v for k, v in PAPER.items()}}
    return Report(results, md, [figure])
