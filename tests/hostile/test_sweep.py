"""Hostile input to `torchdnn sweep` and `run --set`: keys the user never set must not
warn, a grid over a key no variant reads must, and YAML values are bounded (alias bombs
refused quickly with a short message)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from torchdnn import yaml_loader
from torchdnn.cli import main
from torchdnn.runner.base import EXPERIMENTS, ExperimentResult, experiment

BOMB = ("[&a [1,1,1,1,1,1,1,1,1], &b [*a,*a,*a,*a,*a,*a,*a,*a,*a], "
        "&c [*b,*b,*b,*b,*b,*b,*b,*b,*b], &d [*c,*c,*c,*c,*c,*c,*c,*c,*c], "
        "&e [*d,*d,*d,*d,*d,*d,*d,*d,*d], &f [*e,*e,*e,*e,*e,*e,*e,*e,*e], "
        "&g [*f,*f,*f,*f,*f,*f,*f,*f,*f], &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]]")


@pytest.fixture
def toy():
    """An experiment that reads ``gain`` and ``values`` only: ``unused`` and ``label``
    are never read."""

    @experiment("_toy-hostile-sweep", help="toy", defaults={
        "gain": 1.0, "unused": 0, "label": "a", "values": [1.0]})
    def _toy(cfg, ctx):
        return ExperimentResult({"t": np.zeros(1)}, {"y": cfg["gain"] * sum(cfg["values"])})

    yield "_toy-hostile-sweep"
    EXPERIMENTS.pop("_toy-hostile-sweep", None)


def test_sweep_does_not_warn_about_keys_never_set(toy, tmp_path, capsys):
    assert main(["sweep", toy, "--grid", "gain=1,2", "--out", str(tmp_path / "sw"),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "had no effect" not in err and "no variant read" not in err, err


def test_sweep_still_warns_about_a_set_key_never_read(toy, tmp_path, capsys):
    assert main(["sweep", toy, "--grid", "gain=1,2", "--set", "unused=3", "--out",
                 str(tmp_path / "sw"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("--set unused had no effect") == 2, err  # once per variant run
    assert "label" not in err


def test_grid_over_a_key_no_variant_reads_warns_once(toy, tmp_path, capsys):
    assert main(["sweep", toy, "--grid", "unused=1,2,3", "--out", str(tmp_path / "sw"),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("--grid unused: no variant read this key") == 1, err
    assert "--set unused had no effect" not in err


def test_alias_bomb_in_a_set_value_is_refused_fast_and_short(toy, tmp_path, capsys):
    start = time.perf_counter()
    assert main(["run", toy, "--set", f"values={BOMB}", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 2
    assert time.perf_counter() - start < 5  # was 100 s and 2.1 GB of message
    err = capsys.readouterr().err
    assert "expands to more than 100000 nodes through aliases" in err
    assert len(err) < 600, len(err)


def test_alias_bomb_in_a_grid_value_is_refused(toy, tmp_path, capsys):
    assert main(["sweep", toy, "--grid", f"values=[{BOMB}]", "--out", str(tmp_path / "s"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "through aliases" in err and len(err) < 600


def test_alias_bomb_in_a_train_set_value_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dataset: {dir: nowhere}\nmodel: {kind: dnn}\n")
    assert main(["train", str(cfg), "--set", f"train.lr={BOMB}", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "through aliases" in err and len(err) < 600, err


def test_alias_bomb_in_a_config_file_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"dataset: {{dir: nowhere}}\nmodel: {{kind: dnn}}\nx: {BOMB}\n")
    assert main(["train", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "through aliases" in err and len(err) < 600, err


def test_long_wrong_typed_value_is_shown_as_a_short_excerpt(toy, tmp_path, capsys):
    big = "[" + ",".join(["x"] * 5000) + "]"
    assert main(["run", toy, "--set", f"gain={big}", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "expected float" in err and "characters)" in err and len(err) < 1000, len(err)


def test_ordinary_aliases_still_load():
    assert yaml_loader.safe_load("{a: &x [1, 2], b: *x}") == {"a": [1, 2], "b": [1, 2]}


def test_self_referring_alias_is_refused():
    with pytest.raises(yaml_loader.YAMLError):
        yaml_loader.safe_load("&a [1, *a]")
