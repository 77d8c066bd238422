"""A federation's report: one self-contained HTML page from the server's state folder.

``kcfed-server report --state ./server-state --out report.html`` reads what the server kept
(``metrics.jsonl``, ``state.json``, the base-model registry: :mod:`kcfed.server.state`,
:mod:`kcfed.server.registry`) and writes one HTML file with its plots embedded as base64 PNG, no
script and no outside link, so it can be mailed or archived as it is:

- the run: strategy, rounds completed, server starts (resumes), duration;
- each cluster's (each global model's) accuracy over the rounds, and each client's;
- which client is in which cluster, with its Tag and its accuracy on every base model (the SCM
  table of the KCFed paper, section 4.2.1; and the paper's Fig. 6 view: each client placed by
  its accuracy on two base models);
- the base-model registry and where each model came from (prior, or KAM from which client);
- failures by reason (timeouts, crashes, client errors, refused replies) and rejected messages.

It shows only what the server recorded: metrics the clients chose to send, never their data.
The same digest of a round record (:func:`round_summary`) feeds the live dashboard.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import json
import logging
import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from kcfed._plot import pyplot
from kcfed.atomic import atomic_open, json_lines
from kcfed.errors import StateError
from kcfed.server.records import (
    EndRecord,
    FinalRecord,
    Record,
    RoundRecord,
    StartRecord,
    parse_record,
)

__all__ = [
    "REASONS",
    "FederationView",
    "build_report",
    "read_records",
    "round_summary",
    "scm_table",
]

log = logging.getLogger(__name__)

REASONS: dict[str, str] = {
    "timeout": "no reply before the round's deadline",
    "disconnected": "liveliness token vanished (crash, kill, network loss)",
    "client_error": "the client reported an error",
    "not_connected": "selected but not connected when the task was sent",
    "shape": "reply refused: array shape differs from the task's",
    "dtype": "reply refused: array dtype differs from the task's",
    "names": "reply refused: array names differ from the task's",
    "nonfinite": "reply refused: NaN or Inf values",
    "num_examples": "reply refused: num_examples <= 0",
    "models": "reply refused: wrong models in the results",
    "wrong_op": "reply refused: answers another operation",
    "arrays_kind": "reply refused: fit must return a delta",
    "stale": "message refused: answers a task that already failed or closed",
    "duplicate": "message refused: a second answer to a task",
    "unknown_task": "message refused: no such task",
    "wrong_round": "message refused: another round",
    "client_mismatch": "message refused: claims another client's id",
    "not_msgpack": "message refused: not a kcfed frame",
    "invalid_fields": "message refused: missing or extra fields",
    "unknown_kind": "message refused: unknown message kind",
    "version": "message refused: another protocol version",
    "length_mismatch": "message refused: truncated or padded frame",
    "too_large": "message refused: over the size limit",
    "bad_key": "message refused: on an unexpected key",
    "unexpected_kind": "message refused: a kind clients may not send",
}
"""What each failure and rejection reason means (the engine's and the codec's codes)."""


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def read_records(state_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of ``<state_dir>/metrics.jsonl`` (torn lines skipped); never creates files."""
    path = Path(state_dir) / "metrics.jsonl"
    if not Path(state_dir).is_dir():
        raise StateError(f"{state_dir}: state folder does not exist")
    if not path.exists():
        raise StateError(f"{path}: no metrics log: has a server run with --state {state_dir}?")
    return list(json_lines(path.read_text(encoding="utf-8"), path))


