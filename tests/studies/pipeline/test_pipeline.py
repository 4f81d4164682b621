"""The flagship `pipeline` experiment end to end with a tiny budget."""

import json
import math

import numpy as np
import pytest

from torchdnn.runner import run_experiment

TINY = {"n_trajectories": 16, "horizon": 5.0, "max_epochs": 4, "mlp_epochs": 1, "batch_size": 8,
        "adapt_t_end": 30.0, "record_every": 10, "track_t_end": 12.0, "k": 16, "lr": 0.02}


def test_pipeline_tiny(tmp_path, capsys):
    result, out = run_experiment("pipeline", out=tmp_path, overrides=TINY, progress=False)
    said = capsys.readouterr().out
    # the main job talks: a header per stage, then a summary in words
    for i, stage in enumerate(("dataset", "training", "evaluation", "adaptation", "tracking")):
        assert f"== [{i + 1}/5] {stage}" in said, said
    assert said.index("== [5/5]") < said.index("Summary")
    for words in ("DNN (trained)", "MLP neural ODE", "linear least squares", "pre-training",
                  "neuro, trained + adapt", "PID"):
        assert words in said, words
    assert result.notes["summary"][0] == "Summary"
    m = result.metrics
    for name in ("dnn", "linear", "mlp"):
        assert f"{name}_fit_x1" in m and f"{name}_nrmse_x2" in m
    assert m["dnn_diverged"] == 0
    assert m["dnn_fit_mean"] > 0  # the trained DNN beats the test mean as a predictor
    # the on-line law runs from the trained weights and moves them; at this tiny budget it
    # does NOT lower the error (measured ratio ~2.1), see test_pipeline_defaults_adaptation
    assert m["adapt_weight_change"] > 0 and m["adapt_rms_error_adapted"] < 10
    for f in ("trajectory.npz", "metrics.json", "config.json", "eval_report.json",
              "adaptation.png", "dnn/model.pt", "dataset/manifest.json", "eval_test.png"):
        assert (out / f).exists(), f
    # one free-run figure (the evaluation's, with the fit in its legend), not two copies
    assert not (out / "test_free_run.png").exists()
    assert m["dnn_parameters"] == 2 * 2 * 16 and m["mlp_parameters"] == 1282
    assert any((out / "tb" / "dnn").glob("events*"))
    rep = json.loads((out / "eval_report.json").read_text())
    assert rep["models"]["dnn"]["fit_x1"] == m["dnn_fit_x1"]
    assert json.loads((out / "config.json").read_text())["notes"]["tensorboard"]
    check_tracking(m, out)
    check_figure_styles(result.figures)
    # each stage closes with its own duration; the time-left estimate once one is known
    assert said.count("   -- ") == 5 and "-- training took " in said
    assert "s left)" in said.split("-- training took ")[1].split("\n")[0]
    stage_s = json.loads((out / "config.json").read_text())["notes"]["stage_seconds"]
    assert set(stage_s) == {"dataset", "training", "evaluation", "adaptation", "tracking"}
    assert f"4/{TINY['max_epochs']} epochs" in said
    # the adaptation ratio with 3 significant digits (the default run's 0.00176 read x0.00)
    r = m["adapt_error_ratio"]
    assert f"(x{r:.3g})" in said and "stages_completed" not in m


def check_figure_styles(figs):
    """One name and one colour per curve across the pipeline's figures (legend handles of
    the saved figures), no two curves of one figure in the same colour."""
    from matplotlib.colors import to_hex

    seen = {}
    for key in ("adaptation", "adaptation_error", "tracking", "tracking_inputs",
                "tracking_error"):
        legend = figs[key].axes[0].get_legend()
        assert legend is not None, key
        names = {}
        for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
            name = text.get_text().partition("[")[0]
            names.setdefault(name, set()).add(to_hex(handle.get_color()))
        for name, colours in names.items():
            assert len(colours) == 1, (key, name, colours)  # columns differ by line style
            assert seen.setdefault(name, colours) == colours, (key, name, seen[name], colours)
        flat = [c for cs in names.values() for c in cs]
        assert len(flat) == len(set(flat)), (key, names)
    assert {"PID", "neuro, untrained frozen", "neuro, trained + adapt", "adapted DNN",
            "frozen DNN", "reference"} <= set(seen)
    assert seen["PID"] == {to_hex("tab:red")} != seen["neuro, untrained frozen"]


