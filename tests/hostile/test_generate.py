"""Hostile conditions for `torchdnn generate`: SIGTERM (nothing that loads is written, no
hidden leftover blocks a rerun), a staging folder left by a killed process, and a recipe
too large for memory (refused before allocating)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml

from tests.hostile.signals import signal_when
from torchdnn.cli import main
from torchdnn.data.generate import load_dataset

TINY = {"name": "tiny", "plant": "van-der-pol", "params": {"mu": 0.5, "a": 0.0},
        "x0": {"low": [-1.0, -1.0], "high": [1.0, 1.0]}, "horizon": 2.0, "dt": 0.01,
        "sample_period": 0.05, "n_trajectories": 8,
        "excitation": [{"kind": "sines", "amplitude": 0.5, "n_sines": 2,
                        "freq": [0.1, 0.5]}],
        "split": {"train": 0.5, "val": 0.25, "test": 0.25}, "seed": 0}


def _recipe(tmp_path, **kw):
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump(TINY | kw))
    return path


@pytest.mark.slow
def test_sigterm_during_generate_leaves_nothing_and_a_rerun_works(tmp_path):
    """SIGTERM while simulating a long recipe: exit 143, no hidden .partial-* folder
    (it used to stay, and the rerun said "folder is not empty" over an empty-looking
    folder), and the rerun into the same --out succeeds."""
    out = tmp_path / "ds"
    long = _recipe(tmp_path, horizon=4000.0, n_trajectories=4)
    proc = signal_when(["generate", str(long), "--out", str(out), "--quiet"],
                       lambda: out.is_dir() and any(out.glob(".partial-*")), delay=1.0)
    assert proc.returncode == 143, proc.stderr[-3000:]
    assert "interrupted" in proc.stderr
    assert not out.exists() or not list(out.iterdir())
    assert main(["generate", str(_recipe(tmp_path)), "--out", str(out), "--quiet"]) == 0
    assert load_dataset(out).manifest["splits"]["train"] == 4


def test_staging_folder_of_a_killed_process_does_not_block_a_rerun(tmp_path, capsys):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    out = tmp_path / "ds"
    (out / f".partial-{int(dead.stdout)}-abc123").mkdir(parents=True)
    (out / f".partial-{int(dead.stdout)}-abc123" / "train.x.npy").write_bytes(b"x" * 100)
    assert main(["generate", str(_recipe(tmp_path)), "--out", str(out), "--quiet"]) == 0
    assert not list(out.glob(".partial-*"))


def test_non_empty_message_names_hidden_entries(tmp_path, capsys):
    out = tmp_path / "ds"
    (out / ".hidden").mkdir(parents=True)
    assert main(["generate", str(_recipe(tmp_path)), "--out", str(out), "--quiet"]) == 2
    assert "folder is not empty (holds .hidden)" in capsys.readouterr().err


def test_a_hundred_million_trajectories_are_refused_before_allocating(tmp_path, capsys,
                                                                     monkeypatch):
    monkeypatch.setenv("TORCHDNN_MEMORY_LIMIT", "2G")
    out = tmp_path / "ds"
    assert main(["generate", str(_recipe(tmp_path, n_trajectories=100_000_000)), "--out",
                 str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "n_trajectories: needs about" in err and "refused before allocating" in err, err
    assert not out.exists()


def test_a_dataset_larger_than_the_free_disk_is_refused(tmp_path, capsys, monkeypatch):
    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=10_000))
    assert main(["generate", str(_recipe(tmp_path)), "--out", str(tmp_path / "ds"),
                 "--quiet"]) == 2
    assert "of disk for 8 trajectories" in capsys.readouterr().err


def test_generated_manifest_unchanged_by_the_checks(tmp_path):
    assert main(["generate", str(_recipe(tmp_path)), "--out", str(tmp_path / "ds"),
                 "--quiet"]) == 0
    man = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert man["splits"] == {"train": 4, "val": 2, "test": 2}
