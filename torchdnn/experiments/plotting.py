"""Figures shared by the experiments (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def _np(a):
    import torch

    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def compare_states(t, curves: Mapping[str, object], *, names: Sequence[str] | None = None,
                   title: str = "", styles: Sequence[str] = ("-", "--", ":", "-.")):
    """One subplot per state component; each entry of ``curves`` (T, n) is a line
    (e.g. ``{"plant": x, "identifier": x_hat}``, like the book's figures)."""
    import matplotlib.pyplot as plt

    t = _np(t)
    arrays = {k: _np(v).reshape(len(t), -1) for k, v in curves.items()}
    n = next(iter(arrays.values())).shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        for (label, a), style in zip(arrays.items(), list(styles) * 4, strict=False):
            ax.plot(t, a[:, i], style, lw=1.0, label=label)
        ax.set_ylabel(names[i] if names else f"x{i + 1}")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_signals(t, signals: Mapping[str, object], *, title: str = "", ylabel: str = "",
                 logy: bool = False):
    """All columns of every signal on one axis (inputs, errors, weights)."""
    import matplotlib.pyplot as plt

    t = _np(t)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for label, v in signals.items():
        a = _np(v).reshape(len(t), -1)
        for j in range(a.shape[1]):
            ax.plot(t, a[:, j], lw=0.9, label=f"{label}[{j}]" if a.shape[1] > 1 else label)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if sum(_np(v).reshape(len(t), -1).shape[1] for v in signals.values()) <= 12:
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def phase_portrait(curves: Mapping[str, object], *, title: str = "", labels=("x1", "x2")):
    """2-D phase portraits of (T, >=2) trajectories, first two columns."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for label, v in curves.items():
        a = _np(v)
        ax.plot(a[:, 0], a[:, 1], lw=0.8, label=label)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig
