"""Figures like the paper's: mean absolute joint goal error over time per experiment, and the
strip of observed and predicted camera images along a trajectory."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path: str | Path) -> Path:
    """Lay ``fig`` out tightly, write it to ``path`` (the format from the suffix), close it.

    Args:
        fig: a matplotlib Figure.
        path: the file.

    Returns:
        ``path`` as a Path.
    """
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def mean_abs_goal_error(logs: Mapping, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t (T,), mean over arms and joints of |q - q_goal| (T,)) from batched logs."""
    q = np.asarray(logs["q"])  # (arms, T, 7)
    seg = np.asarray(logs["goal"])  # (arms, T)
    err = np.abs(q - goals[seg]).mean(axis=(0, 2))
    return np.asarray(logs["t"])[0], err


def goal_error_figure(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    title: str,
    path: str | Path,
    windows: np.ndarray | None = None,
) -> Path:
    """One line per controller; shaded push windows (the paper's red rectangles)."""
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=120)
    if windows is not None:
        for a, b in np.asarray(windows):
            ax.axvspan(a, b, color="red", alpha=0.12, lw=0)
    for name, (t, e) in curves.items():
        ax.plot(t, e, lw=1.0, label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean |q - q_goal| [rad]")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    return save_figure(fig, path)


def image_strip_figure(
    t: np.ndarray, observed: np.ndarray, predicted: np.ndarray, title: str, path: str | Path
) -> Path:
    """Top row: camera images x_v at times ``t``; bottom row: the belief's prediction g_v(z)."""
    n = len(t)
    fig, axes = plt.subplots(2, n, figsize=(1.3 * n, 3.0), dpi=120, squeeze=False)
    for j in range(n):
        for i, (img, name) in enumerate(((observed[j], "camera"), (predicted[j], "g_v(z)"))):
            ax = axes[i, j]
            ax.imshow(np.asarray(img), cmap="gray", vmin=0.0, vmax=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(name, fontsize=8)
        axes[0, j].set_title(f"{t[j]:.1f} s", fontsize=8)
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
