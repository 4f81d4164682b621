"""Tracking experiments (book ch. 7 Exp. 1.2, 1.3; book 6.1 compensators), short horizons."""

import json

import pytest

from torchdnn.experiments import run_experiment


def _metrics(name, tmp_path, overrides):
    run_experiment(name, out=tmp_path, overrides=overrides, progress=False)
    return json.loads((tmp_path / "metrics.json").read_text())


def test_lorenz_regulation_settles_at_both_set_points(tmp_path):
    # shortened schedule: set point 1 until 1.8 s, then set point 2 (book: 4.8 s)
    m = _metrics("lorenz-regulation", tmp_path,
                 {"t_end": 3.2, "t_switch": 1.8, "settle": 0.8, "baselines": False})
    # the sliding-mode identifier leaves a chattering error of ~ tau |x''| / 8: << 1 % of |x*|
    assert m["neuro_settling_error_set1"] < 0.15
    assert m["neuro_settling_error_set2"] < 0.15
    assert m["neuro_peak_input_after_1s"] < 300.0  # |f(x*)| = 198 at (11, 11, 45)
    assert (tmp_path / "states.png").exists()


def test_lorenz_tracking_small_bounded_error(tmp_path):
    m = _metrics("lorenz-tracking", tmp_path, {"t_end": 2.5, "baselines": False})
    assert m["neuro_rms_error_after_transient"] < 0.1
    assert m["neuro_max_error_after_transient"] < 0.2


@pytest.mark.slow
def test_tracking_compensators_table(tmp_path):
    m = _metrics("tracking-compensators", tmp_path, {"t_end": 2.0})
    assert m["exact_rms_error_after_transient"] < m["none_rms_error_after_transient"]
    assert m["exact_rms_error_after_transient"] < m["local-optimal_rms_error_after_transient"]
    assert m["local-optimal-constrained_peak_input"] <= 250.0 + 1e-6
    assert m["sliding_chattering_tv"] > m["local-optimal_chattering_tv"]
