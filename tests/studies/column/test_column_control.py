"""The 40 000 s column-control scenario (book 10.4) with the neuro controller (10.14-10.25,
input limits, sign-informed W2(0)) and the decentralised PI: slow reproduction runs that
assert the numbers of the README section (measured values in the comments)."""

from __future__ import annotations

import math
import re

import pytest

from torchdnn.runner.base import run_experiment


@pytest.mark.slow
def test_book_w2_identity_stops_at_once(tmp_path):
    """The book's W2(0) = I has the wrong sign pattern: the neuro loop turns the cut the
    wrong way and B = L_14 - R_V goes negative within a minute (measured t = 42.6 s)."""
    res, _ = run_experiment("column-control", out=tmp_path, progress=False,
                            overrides={"methods": ["neuro"], "W2_init": "book",
                                       "t_end": 2000.0})
    assert res.status == "diverged"
    assert "bottoms B" in res.message
    assert res.metrics["neuro_ok"] == 0.0
    # the plant's error names the time; the first 10 000 s segment kept nothing
    t_stop = float(re.search(r"at t = ([0-9.e+-]+) s", res.message).group(1))
    assert 10.0 < t_stop < 100.0


@pytest.mark.slow
def test_book_schedule_runs_through_and_misses_only_the_unreachable(tmp_path):
    """Both controllers complete the 40 000 s. The second set point (0.3, 0.9) is on the
    attainable curve and both hold it; the first and third are not, and no output on the
    curve is closer to them than ``unreachable_by`` (0.038 and 0.129): both methods'
    errors stay at or above that bound (0.95: the records include the slow approach;
    at steady state the bound is exact up to the 1e-8 leakage)."""
    res, _ = run_experiment("column-control", out=tmp_path, progress=False)
    m = res.metrics
    assert res.status == "ok", res.message
    for method in ("pi", "neuro"):
        assert m[f"{method}_t_reached"] == 40000.0
        assert m[f"{method}_ok"] == 1.0
        # sp2 reachable: held (measured neuro < 1e-4 after settling; PI 0.003 / 0.005
        # in the earlier LSODA runs) -- 0.01 is 10 % of the set-point change
        assert m[f"{method}_sp2_mean_abs_err_x11"] < 0.01
        assert m[f"{method}_sp2_mean_abs_err_x155"] < 0.01
        for sp in ("sp1", "sp3"):
            assert m[f"{method}_{sp}_mean_err_norm"] >= 0.95 * m[f"{sp}_unreachable_by"]
        # sum_j x_ij = 1 drifts only by integration error (the model conserves it to
        # rounding): measured 2.4e-9 (neuro, BDF) and 2.0e-10 (PI, LSODA) at rtol 1e-6
        assert m[f"{method}_fraction_sum_error"] < 1e-8
        assert m[f"{method}_bubble_residual_max"] < 1e-8
        assert m[f"{method}_inventory_balance_rel"] < 1e-4  # trapezoid over 50 s records
        assert m[f"{method}_u_min_reached_RL"] >= 0.5 - 1e-12  # the input limits hold
        assert m[f"{method}_u_min_reached_RV"] >= 0.5 - 1e-12
    assert m["sp1_unreachable_by"] == pytest.approx(0.0379, abs=1e-4)
    assert m["sp2_unreachable_by"] < 1e-9
    assert m["sp3_unreachable_by"] == pytest.approx(0.1288, abs=1e-4)


@pytest.mark.slow
def test_reachable_schedule_is_reached_and_feed_step_rejected(tmp_path):
    """The book's set points projected on the attainable curve (``set_points_mode=
    reachable``): both controllers reach them and return after the feed step. Bounds
    are a few times the measured values (see the README section / note_13b)."""
    res, _ = run_experiment("column-control", out=tmp_path, progress=False,
                            overrides={"set_points_mode": "reachable", "neuro_solver": "Radau"})
    m = res.metrics
    assert res.status == "ok", res.message
    for method, tol in (("neuro", 0.002), ("pi", 0.012)):
        assert m[f"{method}_t_reached"] == 40000.0
        for w in ("sp1", "sp2", "sp3", "feed"):
            assert m[f"{method}_{w}_dist_to_reachable"] < tol, (method, w)
        for y in ("x155", "x11"):
            assert m[f"{method}_feed_recovered_{y}"] == 1.0
            assert m[f"{method}_feed_final_dev_{y}"] < 0.005  # the recovery band
            assert not math.isnan(m[f"{method}_feed_recovery_s_{y}"])
    # the feed step does disturb the PI loop (measured max deviation 0.116 in x155)
    assert m["pi_feed_max_dev_x155"] > 0.02