def scm_table(assign: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``scm/<client>/…`` keys of an assign record → ``{client: {cluster, tag, threshold,
    acc: {base: accuracy}}}``."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in assign.items():
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "scm":
            continue
        row = out.setdefault(parts[1], {"acc": {}})
        if parts[2] == "acc" and len(parts) >= 4:
            row["acc"]["/".join(parts[3:])] = value
        elif len(parts) == 3:
            row[parts[2]] = value
    return out


def _per_client(block: Mapping[str, Any]) -> dict[str, tuple[str, dict[str, Any]]]:
    """``fit_clients``/``evaluate_clients`` → ``{client: (model, metrics)}``."""
    out = {}
    for key, metrics in (block or {}).items():
        if isinstance(metrics, dict):
            out[key.split("/")[0]] = (str(metrics.get("model", "")), metrics)
    return out


def _weighted(rows: Iterable[tuple[float, float]]) -> float | None:
    rows = list(rows)
    w = sum(n for _, n in rows)
    return sum(v * n for v, n in rows) / w if w > 0 else None


def round_summary(record: RoundRecord | Mapping[str, Any]) -> dict[str, Any]:
    """The digest of one ``round`` record (or its JSON) the report and the dashboard draw from.

    ``accuracy`` is each model's (cluster's) accuracy in that round: the federated evaluation
    of the global model (``evaluate_clients``' ``accuracy``, weighted by ``num_examples``) when
    the round had one, else the clients' test accuracy after local training
    (``fit_clients``' ``test_accuracy``); ``accuracy_source`` says which. ``client_accuracy``
    is each client's, from the same source.
    """
    r = record if isinstance(record, RoundRecord) else RoundRecord.from_json(record)
    ev, fit = _per_client(r.evaluate_clients), _per_client(r.fit_clients)
    source, metric, rows = ("evaluate", "accuracy", ev)
    if not any(_num(m.get("accuracy")) is not None for _, m in ev.values()):
        source, metric, rows = ("fit", "test_accuracy", fit)
    by_model: dict[str, list[tuple[float, float]]] = {}
    client_acc: dict[str, float] = {}
    for cid, (model, m) in rows.items():
        v = _num(m.get(metric))
        if v is None:
            continue
        client_acc[cid] = v
        by_model.setdefault(model, []).append((v, float(m.get("num_examples") or 1)))
    client_model = {cid: model for cid, (model, _) in {**ev, **fit}.items()}
    best = {cid: v for cid, (_, m) in fit.items()
            if (v := _num(m.get("best_test_accuracy"))) is not None}
    return {
        "round": r.round,
        "time": r.time,
        "duration_s": r.duration_s,
        "num_clients": r.num_clients,
        "accuracy": {m: _weighted(v) for m, v in sorted(by_model.items())},
        "accuracy_source": source if client_acc else None,
        "client_accuracy": client_acc,
        "client_best": best,
        "client_epsilon": {cid: v for cid, (_, m) in fit.items()
                           if (v := _num(m.get("dp_epsilon"))) is not None},
        "dp_epsilon": _num((r.fit or {}).get("dp/epsilon")),
        "client_model": client_model,
        "failures": dict(r.failures),
        "rejections": dict(r.rejections),
        "scm": scm_table(r.assign),
        "new_base_models": list(r.new_base_models),
    }


class FederationView:
    """The records of one state folder (as :func:`read_records` gives them), digested: several
    server runs, resumes included."""

    def __init__(self, records: Sequence[Mapping[str, Any]], *,
                 bases: Sequence[str] = ()) -> None:
        self.records: list[Record] = [r for r in map(parse_record, records) if r is not None]
        self.bases = list(bases)  # the registry's order (records are stored with sorted keys)
        self.starts = [r for r in self.records if isinstance(r, StartRecord)]
        self.ends = [r for r in self.records if isinstance(r, EndRecord)]
        self.finals = [r for r in self.records if isinstance(r, FinalRecord)]
        rounds: dict[int, RoundRecord] = {}
        for r in self.records:
            if isinstance(r, RoundRecord) and isinstance(r.round, int) and r.round > 0:
                rounds[r.round] = r  # a resumed round replaces a lost one
        self.rounds = [round_summary(rounds[k]) for k in sorted(rounds)]

    # -- clusters and clients ----------------------------------------------------------------
    def scm(self) -> dict[str, dict[str, Any]]:
        """Each client's SCM row (latest assignment wins), with the round it was clustered in."""
        out: dict[str, dict[str, Any]] = {}
        for r in self.rounds:
            for cid, row in r["scm"].items():
                out[cid] = {**row, "round": r["round"]}
        return out

    def base_order(self) -> list[str]:
        """The base models clients were tested on: in registry order, then by name."""
        seen = {b for row in self.scm().values() for b in row["acc"]}
        return [b for b in self.bases if b in seen] + sorted(seen - set(self.bases))

    def membership(self) -> dict[str, str]:
        """Each client's model (cluster) in the last round it took part in."""
        out: dict[str, str] = {}
        for r in self.rounds:
            out.update(r["client_model"])
        for cid, row in self.scm().items():
            out.setdefault(cid, str(row.get("cluster")))
        return dict(sorted(out.items()))

    def cluster_series(self) -> dict[str, list[tuple[int, float]]]:
        out: dict[str, list[tuple[int, float]]] = {}
        for r in self.rounds:
            for model, acc in r["accuracy"].items():
                if acc is not None:
                    out.setdefault(model, []).append((r["round"], acc))
        return out

    def client_series(self) -> dict[str, list[tuple[int, float]]]:
        out: dict[str, list[tuple[int, float]]] = {}
        for r in self.rounds:
            for cid, acc in r["client_accuracy"].items():
                out.setdefault(cid, []).append((r["round"], acc))
        return dict(sorted(out.items()))

    # -- failures ----------------------------------------------------------------------------
    def _segments(self) -> list[list[Record]]:
        segs: list[list[Record]] = []
        for r in self.records:
            if isinstance(r, StartRecord) or not segs:
                segs.append([])
            segs[-1].append(r)
        return segs

    def totals(self, what: str) -> Counter[str]:
        """Failures (``what="failures"``) or rejections by reason over every server run: a
        run's ``end`` record when it has one, else the sum of its rounds (a killed server)."""
        total: Counter[str] = Counter()
        for seg in self._segments():
            end = next((r for r in seg if isinstance(r, EndRecord)), None)
            if end is not None:
                total.update(getattr(end, what))
            else:
                for r in seg:
                    if isinstance(r, RoundRecord | FinalRecord):
                        total.update(getattr(r, what, {}))  # a final record has no rejections
        return total

    @property
    def completed_round(self) -> int:
        return max((r["round"] for r in self.rounds), default=0)


# ------------------------------------------------------------------------------------ plots


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _colors(names: Sequence[str]) -> dict[str, Any]:
    plt = pyplot()
    cmap = plt.get_cmap("tab10")
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def plot_accuracy(view: FederationView) -> str | None:
    """Cluster accuracy (thick) and client accuracy (thin, cluster colour) over rounds."""
    clusters, clients = view.cluster_series(), view.client_series()
    if not clusters:
        return None
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    colors = _colors(list(clusters))
    member = view.membership()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for name, pts in clusters.items():
        ax1.plot(*zip(*pts, strict=True), marker="o", lw=2, ms=4, color=colors[name], label=name)
    for cid, pts in clients.items():
        ax2.plot(*zip(*pts, strict=True), marker=".", lw=1, color=colors.get(member.get(cid, ""),
                 "grey"), alpha=0.8)
        ax2.annotate(cid, pts[-1], fontsize=7, xytext=(3, 0), textcoords="offset points")
    src = {r["accuracy_source"] for r in view.rounds} - {None}
    what = "federated evaluation" if src == {"evaluate"} else "clients' test accuracy"
    ax1.set(title=f"accuracy of each cluster's model ({what})", xlabel="round",
            ylabel="accuracy", ylim=(0, 1.02))
    ax2.set(title="each client (colour: its cluster)", xlabel="round")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax1.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def plot_scm(view: FederationView) -> str | None:
    """The paper's Fig. 6 view: clients by their accuracy on the first two base models."""
    scm, bases = view.scm(), view.base_order()
    if len(bases) < 2 or not scm:
        return None
    plt = pyplot()
    bx, by = bases[0], bases[1]
    clusters = sorted({str(r.get("cluster")) for r in scm.values()})
    colors = _colors(clusters)
    fig, ax = plt.subplots(figsize=(4.8, 4.4))
    ax.plot([0, 1], [0, 1], ":", color="grey", lw=1)
    for cid, row in sorted(scm.items()):
        x, y = _num(row["acc"].get(bx)), _num(row["acc"].get(by))
        if x is None or y is None:
            continue
        tag = row.get("tag")
        ax.scatter([x], [y], s=60, marker="o" if tag == 1 else "X",
                   color=colors[str(row.get("cluster"))], edgecolor="black", lw=0.5)
        ax.annotate(cid, (x, y), fontsize=7, xytext=(4, 3), textcoords="offset points")
    for c in clusters:
        ax.scatter([], [], color=colors[c], label=f"cluster {c}")
    ax.scatter([], [], marker="X", color="white", edgecolor="black", label="Tag 0 (new)")
    ax.set(xlabel=f"accuracy on base model {bx}", ylabel=f"accuracy on base model {by}",
           xlim=(-0.02, 1.02), ylim=(-0.02, 1.02), title="SCM: clients by base-model accuracy")
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def plot_failures(view: FederationView) -> str | None:
    """Failures and rejected messages by reason, per round (stacked bars)."""
    reasons = sorted({k for r in view.rounds for k in (*r["failures"], *r["rejections"])})
    if not reasons:
        return None
    plt = pyplot()
    import numpy as np

    rounds = [r["round"] for r in view.rounds]
    fig, ax = plt.subplots(figsize=(7, 2.8))
    bottom = np.zeros(len(rounds))
    colors = _colors(reasons)
    for reason in reasons:
        vals = np.array([r["failures"].get(reason, 0) + r["rejections"].get(reason, 0)
                         for r in view.rounds], dtype=float)
        ax.bar(rounds, vals, bottom=bottom, label=reason, color=colors[reason])
        bottom += vals
    ax.set(xlabel="round", ylabel="count", title="failures and rejected messages per round")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    return _png(fig)


# ------------------------------------------------------------------------------------ HTML

_CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:24px auto;max-width:1100px;color:#222;
padding:0 12px}
h1{font-size:22px;margin-bottom:4px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ddd;padding:3px 8px;
text-align:left;font-variant-numeric:tabular-nums}th{background:#f4f4f4}
.num{text-align:right}.best{font-weight:bold;background:#e8f4e8}.tag0{color:#b00;font-weight:bold}
.muted{color:#777}img{max-width:100%;border:1px solid #eee}.kv td:first-child{color:#555}
"""


def _e(v: Any) -> str:
    return html.escape("" if v is None else str(v))


def _f(v: Any, digits: int = 4) -> str:
    n = _num(v)
    return "" if n is None else f"{n:.{digits}f}"


def _table(head: Sequence[str], rows: Iterable[Sequence[str]], raw: bool = False) -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{c if raw else _e(c)}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><tr>{th}</tr>{body}</table>"


def _img(b64: str | None, alt: str) -> str:
    if b64 is None:
        return f'<p class="muted">({_e(alt)}: nothing recorded)</p>'
    return f'<p><img alt="{_e(alt)}" src="data:image/png;base64,{b64}"></p>'


def _when(t: Any) -> str:
    n = _num(t)
    if n is None:
        return ""
    return dt.datetime.fromtimestamp(n, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def render_html(view: FederationView, *, title: str, state_meta: Mapping[str, Any] | None,
                registry: Mapping[str, Mapping[str, Any]] | None) -> str:
    """The report page (see the module docstring)."""
    parts: list[str] = [f"<!doctype html><html><head><meta charset='utf-8'><title>{_e(title)}"
                        f"</title><style>{_CSS}</style></head><body><h1>{_e(title)}</h1>"]
    strategy = next((s.strategy for s in reversed(view.starts)), None)
    meta = state_meta or {}
    t0 = _num(view.starts[0].time) if view.starts else None
    t1 = max((_num(r.time) or 0 for r in view.records), default=None)
    planned = meta.get("num_rounds", view.starts[-1].num_rounds if view.starts else None)
    resumed = ", ".join(str(s.start_round) for s in view.starts[1:]) or "-"
    kv = [
        ("strategy", strategy or meta.get("strategy", "")),
        ("rounds completed", f"{view.completed_round} of {planned or '?'}"),
        ("server starts", f"{len(view.starts)} (resumed at rounds {resumed})"),
        ("final phase done", "yes" if meta.get("final_done") else "no"),
        ("first start", _when(t0)),
        ("last record", _when(t1)),
        ("duration", f"{(t1 - t0):.1f} s" if t0 and t1 else ""),
        ("clients seen", str(len(view.membership()))),
    ]
    parts.append('<table class="kv">' + "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>"
                                                for k, v in kv) + "</table>")

    parts.append("<h2>Accuracy over rounds</h2>")
    parts.append(_img(plot_accuracy(view), "accuracy over rounds"))

    parts.append("<h2>Clusters, tags and base-model accuracy (SCM)</h2>")
    scm, bases, member = view.scm(), view.base_order(), view.membership()
    last = view.rounds[-1] if view.rounds else None
    best_final, epsilon = {}, {}
    for r in view.rounds:
        best_final.update(r["client_best"])
        epsilon.update(r["client_epsilon"])  # a client's epsilon only grows: its latest
    rows = []
    for cid in sorted(set(member) | set(scm)):
        row = scm.get(cid, {"acc": {}})
        accs = [_num(row["acc"].get(b)) for b in bases]
        top = max((a for a in accs if a is not None), default=None)
        cells = [f'<td class="num{" best" if a is not None and a == top else ""}">{_f(a)}</td>'
                 for a in accs]
        tag = row.get("tag")
        tag_cell = ('<td class="tag0">0 (new)</td>' if tag == 0 else
                    f"<td>{_e(tag) if tag is not None else ''}</td>")
        last_acc = last["client_accuracy"].get(cid) if last else None
        rows.append(f"<tr><td>{_e(cid)}</td><td>{_e(member.get(cid, row.get('cluster')))}</td>"
                    f"{tag_cell}<td class='num'>{_f(row.get('threshold'))}</td>{''.join(cells)}"
                    f"<td class='num'>{_f(last_acc)}</td><td class='num'>"
                    f"{_f(best_final.get(cid))}</td><td>{_e(row.get('round', ''))}</td>"
                    + (f"<td class='num'>{_f(epsilon.get(cid), 3)}</td>" if epsilon else "")
                    + "</tr>")
    head = ["client", "cluster", "Tag", "threshold", *(f"acc on {b}" for b in bases),
            "last accuracy", "best (A_max)", "clustered in round",
            *(["epsilon (DP, spent)"] if epsilon else [])]
    parts.append("<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"
                 + "".join(rows) + "</table>")
    if not scm:
        parts.append('<p class="muted">No SCM assignment recorded (not a KCFed run): clusters'
                     " are the models each client trained.</p>")
    parts.append(_img(plot_scm(view), "SCM scatter (the paper's Fig. 6 view)"))

    parts.append("<h2>Rounds</h2>")
    models = sorted({m for r in view.rounds for m in r["accuracy"]})

    def round_epsilon(r: Mapping[str, Any]) -> float | None:  # the server's, else clients' max
        return r["dp_epsilon"] if r["dp_epsilon"] is not None else max(
            r["client_epsilon"].values(), default=None)

    dp = any(round_epsilon(r) is not None for r in view.rounds)
    parts.append(_table(
        ["round", "clients", "duration (s)", *(f"acc {m}" for m in models),
         *(["epsilon (DP)"] if dp else []), "failures", "rejected", "new base models",
         "finished"],
        [[str(r["round"]), str(r["num_clients"]), _f(r["duration_s"], 2),
          *(_f(r["accuracy"].get(m)) for m in models),
          *([_f(round_epsilon(r), 3)] if dp else []),
          ", ".join(f"{k} {v}" for k, v in sorted(r["failures"].items())),
          ", ".join(f"{k} {v}" for k, v in sorted(r["rejections"].items())),
          ", ".join(r["new_base_models"]), _when(r["time"])] for r in view.rounds]))

    parts.append("<h2>Base-model registry</h2>")
    if registry:
        parts.append(_table(
            ["name", "origin", "task", "from client", "round", "cluster", "accuracy", "created",
             "source / note", "sha256"],
            [[n, e.get("origin", ""), e.get("task") or "", e.get("client_id") or "",
              str(e.get("server_round") or ""), str(e.get("cluster") or ""),
              _f(e.get("accuracy")), str(e.get("created", "")),
              " ".join(str(x) for x in (e.get("source_file"), e.get("note")) if x),
              str(e.get("sha256", ""))[:12]] for n, e in registry.items()]))
    else:
        parts.append('<p class="muted">No base models in the registry.</p>')
    kam = [n for f in view.finals for n in f.new_base_models]
    if kam:
        parts.append(f"<p>KAM added: {_e(', '.join(kam))}.</p>")

    parts.append("<h2>Failures and rejected messages</h2>")
    for what, label in (("failures", "Failures (a client's task that did not succeed)"),
                        ("rejections", "Rejected messages (not tied to a pending task)")):
        total = view.totals(what)
        parts.append(f"<h3>{_e(label)}</h3>")
        if total:
            parts.append(_table(["reason", "count", "meaning"],
                                [[k, str(v), REASONS.get(k, "")]
                                 for k, v in sorted(total.items(), key=lambda kv: -kv[1])]))
        else:
            parts.append('<p class="muted">none</p>')
    parts.append(_img(plot_failures(view), "failures per round"))
    parts.append(f'<p class="muted">Written by kcfed-server report on '
                 f'{_when(dt.datetime.now(dt.UTC).timestamp())}. Only what the server recorded:'
                 " metrics the clients sent, never their recordings.</p></body></html>")
    return "\n".join(parts)


def build_report(
    state_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    registry_dir: str | os.PathLike[str] | None = None,
    title: str | None = None,
) -> Path:
    """Write the report of the state folder ``state_dir`` to ``out`` (atomically); return it."""
    from kcfed.server.registry import BaseModelRegistry

    root = Path(state_dir)
    reg_root = Path(registry_dir) if registry_dir is not None else root / "base-models"
    registry = BaseModelRegistry(reg_root).entries() if reg_root.exists() else {}
    view = FederationView(read_records(root), bases=list(registry))
    meta = None
    state_file = root / "state.json"
    if state_file.exists():
        try:
            meta = json.loads(state_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StateError(f"{state_file}: unreadable ({exc})") from exc
    page = render_html(view, title=title or f"kcfed federation report: {root.resolve().name}",
                       state_meta=meta, registry=registry)
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(p, "w") as f:
        f.write(page)
    return p
