"""Local training, evaluation and prediction for the fault-diagnosis CNN (numpy in, numpy out).

Training is cross-entropy (softmax classifier, the KCFed paper's Table 1) with Adam, on
mini-batches shuffled by a ``torch.Generator`` seeded with ``seed``; dropout (if any) also draws
from ``seed`` inside a forked RNG, so a call is deterministic under its seed and does not touch
torch's global RNG. Callers set ``torch.set_num_threads`` (the client does).

FedProx (Li et al., "Federated Optimization in Heterogeneous Networks", MLSys 2020): with
``proximal_mu`` > 0 the loss minimised is ``CE + μ/2 · Σ ‖w − w_global‖²`` over the trainable
parameters, ``w_global`` the ``anchor`` arrays (by default the parameters the call starts from),
so each step's gradient has the extra ``μ (w − w_global)``. With ``proximal_mu`` 0 nothing is
added: the same steps, bit for bit, as without it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

__all__ = ["evaluate", "predict_proba", "train_epochs"]


def _tensors(x: np.ndarray, y: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    if y is None:
        return xt, torch.zeros(0, dtype=torch.int64)
    yt = torch.from_numpy(np.ascontiguousarray(y, dtype=np.int64))
    if len(xt) != len(yt):
        raise ValueError(f"x has {len(xt)} rows but y has {len(yt)}")
    return xt, yt


def train_epochs(
    model: nn.Module,
    x: np.ndarray,
    y: np.ndarray,
    *,
    epochs: int,
    lr: float,
    batch_size: int,
    seed: int,
    optimizer: str = "adam",
    proximal_mu: float = 0.0,
    anchor: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Train ``model`` in place for ``epochs`` passes over ``(x, y)``.

    ``optimizer`` is ``"adam"`` (default) or ``"sgd"``; a fresh optimizer is made for each call
    (the usual federated client: no optimizer state carried across rounds). ``proximal_mu`` > 0
    adds FedProx's proximal term towards ``anchor`` (parameter name → array; the trainable
    parameters it names; ``None``: all of them, as the call starts). Returns ``{"loss",
    "accuracy"}`` of the last epoch (running, measured during training, in train mode; the loss
    is the cross-entropy, without the proximal term) and ``{"epochs", "steps",
    "num_examples"}``.
    """
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise ValueError(
            f"need epochs >= 1, batch_size >= 1, lr > 0; got {epochs}, {batch_size}, {lr}"
        )
    if not proximal_mu >= 0:
        raise ValueError(f"proximal_mu must be >= 0, got {proximal_mu}")
    xt, yt = _tensors(x, y)
    n = len(xt)
    if n == 0:
        raise ValueError("no training examples")
    params = [p for p in model.parameters() if p.requires_grad]
    if optimizer == "adam":
        opt: torch.optim.Optimizer = torch.optim.Adam(params, lr=lr)
    elif optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=lr, momentum=0.9)
    else:
        raise ValueError(f"optimizer must be 'adam' or 'sgd', got {optimizer!r}")
    prox = _proximal_pairs(model, anchor) if proximal_mu > 0 else []
    gen = torch.Generator().manual_seed(int(seed))
    was_training = model.training
    model.train()
    steps = 0
    loss_sum = correct = 0.0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        for _ in range(epochs):
            loss_sum = correct = 0.0
            perm = torch.randperm(n, generator=gen)
            for start in range(0, n, batch_size):
                idx = perm[start : start + batch_size]
                xb, yb = xt[idx], yt[idx]
                opt.zero_grad(set_to_none=True)
                logits = model(xb)
                loss = functional.cross_entropy(logits, yb)
                if prox:
                    term = sum(((w - g) ** 2).sum() for w, g in prox)
                    (loss + (proximal_mu / 2) * term).backward()
                else:
                    loss.backward()
                opt.step()
                steps += 1
                loss_sum += float(loss.detach()) * len(idx)
                correct += float((logits.detach().argmax(1) == yb).sum())
    model.train(was_training)
    return {
        "loss": loss_sum / n,
        "accuracy": correct / n,
        "epochs": epochs,
        "steps": steps,
        "num_examples": n,
    }


def _proximal_pairs(
    model: nn.Module, anchor: Mapping[str, np.ndarray] | None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(parameter, its fixed global value) for each trainable parameter ``anchor`` names."""
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
    for name, w in model.named_parameters():
        if not w.requires_grad:
            continue
        if anchor is None:
            pairs.append((w, w.detach().clone()))
        elif name in anchor:
            g = torch.as_tensor(np.array(anchor[name]), dtype=w.dtype)
            if g.shape != w.shape:
                raise ValueError(f"anchor {name}: shape {tuple(g.shape)} differs from"
                                 f" {tuple(w.shape)}")
            pairs.append((w, g))
    return pairs


EVAL_BATCH = 64
"""Images per forward pass when evaluating. Against 512, a client's peak memory (which the process
keeps for the next round) is about 150 MB lower (measured in a 16-client training fleet).
Evaluation alone was 1.5-1.7x faster on one thread (the whole fit: no measurable change). The
logits were bit for bit the same for full batches of 64 to 1000 on the machine measured; a
ragged last batch may round differently (tests/test_nn.py checks that accuracy and loss do not
move)."""


def _logits(model: nn.Module, xt: torch.Tensor, batch_size: int) -> torch.Tensor:
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            parts = [model(xt[i : i + batch_size]) for i in range(0, len(xt), batch_size)]
    finally:
        model.train(was_training)
    return torch.cat(parts) if parts else torch.zeros(0, 0)


def evaluate(
    model: nn.Module, x: np.ndarray, y: np.ndarray, batch_size: int = EVAL_BATCH
) -> tuple[float, float]:
    """Mean cross-entropy loss and accuracy of ``model`` on ``(x, y)`` (eval mode, no grad)."""
    xt, yt = _tensors(x, y)
    if len(xt) == 0:
        raise ValueError("no examples to evaluate")
    logits = _logits(model, xt, batch_size)
    loss = float(functional.cross_entropy(logits, yt))
    acc = float((logits.argmax(1) == yt).float().mean())
    return loss, acc


def predict_proba(
    model: nn.Module, x: np.ndarray, batch_size: int = EVAL_BATCH
) -> np.ndarray:
    """Class probabilities (softmax of the logits), ``(N, num_classes)`` float32."""
    xt, _ = _tensors(x)
    if len(xt) == 0:
        raise ValueError("no examples to predict")
    return torch.softmax(_logits(model, xt, batch_size), dim=1).numpy().astype(np.float32)
