"""Fig. 4 of the KCFed paper: local against federated training (section 6.2.2).

The same sixteen small-data clients as Fig. 3. Arms:

- **Local**: each client trains alone (``clustered`` with one cluster per client; nothing is
  averaged). The paper's Hard-Local and Uniform-Local differ only in which layers would be shared;
  with nothing shared the two are the same run, so it is reported once for both.
- **Hard-Federated**: FedAvg over the convolutional layers only (``share=conv``), each client's
  fully connected layers its own.
- **Uniform-Federated**: FedAvg over every layer (``share=all``): one model for all tasks.

Reported, per the paper's Eq. 3 and 4: the mean over clients of the test accuracy ``Tes_i`` and
training accuracy ``Tra_i`` each client measures after fine-tuning, per round and at the end (and
the mean A_max, the best kept model's test accuracy). The gap train − test is the overfitting the
paper says federation reduces.
"""

from __future__ import annotations

from typing import Any

from kcfed.experiments.common import (
    Context,
    Report,
    factories,
    federate,
    local_assignment,
    markdown_table,
    mean_series,
    pyplot,
    save_figure,
)
from kcfed.experiments.fig3 import summarise
from kcfed.experiments.table2 import TASKS8

SIZES = {
    "quick": {"stations": "distinct",
              "tasks": ["P1", "G1"], "copies": 1, "rounds": 2, "runs": 3, "test_pool": 1,
              "train_runs": 1, "test_runs": 1, "augment": 2, "target": 0.9},
    "default": {"stations": "distinct",
                "tasks": TASKS8, "copies": 2, "rounds": 100, "runs": 30, "test_pool": 10,
                "train_runs": 5, "test_runs": 5, "augment": 5, "target": 0.9},
}

PAPER = ("Fig. 4 (bars only, no table): federated training is no worse than local in test "
         "accuracy and narrows the train-test gap (less overfitting); federated test accuracy is "
         "above Table 2's Period=5 (0.8398) but below Period=25 (0.9424).")


def run(ctx: Context) -> Report:
    by_task = factories(ctx, "fed16", ctx["tasks"], copies=ctx["copies"])
    folders = [f for fs in by_task.values() for f in fs]
    plans = {
        "Local": ("clustered", local_assignment(folders)),
        # The same arguments as Fig. 3's Full0 and ALL, so those runs are reused when present.
        "Hard-Federated": ("fedavg", {"share": "full0", "evaluate_every": 0}),
        "Uniform-Federated": ("fedavg", {"share": "all", "evaluate_every": 0}),
    }
    arms: dict[str, Any] = {}
    for arm, (strategy, args) in plans.items():
        res = federate(ctx, f"fig4-{arm}", folders, strategy=strategy, rounds=ctx["rounds"],
                       strategy_args=args)
        s = summarise(res, ctx["target"])
        best = mean_series(res, "best_test_accuracy")
        s["mean_best_test_accuracy"] = best
        s["final_best_test_accuracy"] = best[-1] if best else None
        arms[arm] = s
    rows = []
    for arm, s in arms.items():
        tr, te = s["final_train_accuracy"], s["final_test_accuracy"]
        gap = tr - te if tr is not None and te is not None else None
        rows.append([arm, tr, te, gap, s["final_best_test_accuracy"], s["last3_test_accuracy"]])
    table = markdown_table(["arm", "training accuracy (Eq. 4)", "testing accuracy (Eq. 3)",
                            "train − test", "mean A_max", "test, mean of last 3 rounds"], rows)
    md = (f"### Fig. 4 — local vs federated, {len(folders)} clients, {ctx['rounds']} rounds\n\n"
          f"{table}\n\n'Local' stands for both Hard-Local and Uniform-Local (nothing is shared when"
          f" a client trains alone).\n\nPaper: {PAPER}\n")
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    names = list(arms)
    xs = range(len(names))
    ax.bar([x - 0.2 for x in xs], [arms[n]["final_train_accuracy"] or 0 for n in names], 0.4,
           label="training accuracy")
    ax.bar([x + 0.2 for x in xs], [arms[n]["final_test_accuracy"] or 0 for n in names], 0.4,
           label="testing accuracy")
    ax.axhline(0.8398, color="grey", ls=":", lw=1, label="paper Table 2, Period=5")
    ax.axhline(0.9424, color="grey", ls="--", lw=1, label="paper Table 2, Period=25")
    ax.set_xticks(list(xs), names, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_title("Eq. 3-4 after the last round", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    for n in names:
        r = range(1, arms[n]["rounds"] + 1)
        line = ax2.plot(r, arms[n]["mean_test_accuracy"], label=f"{n} test")[0]
        ax2.plot(r, arms[n]["mean_train_accuracy"], ls="--", color=line.get_color(),
                 label=f"{n} train")
    ax2.set_xlabel("round")
    ax2.set_ylim(0, 1.02)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7, loc="lower right")
    figure = save_figure(fig, ctx.out / "fig4.png")
    return Report({"clients": [f.name for f in folders], "arms": arms, "paper": PAPER}, md,
                  [figure])
