"""The scripts of examples/ run, do what they say, and use only public names."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import torchdnn

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPTS = sorted(p.name for p in EXAMPLES.glob("*.py"))


def _run(name: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(EXAMPLES.parent), OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True,
                         text=True, timeout=300, env=env, cwd=EXAMPLES.parent)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


def test_there_are_the_three_examples():
    assert SCRIPTS == ["export_and_run.py", "online_law_own_plant.py", "train_odeint.py"]


@pytest.mark.parametrize("name", SCRIPTS)
def test_examples_use_only_public_names(name):
    tree = ast.parse((EXAMPLES / name).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            assert not node.module.startswith("torchdnn"), f"{name}: from {node.module}"
        if isinstance(node, ast.Import):
            for alias in node.names:
                assert alias.name == "torchdnn" or not alias.name.startswith("torchdnn"), \
                    alias.name
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id == "torchdnn":
            assert node.attr in torchdnn.__all__, f"{name}: torchdnn.{node.attr}"


def test_train_odeint_lowers_the_loss():
    out = _run("train_odeint.py")
    before, after = map(float, re.search(r"MSE: ([\d.]+) before, ([\d.]+) after", out).groups())
    assert after < 0.6 * before, out


def test_online_law_learns():
    out = _run("online_law_own_plant.py")
    first, last = map(float, re.search(r"first 2 s ([\d.]+), last 2 s ([\d.]+)", out).groups())
    assert last < 0.5 * first, out


def test_export_and_run_without_torchdnn():
    out = _run("export_and_run.py")
    diff = float(re.search(r"to the module ([\d.e+-]+)", out).group(1))
    assert diff <= 1e-12, out
