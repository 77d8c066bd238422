"""Fig. 3 of the KCFed paper: how much of the model to share (section 6.2.1).

Sixteen clients, two per task over P1–P4 and G1–G4, with small data (5 runs per state), run
FedAvg four times: ``--share all`` (ALL: every layer federated), ``full0`` (the convolutional
layers only; each client keeps its own fully connected layers), ``full1`` (conv + fc1) and
``full2`` (conv + fc1 + fc2). The curve is the paper's: the mean over clients of the test
accuracy each client measures after fine-tuning the received model on its data
(``test_accuracy``); the received (global) model's own accuracy on the client's test data before
fine-tuning (``received_test_accuracy``) is reported beside it.

The paper's qualitative finding (no numbers are printed in it): among the Full variants, more
sharing rises more slowly but ends higher; ALL ends highest and rises second fastest.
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
    pyplot,
    save_figure,
)
from kcfed.experiments.table2 import TASKS8

ARMS = {"ALL": "all", "Full0": "full0", "Full1": "full1", "Full2": "full2"}

SIZES = {
    "quick": {"stations": "distinct",
              "tasks": ["P1", "G1"], "copies": 1, "rounds": 2, "runs": 3, "test_pool": 1,
              "train_runs": 1, "test_runs": 1, "augment": 2, "arms": list(ARMS), "target": 0.9},
    "default": {"stations": "distinct",
                "tasks": TASKS8, "copies": 2, "rounds": 100, "runs": 30, "test_pool": 10,
                "train_runs": 5, "test_runs": 5, "augment": 5, "arms": list(ARMS),
                "target": 0.9},
}

PAPER = ("Fig. 3 (curves only, no table): over 100 epochs ALL ends highest and rises second "
         "fastest; among Full0/Full1/Full2, more sharing rises more slowly but ends higher; all "
         "reach near 100% training accuracy.")


def summarise(res: Any, target: float) -> dict[str, Any]:
    """Per-round means (fine-tuned test, received, train) and their end values."""
    test = mean_series(res, "test_accuracy")
    recv = mean_series(res, "received_test_accuracy")
    train = mean_series(res, "train_accuracy")
    tail = [v for v in test[-3:] if v is not None]
    return {
        "rounds": len(test),
        "clients": sorted({c for r in res.rounds for c in r.get("fit_clients", {})}),
        "mean_test_accuracy": test,
        "mean_received_test_accuracy": recv,
        "mean_train_accuracy": train,
        "final_test_accuracy": test[-1] if test else None,
        "final_received_test_accuracy": recv[-1] if recv else None,
        "final_train_accuracy": train[-1] if train else None,
        "last3_test_accuracy": sum(tail) / len(tail) if tail else None,
        "best_mean_test_accuracy": max((v for v in test if v is not None), default=None),
        "rounds_to_target": first_round_reaching(test, target),
        "mean_round_seconds": (sum(r.get("duration_s", 0) for r in res.rounds)
                               / max(1, len(res.rounds))),
    }


def run(ctx: Context) -> Report:
    by_task = factories(ctx, "fed16", ctx["tasks"], copies=ctx["copies"])
    folders = [f for fs in by_task.values() for f in fs]
    arms: dict[str, Any] = {}
    for arm in ctx["arms"]:
        res = federate(ctx, f"fig3-{arm}", folders, strategy="fedavg", rounds=ctx["rounds"],
                       strategy_args={"share": ARMS[arm], "evaluate_every": 0})
        arms[arm] = summarise(res, ctx["target"])
    rows = [[arm, s["final_test_accuracy"], s["last3_test_accuracy"],
             s["best_mean_test_accuracy"], s["final_received_test_accuracy"],
             s["final_train_accuracy"], s["rounds_to_target"] or f">{s['rounds']}",
             f"{s['mean_round_seconds']:.1f}"] for arm, s in arms.items()]
    table = markdown_table(
        ["sharing", "final test (fine-tuned)", "mean of last 3 rounds", "best round mean",
         "final received (global)", "final train", f"rounds to {ctx['target']}",
         "s / round"], rows)
    md = (f"### Fig. 3 — parameter sharing, {len(folders)} clients, {ctx['rounds']} rounds\n\n"
          f"{table}\n\nPaper: {PAPER}\n")
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for arm, s in arms.items():
        xs = range(1, s["rounds"] + 1)
        ax.plot(xs, s["mean_test_accuracy"], label=arm)
        ax2.plot(xs, s["mean_received_test_accuracy"], label=arm)
    for a, title in ((ax, "mean test accuracy after fine-tuning (paper's Fig. 3)"),
                     (ax2, "mean test accuracy of the received model")):
        a.set_xlabel("round")
        a.set_ylabel("accuracy")
        a.set_ylim(0, 1.02)
        a.grid(alpha=0.3)
        a.set_title(title, fontsize=9)
        a.legend(fontsize=8, loc="lower right")
    figure = save_figure(fig, ctx.out / "fig3.png")
    return Report({"clients": [f.name for f in folders], "arms": arms, "paper": PAPER}, md,
                  [figure])
