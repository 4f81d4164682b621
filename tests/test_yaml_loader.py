"""``1e-2`` is a number in every YAML place: recipes, train configs, ``--set`` (nested
values too) and ``--grid`` (PyYAML's YAML 1.1 reads it as a string)."""

from __future__ import annotations

from pathlib import Path

import yaml

from torchdnn.data.recipe import load_recipe
from torchdnn.runner.base import get_experiment, parse_overrides
from torchdnn.runner.sweep import parse_grid
from torchdnn.training.settings import load_config
from torchdnn.yaml_loader import safe_load


def test_safe_load_reads_exponents_without_a_dot():
    assert yaml.safe_load("a: 1e-2")["a"] == "1e-2"  # the PyYAML behaviour we correct
    got = safe_load("a: 1e-2\nb: [5E3, -3e+4, +2e0, 1.5e-3, 12, x1e2, '1e3']\nc: 1_000")
    assert got == {"a": 0.01, "b": [5000.0, -30000.0, 2.0, 1.5e-3, 12, "x1e2", "1e3"],
                   "c": 1000}
    assert all(isinstance(v, float) for v in got["b"][:4])


def test_set_nested_values_and_grid():
    exp = get_experiment("lorenz-identification")
    cfg = parse_overrides(exp, ["x_hat0=[1e-1, 2e0, 0]", "dt=5e-4"])
    assert cfg["x_hat0"] == [0.1, 2.0, 0.0] and cfg["dt"] == 5e-4
    assert parse_grid(exp, ["dt=1e-3,2e-3"]) == {"dt": [1e-3, 2e-3]}


def test_recipe_and_train_config(tmp_path):
    src = (Path(__file__).resolve().parents[1] / "datasets" / "van_der_pol.yaml").read_text()
    recipe = tmp_path / "r.yaml"
    recipe.write_text(src.replace("dt: 0.01", "dt: 1e-2").replace("noise_std: 0.01",
                                                                  "noise_std: 1e-2"))
    rec = load_recipe(recipe)
    assert rec["dt"] == 0.01 and rec["noise_std"] == [0.01, 0.01]  # per state
    cfg_file = tmp_path / "train.yaml"
    cfg_file.write_text("train: {lr: 5e-3, weight_decay: 1e-6}\n")
    cfg = load_config(cfg_file)
    assert cfg["train"]["lr"] == 5e-3 and cfg["train"]["weight_decay"] == 1e-6
