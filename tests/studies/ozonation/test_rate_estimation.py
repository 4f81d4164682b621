"""Rate constants of the ozonation compounds from c_gas alone (ours): the regressors of the
ozone balance, the fit, its propagated uncertainty, the labelling, and the cases where the
data cannot separate the constants (k1 = k2, Q = 0, too short a transient)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchdnn.runner.base import run_experiment
from torchdnn.sim import simulate
from torchdnn.studies.ozonation.estimation import rate_fit_loop
from torchdnn.studies.ozonation.rate_estimation import (
    OzoneBalanceIntegrals,
    cumtrapz,
    fit_rate_constants,
    rate_order,
    whiten,
)

F64 = torch.float64


def _fit(preset="9.7.1", t_end=30.0, noise=0.0, every=10, seed=0, std=None, **over):
    loop, r, bal = rate_fit_loop(preset, noise=noise, t_end=t_end, seed=seed, **over)
    tr = simulate(loop, (0.0, t_end), 0.1, progress=False)
    tau, Y = tr["balance.tau"][:, 0, 0], tr["balance.Y"][:, 0, 0]
    ends = torch.arange(every, len(tr.t), every)
    std = max(noise, 1e-3) * r.c_gas_in if std is None else std
    fit = fit_rate_constants(tr.t, tau, Y, bal, ends=ends, c_gas_std=std,
                             corr_time=0.5 if noise else 0.0)
    return tr, r, fit


def test_balance_regressors_match_the_true_integrals():
    """tau_s = int Q dt / Q_scale and Y_s = int y dt / c_scale from c_gas alone (ozone
    balance 9.2, no differentiation) equal the integrals of the true Q and sum c_i
    (integrated here by the trapezoidal rule on 0.01 s samples, error ~1e-5 s)."""
    loop, r, bal = rate_fit_loop("9.7.2", t_end=5.0)
    tr = simulate(loop, (0.0, 5.0), 0.01, progress=False)
    p = r.physical(tr["plant.x"][:, 0])
    tau_true = cumtrapz(p["Q"] / r.Q_scale, tr.t)
    Y_true = cumtrapz(p["c"].sum(-1) / r.c_scale, tr.t)
    torch.testing.assert_close(tr["balance.tau"][:, 0, 0], tau_true, rtol=0, atol=2e-4)
    torch.testing.assert_close(tr["balance.Y"][:, 0, 0], Y_true, rtol=0, atol=2e-4)
    # and (*) holds: Y = sum_i c_i(0) int exp(-k_i tau) ds with the true k (to the
    # trapezoid's error in tau_true, ~1e-4 relative in exp(-k tau))
    theta = r.k * r.Q_scale / r.v_liq
    model = (torch.exp(-theta[:, None] * tau_true) * (r.c0 / r.c_scale)[:, None]).sum(0)
    torch.testing.assert_close(cumtrapz(model, tr.t), Y_true, rtol=1e-4, atol=0)


def test_whitening_inverts_the_noise_map_built_from_its_definition():
    """B (c_gas errors -> residuals of (*)) built column by column from the perturbation of
    the balance; whiten(B x) = x."""
    torch.manual_seed(0)
    t = torch.cumsum(torch.rand(12, dtype=F64) + 0.1, 0)
    T = cumtrapz(torch.eye(12, dtype=F64), t).T  # (T f) = T @ f
    _, r, bal = rate_fit_loop("9.7.1")
    g = torch.randn(1, 12, dtype=F64)
    eye = torch.eye(12, dtype=F64)
    dG = -r.w_gas * T @ eye - r.v_gas * eye  # d G = dF - v_gas d c_gas
    dintQ = -dG / r.Ksat  # int Q = Qmax t - (G - G0) / Ksat
    dY = (dintQ - T @ dG) / (r.v_liq * r.c_scale)
    dm = T @ (g[0][:, None] * dintQ / r.Q_scale)  # model: d/dtau_s of sum a int exp(-th tau)
    B = dY - dm
    x = torch.randn(2, 3, 12, dtype=F64)
    torch.testing.assert_close(whiten(x @ B.T, g.expand(2, 12), t, bal), x, rtol=0,
                               atol=1e-9 * float(x.abs().max()))


@pytest.mark.parametrize("preset", ["9.7.1", "9.7.2"])
def test_noise_free_both_constants_within_5_percent_early(preset):
    """Target: both k within 5 % well before 150 s (30 s suffice), labelled k1 >= k2."""
    tr, r, fit = _fit(preset, 30.0)
    theta = r.k * r.Q_scale / r.v_liq
    rel = (fit.theta[-1] - theta).abs() / theta
    assert bool(fit.identifiable[-1])
    assert float(rel.max()) < 5e-3  # 9.7.2: 1.2e-3 (trapezoid of the fast start)
    assert bool((fit.theta_fit[:, 0] >= fit.theta_fit[:, 1]).all())
    assert float(fit.rel_std[-1].max()) < 0.05


def test_labelling_is_by_rate_for_equal_initial_concentrations():
    """Compound 1 slow, compound 2 fast, equal c(0): the estimator labels k1 >= k2, and
    rate_order labels the truth alike; unequal c(0) keep their own labels."""
    _, r, fit = _fit("9.7.1", 30.0, k=(1e4, 1e5))
    k_hat = fit.theta[-1] * r.v_liq / r.Q_scale
    torch.testing.assert_close(k_hat, torch.tensor([1e5, 1e4], dtype=F64), rtol=5e-3, atol=0)
    torch.testing.assert_close(rate_order(r.k, r.c0), torch.tensor([1e5, 1e4], dtype=F64))
    assert rate_order([1e4, 1e5], [1e-5, 2e-5]).tolist() == [1e4, 1e5]


@pytest.mark.slow
def test_propagated_standard_error_matches_the_spread_over_noise_seeds():
    """The covariance from the sensor noise (whitened Jacobian) predicts the
    spread of the estimates over independent noise realisations (9.7.1, 1 % noise, 40 s,
    12 seeds: the sample std has a ~20 % sampling error, so a factor 2 either way fails)."""
    from torchdnn.plants.ozonation import OzonationReactor
    from torchdnn.sim import ClosedLoop
    from torchdnn.sim.signals import RandomSteps

    r = OzonationReactor.preset("9.7.1")
    a = math.sqrt(3.0) * 0.01 * r.c_gas_in / r.cgas_scale
    bal = OzoneBalanceIntegrals(r, noise=RandomSteps(1, 0.5, 41.0, -a, a, batch=12))
    tr = simulate(ClosedLoop({"plant": r, "balance": bal}, {"balance.x": "plant.x"}),
                  (0.0, 40.0), 0.1, batch=12, progress=False)
    theta = r.k * r.Q_scale / r.v_liq
    errs, stds = [], []
    for b in range(12):
        fit = fit_rate_constants(tr.t, tr["balance.tau"][:, b, 0], tr["balance.Y"][:, b, 0],
                                 bal, ends=torch.tensor([len(tr.t) - 1]),
                                 c_gas_std=0.01 * r.c_gas_in, corr_time=0.5)
        errs.append((fit.theta_fit[-1] / theta).log())
        stds.append(fit.rel_std[-1])
    errs, stds = torch.stack(errs), torch.stack(stds)
    ratio = errs.pow(2).mean(0).sqrt() / stds.mean(0)
    assert bool((ratio > 0.5).all()) and bool((ratio < 2.0).all()), ratio.tolist()


def test_equal_rate_constants_are_reported_not_separable(tmp_path, capsys):
    res, out = run_experiment("ozonation-estimation", out=tmp_path / "eq",
                              overrides={"k": [1e5, 1e5], "t_end": 25.0}, progress=False)
    m = json.loads((out / "metrics.json").read_text())
    assert m["identifiable"] == 0.0
    assert math.isnan(m["k1_rel_error"]) and math.isnan(m["k2_final"])
    assert m["time_to_5pct"] == math.inf
    err = capsys.readouterr().err
    assert "cannot be separated" in err and "k = 1e+05" in err
    assert "cannot be separated" in res.notes["identifiability"]


def test_no_dissolved_ozone_is_reported():
    """Q = 0 (no initial ozone, saturation 1e-6 of the preset): nothing reacts, the
    estimator says so."""
    _, r, fit = _fit("9.7.1", 20.0, Q0=0.0, Qmax=1.68e-14)
    assert not bool(fit.identifiable.any())
    assert bool(fit.theta.isnan().all())
    assert "no measurable reaction" in fit.reason and "Q = 0" in fit.reason


def test_too_short_a_transient_is_reported():
    """After 2 s the slow compound has decayed by 1.3 %: one rate fits, the constants are
    not reported; by 20 s they are."""
    _, r, fit = _fit("9.7.1", 2.0, every=5)
    assert not bool(fit.identifiable[-1]) and "cannot be separated" in fit.reason
    _, r, fit = _fit("9.7.1", 20.0, every=50)
    assert bool(fit.identifiable[-1]) and fit.reason == ""


def test_bad_input_is_rejected_with_the_parameter_named():
    loop, r, bal = rate_fit_loop("9.7.1")
    t = torch.linspace(0, 1, 11, dtype=F64)
    z = torch.zeros(11, dtype=F64)
    with pytest.raises(ValueError, match="c_gas_std"):
        fit_rate_constants(t, z, z, bal, c_gas_std=0.0)
    with pytest.raises(ValueError, match="tau, Y"):
        fit_rate_constants(t, z[:5], z, bal, c_gas_std=1e-9)
    with pytest.raises(ValueError, match="ends"):
        fit_rate_constants(t, z, z, bal, ends=torch.tensor([20]), c_gas_std=1e-9)
    with pytest.raises(ValueError, match="corr_time"):
        fit_rate_constants(t, z, z, bal, c_gas_std=1e-9, corr_time=-1.0)
    with pytest.raises(TypeError, match="noise"):
        OzoneBalanceIntegrals(r, noise=0.01)
    with pytest.raises(ValueError, match="preset"):
        rate_fit_loop("9.7.3")
    with pytest.raises(ValueError, match="observer"):
        run_experiment("ozonation-estimation", overrides={"observer": "kalman"},
                       progress=False)
    with pytest.raises(ValueError, match="t_end"):
        run_experiment("ozonation-estimation", overrides={"t_end": 0.2}, progress=False)
    with pytest.raises(ValueError, match="k: expected"):
        run_experiment("ozonation-estimation", overrides={"k": 3.0}, progress=False)
    with pytest.raises(ValueError, match="k: only"):
        run_experiment("ozonation-estimation", overrides={"observer": "book", "k": [1.0, 2.0]},
                       progress=False)


def test_experiment_files(tmp_path):
    res, out = run_experiment("ozonation-estimation", out=tmp_path / "run",
                              overrides={"t_end": 20.0}, progress=False)
    z = np.load(out / "trajectory.npz")
    W = z["t_fit"].shape[0]
    assert z["k_hat"].shape == (W, 2) and z["k_rel_std"].shape == (W, 2)
    assert z["c_hat"].shape == (W, 2) and z["tau"].shape == z["t"].shape
    m = json.loads((out / "metrics.json").read_text())
    assert m["identifiable"] == 1.0 and m["k1_rel_error"] < 0.05 and m["k2_rel_error"] < 0.05
    assert m["time_to_5pct"] <= 15.0
    for name in ("rate_constants", "concentrations"):
        assert (out / f"{name}.png").exists()


# ------------------------------------------------------------------ the targets (slow)
@pytest.mark.slow
@pytest.mark.parametrize("preset,noise,t_tol", [("9.7.1", 0.0, 15.0), ("9.7.2", 0.0, 20.0),
                                                ("9.7.1", 0.01, 60.0),
                                                ("9.7.2", 0.01, 60.0)])
def test_targets_after_150_s(tmp_path, preset, noise, t_tol):
    """Both k within 5 % after 150 s noise-free (within 0.1 %, from 7 s / 12 s on), within
    10 % with 1 % noise (default seed: 9.7.1 0.09 % / 0.7 %, 9.7.2 6.4 % / 0.3 %, whose fast
    constant has a standard error of 4.6 %; the time is then that to 10 %)."""
    res, _ = run_experiment("ozonation-estimation", out=tmp_path / "run",
                            overrides={"preset": preset, "noise": noise}, progress=False)
    m = res.metrics
    tol = 1e-3 if noise == 0 else 0.1
    assert m["identifiable"] == 1.0
    assert m["k1_rel_error"] < tol and m["k2_rel_error"] < tol
    assert m["time_to_5pct" if noise == 0 else "time_to_10pct"] <= t_tol
