"""Progress bars only on a terminal: piped or redirected, a run prints one line per stage
and one per training epoch, no carriage-return redraws."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchdnn.sim import progress

ROOT = Path(__file__).resolve().parents[1]


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


@pytest.mark.parametrize("tty", [True, False])
def test_bars_are_drawn_only_on_a_terminal(tty, monkeypatch):
    monkeypatch.setattr(sys, "stderr", _Stream(tty))
    assert progress.on_terminal() is tty
    assert progress.step_bar(10, True).disable is (not tty)
    assert progress.SimTimeProgress(0.0, 1.0, True).bar.disable is (not tty)
    assert progress.step_bar(10, False).disable  # a bar that was not asked for stays off


def test_a_closed_stderr_is_not_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stderr", None)
    assert progress.on_terminal() is False


def test_epoch_lines_take_the_progress_bar_slot_off_a_terminal(monkeypatch):
    from torchdnn.training.epoch_lines import EpochLines
    from torchdnn.training.module import epoch_progress_bar

    monkeypatch.setattr(sys, "stderr", _Stream(False))
    assert isinstance(epoch_progress_bar(), EpochLines)
    monkeypatch.setattr(sys, "stderr", _Stream(True))
    assert not isinstance(epoch_progress_bar(), EpochLines)


def test_a_piped_run_prints_lines_not_redraws(tmp_path):
    """A short run of the pipeline (training, adaptation and tracking stages) with its
    output piped: bounded size, no carriage returns, one line per training epoch."""
    cmd = [sys.executable, "-m", "torchdnn.cli", "run", "gradient-identification",
           "--out", str(tmp_path / "run"), "--set", "n_trajectories=12", "--set", "k=16",
           "--set", "max_epochs=3", "--set", "mlp_epochs=2", "--set", "adapt_t_end=4",
           "--set", "track_t_end=6", "--set", "progress_bar=true"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-2000:]
    assert "\r" not in out
    assert len(out.encode()) < 6_000, len(out.encode())  # lines: ~3 kB; with bars: ~14 kB
    epochs = [line for line in out.splitlines() if line.startswith("epoch ")]
    assert [line.split(":")[0] for line in epochs[:3]] == ["epoch 1/3", "epoch 2/3", "epoch 3/3"]
    assert all("val/loss" in line for line in epochs[:3]), epochs
