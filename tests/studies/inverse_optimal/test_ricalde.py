"""Bounded inverse-optimal tracking (Ricalde & Sanchez eq. 22) and the Ricalde experiments."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchdnn.control.inverse_optimal import (
    BoundedInverseOptimalControl,
    bounded_control,
    inverse_optimal_gain,
    lin_sontag_gain,
    ultimate_bound_beta,
)
from torchdnn.identifiers.rhonn import RHONN
from torchdnn.plants.chaotic import DuffingReference
from torchdnn.runner import run_experiment
from torchdnn.sim import simulate
from torchdnn.studies.inverse_optimal.ricalde import ricalde_loop

D64 = torch.float64


def _controller(**kw) -> BoundedInverseOptimalControl:
    return BoundedInverseOptimalControl(RHONN(2, A=-5.0), DuffingReference(), **kw)


def _law_np(LfV, en, chi, phi, w_b, umax):
    """Eq. 22 written out literally (numpy, no stabilisation)."""
    a = umax * en
    Lf1 = LfV + chi * w_b * en**2 / (en + phi)
    Lf2 = LfV + chi * w_b * en
    return (Lf1 + np.sqrt(Lf2**2 + a**4)) / (en**2 * (1 + np.sqrt(1 + a**2)))


floats = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-6, 1e2), wscale=st.floats(0, 50),
       chi=st.floats(1.01, 10), phi=st.floats(1e-4, 10), w_b=st.floats(0, 10),
       umax=st.floats(1e-3, 100), eps=st.sampled_from([0.0, 1e-3, 0.1]))
def test_control_bounded_for_random_states_and_weights(seed, scale, wscale, chi, phi, w_b,
                                                       umax, eps):
    g = torch.Generator().manual_seed(seed)
    ctrl = _controller(chi=chi, phi=phi, w_b=w_b, umax=umax, eps=eps)
    x_ref = 2 * torch.randn(8, 2, generator=g, dtype=D64)
    x = x_ref + scale * torch.randn(8, 2, generator=g, dtype=D64)
    x[0] = x_ref[0]  # e = 0 exactly
    W = wscale * torch.randn(8, 2, 12, generator=g, dtype=D64)
    q = ctrl.law(torch.tensor(1.3, dtype=D64), x, x_ref, W)
    unorm = q["u"].norm(dim=-1)
    assert bool(torch.isfinite(q["u"]).all()) and bool(torch.isfinite(q["k"]).all())
    assert float(unorm.max()) <= umax * (1 + 1e-12)
    assert float(q["u"][0].abs().max()) == 0.0


def test_formula_matches_eq22_and_respects_bound_inside_region():
    rng = np.random.default_rng(1)
    LfV = rng.normal(0, 3, 200)
    en = rng.uniform(1e-3, 3, 200)
    chi, phi, w_b, umax = 2.1, 0.1, 0.5, 5.0
    k = inverse_optimal_gain(torch.tensor(LfV), torch.tensor(en), chi=chi, phi=phi, w_b=w_b,
                             umax=umax).numpy()
    assert np.allclose(k, _law_np(LfV, en, chi, phi, w_b, umax), rtol=1e-9, atol=1e-12)
    # El-Farra-Christofides region Lf2 <= umax |e|: the formula itself gives |u| <= umax
    inside = LfV + chi * w_b * en <= umax * en
    assert inside.sum() > 50
    assert np.all(np.abs(k[inside]) * en[inside] <= umax * (1 + 1e-12))
    # outside it the raw formula exceeds umax somewhere: the projection is needed
    assert np.any(np.abs(k) * en > umax)


def test_reduces_to_lin_sontag_when_wb_zero():
    g = torch.Generator().manual_seed(3)
    ctrl = _controller(w_b=0.0, umax=2.0)
    x_ref = torch.randn(64, 2, generator=g, dtype=D64)
    x = x_ref + torch.randn(64, 2, generator=g, dtype=D64)
    W = torch.randn(64, 2, 12, generator=g, dtype=D64)
    q = ctrl.law(torch.tensor(0.0, dtype=D64), x, x_ref, W)
    e = x - x_ref
    b = e.norm(dim=-1).numpy()
    a = q["LfV"].numpy()
    # Lin & Sontag (1991), bounded universal formula, written out
    k_ls = (a + np.sqrt(a**2 + (2.0 * b) ** 4)) / (b**2 * (1 + np.sqrt(1 + (2.0 * b) ** 2)))
    inside = a <= 2.0 * b  # where the formula needs no projection
    assert inside.sum() > 10
    assert np.allclose(q["k"].numpy(), k_ls, rtol=1e-10)
    assert np.allclose(q["u"].numpy()[inside], (-k_ls[:, None] * e.numpy())[inside], rtol=1e-10)
    assert torch.allclose(lin_sontag_gain(q["LfV"], e.norm(dim=-1), 2.0), q["k"], rtol=1e-12)


def test_drift_is_model_of_eq18():
    ctrl = _controller()
    g = torch.Generator().manual_seed(5)
    x, x_ref = torch.randn(3, 2, generator=g, dtype=D64), torch.randn(3, 2, generator=g,
                                                                      dtype=D64)
    W = torch.randn(3, 2, 12, generator=g, dtype=D64)
    t = torch.tensor(0.7, dtype=D64)
    f_r = DuffingReference().f(t, x_ref)
    Wz = (W * ctrl.identifier.features(x, x).unsqueeze(-2)).sum(-1)
    expected = ((x - x_ref) * (Wz - 5.0 * x_ref - f_r)).sum(-1)
    assert torch.allclose(ctrl.law(t, x, x_ref, W)["LfV"], expected, atol=1e-13)


def test_zero_error_no_nan_in_gradients_and_smoothing():
    for eps in (0.0, 0.05):
        ctrl = _controller(eps=eps)
        x_ref = torch.tensor([[0.4, -0.2]], dtype=D64)
        x = x_ref.clone().requires_grad_(True)
        W = torch.full((1, 2, 12), 0.3, dtype=D64)
        q = ctrl.law(torch.tensor(0.0, dtype=D64), x, x_ref, W)
        assert float(q["u"].detach().abs().max()) == 0.0
        (grad,) = torch.autograd.grad(q["u"].sum() + q["cost_rate"].sum(), x)
        assert bool(torch.isfinite(grad).all())
    # near e = 0: unit-vector behaviour without smoothing, continuous with it
    W = torch.full((1, 2, 12), 0.3, dtype=D64)
    x_ref = torch.tensor([[0.4, -0.2]], dtype=D64)
    d = torch.tensor([[1.0, 1.0]], dtype=D64) / math.sqrt(2)
    for r in (1e-3, 1e-6):
        u0 = _controller().law(torch.tensor(0.0), x_ref + r * d, x_ref, W)["u"].norm()
        u1 = _controller(eps=0.05).law(torch.tensor(0.0), x_ref + r * d, x_ref, W)["u"].norm()
        assert float(u0) > 0.2  # does not vanish as e -> 0
        assert float(u1) < 30 * r  # Lipschitz: k(0) ~ chi w_b / eps = 21
    q = bounded_control(torch.tensor([100.0]), torch.tensor([[3.0, 4.0]]), 5.0)
    assert float(q[0].norm()) == pytest.approx(5.0) and float(q[1]) == pytest.approx(0.01)


@pytest.mark.parametrize("name,value", [("chi", 1.0), ("chi", 0.5), ("phi", 0.0),
                                        ("phi", -1.0), ("umax", 0.0), ("umax", -2.0),
                                        ("w_b", -0.1), ("eps", -1.0)])
def test_invalid_parameters_rejected(name, value):
    with pytest.raises(ValueError, match=rf"^{name}: expected {name} >"):
        _controller(**{name: value})
    with pytest.raises(ValueError, match=rf"^{name}:"):
        _controller(**{name: torch.tensor([1.5, value])})


def test_per_sample_parameter_length_checked():
    ctrl = _controller(phi=torch.tensor([0.1, 0.2, 0.3]))
    x = torch.zeros(2, 2, dtype=D64)
    with pytest.raises(ValueError, match="phi"):
        ctrl.law(torch.tensor(0.0), x, x + 1, torch.zeros(2, 2, 12, dtype=D64))


def test_beta():
    assert float(ultimate_bound_beta(0.1, 2.1, 0.5)) == pytest.approx(0.5 * 0.01 / 1.1**2)


def test_batched_parameters_equal_single_runs():
    phis, umaxs = [0.1, 1.0], [5.0, 1.5]
    kw = {"t_on": 0.5}
    loop = ricalde_loop(phi=torch.tensor(phis), umax=torch.tensor(umaxs), **kw)
    batched = simulate(loop, (0.0, 1.5), 2e-3, method="euler", batch=2, record_every=50,
                       progress=False)
    for i in range(2):
        single = simulate(ricalde_loop(phi=torch.tensor([phis[i]]),
                                       umax=torch.tensor([umaxs[i]]), **kw),
                          (0.0, 1.5), 2e-3, method="euler", record_every=50, progress=False)
        for sig in ("plant.x", "ctrl.u", "law.W", "ctrl.J"):
            assert torch.allclose(batched[sig][:, i], single[sig][:, 0], atol=1e-12), sig
    assert float(batched["ctrl.u"][:, 1].norm(dim=-1).max()) <= 1.5 + 1e-12
    assert float(batched["ctrl.u"][batched.t < 0.5].abs().max()) == 0.0  # off before t_on


def test_scalar_and_per_sample_parameters_agree_with_smoothing():
    # with eps = 0 the switching near e = 0 amplifies 1-ulp differences between the float
    # and the tensor code paths to O(dt); the smoothed law is Lipschitz, so they agree
    kw = {"t_on": 0.5, "eps": 0.05}
    a = simulate(ricalde_loop(phi=torch.tensor([0.1, 0.1]), **kw), (0.0, 1.5), 2e-3,
                 method="euler", batch=2, record_every=50, progress=False)
    b = simulate(ricalde_loop(phi=0.1, **kw), (0.0, 1.5), 2e-3, method="euler",
                 record_every=50, progress=False)
    assert torch.allclose(a["plant.x"][:, 0], b["plant.x"][:, 0], atol=1e-9)
    assert torch.allclose(a["plant.x"][:, 1], b["plant.x"][:, 0], atol=1e-9)


def test_tracking_experiment_defaults(tmp_path):
    # defaults of section V, horizon shortened to 8 s (RMS over the last 2 s)
    res, out = run_experiment("ricalde-tracking", out=tmp_path,
                              overrides={"t_end": 8.0, "window": 2.0}, progress=False)
    m = res.metrics
    assert res.status == "ok"
    # bound, not a value: the switching law amplifies round-off (the 20 s default run gives
    # 6.4e-3 over its last 10 s: README table, rebuilt by benchmarks/readme_table.py)
    assert m["rms_tracking_error"] < 1.5e-2
    assert m["max_abs_u"] <= 5.0 * (1 + 1e-12)
    assert m["u_norm_at_switch_on"] == pytest.approx(5.0, rel=1e-9)  # saturated at switch-on
    assert m["projection_active_time_first_s"] > 0.05
    assert m["rms_identification_error_before_on"] < 0.3
    # cost functional: exact identity (trapezoid on the record) and J <= V(t_on)
    scale = abs(m["J_term_Ae"]) + abs(m["J_term_disturbance"]) + m["V_switch_on"]
    assert abs(m["J_identity_residual"]) < 5e-3 * scale
    assert m["J"] < m["V_switch_on"]
    # counting e^T A e in LfV (the paper's f_t) leaves only the disturbance slack
    # int (e^T w_per - w_b |e|) <= 0 and the projection excess: J close to V(t_on) (0.93 V)
    assert 0.85 * m["V_switch_on"] < m["J_full_drift"] < m["V_switch_on"]
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["rms_tracking_error"] == pytest.approx(m["rms_tracking_error"])
    for f in ("states", "phase_reference", "phase_plant", "inputs", "weights", "cost"):
        assert (out / f"{f}.png").exists()


@pytest.mark.slow
def test_tracking_experiment_full_defaults(tmp_path):
    res, _ = run_experiment("ricalde-tracking", out=tmp_path, progress=False)
    m = res.metrics
    # last 10 s of 20 s: measured 6.40e-3 and max 3.16e-2 (torch 2.13 CPU, float64; earlier
    # builds gave 5.4e-3 / 2.8e-2: the switching law amplifies round-off of the stepping
    # order, so the test bounds the values instead of pinning them)
    assert m["rms_tracking_error"] < 1e-2
    assert m["max_tracking_error"] < 5e-2
    assert m["max_abs_u"] <= 5.0 * (1 + 1e-12)
    assert m["settling_time"] < 2.0  # |e| < 0.05 for good after 0.42 s


@pytest.mark.slow
def test_sweep_experiment(tmp_path):
    res, _ = run_experiment("ricalde-sweep", out=tmp_path,
                            overrides={"t_end": 12.0, "phis": [0.02, 2.0], "chis": [],
                                       "umaxs": [0.5]}, progress=False)
    m = res.metrics
    assert m["scenarios"] == 3.0
    # the error bound shrinks with phi; a too small umax cannot track
    assert m["max_tracking_error_phi_0.02"] < m["max_tracking_error_phi_2"]
    assert m["rms_tracking_error_umax_0.5"] > 10 * m["rms_tracking_error_phi_0.02"]
    assert m["max_abs_u_umax_0.5"] <= 0.5 * (1 + 1e-12)
