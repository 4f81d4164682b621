"""CLI as a new user meets it: plain-text help listing every command, --version, "did
you mean", `run --help` listing experiments, `--show-config` explaining each key with its
unit."""

from __future__ import annotations

import re

import pytest

from torchdnn.cli import build_parser, main
from torchdnn.runner import load_all
from torchdnn.runner.base import EXPERIMENTS, experiment

# the experiments present when the descriptions were written: each key has a description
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


def test_set_reads_exponent_floats_without_a_dot():
    """YAML 1.1 reads ``1e-5`` as a string; a float key takes it as the number."""
    from torchdnn.runner.base import get_experiment, parse_overrides

    exp = get_experiment("lorenz-identification")
    assert parse_overrides(exp, ["dt=1e-3"])["dt"] == 1e-3
    with pytest.raises(ValueError, match="expected float"):
        parse_overrides(exp, ["dt=abc"])
