"""Figures shared by the experiments and the training reports (matplotlib, Agg backend).

Conventions: every controller has one display name and one colour in every figure
(:data:`CONTROLLERS`, looked up by :func:`controller_style` from the curve's key, e.g.
``"pid"`` or ``"neuro"``); legends sit outside the axes, right of the data; bar charts of
metrics (:func:`metric_bars`) start at zero on a linear axis unless the values spread
over more than :data:`LOG_SPREAD` (then a log axis), and carry their values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

#: key -> (display name, colour); the same in every figure of every experiment
CONTROLLERS: dict[str, tuple[str, str]] = {
    "reference": ("reference", "black"),
    "neuro": ("neuro-controller", "tab:blue"),
    "pid": ("PID", "tab:red"),
    "lqr": ("LQR", "tab:green"),
    "none": ("no compensator", "tab:gray"),
    "exact": ("exact compensation", "tab:purple"),
    "sliding": ("sliding mode", "tab:orange"),
    "sliding-bl": ("sliding mode, boundary layer", "tab:brown"),
    "derivative": ("derivative estimate", "tab:olive"),
    "local-optimal": ("local optimal", "tab:cyan"),
    "local-optimal-constrained": ("local optimal, |u| bounded", "tab:pink"),
    "pd": ("PD", "firebrick"),
    "pd-rbf": ("PD + RBF", "royalblue"),
    "pd-rbf-hgo": ("PD + RBF + high-gain observer", "mediumseagreen"),
    "computed-torque": ("computed torque (model-based)", "dimgray"),
}
#: controllers drawn dashed in line plots: they lie on top of another one's curve (the
#: observer-based PD + RBF on the measured-velocity one)
DASHED = frozenset({"pd-rbf-hgo"})
_BY_NAME = {v[0].lower(): k for k, v in CONTROLLERS.items()}

# colours of names not in CONTROLLERS (bar charts): none of the controllers' colours
_OTHER_COLOURS = ("navy", "gold", "teal", "salmon", "darkkhaki", "orchid", "sienna")

#: max/min ratio of positive bar values beyond which :func:`metric_bars` uses a log axis
LOG_SPREAD = 1e3


def controller_style(key: str) -> dict[str, str | None]:
    """``{"label", "color"}`` of a controller key or display name; unknown keys keep their
    own name and get no fixed colour (``color`` None: matplotlib's cycle)."""
    k = _controller_key(key)
    if k is None:
        return {"label": str(key), "color": None}
    label, color = CONTROLLERS[k]
    return {"label": label, "color": color}


def _controller_key(key: str) -> str | None:
    """The :data:`CONTROLLERS` key of a key (``_`` and ``-`` alike: ``pd_rbf_hgo``) or of a
    display name; None when unknown."""
    k = str(key).replace("_", "-")
    return k if k in CONTROLLERS else _BY_NAME.get(str(key).lower())


def legend_outside(ax, **kw):
    """The legend of ``ax`` right of the axes, off the data."""
    kw.setdefault("fontsize", 8)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)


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
            ax.plot(t, a[:, i], style, lw=1.0, **controller_style(label))
        ax.set_ylabel(names[i] if names else f"x{i + 1}")
        ax.grid(alpha=0.3)
    legend_outside(axes[0, 0])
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
        style = controller_style(label)
        ls = "--" if _controller_key(label) in DASHED else "-"
        for j in range(a.shape[1]):
            ax.plot(t, a[:, j], ls, lw=0.9, color=style["color"] if a.shape[1] == 1 else None,
                    label=f"{style['label']}[{j}]" if a.shape[1] > 1 else style["label"])
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if sum(_np(v).reshape(len(t), -1).shape[1] for v in signals.values()) <= 12:
        legend_outside(ax, fontsize=7)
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
        ax.plot(a[:, 0], a[:, 1], lw=0.8, **controller_style(label))  # type: ignore[arg-type]  # label, color
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.grid(alpha=0.3)
    legend_outside(ax)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def metric_bars(values: Mapping[str, float], *, ylabel: str, title: str = "", ax=None,
                fmt: str = "{:.3g}"):
    """Bar chart of one metric per name (controllers coloured by :func:`controller_style`).

    Linear axis from zero, unless all values are positive and ``max / min > LOG_SPREAD``
    (a log axis). Each bar is labelled with its value; ``ylabel`` should carry the unit.
    Draws on ``ax`` when given (its figure's layout is then left to the caller). Returns
    the figure."""
    import matplotlib.pyplot as plt

    names = list(values)
    vals = np.array([float(values[k]) for k in names])
    own = ax is None  # a given ax's figure is laid out by its maker, once (not per panel)
    if own:
        fig, ax = plt.subplots(figsize=(max(3.5, 0.7 * len(names) + 1.5), 3.4))
    else:
        fig = ax.figure
    finite = vals[np.isfinite(vals)]
    log = bool(finite.size and (finite > 0).all() and finite.max() / finite.min() > LOG_SPREAD)
    colors = [controller_style(k)["color"] or _OTHER_COLOURS[i % len(_OTHER_COLOURS)]
              for i, k in enumerate(names)]
    bars = ax.bar(range(len(names)), np.where(np.isfinite(vals), vals, 0.0), color=colors)
    ax.set_xticks(range(len(names)), [controller_style(k)["label"] for k in names],
                  rotation=30, ha="right", fontsize=8)
    if log:
        ax.set_yscale("log")
    elif not finite.size or finite.min() >= 0:
        ax.set_ylim(0.0, (float(finite.max()) if finite.size else 0.0) * 1.3 or 1.0)
    ax.bar_label(bars, labels=[fmt.format(v) for v in vals], fontsize=7, padding=1,
                 rotation=90 if len(names) > 5 else 0)
    if log:  # room for the rotated labels above the tallest bar
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi * 10)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis="y")
    if title:
        ax.set_title(title, fontsize=9)
    if own:
        fig.tight_layout()
    return fig
