"""The pipeline's MLP baseline trained in a background process: the same numbers as
trained in the main process, and a failing child reported by name, with no orphan."""

import json

import pytest

from torchdnn.runner import run_experiment

SMALL = {"n_trajectories": 8, "horizon": 3.0, "max_epochs": 2, "mlp_epochs": 3, "k": 8,
         "batch_size": 4, "mlp_batch_size": 4, "baselines": ["linear", "mlp"],
         "tracking": False, "adapt_t_end": 2.0}


def test_background_mlp_gives_the_sequential_metrics(tmp_path, monkeypatch, capsys, one_thread):
    import torchdnn.studies.pipeline.experiments as pl

    monkeypatch.setattr(pl, "background_pays", lambda cfg, ds: True)  # even at this budget
    seq, _ = run_experiment("pipeline", out=tmp_path / "seq", progress=False,
                            overrides=SMALL | {"parallel_baselines": False})
    assert "background process" not in capsys.readouterr().out
    par, out = run_experiment("pipeline", out=tmp_path / "par", progress=False,
                              overrides=SMALL)
    said = capsys.readouterr().out
    assert "the MLP baseline trains meanwhile in a background process" in said, said
    assert "MLP baseline trained in the background" in said
    assert par.status == seq.status == "ok"
    assert par.metrics == seq.metrics  # bit for bit: the child seeds its own training
    assert par.metrics["mlp_fit_mean"] == json.loads(
        (out / "eval_report.json").read_text())["models"]["mlp"]["fit_mean"]
    assert json.loads((out / "mlp" / "model.json").read_text())["status"] == "ok"


def test_background_pays_for_the_pipeline_not_for_a_few_epochs(monkeypatch):
    """The main job's MLP (495 steps, ~20 s) outweighs a child's start; the 6 epochs of
    gradient-identification (~2 s) do not; nor does a machine without a free core."""
    import numpy as np

    import torchdnn.training.background as bg
    from torchdnn.studies.pipeline.experiments import DEFAULTS, GRADIENT_DEFAULTS, background_pays

    def split(n):  # the default recipe: 10 s sampled every 0.05 s, 75 % for training
        return {"train": {"y": np.zeros((n, 201, 2))}}

    monkeypatch.setattr(bg, "usable_cores", lambda: 2)
    monkeypatch.setattr("torch.get_num_threads", lambda: 1)
    assert background_pays(DEFAULTS, split(36))
    assert not background_pays(GRADIENT_DEFAULTS, split(18))
    monkeypatch.setattr(bg, "usable_cores", lambda: 1)
    assert not background_pays(DEFAULTS, split(36))


def test_failing_background_training_names_the_model(tmp_path, one_thread):
    from torchdnn.training.background import BackgroundTraining, BaselineFailed
    from torchdnn.training.settings import mlp_config

    cfg = mlp_config({"dataset": {"recipe": None, "dir": str(tmp_path / "no-such-dataset")},
                      "name": "dnn", "out": str(tmp_path)})
    job = BackgroundTraining(cfg, tmp_path, "MLP baseline")
    with pytest.raises(BaselineFailed, match=r"MLP baseline: its training in a background "
                                             r"process failed: \w+Error: .*no-such-dataset"):
        job.wait()
    assert not job.alive and job._proc.exitcode == 0


def test_stop_ends_a_running_child(tmp_path, one_thread):
    """Ctrl-C or an error in the parent: leaving the context ends the child (no orphan)."""
    from torchdnn.training.background import BackgroundTraining
    from torchdnn.training.settings import mlp_config

    cfg = mlp_config({"dataset": {"recipe": None, "dir": str(tmp_path / "none")},
                      "name": "dnn", "out": str(tmp_path)})
    with pytest.raises(KeyboardInterrupt), BackgroundTraining(cfg, tmp_path, "MLP") as job:
        assert job.alive
        raise KeyboardInterrupt
    assert not job.alive and job._proc.exitcode is not None


def test_cli_reports_a_failed_background_training_in_one_line(tmp_path, monkeypatch, capsys):
    import torchdnn.runner as experiments
    from torchdnn.cli import main
    from torchdnn.training.background import BaselineFailed

    def fail(*args, **kwargs):
        raise BaselineFailed("MLP baseline: its training in a background process failed: "
                             "RuntimeError: boom")

    monkeypatch.setattr(experiments, "run_experiment", fail)
    assert main(["run", "pipeline", "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("torchdnn run: error: MLP baseline: its training in a background process "
                   "failed: RuntimeError: boom")


def test_the_child_does_not_rerun_the_parents_script(tmp_path):
    """A user script without an ``if __name__ == "__main__"`` guard: spawn would import it
    again in the child (running its top-level code twice); the child must not."""
    import os
    import subprocess
    import sys

    marker = tmp_path / "runs.txt"
    script = tmp_path / "user_script.py"
    script.write_text(f"""
import pathlib
pathlib.Path({str(marker)!r}).open("a").write("ran\\n")
from torchdnn.training.background import BackgroundTraining, BaselineFailed
from torchdnn.training.settings import mlp_config
cfg = mlp_config({{"dataset": {{"recipe": None, "dir": {str(tmp_path / "none")!r}}},
                  "name": "dnn", "out": {str(tmp_path)!r}}})
try:
    BackgroundTraining(cfg, {str(tmp_path)!r}, "MLP baseline").wait()
except BaselineFailed as exc:
    print("failed as expected:", exc)
""")
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "failed as expected: MLP baseline" in done.stdout, done.stdout + done.stderr
    assert marker.read_text() == "ran\n"  # once: the parent only
