"""Plots: one name and colour per controller, human labels, legends off the data, bar
charts."""

from __future__ import annotations

import numpy as np
import pytest


def test_controller_style_is_the_same_everywhere():
    from torchdnn.plotting import controller_style

    a, b = controller_style("pid"), controller_style("pid")
    assert a == b and a["label"] == "PID"
    names = ["neuro", "pid", "lqr", "none", "exact", "sliding", "sliding-bl", "derivative",
             "local-optimal", "local-optimal-constrained", "pd", "pd-rbf", "pd-rbf-hgo",
             "computed-torque"]
    colours = [controller_style(n)["color"] for n in names]
    assert len(set(colours)) == len(colours)  # one colour per controller
    assert controller_style("something-new")["label"] == "something-new"


def test_robot_figures_use_human_labels_and_keep_every_curve_visible():
    """The robot experiments' keys (``pd_rbf_hgo``, ``local_optimal``) become display
    names, one colour each; the observer-based PD + RBF, which lies on the measured one,
    is dashed so that both stay visible."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.plotting import plot_signals
    from torchdnn.studies.robot import NEURO_VARIANTS, PD_VARIANTS

    t = np.linspace(0.0, 1.0, 5)
    for keys in (PD_VARIANTS, NEURO_VARIANTS):
        fig = plot_signals(t, {k: np.sin(t) for k in keys})
        ax = fig.axes[0]
        texts = [tx.get_text() for tx in ax.get_legend().get_texts()]
        assert not any("_" in tx for tx in texts), texts
        assert len({ln.get_color() for ln in ax.get_lines()}) == len(keys)
        plt.close(fig)
    fig = plot_signals(t, {k: np.sin(t) for k in PD_VARIANTS})
    styles = {tx.get_text(): ln.get_linestyle()
              for tx, ln in zip(fig.axes[0].get_legend().get_texts(), fig.axes[0].get_lines(),
                                strict=True)}
    assert styles["PD + RBF"] == "-" and styles["PD + RBF + high-gain observer"] == "--"
    plt.close(fig)


def test_legend_is_outside_the_axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.plotting import compare_states, phase_portrait, plot_signals

    t = np.linspace(0, 1, 50)
    x = np.stack([np.sin(t), np.cos(t)], -1)
    figs = [compare_states(t, {"plant": x, "identifier": x + 0.1}),
            plot_signals(t, {"u": x}, ylabel="u [-]"),
            phase_portrait({"plant": x, "identifier": x * 0.9})]
    for fig in figs:
        fig.canvas.draw()
        legends = [ax.get_legend() for ax in fig.axes if ax.get_legend()] + list(fig.legends)
        assert legends, "no legend"
        for leg in legends:
            lb = leg.get_window_extent()
            for ax in fig.axes:
                ab = ax.get_window_extent()
                overlap = (min(lb.x1, ab.x1) - max(lb.x0, ab.x0) > 1
                           and min(lb.y1, ab.y1) - max(lb.y0, ab.y0) > 1)
                assert not overlap, "legend over the data"
        plt.close(fig)


@pytest.mark.parametrize(("values", "log"), [({"a": 1.0, "b": 3.0, "c": 0.5}, False),
                                             ({"a": 1e-4, "b": 2.0, "c": 50.0}, True)])
def test_metric_bars_linear_from_zero_unless_spread_needs_log(values, log):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.plotting import metric_bars

    fig = metric_bars(values, ylabel="RMS error [state units]", title="t")
    ax = fig.axes[0]
    assert ax.get_yscale() == ("log" if log else "linear")
    if not log:
        assert ax.get_ylim()[0] == 0.0
    assert ax.get_ylabel() == "RMS error [state units]"
    assert [t.get_text() for t in ax.get_xticklabels()] == list(values)  # unknown: own name
    # each bar is labelled with its value
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == len(values)
    plt.close(fig)
