"""The tutorials of the documentation (docs/tutorials/*.py) run as a user runs them,
``python docs/tutorials/NAME.py OUT``: each checks its own claim (an ``assert`` at the
end) and writes its figures into ``OUT``. Horizons and budgets are small, a few seconds
each on a quiet machine."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "docs" / "tutorials"

#: script -> the figures it writes
FIGURES = {
    "chaotic_identification.py": ("states.png", "error.png"),
    "pretrain_adapt.py": ("adaptation.png",),
    "unmeasured_state.py": ("estimate.png", "error.png"),
    "csv_to_controller.py": ("fit.png", "tracking.png"),
    "own_training_loop.py": ("loss.png", "prediction.png"),
}


def test_every_tutorial_script_is_run_here():
    assert set(FIGURES) == {p.name for p in TUTORIALS.glob("*.py")}


@pytest.mark.parametrize("script", sorted(FIGURES))
def test_tutorial_runs_and_writes_its_figures(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [script, str(tmp_path / "out")])
    runpy.run_path(str(TUTORIALS / script), run_name="__main__")  # its asserts must hold
    for name in FIGURES[script]:
        png = tmp_path / "out" / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
