"""Export a kept model for a robot controller's runtime: ONNX or TorchScript, plus a JSON spec.

The exported graph carries the normalisation with it (the kept model's own per-channel mean and
std are constants inside it), so a runtime feeds raw joint positions and torques, in
:data:`kcfed.data.CHANNELS` order, and reads four probabilities in :data:`kcfed.data.STATES`
order. Three inputs can be chosen (``input=``):

``recording`` (default)
    ``recording``: float32 ``(T, 12)``, one whole assembly run, any ``T >= 120`` (a dynamic
    axis) → ``probabilities`` ``(1, 4)``. The resampling of the paper's section 4.1.3 is built
    in, made deterministic so the graph needs no random numbers: each of the 12 equal parts
    (``[floor(i·T/12), floor((i+1)·T/12))``, length ``L``) gives 108 samples at positions
    ``floor((k + (j + 0.5)/D) · L/108)``, ``k = 0..107``, for ``D`` evenly shifted grids
    ``j = 0..D-1`` (``draws``, 8 by default): ``D`` windows of ``(1296, 12)`` that, like the
    random draws of :mod:`kcfed.client.diagnose`, cover the run; the probabilities are averaged
    over the ``D`` windows.
``window``
    ``window``: float32 ``(N, 1296, 12)`` raw windows the runtime resampled itself (e.g. the
    paper's random draws) → ``probabilities`` ``(N, 4)``; average the rows over a run's draws.
``image``
    ``image``: float32 ``(N, 1, 36, 36)`` normalised images (:func:`kcfed.data.to_image` of
    ``(window - mean) / std``) → ``probabilities`` ``(N, 4)``: the bare CNN of Table 1 plus
    softmax; the runtime does the whole pipeline, with the statistics from the JSON spec.

Beside the model, ``<out>.json`` says all of this in data: the input name, shape and layout, the
channel and state order, the mean and std, the pipeline's constants, the model's metadata, the
file's sha256. ``format="torchscript"`` writes a ``.pt`` loadable with ``torch.jit.load`` (and
LibTorch's ``torch::jit::load``) with the same input and output.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from kcfed.atomic import atomic_open
from kcfed.data import (
    CHANNELS,
    IMAGE_SIZE,
    MIN_SAMPLES,
    NUM_SEGMENTS,
    POINTS_PER_SEGMENT,
    SEQ_LEN,
    STATE_NAMES,
    STATES,
    ChannelStats,
)
from kcfed.errors import DataError

__all__ = [
    "DEFAULT_EXPORT_DRAWS",
    "EXPORT_FORMATS",
    "EXPORT_INPUTS",
    "ImageModel",
    "RecordingModel",
    "WindowModel",
    "build_runtime_module",
    "export_model",
    "stratified_indices",
]

log = logging.getLogger(__name__)

EXPORT_FORMATS = ("onnx", "torchscript")
EXPORT_INPUTS = ("recording", "window", "image")
DEFAULT_EXPORT_DRAWS = 8
_BLOCK = SEQ_LEN // (IMAGE_SIZE * IMAGE_SIZE // len(CHANNELS))  # 12 steps per image pixel


def stratified_indices(num_samples: int, draws: int = DEFAULT_EXPORT_DRAWS) -> np.ndarray:
    """The deterministic resampling of the ``recording`` input, in numpy: ``(draws, 1296)``.

    Computed in float32 as the exported graph does (exact for any realistic ``T``).
    """
    if num_samples < NUM_SEGMENTS or draws < 1:
        raise ValueError(f"need num_samples >= {NUM_SEGMENTS} and draws >= 1")
    t = np.float32(num_samples)
    edges = np.floor(np.arange(NUM_SEGMENTS + 1, dtype=np.float32) * t / np.float32(NUM_SEGMENTS))
    start, length = edges[:-1], edges[1:] - edges[:-1]
    frac = _fractions(draws).numpy()
    pos = start[None, :, None] + np.floor(frac[:, None, :] * length[None, :, None])
    return pos.reshape(draws, SEQ_LEN).astype(np.int64)


def _fractions(draws: int) -> torch.Tensor:
    k = torch.arange(POINTS_PER_SEGMENT, dtype=torch.float32)
    j = (torch.arange(draws, dtype=torch.float32) + 0.5) / draws
    return (k[None, :] + j[:, None]) / float(POINTS_PER_SEGMENT)  # (draws, 108)


class ImageModel(nn.Module):
    """The CNN plus softmax: ``(N, 1, 36, 36)`` normalised images → ``(N, 4)`` probabilities."""

    def __init__(self, cnn: nn.Module) -> None:
        super().__init__()
        self.cnn = cnn

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.cnn(image), dim=1)


class WindowModel(nn.Module):
    """Normalisation and image layout built in: ``(N, 1296, 12)`` raw windows → ``(N, 4)``."""

    mean: torch.Tensor  # buffers (register_buffer)
    std: torch.Tensor

    def __init__(self, cnn: nn.Module, stats: ChannelStats) -> None:
        super().__init__()
        self.cnn = cnn
        self.register_buffer("mean", torch.from_numpy(np.array(stats.mean, dtype=np.float32)))
        self.register_buffer("std", torch.from_numpy(np.array(stats.std, dtype=np.float32)))

    def images(self, window: torch.Tensor) -> torch.Tensor:
        """:func:`kcfed.data.to_image` of the normalised windows, in torch."""
        z = (window - self.mean) / self.std
        points = z.reshape(-1, SEQ_LEN // _BLOCK, _BLOCK, len(CHANNELS)).mean(dim=2)
        return points.transpose(1, 2).reshape(-1, 1, IMAGE_SIZE, IMAGE_SIZE)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.cnn(self.images(window)), dim=1)


class RecordingModel(WindowModel):
    """Deterministic resampling too: ``(T, 12)`` raw recording → ``(1, 4)`` mean probabilities."""

    frac: torch.Tensor  # buffers (register_buffer)
    seg: torch.Tensor

    def __init__(self, cnn: nn.Module, stats: ChannelStats,
                 draws: int = DEFAULT_EXPORT_DRAWS) -> None:
        super().__init__(cnn, stats)
        if draws < 1:
            raise ValueError(f"draws must be >= 1, got {draws}")
        self.draws = int(draws)
        self.register_buffer("frac", _fractions(self.draws))
        self.register_buffer("seg", torch.arange(NUM_SEGMENTS + 1, dtype=torch.float32))

    def indices(self, recording: torch.Tensor) -> torch.Tensor:
        # T as a tensor computed from the data, so the length stays a dynamic axis in any export
        t = torch.ones_like(recording[:, 0]).sum()
        edges = torch.floor(self.seg * t / float(NUM_SEGMENTS))
        start, length = edges[:-1], edges[1:] - edges[:-1]
        pos = start[None, :, None] + torch.floor(self.frac[:, None, :] * length[None, :, None])
        return pos.reshape(-1).to(torch.int64)

    def forward(self, recording: torch.Tensor) -> torch.Tensor:
        window = recording.index_select(0, self.indices(recording))
        window = window.reshape(self.draws, SEQ_LEN, len(CHANNELS))
        probs = torch.softmax(self.cnn(self.images(window)), dim=1)
        return probs.mean(dim=0, keepdim=True)


def build_runtime_module(
    model_path: str | os.PathLike[str],
    input: Literal["recording", "window", "image"] = "recording",
    *,
    draws: int = DEFAULT_EXPORT_DRAWS,
) -> tuple[nn.Module, ChannelStats, dict[str, Any]]:
    """The torch module that gets exported, from a kept-model file: ``(module, stats, meta)``."""
    from kcfed.client.diagnose import load_diagnosis_model

    if input not in EXPORT_INPUTS:
        raise ValueError(f"input must be one of {', '.join(EXPORT_INPUTS)}, got {input!r}")
    cnn, stats, meta = load_diagnosis_model(model_path)
    module: nn.Module
    if input == "image":
        module = ImageModel(cnn)
    elif input == "window":
        module = WindowModel(cnn, stats)
    else:
        module = RecordingModel(cnn, stats, draws)
    return module.eval(), stats, meta


def _example(input: str) -> torch.Tensor:
    if input == "recording":
        return torch.zeros(300, len(CHANNELS))
    if input == "window":
        return torch.zeros(2, SEQ_LEN, len(CHANNELS))
    return torch.zeros(2, 1, IMAGE_SIZE, IMAGE_SIZE)


def _spec(input: str, stats: ChannelStats, meta: dict[str, Any], draws: int) -> dict[str, Any]:
    shapes = {
        "recording": ["T", len(CHANNELS)],
        "window": ["N", SEQ_LEN, len(CHANNELS)],
        "image": ["N", 1, IMAGE_SIZE, IMAGE_SIZE],
    }
    layouts = {
        "recording": "one raw run: rows are samples (about 120 Hz), columns the channels; "
        f"T >= {MIN_SAMPLES}; no normalisation (built in)",
        "window": f"N raw windows of {SEQ_LEN} samples (12 parts x 108 sorted samples each), "
        "columns the channels; no normalisation (built in); average the output rows of a run",
        "image": "N normalised images: (window - mean) / std, 12 consecutive samples averaged "
        "into one pixel, channel c in rows 3c..3c+2, time left to right",
    }
    return {
        "format": "kcfed-export",
        "version": 1,
        "input": {"name": input, "dtype": "float32", "shape": shapes[input],
                  "layout": layouts[input]},
        "output": {"name": "probabilities", "dtype": "float32",
                   "shape": [1 if input == "recording" else "N", len(STATES)]},
        "channels": list(CHANNELS),
        "states": list(STATES),
        "state_names": [STATE_NAMES[s] for s in STATES],
        "normalisation": {"mean": [float(v) for v in stats.mean],
                          "std": [float(v) for v in stats.std],
                          "built_in": input != "image"},
        "pipeline": {
            "segments": NUM_SEGMENTS,
            "points_per_segment": POINTS_PER_SEGMENT,
            "sequence_length": SEQ_LEN,
            "image_size": IMAGE_SIZE,
            "steps_per_pixel": _BLOCK,
            "min_samples": MIN_SAMPLES,
            "resampling": (
                f"built in, deterministic: {draws} evenly shifted grids, "
                "floor((k + (j + 0.5)/D) * L / 108) within each part; probabilities averaged"
                if input == "recording"
                else "by the runtime: per part, 108 sorted samples (random without replacement "
                "when the part has >= 108 samples), several draws averaged"
            ),
            "draws": draws if input == "recording" else None,
        },
        "model": meta,
    }


@contextlib.contextmanager
def _quiet() -> Any:
    """torch.onnx talks on stdout and warns about deprecations: keep the CLI's output clean."""
    noisy = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo",
                                            "torch.fx", "onnxscript")]
    levels = [lg.level for lg in noisy]
    for lg in noisy:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lvl in zip(noisy, levels, strict=True):
            lg.setLevel(lvl)


