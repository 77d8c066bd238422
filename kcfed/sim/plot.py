"""Pictures of simulated runs: the 12 channels of one run per state, and the CNN images."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kcfed.sim.params import SAMPLE_RATE_HZ
from kcfed.sim.tasks import STATES

__all__ = ["plot_states"]

#: per channel set: the channel names and the units of its two halves
_CHANNELS: dict[str, tuple[tuple[str, ...], tuple[str, str]]] = {
    "joint": (("q1", "q2", "q3", "q4", "q5", "q6", "tau1", "tau2", "tau3", "tau4", "tau5",
               "tau6"), ("rad", "N·m")),
    "task": (("x", "y", "z", "rx", "ry", "rz", "fx", "fy", "fz", "mx", "my", "mz"),
             ("m, rad", "N, N·m")),
}
_COLOURS = {"normal": "tab:green", "tilt": "tab:orange", "repeated": "tab:red",
            "missing": "tab:blue"}


def _images(runs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One 36 × 36 image per state, normalised with the stats of the runs shown."""
    from kcfed.data import STD_FLOOR, ChannelStats, images_from_data

    allx = np.concatenate(list(runs.values())).astype(np.float64)
    mean, std = allx.mean(0), allx.std(0)
    std = np.maximum(std, STD_FLOOR * np.maximum(1.0, np.abs(mean)))
    stats = ChannelStats(mean=mean.astype(np.float32), std=std.astype(np.float32))
    rng = np.random.default_rng(0)
    return {s: images_from_data(d, stats, draws=1, rng=rng)[0, 0] for s, d in runs.items()}


def plot_states(runs: dict[str, np.ndarray], out: str | os.PathLike[str], *,
                title: str = "", channels: str = "joint") -> Path:
    """Draw each state's run (``{state: (T, 12)}`` of the channel set ``channels``): 12 channel
    plots and its 36 × 36 image.

    Writes a PNG to ``out`` and returns its path. matplotlib's Agg backend; no display needed.
    """
    from kcfed._plot import pyplot

    plt = pyplot()
    states = [s for s in STATES if s in runs]
    images = _images({s: runs[s] for s in states})
    fig = plt.figure(figsize=(16, 11), layout="constrained")
    grid = fig.add_gridspec(4, 5)
    names, units = _CHANNELS[channels]
    for c, name in enumerate(names):
        ax = fig.add_subplot(grid[c % 4, c // 4])
        for s in states:
            d = runs[s]
            t = np.arange(d.shape[0]) / SAMPLE_RATE_HZ
            ax.plot(t, d[:, c], lw=0.8, color=_COLOURS[s], label=s)
        ax.set_title(f"{name} ({units[c // 6]})", fontsize=9)
        ax.tick_params(labelsize=7)
        if c == 0:
            ax.legend(fontsize=7)
    img_grid = grid[:, 3:].subgridspec(2, 2)
    for i, s in enumerate(states):
        ax = fig.add_subplot(img_grid[i // 2, i % 2])
        ax.imshow(images[s], cmap="viridis", vmin=-3, vmax=3)
        ax.set_title(f"{s}: 36×36 image", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks(np.arange(1, 36, 3), labels=names, fontsize=6)
    fig.suptitle(title)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