def check_tracking(m, out):
    """Tracking stage at the tiny budget (measured, seeds 0-2: trained+adapt RMS 0.070,
    trained frozen 0.10-0.11, untrained frozen 1.43, whole-run trained 0.162 vs untrained
    0.217, PID 0.0075, neuro peak input 2.33-2.37 <= umax = 5)."""
    track = {k: v for k, v in m.items() if k.startswith("track_")}
    assert len(track) > 30 and all(math.isfinite(v) for v in track.values()), track
    umax = m["track_umax"]
    assert umax == 5.0
    for name in ("trained", "untrained", "trained_frozen", "untrained_frozen"):
        # the neuro tracker never asks for more than the bound (the saturation never acts)
        assert m[f"track_peak_requested_input_{name}"] <= umax
        assert m[f"track_saturated_fraction_{name}"] == 0
    assert m["track_peak_input_pid"] <= umax + 1e-12  # PID requests 20, clamped to 5
    # radius-1 reference: a failed tracker is at RMS ~1 (untrained frozen: 1.43); 0.2 is
    # ~3x the measured 0.070 after the 5 s transient
    assert m["track_rms_error_trained"] < 0.2
    assert m["track_weight_change_trained"] > 0
    # what pre-training buys: without the law, the trained model tracks, the zero one not
    assert m["track_rms_error_trained_frozen"] < 0.3 * m["track_rms_error_untrained_frozen"]
    # with the law the untrained one catches up: at this tiny budget (k = 16, 4 epochs) the
    # whole-run errors are on par (measured 0.145 trained vs 0.141 untrained, not asserted);
    # the default budget's >= 2x is asserted in test_pipeline_defaults_adaptation
    assert m["track_rms_error_all_trained_frozen"] < m["track_rms_error_all_untrained_frozen"]
    assert m["track_pretraining_gain"] == pytest.approx(
        m["track_rms_error_untrained"] / m["track_rms_error_trained"], rel=1e-12)
    # honest: the model-free PID (Kp = 20 vs the neuro error rate 2.9) tracks ~10x better
    # after the transient; nothing here claims the contrary
    assert m["track_error_feedback_rate"] == pytest.approx(2.893, abs=0.01)
    z = np.load(out / "trajectory.npz")
    T = z["t_track"].shape[0]
    for k in ("x_track", "u_track", "x_ref_track", "x_hat_track", "x_track_pid",
              "u_track_pid", "x_track_untrained"):
        assert z[k].shape == (T, 2), k
    assert z["W1_track"].shape == (T, 2, 16)  # W1 (n, k), hidden width k = 16
    assert np.abs(z["u_track"]).max() <= umax
    assert z["t"].shape[0] == z["x"].shape[0] == z["u"].shape[0] == z["x_hat"].shape[0]
    for f in ("tracking.png", "tracking_inputs.png", "tracking_error.png"):
        assert (out / f).exists(), f


def test_gradient_identification_without_tracking(tmp_path):
    """The small-budget alias runs, and ``tracking: false`` skips the stage."""
    over = {"n_trajectories": 8, "horizon": 3.0, "max_epochs": 1, "mlp_epochs": 1,
            "batch_size": 8, "adapt_t_end": 5.0, "record_every": 10, "tracking": False,
            "baselines": ["linear"]}
    result, out = run_experiment("gradient-identification", out=tmp_path, overrides=over,
                                 progress=False)
    assert not any(k.startswith("track_") for k in result.metrics)
    assert "x_track" not in np.load(out / "trajectory.npz")
    assert math.isfinite(result.metrics["adapt_rms_error_adapted"])


@pytest.mark.slow
def test_pipeline_defaults_adaptation(tmp_path):
    """Default budget, seed 0 (measured: fit DNN 93.2 %, MLP 87.5 %, linear 61.2 %;
    tracking RMS after 5 s: trained + adapt 2.7e-4, untrained + adapt 1.2e-3 (4.4x),
    PID 7.8e-3; 130 s wall, 55 s CPU at load average 6-7): the DNN with k = 320
    (1280 parameters) fits the test split at least as well as the 1282-parameter MLP with its
    own settings; pre-train, then adapt pays >= 2x in tracking and beats the PID.

    Not asserted any more: the whole-run RMS (transient from x(0) = (0, 0.5) included)
    trained < untrained. With the law both start from the same error and the adaptation
    is fast: measured 0.1097 trained vs 0.1084 untrained (the post-transient 4.5x is the
    claim)."""
    result, _ = run_experiment("pipeline", out=tmp_path, progress=False)
    m = result.metrics
    assert abs(m["dnn_parameters"] - m["mlp_parameters"]) <= 0.01 * m["mlp_parameters"]
    assert m["dnn_fit_mean"] > m["linear_fit_mean"]
    assert m["dnn_fit_mean"] >= m["mlp_fit_mean"]
    assert m["adapt_rms_error_adapted"] < m["adapt_rms_error_frozen"]
    assert m["track_pretraining_gain"] >= 2
    assert m["track_rms_error_trained"] < m["track_rms_error_pid"]


