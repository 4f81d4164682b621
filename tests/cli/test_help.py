"""CLI as a new user meets it: plain-text help listing every command, --version, "did
you mean", `run --help` listing experiments, `--show-config` explaining each key with its
unit; plots: one name and colour per controller, legends off the data, bar charts."""

from __future__ import annotations

import re

import numpy as np
import pytest

from torchdnn.cli import build_parser, main
from torchdnn.runner import load_all
from torchdnn.runner.base import EXPERIMENTS, experiment

# the experiments present when issue 17 was worked on: each key has a description
DOCUMENTED = ("arm-openloop", "chua-identification", "chua-tracking", "delay-openloop",
              "duffing-identification", "duffing-tracking", "gradient-identification",
              "lorenz-identification", "lorenz-regulation", "lorenz-tracking",
              "ozonation-openloop", "pipeline", "ricalde-sweep", "ricalde-tracking",
              "tracking-compensators",
              # observers.py, ozonation.py, robot.py
              "observer-estimation", "observer-tracking", "ozonation-estimation",
              "robot-pd-observer-rbf", "highgain-observer", "robot-identification",
              "robot-neuro-control",
              # backstepping.py
              "delay-backstepping", "delay-backstepping-sweep", "delay-backstepping-order3",
              # column.py
              "column-openloop", "column-identification", "column-control")


def _commands() -> list[str]:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return list(sub.choices)


def test_top_level_help_is_plain_text_and_lists_every_command(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "``" not in out and "\x1b[" not in out  # no reST markup, no ANSI colour
    cmds = _commands()
    assert {"list", "run", "generate", "train", "eval"} <= set(cmds)
    for cmd in cmds:
        assert re.search(rf"^\s+{re.escape(cmd)}\s+\S", out, re.M), cmd  # with its help
    assert "Exit status" in out and "130" in out


def test_version(capsys):
    from torchdnn import __version__

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"torchdnn {__version__}"


@pytest.mark.parametrize("flag", ["--version", "--help"])
def test_version_and_help_do_not_import_torch(flag):
    """``--version`` / ``--help`` answer without importing torch (it takes seconds on a
    busy machine): checked on the modules loaded, not on a wall time."""
    import subprocess
    import sys

    code = ("import sys; from torchdnn.cli import main\n"
            f"try:\n    main([{flag!r}])\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip().splitlines()[-1] == "NO-TORCH"


def test_did_you_mean_for_a_mistyped_experiment(capsys):
    assert main(["run", "lorenz-identifcation"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'lorenz-identification'" in err


def test_run_help_lists_the_experiments(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    for name in load_all():
        assert re.search(rf"^\s+{re.escape(name)}\s+", out, re.M), name
    assert "--force" in out and "--fail-on-divergence" in out


def test_show_config_explains_each_key_with_its_unit(capsys):
    assert main(["run", "lorenz-identification", "--show-config"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    exp = EXPERIMENTS["lorenz-identification"]
    body = lines[2:]
    assert len(body) == len(exp.defaults)  # one line per key
    for key, line in zip(exp.defaults, body, strict=True):
        assert line.startswith(f"{key} = ")
        comment = line.split("#", 1)[1]
        assert re.search(r"\([^()]+\)\s*$", comment), line  # ends with "(unit)"
    assert any("integration step (s)" in line for line in body)


@pytest.mark.parametrize("name", DOCUMENTED)
def test_every_key_of_the_experiments_has_a_description(name):
    exp = load_all()[name]
    missing = [k for k in exp.defaults if exp.describe(k) == "(no description)"]
    assert not missing, (f"{name}: no key_help for {missing}: add a one-line "
                         "'text (unit)' entry to the key_help of its @experiment")
    for key in exp.defaults:
        assert re.search(r"\([^()]+\)$", exp.describe(key)), (name, key)  # a unit last


def test_missing_key_help_does_not_crash():
    @experiment("_toy-nohelp", help="toy", defaults={"zzz": 1.0, "dt": 0.1})
    def _toy(cfg, ctx):
        raise AssertionError("not run")

    try:
        from torchdnn.runner.base import format_config

        text = format_config(EXPERIMENTS["_toy-nohelp"])
        assert "zzz = 1.0" in text and "(no description)" in text
        assert "integration step (s)" in text  # shared description of a common key
    finally:
        EXPERIMENTS.pop("_toy-nohelp")


def test_every_registered_experiment_shows_its_config(capsys):
    for name in load_all():
        assert main(["run", name, "--show-config"]) == 0
        assert len(capsys.readouterr().out.strip().splitlines()) == \
            2 + len(EXPERIMENTS[name].defaults)


# ----------------------------------------------------------------------------- plots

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


def test_set_reads_exponent_floats_without_a_dot():
    """YAML 1.1 reads ``1e-5`` as a string; a float key takes it as the number."""
    from torchdnn.runner.base import get_experiment, parse_overrides

    exp = get_experiment("lorenz-identification")
    assert parse_overrides(exp, ["dt=1e-3"])["dt"] == 1e-3
    with pytest.raises(ValueError, match="expected float"):
        parse_overrides(exp, ["dt=abc"])
