"""The fault-diagnosis CNN of the KCFed paper (section 4.1.1, Table 1) and its parameters by name.

Table 1, on a ``1 × 36 × 36`` image (:mod:`kcfed.data.pipeline`)::

    conv1 3×3 pad 1, 32 ch  → ReLU → max-pool 2    32 × 18 × 18
    conv2 3×3 pad 1, 64 ch  → ReLU → max-pool 2    64 ×  9 ×  9
    conv3 3×3 pad 1, 128 ch → ReLU → max-pool 2   128 ×  4 ×  4  → reshape 2048
    fc1 2048 → 256 → ReLU,  fc2 256 → 64 → ReLU,  fc3 64 → num_classes (softmax)

The paper names "several fully connected layers with a softmax classifier" after the reshape;
kcfed uses 2048 → 256 → 64 → 4 (633,924 parameters). The softmax is folded into the
cross-entropy loss in training and applied by :func:`kcfed.nn.predict_proba`. No dropout by
default (the paper lists none); ``dropout > 0`` adds it before ``fc1`` and ``fc2`` without
changing the parameter names.

Parameters travel by ``state_dict`` name (``conv1.weight`` … ``fc3.bias``): the server shares
layers by these prefixes (``conv``, ``fc1``, …; the paper's Fig. 3).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from kcfed.data import IMAGE_SIZE, STATES

__all__ = ["FaultCNN", "get_arrays", "set_arrays"]


class FaultCNN(nn.Module):
    """The CNN of Table 1: three conv/ReLU/max-pool stages, then fc1 → fc2 → fc3 (logits)."""

    def __init__(self, num_classes: int = len(STATES), *, dropout: float = 0.0) -> None:
        super().__init__()
        if num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.num_classes = num_classes
        self.conv1 = nn.Conv2d(1, 32, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=3, padding=1)
        self.conv3 = nn.Conv2d(64, 128, kernel_size=3, padding=1)
        self.pool = nn.MaxPool2d(2)
        self.drop = nn.Dropout(dropout)
        self.fc1 = nn.Linear(128 * 4 * 4, 256)
        self.fc2 = nn.Linear(256, 64)
        self.fc3 = nn.Linear(64, num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 1, 36, 36)`` images → ``(N, num_classes)`` logits."""
        if x.shape[1:] != (1, IMAGE_SIZE, IMAGE_SIZE):
            raise ValueError(f"expected input (N, 1, 36, 36), got {tuple(x.shape)}")
        x = self.pool(torch.relu(self.conv1(x)))
        x = self.pool(torch.relu(self.conv2(x)))
        x = self.pool(torch.relu(self.conv3(x)))
        x = torch.flatten(x, 1)
        x = torch.relu(self.fc1(self.drop(x)))
        x = torch.relu(self.fc2(self.drop(x)))
        return self.fc3(x)


def get_arrays(model: nn.Module) -> dict[str, np.ndarray]:
    """The model's ``state_dict`` as float32 numpy copies, in ``state_dict`` order."""
    return {
        k: v.detach().cpu().numpy().astype(np.float32, copy=True)
        for k, v in model.state_dict().items()
    }


def set_arrays(model: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy the given named arrays into ``model``; names not given are left as they are.

    All arrays are checked before any is written (all or nothing): an unknown name, a shape or
    dtype different from the model's, or a non-finite value raises ``ValueError`` naming the array.
    Read-only inputs (decoded from the wire) are fine: values are copied.
    """
    state = model.state_dict()
    checked: dict[str, torch.Tensor] = {}
    for name, arr in arrays.items():
        if name not in state:
            raise ValueError(f"unknown parameter {name!r}; the model has {list(state)}")
        target = state[name]
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"parameter {name!r} must be a numpy array, got {type(arr).__name__}")
        want_dtype = torch.empty(0, dtype=target.dtype).numpy().dtype
        if arr.dtype != want_dtype:
            raise ValueError(f"parameter {name!r}: dtype {arr.dtype}, the model has {want_dtype}")
        if tuple(arr.shape) != tuple(target.shape):
            raise ValueError(
                f"parameter {name!r}: shape {arr.shape}, the model has {tuple(target.shape)}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"parameter {name!r} has NaN/Inf values")
        checked[name] = torch.from_numpy(np.array(arr, copy=True))
    with torch.no_grad():
        for name, tensor in checked.items():
            state[name].copy_(tensor)