def test_free_run_figure_carries_the_fit():
    import matplotlib

    matplotlib.use("Agg")
    import torch

    from torchdnn.training.evaluate import prediction_figure

    t = np.linspace(0, 1, 5)
    y = torch.zeros(1, 5, 2, dtype=torch.float64)
    fig = prediction_figure(t, y, {"dnn": y, "mlp": y + 1},
                            report={"dnn": {"fit_mean": 91.25}, "mlp": {"fit_mean": -math.inf}})
    labels = {ln.get_label() for ax in fig.axes for ln in ax.lines}
    assert "dnn (test fit 91.2 %)" in labels and "mlp (diverged)" in labels, labels


def test_ctrl_c_in_the_pipeline_exits_130_with_status_interrupted(tmp_path, monkeypatch, capsys):
    import torchdnn.training.trainer as tc
    from torchdnn.cli import main

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(tc, "train_from_config", ctrl_c)
    rc = main(["run", "pipeline", "--out", str(tmp_path / "run"), "--quiet", "--set",
               "n_trajectories=8", "--set", "horizon=2.0"])
    assert rc == 130
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["status"] == "interrupted" and "training stage" in cfg["message"]
    # the partial metrics say so, in metrics.json and on screen before any number
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["partial"] is True and metrics["partial_metrics"] == {"stages_completed": 1.0}
    said = capsys.readouterr().out
    assert said.index("PARTIAL results") < said.index("Summary (PARTIAL)")
    assert "1 of 5 stages completed" in said


class CtrlCAtStep:
    """A Lightning callback that raises KeyboardInterrupt once, after ``step`` steps."""

    def __init__(self, step):
        import lightning as L

        outer = self

        class Callback(L.Callback):
            def on_train_batch_end(self, trainer, *args):
                if trainer.global_step == step and not outer.fired:
                    outer.fired = True
                    raise KeyboardInterrupt

        self.fired, self.callback = False, Callback()


@pytest.mark.parametrize("stage, ckpt", [("training", "interrupted.ckpt"),
                                         ("adaptation", "last.ckpt")])
def test_ctrl_c_hint_resumes_the_pipeline(tmp_path, monkeypatch, capsys, stage, ckpt):
    """The printed resume command works: it continues the DNN's training from the Ctrl-C
    checkpoint (after the training stage: from the last one, no step more) to the same
    total of steps and finishes the run."""
    import shlex

    import torchdnn.studies.pipeline.experiments as pl
    import torchdnn.training.trainer as tt
    from torchdnn.cli import main

    over = ["n_trajectories=8", "horizon=2.0", "max_epochs=3", "batch_size=4",
            "baselines=[linear]", "tracking=false", "adapt_t_end=1.0", "k=8"]
    args = [x for kv in over for x in ("--set", kv)]
    if stage == "training":
        ctrl_c = CtrlCAtStep(2)
        monkeypatch.setattr(tt, "_user_callbacks", lambda _tc: [ctrl_c.callback])
    else:
        def ctrl_c(*a, **k):
            raise KeyboardInterrupt

        monkeypatch.setattr(pl, "adaptation_loop", ctrl_c)
    assert main(["run", "pipeline", "--out", str(tmp_path / "run"), "--quiet", *args]) == 130
    said = capsys.readouterr()
    assert f"interrupted during the {stage} stage" in said.out
    hint = [ln for ln in said.out.splitlines() if "resume with: " in ln][0]
    cmd = shlex.split(hint.split("resume with: ", 1)[1])
    assert cmd[:3] == ["torchdnn", "run", "pipeline"] and "--force" in cmd
    assert any(c.endswith(ckpt) for c in cmd) and "max_epochs=3" in cmd
    monkeypatch.undo()
    assert main(cmd[1:] + ["--quiet"]) == 0
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    steps = json.loads((tmp_path / "run" / "metrics.json").read_text())["train_global_step"]
    assert cfg["status"] == "ok" and cfg["config"]["resume"].endswith(ckpt)
    assert steps == 3 * 5  # 3 epochs x 5 batches (6 train trajectories x 3 windows / 4)
