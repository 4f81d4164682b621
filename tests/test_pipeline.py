"""The flagship `pipeline` experiment end to end with a tiny budget."""

import json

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
    # pre-train, then adapt: the on-line law lowers the error of the trained model
    assert m["adapt_rms_error_adapted"] < m["adapt_rms_error_frozen"]
    assert m["adapt_weight_change"] > 0
    for f in ("trajectory.npz", "metrics.json", "config.json", "eval_report.json",
              "adaptation.png", "dnn/model.pt", "dataset/manifest.json"):
        assert (out / f).exists(), f
    assert any((out / "tb" / "dnn").glob("events*"))
    rep = json.loads((out / "eval_report.json").read_text())
    assert rep["models"]["dnn"]["fit_x1"] == m["dnn_fit_x1"]
    assert json.loads((out / "config.json").read_text())["notes"]["tensorboard"]