def export_model(
    model_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    format: Literal["onnx", "torchscript"] = "onnx",
    input: Literal["recording", "window", "image"] = "recording",
    draws: int = DEFAULT_EXPORT_DRAWS,
) -> tuple[Path, Path]:
    """Export the kept model in ``model_path`` to ``out``; returns ``(model file, spec file)``.

    The spec is ``out`` with the suffix ``.json``. ONNX needs the ``onnx`` and ``onnxscript``
    packages (``pip install 'kcfed[export]'``); TorchScript needs only torch.
    """
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    module, stats, meta = build_runtime_module(model_path, input, draws=draws)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = _example(input)
    if format == "onnx":
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        except ImportError as exc:
            raise DataError(
                f"ONNX export needs the onnx and onnxscript packages ({exc.name} is missing):"
                " pip install 'kcfed[export]'"
            ) from exc
        tmp = out.with_name(f".{out.name}.tmp")
        dim = torch.export.Dim("T" if input == "recording" else "N",
                               min=MIN_SAMPLES if input == "recording" else 1)
        arg = next(iter(_forward_arg_names(module)))
        try:
            with _quiet():
                torch.onnx.export(
                    module, (example,), str(tmp), input_names=[input],
                    output_names=["probabilities"], dynamic_shapes={arg: {0: dim}},
                    dynamo=True, external_data=False, verbose=False,
                )
            blob = tmp.read_bytes()
        finally:
            tmp.unlink(missing_ok=True)
    else:
        with _quiet():
            scripted = torch.jit.trace(module, (example,), check_trace=False)
            buf = io.BytesIO()
            torch.jit.save(scripted, buf)
        blob = buf.getvalue()
    with atomic_open(out, "wb") as f:
        f.write(blob)
    spec = _spec(input, stats, meta, draws)
    spec["file"] = out.name
    spec["file_format"] = format
    spec["sha256"] = hashlib.sha256(blob).hexdigest()
    spec_path = out.with_suffix(".json")
    with atomic_open(spec_path, "w") as f:
        f.write(json.dumps(spec, indent=1, allow_nan=False) + "\n")
    log.info("exported %s (%s, input %s) and %s", out, format, input, spec_path)
    return out, spec_path


def _forward_arg_names(module: nn.Module) -> list[str]:
    import inspect

    return list(inspect.signature(module.forward).parameters)
