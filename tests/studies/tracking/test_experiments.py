"""Tracking experiments (book ch. 7 Exp. 1.2, 1.3, 2.2, 3.2; book 6.1 compensators).

Short horizons in the default suite; the full-default runs are marked slow.
"""

import json

import pytest

from torchdnn.runner import run_experiment


def _metrics(name, tmp_path, overrides):
    run_experiment(name, out=tmp_path, overrides=overrides, progress=False)
    return json.loads((tmp_path / "metrics.json").read_text())


def test_lorenz_regulation_settles_at_both_set_points(tmp_path):
    # shortened schedule: set point 1 until 1.8 s, then set point 2 (book: 4.8 s)
    m = _metrics("lorenz-regulation", tmp_path,
                 {"t_end": 3.2, "t_switch": 1.8, "settle": 0.8, "baselines": False})
    # |x*| ~ 47 and 31: settling errors below 0.1 are < 0.3 % of the set points
    assert m["neuro_settling_error_set1"] < 0.1
    assert m["neuro_settling_error_set2"] < 0.1
    assert m["neuro_peak_input_after_1s"] < 300.0  # |f(x*)| = 198 at (11, 11, 45)
    assert (tmp_path / "states.png").exists()


def test_lorenz_tracking_small_bounded_error(tmp_path):
    m = _metrics("lorenz-tracking", tmp_path, {"t_end": 2.5, "baselines": False})
    assert m["neuro_rms_error_after_transient"] < 0.02
    assert m["neuro_max_error_after_transient"] < 0.1


def test_duffing_tracking_single_input_tracks_both_states(tmp_path):
    # one input on x2: x1 is steered through the filtered error s = D2 + c D1
    m = _metrics("duffing-tracking", tmp_path, {"t_end": 4.0})
    assert m["neuro_rms_error_after_transient"] < 0.05
    assert m["neuro_max_error_after_transient"] < 0.2
    assert m["neuro_rms_error_after_transient"] < m["pid_rms_error_after_transient"]


def test_chua_tracking_small_error(tmp_path):
    m = _metrics("chua-tracking", tmp_path, {"t_end": 3.0, "baselines": False})
    assert m["neuro_rms_error_after_transient"] < 0.01
    assert m["neuro_max_error_after_transient"] < 0.05


@pytest.mark.slow
def test_tracking_compensators_table(tmp_path):
    m = _metrics("tracking-compensators", tmp_path, {})
    rms = {k[: -len("_rms_error_after_transient")]: v for k, v in m.items()
           if k.endswith("_rms_error_after_transient")}
    assert rms["exact"] < rms["none"] and rms["exact"] < 0.005
    assert rms["derivative"] < 0.01
    # constrained local optimal: the bound binds during the transient and holds
    assert m["local-optimal_peak_input"] > 300.0
    assert m["local-optimal-constrained_peak_input"] <= 250.0 + 1e-6
    assert m["local-optimal-constrained_bound_active_fraction"] > 0.0
    assert m["local-optimal-constrained_qp_max_violation"] < 1e-6
    assert rms["local-optimal-constrained"] < 0.01
    # sign switching without boundary layer: larger error and more input energy
    assert rms["sliding"] > rms["sliding-bl"] and rms["sliding"] > rms["local-optimal"]
    assert m["sliding_input_energy"] > m["local-optimal_input_energy"]
    assert rms["pid"] > 10 * rms["local-optimal"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lorenz-regulation", "lorenz-tracking", "duffing-tracking",
                                  "chua-tracking"])
def test_full_defaults(name, tmp_path):
    m = _metrics(name, tmp_path, {})
    if name == "lorenz-regulation":
        assert m["neuro_settling_error_set1"] < 0.05
        assert m["neuro_settling_error_set2"] < 0.05
        assert m["neuro_settling_error_set1"] < m["pid_settling_error_set1"]
    else:
        assert m["neuro_rms_error_after_transient"] < 0.02
        assert m["neuro_rms_error_after_transient"] < m["pid_rms_error_after_transient"]
