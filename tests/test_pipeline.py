"""The flagship `pipeline` experiment end to end with a tiny budget."""

import json

import pytest

from torchdnn.experiments import run_experiment

TINY = {"n_trajectories": 16, "horizon": 5.0, "max_epochs": 4, "mlp_epochs": 1, "batch_size": 8,
        "adapt_t_end": 30.0, "record_every": 10}


def test_pipeline_tiny(tmp_path):
    result, out = run_experiment("pipeline", out=tmp_path, overrides=TINY, progress=False)
    m = result.metrics
    for name in ("dnn", "linear", "mlp"):
        assert f"{name}_fit_x1" in m and f"{name}_nrmse_x2" in m
    assert m["dnn_diverged"] == 0
    assert m["dnn_fit_mean"] > 0  # the trained DNN beats the test mean as a predictor
    # the on-line law runs from the trained weights and moves them; at this tiny budget it
    # does NOT lower the error (measured ratio ~2.1), see test_pipeline_defaults_adaptation
    assert m["adapt_weight_change"] > 0 and m["adapt_rms_error_adapted"] < 10
    for f in ("trajectory.npz", "metrics.json", "config.json", "eval_report.json",
              "adaptation.png", "dnn/model.pt", "dataset/manifest.json"):
        assert (out / f).exists(), f
    assert any((out / "tb" / "dnn").glob("events*"))
    rep = json.loads((out / "eval_report.json").read_text())
    assert rep["models"]["dnn"]["fit_x1"] == m["dnn_fit_x1"]
    assert json.loads((out / "config.json").read_text())["notes"]["tensorboard"]


@pytest.mark.slow
def test_pipeline_defaults_adaptation(tmp_path):
    """Default budget (~1 min): measured adapted/frozen RMS error ratio 0.76."""
    result, _ = run_experiment("pipeline", out=tmp_path, progress=False)
    m = result.metrics
    assert m["dnn_fit_mean"] > m["linear_fit_mean"]
    assert m["adapt_rms_error_adapted"] < m["adapt_rms_error_frozen"]
